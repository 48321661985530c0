"""The reference anchor of the offline objectives: its closed form, and that it holds normal driving."""

import pytest
import torch

from tests.conftest import tiny_planner
from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.data.source import SceneSource
from trajhf_rl.modules.policy import frozen_copy
from trajhf_rl.objectives.anchor import AnchoredLoss, ReferenceAnchor
from trajhf_rl.objectives.ddpm import DDPMLoss


@pytest.fixture(scope="module")
def scenes(highway_scenes):
    return stack_scenes(highway_scenes[0], SceneSchema())


def test_anchor_matches_the_closed_form_of_a_shifted_noise_prediction(scenes):
    """eps_theta = eps_ref + d everywhere (the output bias shifted by d): with the x0 clip off,
    mu_theta - mu_ref = -coef_x0 * sqrt(1 - abar) / sqrt(abar) * d, so the step KL is
    (coef_x0 sqrt(1 - abar) / sqrt(abar))^2 * L * 2 * d^2 / (2 s_t^2), averaged over t = T .. 1."""
    planner = tiny_planner(scenes)
    planner.config.clip_x0 = None
    anchor = ReferenceAnchor(planner, scenes[:6], scenes=6, std_floor=0.1, generator=torch.Generator().manual_seed(0))
    d = 0.3
    with torch.no_grad():
        planner.net.out.bias += d
    s = planner.schedule
    t = torch.arange(1, planner.T + 1)
    coef = s.coef_x0[t] * (1 - s.abar[t]).sqrt() / s.abar[t].sqrt()
    std = s.step_std(t, floor=0.1)
    L = planner.config.denoiser.horizon
    expected = (coef**2 * L * 2 * d**2 / (2 * std**2)).mean()
    got = anchor.kl(scenes[:6])
    assert torch.allclose(got, expected.expand(6), rtol=1e-4)
    # doubling the shift quadruples it; at the reference it is zero
    with torch.no_grad():
        planner.net.out.bias += d
    assert torch.allclose(anchor.kl(scenes[:6]), 4 * expected.expand(6), rtol=1e-4)
    with torch.no_grad():
        planner.net.out.bias -= 2 * d
    assert anchor.kl(scenes[:6]).abs().max() < 1e-8


def test_anchored_loss_adds_the_weighted_anchor_and_its_gradient_pulls_back(scenes):
    planner = tiny_planner(scenes)
    ref = frozen_copy(planner)
    with torch.no_grad():
        planner.net.out.bias += 0.5
    g = torch.Generator().manual_seed(0)
    anchor = ReferenceAnchor(planner, scenes[:4], scenes=4, reference=ref, generator=g)
    loss = AnchoredLoss(DDPMLoss(planner, generator=g), anchor, weight=2.0)
    out = loss(scenes[:8])
    assert out["loss_anchor"].item() == pytest.approx(2.0 * out["anchor_kl"].item())
    out["loss_anchor"].backward()
    # the bias was pushed up by 0.5: the anchor's gradient points up too (descent brings it back)
    assert (planner.net.out.bias.grad > 0).all()


def test_errors_name_the_setting(scenes):
    planner = tiny_planner(scenes)
    with pytest.raises(ValueError, match="anchor scenes per step must be >= 1"):
        ReferenceAnchor(planner, scenes, scenes=0)
    with pytest.raises(ValueError, match="anchor weight must be >= 0"):
        AnchoredLoss(DDPMLoss(planner), ReferenceAnchor(planner, scenes, scenes=2), weight=-1.0)


def _normal_gap(planner, ref, normal, seed=5) -> float:
    """Mean |eps_theta - eps_ref|^2 on noised normal futures (computed here, not by the anchor)."""
    g = torch.Generator().manual_seed(seed)
    x0 = planner.target_actions(normal).unsqueeze(1)
    t = torch.randint(1, planner.T + 1, (x0.shape[0], 1), generator=g)
    x_t = planner.schedule.q_sample(x0, t, torch.randn(x0.shape, generator=g))
    with torch.no_grad():
        cur = planner.predict_eps(x_t, t, planner.encode(normal))
        with ref.to_module(planner):
            r = planner.predict_eps(x_t, t, planner.encode(normal))
    return float((cur - r).pow(2).sum((-1, -2)).mean())


@pytest.mark.parametrize("steps", [40])
def test_with_the_anchor_normal_scenes_stay_near_the_reference(scenes, steps):
    """SL on style scenes (futures pushed left) with and without the anchor on the other scenes: with it
    the planner's noise prediction on the normal scenes stays much nearer the reference's."""
    style = scenes[:8].clone()
    style["future"][..., 1] += torch.linspace(0.5, 4.0, style["future"].shape[1])
    normal = scenes[8:16]
    gaps = {}
    for weight in (0.0, 5.0):
        planner = tiny_planner(scenes)
        ref = frozen_copy(planner)
        g = torch.Generator().manual_seed(1)
        base = DDPMLoss(planner, generator=g)
        anchor = ReferenceAnchor(planner, SceneSource(normal, torch.Generator().manual_seed(2)), scenes=8, generator=g)
        loss = AnchoredLoss(base, anchor, weight=weight)
        opt = torch.optim.Adam([p for n, p in planner.named_parameters() if n.startswith("net.")], lr=3e-3)
        for _ in range(steps):
            out = loss(style)
            opt.zero_grad()
            (out["loss_objective"] + out["loss_anchor"]).backward()
            opt.step()
        gaps[weight] = _normal_gap(planner, ref, normal)
    assert gaps[5.0] < 0.5 * gaps[0.0], gaps
