import pytest
import torch
from tests.conftest import tiny_planner
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.diffusion.schedule import gaussian_log_prob
from trajhf_rl.envs.denoising import DenoisingEnv, make_policy
from trajhf_rl.envs.rewards import NegativeADEReward, StyleRuleReward
from trajhf_rl.modules.scene_cache import SceneCache


@pytest.fixture(scope="module")
def scenes(highway_scenes):
    return stack_scenes(highway_scenes[0], SceneSchema())


def make(scenes, b=3, k=4, **kw):
    planner = tiny_planner(scenes)
    cache = SceneCache()
    env = DenoisingEnv(planner, scenes, NegativeADEReward(), num_scenes=b, group_size=k, cache=cache, **kw)
    return planner, cache, env, make_policy(planner, cache, spec=env.action_spec)


def test_specs_and_shapes(scenes):
    _, _, env, _ = make(scenes)
    check_env_specs(env)
    td = env.reset()
    assert td["x_t"].shape == (12, 8, 2) and (td["t"] == 10).all()
    assert td["scene_uid"].view(3, 4).unique(dim=1).shape == (3, 1)  # K contiguous rows per scene
    assert torch.equal(td["x_t"][0], td["x_t"][3])  # shared initial noise within a group
    _, _, env2, _ = make(scenes, shared_noise=False)
    td2 = env2.reset()
    assert not torch.equal(td2["x_t"][0], td2["x_t"][1])


def test_collector_rollout_structure(scenes):
    _, _, env, policy = make(scenes)
    col = Collector(env, policy, frames_per_batch=12 * 10, total_frames=240, auto_register_policy_transforms=False)
    batches = list(col)
    col.shutdown()
    assert len(batches) == 2
    b = batches[1]
    assert b.batch_size == (12, 10)
    assert b["t"][:, :, 0].tolist() == [list(range(10, 0, -1))] * 12
    r = b["next", "reward"][..., 0]
    assert (r[:, :-1] == 0).all() and (r[:, -1] < 0).all()  # terminal reward only (-ADE < 0)
    assert b["next", "done"][:, -1].all() and not b["next", "done"][:, :-1].any()
    assert torch.equal(b["next", "x_t"][:, :-1], b["x_t"][:, 1:])  # deterministic transition
    assert not torch.equal(batches[0]["scene_uid"], b["scene_uid"])  # fresh scenes each batch


def test_log_prob_is_the_closed_form_gaussian(scenes):
    planner, cache, env, policy = make(scenes)
    td = env.reset()
    with set_exploration_type(ExplorationType.RANDOM):
        td = policy(td)
    ref = gaussian_log_prob(td["action"], td["loc"], td["scale"], "sum")
    torch.testing.assert_close(td["action_log_prob"], ref)
    cond = cache.conditions(td["scene_uid"][::4])
    lp = planner.log_prob(
        td["action"].view(3, 4, 8, 2), td["x_t"].view(3, 4, 8, 2), td["t"].view(3, 4), cond, std_floor=0.1
    )
    torch.testing.assert_close(td["action_log_prob"].view(3, 4), lp, atol=1e-4, rtol=1e-5)
    assert (td["scale"] >= 0.1 - 1e-7).all()  # std floor


def test_reward_modules(scenes):
    td = scenes[:4].clone()
    td["trajectory"] = td["future"].clone()
    assert torch.allclose(NegativeADEReward()(td), torch.zeros(4))
    fast = td.clone()
    fast["trajectory"] = td["future"] * torch.tensor([1.2, 1.0, 1.0])
    agg, dfn = StyleRuleReward("aggressive"), StyleRuleReward("defensive")
    assert (agg(fast) > agg(td)).all() and (dfn(fast) < dfn(td)).all()
    with pytest.raises(ValueError, match="knows 'aggressive' and 'defensive'"):
        StyleRuleReward("sporty")


def test_cache_evicts_old_batches(scenes):
    cache = SceneCache(capacity=1)
    cache.add(scenes[:2], None)
    cache.add(scenes[2:4], None)
    with pytest.raises(KeyError, match="no longer in the cache"):
        cache.scenes(torch.tensor([0]))
    assert cache.scenes(torch.tensor([3, 2]))["scene_id"].tolist() == scenes[2:4]["scene_id"].flip(0).tolist()


def test_multiprocess_collector_and_loss_in_main(scenes, tmp_path):
    from torchrl.collectors import MultiSyncCollector

    from trajhf_rl.data.dataset import SceneDataset, write_dataset
    from trajhf_rl.envs.denoising import denoising_env_factory
    from trajhf_rl.objectives.grpo import DPGRPOLoss, GroupRelativeAdvantage

    planner = tiny_planner(scenes)
    planner.save_pretrained(tmp_path / "model")
    write_dataset(tmp_path / "ds", scenes, schema=SceneSchema(), meta={"source": "highway"})
    train = SceneDataset(tmp_path / "ds").split("train")
    make_env = denoising_env_factory(tmp_path / "model", tmp_path / "ds", num_scenes=2, group_size=4)
    policy = make_policy(planner, SceneCache(store=train))  # the main process has never seen these scenes
    col = MultiSyncCollector(
        [make_env, make_env],
        policy,
        frames_per_batch=2 * 8 * 10,
        total_frames=2 * 8 * 10 * 2,
        auto_register_policy_transforms=False,
    )
    col.set_seed(3)
    loss = DPGRPOLoss(policy, alpha=0.1)
    for batch in col:
        assert batch.batch_size == (2, 8, 10)
        groups = batch["group_id"][..., 0]
        assert not set(groups[0].tolist()) & set(groups[1].tolist())  # workers never share a group id
        GroupRelativeAdvantage()(batch)
        out = loss(batch)
        assert torch.isfinite(out["loss_objective"]) and out["loss_bc"].requires_grad
    col.shutdown()


def test_torch_distributed_collector(scenes, tmp_path):
    """TorchRL's DistributedCollector (torch.distributed, gloo, local processes) runs the DenoisingEnv."""
    from torchrl.collectors.distributed import DistributedCollector

    from trajhf_rl.data.dataset import SceneDataset, write_dataset
    from trajhf_rl.envs.denoising import denoising_env_factory

    planner = tiny_planner(scenes)
    planner.save_pretrained(tmp_path / "model")
    write_dataset(tmp_path / "ds", scenes, schema=SceneSchema(), meta={"source": "highway"})
    make_env = denoising_env_factory(tmp_path / "model", tmp_path / "ds", num_scenes=2, group_size=4)
    policy = make_policy(planner, SceneCache(store=SceneDataset(tmp_path / "ds").split("train")))
    col = DistributedCollector(
        [make_env, make_env],
        policy,
        frames_per_batch=2 * 80,
        total_frames=2 * 80 * 2,
        launcher="mp",
        backend="gloo",
        sync=True,
        tcp_port=10141,
        collector_kwargs={"auto_register_policy_transforms": False},
    )
    shapes = [tuple(b.batch_size) for b in col]
    col.shutdown()
    assert shapes == [(2, 8, 10), (2, 8, 10)]


def test_reward_is_scored_on_the_last_step_mean_or_the_sample(scenes):
    """reward_on='mean' scores the noise-free loc of the last step, 'sample' the sampled x_0; the next
    state is the sampled action either way (the std floor stays in the log-prob)."""
    for reward_on in ("mean", "sample"):
        planner, cache, env, policy = make(scenes, reward_on=reward_on)
        b = next(
            iter(Collector(env, policy, frames_per_batch=120, total_frames=120, auto_register_policy_transforms=False))
        )
        last = b[:, -1]
        x0 = last["loc"] if reward_on == "mean" else last["action"]
        expected = env.reward_of(last["scene_uid"], x0)
        torch.testing.assert_close(last["next", "reward"][:, 0], expected)
        other = env.reward_of(last["scene_uid"], last["action"] if reward_on == "mean" else last["loc"])
        assert not torch.allclose(other, expected)  # the floor's noise moves the reward
        assert torch.equal(last["next", "x_t"], last["action"])
    with pytest.raises(ValueError, match="reward_on"):
        make(scenes, reward_on="median")


def test_mixed_rl_scenes_get_the_style_reward_on_the_primary_scenes_only(scenes):
    """RL scenes beyond D_p: the extra scenes' terminal reward is the safety terms' alone (0 when they pass)."""
    from trajhf_rl.data.source import MixedSceneSource
    from trajhf_rl.envs.rewards import SceneWeightedReward
    from trajhf_rl.safety import SafetyReward

    planner = tiny_planner(scenes)
    cache = SceneCache()
    pri, ext = scenes[:8], scenes[8:]
    ext = ext.clone()
    ext["agents", "mask"][:] = False  # nothing to collide with: the safety term passes on every extra scene
    src = MixedSceneSource(pri, ext, share=0.5, generator=torch.Generator().manual_seed(1))
    reward = SafetyReward(SceneWeightedReward(NegativeADEReward()), {"collision": 2.0})
    env = DenoisingEnv(planner, src, reward, num_scenes=4, group_size=3, cache=cache)
    policy = make_policy(planner, cache, spec=env.action_spec)
    with torch.no_grad():
        td = env.rollout(env.T, policy, break_when_any_done=False)
    r = td["next", "reward"][:, -1, 0]
    uid = td["scene_uid"][:, 0]
    extra = uid >= 8
    assert extra.sum() == 6  # 2 of the 4 scenes, K = 3 rows each
    assert torch.all(r[extra] == 0.0)
    assert torch.all(r[~extra] < 0.0)  # -ADE to the recorded future (minus 2 where a plan collides)
