"""Planner speed on this CPU: sampling (K=8, T=10, 256 scenes), training samples/s, and what
encoding the conditions once saves against re-encoding them at every denoising step.

Usage:
    python benchmarks/planner_benchmark.py --data data/highway-mixture [--checkpoint runs/.../model]
        [--scenes 256] [--threads 1] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from trajhf_rl.data.dataset import SceneDataset
from trajhf_rl.diffusion.actions import ActionNormalizer, trajectory_to_actions
from trajhf_rl.keys import SCENE
from trajhf_rl.modules.planner import DiffusionPlanner, PlannerConfig, load_planner


def timed(fn, repeats: int = 3) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


@torch.no_grad()
def sample_reencoding(planner: DiffusionPlanner, scenes, k: int, g: torch.Generator) -> torch.Tensor:
    """The naive loop: every step re-encodes the K-times repeated scenes."""
    b = scenes.batch_size[0]
    rep = scenes[torch.arange(b).repeat_interleave(k)]
    x = torch.randn(b * k, 1, planner.config.denoiser.horizon, 2, generator=g)
    for step in range(planner.T, 0, -1):
        cond = planner.encode(rep)
        t = torch.full((b * k, 1), step, dtype=torch.long)
        mean, std = planner.step_distribution(x, t, cond)
        x = mean + std * torch.randn(x.shape, generator=g)
    return x


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--scenes", type=int, default=256)
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ds = SceneDataset(args.data)
    scenes = ds.split("train")[: args.scenes].clone()
    if args.checkpoint:
        planner = load_planner(args.checkpoint)
    else:
        norm = ActionNormalizer.fit(trajectory_to_actions(scenes.get(SCENE.future)))
        planner = DiffusionPlanner(PlannerConfig(), ds.schema, norm)
    planner.eval()
    g = torch.Generator().manual_seed(0)
    b, k = scenes.batch_size[0], args.k
    res = {"scenes": b, "k": k, "T": planner.T, "threads": args.threads, "parameters": planner.num_parameters()}
    t_once = timed(lambda: planner.sample(scenes, k, generator=g, check=False))
    t_naive = timed(lambda: sample_reencoding(planner, scenes, k, g), repeats=1)
    t_em = timed(lambda: planner.plan(scenes, k, generator=g, check=False))
    res["sample_s"] = t_once
    res["plans_per_s"] = b * k / t_once
    res["scenes_per_s_with_em"] = b / t_em
    res["reencode_every_step_s"] = t_naive
    res["encode_once_speedup"] = t_naive / t_once
    # training throughput (eps-MSE step, batch 64)
    planner.train()
    opt = torch.optim.AdamW(planner.parameters(), lr=1e-4)
    batch = scenes[:64]

    def train_step():
        loss = planner.eps_loss(batch, generator=g).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    t_train = timed(lambda: [train_step() for _ in range(5)])
    res["train_samples_per_s"] = 5 * 64 / t_train
    print(f"parameters: {res['parameters']:,}")
    print(f"sampling K={k}, T={planner.T}, {b} scenes: {t_once:.2f} s -> {res['plans_per_s']:.0f} plans/s")
    print(f"  with EM aggregation: {res['scenes_per_s_with_em']:.0f} scenes/s")
    print(f"  re-encoding the conditions at every step: {t_naive:.2f} s ({res['encode_once_speedup']:.1f}x slower)")
    print(f"training (eps-MSE, batch 64): {res['train_samples_per_s']:.0f} samples/s")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
