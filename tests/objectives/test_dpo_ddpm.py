import math

import pytest
import torch

from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.diffusion.actions import ActionNormalizer, trajectory_to_actions
from trajhf_rl.modules.denoiser import DenoiserConfig
from trajhf_rl.modules.encoders import EncoderConfig
from trajhf_rl.modules.planner import DiffusionPlanner, PlannerConfig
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
    torch.manual_seed(0)
    cfg = PlannerConfig(encoder=EncoderConfig(dim=16), denoiser=DenoiserConfig(dim=16, depth=1, heads=2))
    return DiffusionPlanner(cfg, SceneSchema(), ActionNormalizer.fit(trajectory_to_actions(scenes["future"])))


def test_dpo_is_log2_at_the_reference(pairs):
    out = DiffusionDPOLoss(planner(pairs), beta=50.0, generator=torch.Generator().manual_seed(0))(pairs)
    assert out["loss_dpo"].item() == pytest.approx(math.log(2.0), abs=1e-5)
    assert out["implicit_margin"].item() == pytest.approx(0.0, abs=1e-5)


def test_dpo_steps_prefer_winners_and_keep_the_reference(pairs):
    p = planner(pairs)
    loss = DiffusionDPOLoss(p, beta=50.0, generator=torch.Generator().manual_seed(1))
    ref0 = loss.ref_params.clone()
    opt = torch.optim.Adam(p.parameters(), lr=1e-3)
    for _ in range(30):
        out = loss(pairs)
        opt.zero_grad()
        out["loss_dpo"].backward()
        opt.step()
    loss.generator = torch.Generator().manual_seed(5)
    after = loss(pairs)
    assert after["loss_dpo"].item() < math.log(2.0) - 0.05
    assert after["reward_accuracy"].item() > 0.5
    assert (loss.ref_params == ref0).all()


def test_ddpm_loss_matches_planner_eps_loss(pairs):
    p = planner(pairs)
    a = DDPMLoss(p, generator=torch.Generator().manual_seed(3))(pairs)["loss_eps"]
    b = p.eps_loss(pairs, generator=torch.Generator().manual_seed(3)).mean()
    torch.testing.assert_close(a, b)
