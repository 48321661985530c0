"""Torch threads on a shared CPU: a pretraining step and a reward-model step, with 1 and 2 torch
threads (and OpenMP's wait policies), on an idle machine and beside one competing CPU-bound process.

Why: a 2-thread torch process whose second thread loses its core to another program waits at every
parallel region's barrier (OpenMP spins, then sleeps); this prints how much each choice costs so
the recipes' thread defaults follow a measurement (docs/pipeline.md,
"How long the main job takes, and a busy machine").

Usage:
    python benchmarks/threads_under_load.py --checkpoint runs/pipeline-aggressive/pretrain/model \
        --data runs/pipeline-aggressive/data/mixture [--steps 40] [--json FILE]

Run it on an otherwise idle machine: it starts the competing process itself.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

SETTINGS = (  # (torch threads, extra environment)
    (1, {}),
    (2, {}),
    (2, {"OMP_WAIT_POLICY": "PASSIVE"}),
    (2, {"GOMP_SPINCOUNT": "10000"}),
    ("auto", {}),  # the recipes' default: training.threads.ThreadTuner, probing 1 vs 2 threads
)


def _step_times(kind: str, checkpoint: str, data: str, steps: int, threads: str) -> float:
    """ms per training step (after 5 warm-up steps) of one kind, in this process; ``threads`` a number
    or "auto" (a ThreadTuner probing every 20 steps, ticked once per step as the recipes do)."""
    import torch

    from trajhf_rl.data.dataset import SceneDataset
    from trajhf_rl.keys import PREF, SCENE
    from trajhf_rl.modules.planner import load_planner
    from trajhf_rl.modules.reward_model import RewardModel, RewardModelConfig
    from trajhf_rl.objectives.bradley_terry import BradleyTerryLoss
    from trajhf_rl.training.threads import apply_threads, tick

    tuner = apply_threads(threads, every=20, probe=2)
    g = torch.Generator().manual_seed(0)
    planner = load_planner(checkpoint, safety_select=False)
    scenes = SceneDataset(data).split("train")[:512]
    n = scenes.batch_size[0]
    if kind == "pretrain":
        planner.train()
        opt = torch.optim.AdamW(planner.parameters(), 1e-3)

        def step() -> None:
            batch = scenes[torch.randint(0, n, (64,), generator=g)]
            loss = planner.eps_loss(batch, generator=g).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()

    else:  # a Bradley-Terry step on (ground truth, ground truth + noise) pairs, frozen encoder
        rm = RewardModel(planner.schema, RewardModelConfig(), planner.config.encoder)
        rm.init_encoder_from(planner)
        for p in rm.encoder.parameters():
            p.requires_grad_(False)
        pairs = scenes.clone()
        fut = pairs.get(SCENE.future)
        pairs.set(PREF.chosen, fut)
        pairs.set(PREF.rejected, fut + torch.randn(fut.shape, generator=g))
        loss_fn = BradleyTerryLoss(rm)
        opt = torch.optim.Adam([p for p in rm.parameters() if p.requires_grad], 1e-3)

        def step() -> None:
            out = loss_fn(pairs[torch.randint(0, n, (32,), generator=g)])
            opt.zero_grad()
            (out["loss_bt"] + out["loss_margin"]).backward()
            opt.step()

    for _ in range(5):
        step()
        tick(tuner)
    t = time.perf_counter()
    for _ in range(steps):
        step()
        tick(tuner)
    return (time.perf_counter() - t) / steps * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--json", default=None)
    ap.add_argument("--_child", nargs=2, help=argparse.SUPPRESS)  # kind threads: one measurement
    a = ap.parse_args()
    if a._child:
        ms = _step_times(a._child[0], a.checkpoint, a.data, a.steps, a._child[1])
        sys.stdout.write(f"{ms}\n")
        return

    def measure(kind: str, threads: int | str, env: dict) -> float:
        cmd = [sys.executable, __file__, "--checkpoint", a.checkpoint, "--data", a.data, "--steps", str(a.steps)]
        out = subprocess.run(
            [*cmd, "--_child", kind, str(threads)],
            env={**os.environ, **env},
            capture_output=True,
            text=True,
            check=True,
        )
        return float(out.stdout.strip().splitlines()[-1])

    rows = []
    for load in ("idle", "busy"):
        competitor = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if load == "busy" else None
        try:
            for kind in ("pretrain", "reward_model"):
                for threads, env in SETTINGS:
                    ms = measure(kind, threads, env)
                    rows.append({"kind": kind, "threads": threads, "env": env, "load": load, "ms_per_step": ms})
        finally:
            if competitor is not None:
                competitor.kill()
    idle = {(r["kind"], r["threads"], json.dumps(r["env"])): r["ms_per_step"] for r in rows if r["load"] == "idle"}
    base = {k: v for (k, t, e), v in idle.items() if t == 1}
    sys.stdout.write(
        "| step | torch threads | environment | idle ms | busy ms (one competing process) | busy / idle "
        "| idle vs 1 thread |\n|---|---|---|---|---|---|---|\n"
    )
    for r in rows:
        if r["load"] != "busy":
            continue
        i = idle[(r["kind"], r["threads"], json.dumps(r["env"]))]
        env = " ".join(f"{k}={v}" for k, v in r["env"].items()) or "default"
        sys.stdout.write(
            f"| {r['kind']} | {r['threads']} | {env} | {i:.1f} | {r['ms_per_step']:.1f} | "
            f"{r['ms_per_step'] / i:.2f}x | {base[r['kind']] / i:.2f}x faster |\n"
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
