"""TorchRL's Ray collector over denoising environments on a local Ray cluster (the ``ray`` extra).

Starting Ray takes tens of seconds on a small CPU: marked slow (``pytest -m slow``), skipped without ray.
"""

import pytest
import torch
from tests.conftest import tiny_planner

from trajhf_rl.data.dataset import SceneDataset, stack_scenes, write_dataset
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.envs.denoising import denoising_env_factory
from trajhf_rl.modules.policy import make_policy
from trajhf_rl.modules.scene_cache import SceneCache

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.slow


def test_ray_collector_starts_collects_and_stops_a_local_cluster(tmp_path, highway_scenes):
    from trajhf_rl.training.builders import make_ray_collector

    scenes = stack_scenes(highway_scenes[0], SceneSchema())
    write_dataset(tmp_path / "ds", scenes, schema=SceneSchema(), meta={"source": "highway"})
    planner = tiny_planner(scenes)
    planner.save_pretrained(tmp_path / "pre")
    store = SceneDataset(tmp_path / "ds").split("train")
    make_env = denoising_env_factory(tmp_path / "pre", tmp_path / "ds", num_scenes=2, group_size=4)
    policy = make_policy(planner, SceneCache(store=store))
    per = 2 * 4 * planner.T
    col = make_ray_collector([make_env, make_env], policy, frames_per_batch=2 * per, total_frames=4 * per, num_cpus=2)
    try:
        assert ray.is_initialized()
        batches = [b for b in col]  # noqa: C416 (iteration; len() of a RayCollector fails in torchrl 0.15)
        assert len(batches) == 2
        for b in batches:
            assert b.numel() == 2 * per and b["next", "done"][..., -1, 0].all()  # complete T-step chains
            assert torch.isfinite(b["next", "reward"]).all()
            assert b["scene_uid"].max() < store.batch_size[0]  # ids are rows of the shared split
    finally:
        col.shutdown()
        ray.shutdown()
    assert not ray.is_initialized()
