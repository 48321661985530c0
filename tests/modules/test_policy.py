"""modules/policy.py: the step accessor, the frozen reference and the closed-form step KL."""

import pytest
import torch
from tensordict import TensorDict
from tests.conftest import tiny_planner

from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.modules.policy import (
    PlannerStep,
    TrajectoryNormal,
    frozen_copy,
    gaussian_step_kl,
    make_policy,
    planner_step,
    reference_mean,
)
from trajhf_rl.modules.scene_cache import SceneCache


@pytest.fixture(scope="module")
def parts(highway_scenes):
    scenes = stack_scenes(highway_scenes[0], SceneSchema())[:2]
    planner = tiny_planner(scenes)
    cache = SceneCache()
    uids = torch.arange(2)
    cache.add(scenes, planner.encode(scenes).detach(), uids)
    return planner, cache, make_policy(planner, cache)


def _obs(planner) -> TensorDict:
    L = planner.config.denoiser.horizon
    g = torch.Generator().manual_seed(1)
    return TensorDict(
        {"x_t": torch.randn(4, L, 2, generator=g), "t": torch.full((4, 1), 3), "scene_uid": torch.tensor([0, 0, 1, 1])},
        batch_size=[4],
    )


def test_planner_step_accessor(parts):
    planner, _, policy = parts
    step = planner_step(policy)
    assert isinstance(step, PlannerStep) and step.planner is planner and planner_step(step) is step
    with pytest.raises(TypeError, match="expected an actor from trajhf_rl.modules.policy.make_policy"):
        planner_step(torch.nn.Linear(2, 2))


def test_gaussian_step_kl_closed_form():
    loc = torch.zeros(2, 8, 2)
    d = TrajectoryNormal(loc, torch.full_like(loc, 0.5))
    ref = loc.clone()
    ref[0, 0, 0] = 1.0  # one entry off by 1 at std 0.5: 1 / (2 * 0.25) = 2
    kl = gaussian_step_kl(d, ref)
    torch.testing.assert_close(kl, torch.tensor([2.0, 0.0]))
    q = TrajectoryNormal(ref, torch.full_like(loc, 0.5))
    torch.testing.assert_close(kl, torch.distributions.kl_divergence(d, q))  # torch's KL agrees


def test_frozen_reference_stays_while_the_policy_moves(parts):
    planner, _, policy = parts
    ref = frozen_copy(planner)
    obs = _obs(planner)
    before = reference_mean(policy, ref, obs)
    torch.testing.assert_close(before, policy.get_dist(obs.clone()).mean)  # at theta = ref
    with torch.no_grad():
        for p in planner.parameters():
            p.add_(0.05 * torch.randn_like(p))
    moved = policy.get_dist(obs.clone()).mean
    assert not torch.allclose(moved, before)
    torch.testing.assert_close(reference_mean(policy, ref, obs), before)  # the reference did not move
    assert gaussian_step_kl(policy.get_dist(obs.clone()), before).min() > 0
    assert not any(p.requires_grad for p in ref.values(include_nested=True, leaves_only=True))
