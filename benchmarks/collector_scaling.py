"""DenoisingEnv collection throughput: in-process Collector vs TorchRL's MultiSyncCollector with 1 and 2 workers,
its torch.distributed DistributedCollector and (with the ray extra) its RayCollector, 2 workers each.

Usage:
    python benchmarks/collector_scaling.py --checkpoint runs/pretrain-mix/model --data data/highway-aggressive
        [--scenes 16] [--k 8] [--batches 6] [--json FILE]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from pathlib import Path

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.collectors.distributed import DistributedCollector

from trajhf_rl.data.dataset import SceneDataset
from trajhf_rl.envs.denoising import denoising_env_factory, make_policy
from trajhf_rl.modules.planner import load_planner
from trajhf_rl.modules.scene_cache import SceneCache


def rate(collector, frames_per_batch: int, batches: int) -> float:
    it = iter(collector)
    next(it)  # warm-up (worker start, first reset)
    t = time.perf_counter()
    for _ in range(batches):
        next(it)
    el = time.perf_counter() - t
    collector.shutdown()
    return frames_per_batch * batches / el


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--scenes", type=int, default=16)
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--batches", type=int, default=6)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    planner = load_planner(args.checkpoint, safety_select=False)
    store = SceneDataset(args.data).split("train")
    make_env = denoising_env_factory(args.checkpoint, args.data, num_scenes=args.scenes, group_size=args.k)
    per_env = args.scenes * args.k * planner.T
    res = {}
    env = make_env()
    policy = make_policy(planner, env.cache, spec=env.action_spec)
    col = Collector(
        env,
        policy,
        frames_per_batch=per_env,
        total_frames=per_env * (args.batches + 1),
        auto_register_policy_transforms=False,
    )
    res["in_process"] = rate(col, per_env, args.batches)
    for workers in (1, 2):
        policy = make_policy(planner, SceneCache(store=store))
        fpb = per_env * workers
        col = MultiSyncCollector(
            [make_env] * workers,
            policy,
            frames_per_batch=fpb,
            total_frames=fpb * (args.batches + 1),
            auto_register_policy_transforms=False,
        )
        col.set_seed(0)
        res[f"{workers}_workers"] = rate(col, fpb, args.batches)
    policy = make_policy(planner, SceneCache(store=store))
    col = DistributedCollector(
        [make_env] * 2,
        policy,
        frames_per_batch=2 * per_env,
        total_frames=2 * per_env * (args.batches + 1),
        launcher="mp",
        backend="gloo",
        sync=True,
        tcp_port=10157,
        collector_kwargs={"auto_register_policy_transforms": False},
    )
    res["distributed_2_workers"] = rate(col, 2 * per_env, args.batches)
    if importlib.util.find_spec("ray") is not None:  # TorchRL's Ray collector on a local 2-CPU cluster
        import ray

        from trajhf_rl.training.builders import make_ray_collector

        policy = make_policy(planner, SceneCache(store=store))
        t = time.perf_counter()
        col = make_ray_collector(
            [make_env] * 2,
            policy,
            frames_per_batch=2 * per_env,
            total_frames=2 * per_env * (args.batches + 1),
            num_cpus=2,
        )
        res["ray_start_s"] = time.perf_counter() - t
        res["ray_2_workers"] = rate(col, 2 * per_env, args.batches)
        ray.shutdown()
    for k, v in res.items():
        if k.endswith("_s"):
            print(f"{k}: {v:.1f} s")
        else:
            print(f"{k}: {v:.0f} transitions/s ({v / planner.T:.0f} denoising chains/s)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
