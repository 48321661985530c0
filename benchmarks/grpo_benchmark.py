"""DPGRPO framework overhead and iteration breakdown on this CPU.

1. A TorchRL ``Collector`` rollout of B scenes x K x T (default 32 x 8 x 10) against a bare torch
   loop doing the same policy forwards (encode once, T reverse steps with the same std floor and
   sampling), timed side by side in one run.
2. One full DPGRPO iteration (BC regulariser) broken down: collect, advantage, loss forward, backward
   + step, against a bare torch loop doing the same policy forwards, backward and step
   (``bare_iteration``), interleaved; ``--kl-rows`` sets how many transitions the ``kl_ref``
   diagnostic's reference forward covers (0: all, the earlier behaviour).

Usage:
    python benchmarks/grpo_benchmark.py --checkpoint runs/pretrain/model --data data/highway-aggressive
        [--scenes 32] [--k 8] [--repeats 5] [--threads 1] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from torchrl.collectors import Collector

from trajhf_rl.data.dataset import SceneDataset
from trajhf_rl.envs.denoising import DenoisingEnv, SceneSource, make_policy
from trajhf_rl.envs.rewards import NegativeADEReward
from trajhf_rl.modules.planner import load_planner
from trajhf_rl.modules.policy import planner_step
from trajhf_rl.modules.scene_cache import SceneCache
from trajhf_rl.objectives.grpo import DPGRPOLoss, GroupRelativeAdvantage
from trajhf_rl.training.loop import optimizer_step, total_loss


@torch.no_grad()
def bare_rollout(
    planner, source: SceneSource, b: int, k: int, std_floor: float, reward, g: torch.Generator
) -> torch.Tensor:
    scenes, _ = source(b)
    cond = planner.encode(scenes)
    x = torch.randn(b, 1, planner.config.denoiser.horizon, 2, generator=g).expand(b, k, -1, -1).clone()
    for step in range(planner.T, 0, -1):
        t = torch.full((b, k), step, dtype=torch.long)
        mean, std = planner.step_distribution(x, t, cond, std_floor)
        x = mean + std * torch.randn(x.shape, generator=g)
    rep = scenes[torch.arange(b).repeat_interleave(k)].clone()
    rep.set("trajectory", planner.actions_to_plans(x.reshape(b * k, *x.shape[-2:])))
    return reward(rep)


def bare_iteration(planner, ref, source, b, k, std_floor, reward, g, opt, alpha=0.1, gamma=0.99) -> None:
    """One DPGRPO iteration (BC regulariser) as a bare torch loop: the same policy forwards (a K-chain
    rollout per scene, the loss forward on every transition, one reference chain per scene and its
    forward) and the backward + Adam step, without TorchRL or TensorDicts in the way."""
    T, L = planner.T, planner.config.denoiser.horizon

    def chains(cond, n):
        x = torch.randn(b, 1, L, 2, generator=g).expand(b, n, L, 2).clone()
        xs, ts, acts = [], [], []
        for step in range(T, 0, -1):
            t = torch.full((b, n), step, dtype=torch.long)
            mean, std = planner.step_distribution(x, t, cond, std_floor)
            a = mean + std * torch.randn(x.shape, generator=g)
            xs.append(x), ts.append(t), acts.append(a)
            x = a
        return torch.stack(xs, 2), torch.stack(ts, 2), torch.stack(acts, 2), mean

    def log_prob(cond, x, t, a, n):
        mean, std = planner.step_distribution(x.reshape(b, n * T, L, 2), t.reshape(b, n * T), cond, std_floor)
        return torch.distributions.Normal(mean, std).log_prob(a.reshape(b, n * T, L, 2)).sum((-1, -2))

    with torch.no_grad():
        scenes, _ = source(b)
        cond = planner.encode(scenes)
        x, t, a, last_mean = chains(cond, k)
        rep = scenes[torch.arange(b).repeat_interleave(k)].clone()
        rep.set("trajectory", planner.actions_to_plans(last_mean.reshape(b * k, L, 2)))
        r = reward(rep).reshape(b, k)
        adv = (r - r.mean(1, keepdim=True)) / (r.std(1, keepdim=True) + 1e-6)
        with ref.to_module(planner):
            bx, bt, ba, _ = chains(cond, 1)
    lp = log_prob(cond, x, t, a, k).reshape(b, k, T)
    disc = gamma ** torch.arange(T - 1, -1, -1, dtype=torch.float32)
    loss = -(lp * adv[..., None] * disc).mean() - alpha * log_prob(cond, bx, bt, ba, 1).mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def timed_once(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--scenes", type=int, default=32)
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    ap.add_argument("--kl-rows", type=int, default=256, help="transitions of the kl_ref diagnostic (0: all)")
    args = ap.parse_args()
    args.kl_rows = args.kl_rows or None
    torch.set_num_threads(args.threads)
    planner = load_planner(args.checkpoint, safety_select=False)
    for p in planner.encoder.parameters():
        p.requires_grad_(False)
    train = SceneDataset(args.data).split("train")
    reward = NegativeADEReward()
    cache = SceneCache()
    env = DenoisingEnv(planner, train, reward, num_scenes=args.scenes, group_size=args.k, cache=cache, seed=0)
    policy = make_policy(planner, cache, spec=env.action_spec)
    frames = env.batch_size[0] * env.T
    collector = Collector(
        env,
        policy,
        frames_per_batch=frames,
        total_frames=frames * (2 * args.repeats + 2),
        auto_register_policy_transforms=False,
    )
    it = iter(collector)
    next(it)  # warm-up
    src = SceneSource(train, torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(2)
    bare_rollout(planner, src, args.scenes, args.k, 0.1, reward, g)
    t_col, t_bare = [], []
    for _ in range(args.repeats):  # interleaved, side by side
        t = time.perf_counter()
        next(it)
        t_col.append(time.perf_counter() - t)
        t = time.perf_counter()
        bare_rollout(planner, src, args.scenes, args.k, 0.1, reward, g)
        t_bare.append(time.perf_counter() - t)
    col_s, bare_s = min(t_col), min(t_bare)
    # one DPGRPO iteration broken down (BC regulariser, the paper's), interleaved with the bare loop's
    adv = GroupRelativeAdvantage()
    loss = DPGRPOLoss(policy, alpha=0.1, regularizer="bc", kl_diagnostic_rows=args.kl_rows)
    params = [p for p in planner.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-5)
    bare_opt = torch.optim.Adam(params, lr=1e-5)
    parts = {"collect": [], "advantage": [], "loss": [], "backward": []}
    t_bare_it = []
    bare_iteration(planner, loss.ref_params, src, args.scenes, args.k, 0.1, reward, g, bare_opt)  # warm-up
    for _ in range(args.repeats):
        t = time.perf_counter()
        batch = next(it)
        parts["collect"].append(time.perf_counter() - t)
        t = time.perf_counter()
        adv(batch)
        parts["advantage"].append(time.perf_counter() - t)
        t = time.perf_counter()
        out = loss(batch)
        parts["loss"].append(time.perf_counter() - t)
        t = time.perf_counter()
        optimizer_step(total_loss(out), opt, params, grad_clip=1.0)
        parts["backward"].append(time.perf_counter() - t)
        t_bare_it.append(
            timed_once(
                lambda: bare_iteration(planner, loss.ref_params, src, args.scenes, args.k, 0.1, reward, g, bare_opt)
            )
        )
    collector.shutdown()
    # carrying the encodings per row (as a TensorDict entry would) vs one condition set per scene (the cache)
    td0 = env.reset()
    uid = td0["scene_uid"]
    cond = cache.conditions(torch.unique(uid))
    n = uid.shape[0]
    x = td0["x_t"]
    t = td0["t"]

    @torch.no_grad()
    def grouped():
        return planner_step(policy)(x, t, uid)

    @torch.no_grad()
    def per_row():
        rows = cond[torch.unique(uid, return_inverse=True)[1]]  # the tokens copied for every row
        return planner.step_distribution(x.unsqueeze(1), t.reshape(n, 1), rows, 0.1)

    t_grouped = min(timed_once(grouped) for _ in range(args.repeats))
    t_rows = min(timed_once(per_row) for _ in range(args.repeats))
    med = {k: sorted(v)[len(v) // 2] for k, v in parts.items()}
    res = {
        "scenes": args.scenes,
        "k": args.k,
        "T": planner.T,
        "threads": args.threads,
        "collector_s": col_s,
        "bare_loop_s": bare_s,
        "overhead_ratio": col_s / bare_s,
        "iteration_breakdown_s": med,
        "iteration_s": sum(med.values()),
        "bare_iteration_s": sorted(t_bare_it)[len(t_bare_it) // 2],
        "iteration_ratio": sum(med.values()) / sorted(t_bare_it)[len(t_bare_it) // 2],
        "kl_diagnostic_rows": args.kl_rows,
        "policy_step_grouped_s": t_grouped,
        "policy_step_per_row_s": t_rows,
    }
    print(
        f"rollout {args.scenes} scenes x K={args.k} x T={planner.T}: Collector {col_s * 1e3:.0f} ms, "
        f"bare torch loop {bare_s * 1e3:.0f} ms -> {col_s / bare_s:.2f}x"
    )
    print(
        f"one policy step over {n} rows: conditions per scene (cache) {t_grouped * 1e3:.1f} ms, "
        f"conditions carried per row {t_rows * 1e3:.1f} ms"
    )
    print(
        "DPGRPO iteration (median): "
        + ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in med.items())
        + f"; total {res['iteration_s'] * 1e3:.0f} ms; bare torch iteration {res['bare_iteration_s'] * 1e3:.0f} ms"
        + f" -> {res['iteration_ratio']:.2f}x (kl_ref on {args.kl_rows or 'all'} transitions)"
    )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
