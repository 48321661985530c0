import math

import pytest
import torch

from tests.conftest import tiny_planner
from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.diffusion.actions import trajectory_to_actions
from trajhf_rl.objectives.ddpm import DDPMLoss
from trajhf_rl.objectives.dpo import DiffusionDPOLoss


@pytest.fixture(scope="module")
def pairs(highway_scenes):
    scenes = stack_scenes(highway_scenes[0], SceneSchema())[:8]
    scenes["pref", "chosen"] = scenes["future"].clone()
    loser = scenes["future"].clone()
    loser[..., 1] += torch.linspace(0.5, 4.0, 8)  # drifts to the left
    scenes["pref", "rejected"] = loser
    return scenes


def planner(scenes):
    return tiny_planner(scenes)


def test_dpo_is_log2_at_the_reference(pairs):
    out = DiffusionDPOLoss(planner(pairs), beta=50.0, generator=torch.Generator().manual_seed(0))(pairs)
    assert out["loss_objective"].item() == pytest.approx(math.log(2.0), abs=1e-5)
    assert out["implicit_margin"].item() == pytest.approx(0.0, abs=1e-5)


def mse_gaps(planner, ref_params, pairs, seed=123, draws=8):
    """Mean (mse_theta - mse_ref) of winners and of losers on fresh t and noise, computed here from
    the planner's own eps prediction (not through the loss under test)."""
    g = torch.Generator().manual_seed(seed)
    gaps = {}
    for name in ("chosen", "rejected"):
        x0 = planner.normalizer.normalize(trajectory_to_actions(pairs["pref", name])).unsqueeze(1)
        tot = 0.0
        for _ in range(draws):
            t = torch.randint(1, planner.T + 1, (x0.shape[0], 1), generator=g)
            eps = torch.randn(x0.shape, generator=g)
            x_t = planner.schedule.q_sample(x0, t, eps)
            with torch.no_grad():
                cur = (planner.predict_eps(x_t, t, planner.encode(pairs)) - eps).pow(2).sum((-1, -2))
                with ref_params.to_module(planner):
                    ref = (planner.predict_eps(x_t, t, planner.encode(pairs)) - eps).pow(2).sum((-1, -2))
            tot += (cur - ref).mean().item()
        gaps[name] = tot / draws
    return gaps["chosen"], gaps["rejected"]


def test_dpo_loss_matches_its_closed_form(pairs):
    """loss = -log sigmoid(-beta/2 [(mse_w - mse_w_ref) - (mse_l - mse_l_ref)]) on the loss's own t and eps."""
    p = planner(pairs)
    loss = DiffusionDPOLoss(p, beta=7.0, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():  # move the policy off the reference so the margin is not zero
        for q in p.net.parameters():
            q.add_(0.05 * torch.randn_like(q))
    out = loss(pairs)
    g = torch.Generator().manual_seed(2)
    x_w = p.normalizer.normalize(trajectory_to_actions(pairs["pref", "chosen"])).unsqueeze(1)
    x_l = p.normalizer.normalize(trajectory_to_actions(pairs["pref", "rejected"])).unsqueeze(1)
    t = torch.randint(1, p.T + 1, (x_w.shape[0], 1), generator=g)
    eps = torch.randn(x_w.shape, generator=g)
    with torch.no_grad():

        def mse(x0):
            x_t = p.schedule.q_sample(x0, t, eps)
            return (p.predict_eps(x_t, t, p.encode(pairs)) - eps).pow(2).sum((-1, -2)).squeeze(1)

        cur_w, cur_l = mse(x_w), mse(x_l)
        with loss.ref_params.to_module(p):
            ref_w, ref_l = mse(x_w), mse(x_l)
    margin = -3.5 * ((cur_w - ref_w) - (cur_l - ref_l))
    expected = -torch.nn.functional.logsigmoid(margin).mean()
    assert abs(margin.mean().item()) > 1e-3
    torch.testing.assert_close(out["loss_objective"].detach(), expected, rtol=1e-4, atol=1e-5)


def test_dpo_steps_prefer_winners_and_keep_the_reference(pairs):
    p = planner(pairs)
    loss = DiffusionDPOLoss(p, beta=50.0, generator=torch.Generator().manual_seed(1))
    ref0 = loss.ref_params.clone()
    opt = torch.optim.Adam(p.parameters(), lr=1e-3)
    for _ in range(30):
        out = loss(pairs)
        opt.zero_grad()
        out["loss_objective"].backward()
        opt.step()
    loss.generator = torch.Generator().manual_seed(5)
    after = loss(pairs)
    assert after["loss_objective"].item() < math.log(2.0) - 0.05
    assert after["reward_accuracy"].item() > 0.5
    assert (loss.ref_params == ref0).all()
    # the direction, measured outside the loss: the winners' denoising error fell relative to the
    # reference more than the losers' did (a flipped sign makes the winners' gap the larger one)
    gap_w, gap_l = mse_gaps(p, loss.ref_params, pairs)
    assert gap_w < gap_l - 1e-3


def test_ddpm_loss_matches_planner_eps_loss(pairs):
    p = planner(pairs)
    a = DDPMLoss(p, generator=torch.Generator().manual_seed(3))(pairs)["loss_objective"]
    b = p.eps_loss(pairs, generator=torch.Generator().manual_seed(3)).mean()
    torch.testing.assert_close(a, b)
