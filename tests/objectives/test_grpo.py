import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector

from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.diffusion.actions import ActionNormalizer, trajectory_to_actions
from trajhf_rl.envs.denoising import DenoisingEnv, make_policy
from trajhf_rl.envs.scene_cache import SceneCache
from trajhf_rl.modules.denoiser import DenoiserConfig
from trajhf_rl.modules.encoders import EncoderConfig
from trajhf_rl.modules.planner import DiffusionPlanner, PlannerConfig
from trajhf_rl.objectives.grpo import DPGRPOLoss, GroupRelativeAdvantage


class LeftReward(torch.nn.Module):
    """Known reward: the final lateral position (prefer ending to the left)."""

    def forward(self, td):
        return td["trajectory"][:, -1, 1]


@pytest.fixture(scope="module")
def scenes(highway_scenes):
    return stack_scenes(highway_scenes[0], SceneSchema())[:4]


def setup(scenes, alpha=0.1, seed=0, **kw):
    torch.manual_seed(seed)
    cfg = PlannerConfig(encoder=EncoderConfig(dim=16), denoiser=DenoiserConfig(dim=16, depth=1, heads=2))
    planner = DiffusionPlanner(cfg, SceneSchema(), ActionNormalizer.fit(trajectory_to_actions(scenes["future"])))
    cache = SceneCache()
    env = DenoisingEnv(planner, scenes, LeftReward(), num_scenes=4, group_size=8, cache=cache, seed=seed)
    policy = make_policy(planner, cache, spec=env.action_spec)
    loss = DPGRPOLoss(policy, alpha=alpha, **kw)
    return planner, env, policy, loss


def test_group_advantage_closed_form():
    r = torch.zeros(6, 3)
    r[:, -1] = torch.tensor([1.0, 2.0, 3.0, 5.0, 5.0, 5.0])
    td = TensorDict(
        {"group_id": torch.tensor([0, 0, 0, 1, 1, 1])[:, None].expand(6, 3), "next": {"reward": r.unsqueeze(-1)}},
        batch_size=[6, 3],
    )
    adv = GroupRelativeAdvantage(gamma=0.9)(td)["advantage"][..., 0]
    a = torch.tensor([-1.0, 0.0, 1.0])  # (r - 2) / std(ddof=1) = (r - 2) / 1
    torch.testing.assert_close(adv[:3, -1], a, atol=1e-5, rtol=0)
    torch.testing.assert_close(adv[:3, 0], a * 0.81, atol=1e-5, rtol=0)  # gamma^(T-1-t)
    assert torch.equal(adv[3:], torch.zeros(3, 3))  # equal rewards: zero, not NaN
    with pytest.raises(ValueError, match=r"expected a batch \[..., N, T\]"):
        GroupRelativeAdvantage()(td[:, 0])


def collect(env, policy, n=1):
    """Yield n on-policy batches (the scene cache keeps only the last few)."""
    col = Collector(
        env,
        policy,
        frames_per_batch=env.batch_size[0] * env.T,
        total_frames=env.batch_size[0] * env.T * n,
        auto_register_policy_transforms=False,
    )
    yield from col
    col.shutdown()


def test_loss_keys_and_diagnostics(scenes):
    _, env, policy, loss = setup(scenes)
    batch = next(collect(env, policy))
    GroupRelativeAdvantage()(batch)
    out = loss(batch)
    assert out["loss_rl"].requires_grad and out["loss_bc"].requires_grad
    for k in ("clip_fraction", "kl_ref", "advantage_std", "reward_mean", "ratio"):
        assert not out[k].requires_grad
    assert out["kl_ref"].item() == pytest.approx(0.0, abs=1e-6)  # the policy is still the reference
    assert out["ratio"].item() == pytest.approx(1.0, abs=1e-4)
    loss.set_keys(advantage="adv2")
    batch["adv2"] = batch["advantage"]
    loss(batch)


def _one_step_delta(scenes, sign):
    planner, env, policy, loss = setup(scenes, alpha=0.0)
    batch = next(collect(env, policy))
    batch["advantage"] = sign[:, None, None].expand(32, 10, 1).clone()
    opt = torch.optim.SGD(planner.parameters(), lr=1e-4)
    obs = batch.select("x_t", "t", "scene_uid")
    before = policy.get_dist(obs.clone()).log_prob(batch["action"]).detach()
    out = loss(batch)
    opt.zero_grad()
    out["loss_rl"].backward()
    opt.step()
    after = policy.get_dist(obs.clone()).log_prob(batch["action"]).detach()
    return (after - before).mean(-1)  # per chain


def test_one_step_moves_log_probs_by_advantage_sign(scenes):
    up = _one_step_delta(scenes, torch.ones(32))
    down = _one_step_delta(scenes, -torch.ones(32))
    assert up.mean() > 0 and down.mean() < 0
    sign = torch.tensor([1.0, -1.0]).repeat_interleave(16)  # half the groups positive, half negative
    mixed = _one_step_delta(scenes, sign)
    assert mixed[sign > 0].mean() > mixed[sign < 0].mean()


def finetune(scenes, alpha, iters=25, lr=3e-3, seed=0):
    planner, env, policy, loss = setup(scenes, alpha=alpha, seed=seed)
    ref0 = loss.ref_params.clone()
    adv = GroupRelativeAdvantage()
    opt = torch.optim.Adam(planner.parameters(), lr=lr)
    rewards, kls = [], []
    for batch in collect(env, policy, iters):
        adv(batch)
        out = loss(batch)
        opt.zero_grad()
        (out["loss_rl"] + out["loss_bc"]).backward()
        opt.step()
        rewards.append(batch["next", "reward"][:, -1].mean().item())
        kls.append(out["kl_ref"].item())
    return rewards, kls, loss, ref0


def test_finetuning_raises_known_reward_and_keeps_reference(scenes):
    rewards, _, loss, ref0 = finetune(scenes, alpha=0.1)
    first, last = sum(rewards[:5]) / 5, sum(rewards[-5:]) / 5
    assert last > first + 1.0  # metres further left, clearly
    assert (loss.ref_params == ref0).all()  # the reference stayed bit-identical


def test_large_alpha_keeps_kl_small(scenes):
    _, kl_free, _, _ = finetune(scenes, alpha=0.0, iters=15)
    _, kl_bc, _, _ = finetune(scenes, alpha=20.0, iters=15)
    assert sum(kl_bc[-5:]) < 0.5 * sum(kl_free[-5:])


def test_ratio_clip(scenes):
    planner, env, policy, loss = setup(scenes, alpha=0.0, clip_epsilon=0.2)
    batch = next(collect(env, policy))
    GroupRelativeAdvantage()(batch)
    opt = torch.optim.Adam(planner.parameters(), lr=5e-2)
    for _ in range(3):
        out = loss(batch)
        opt.zero_grad()
        out["loss_rl"].backward()
        opt.step()
    assert loss(batch)["clip_fraction"].item() > 0
