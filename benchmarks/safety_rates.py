"""How often plans pass each plan-level safety term (docs/safety.md): the recorded futures and the
planners' samples and EM plans on a dataset split.

The recorded futures were driven by IDM/MOBIL in highway-env without a crash, so their pass rates
check the terms themselves (a term that fails many recorded futures is mis-specified); the planners'
rates show what a safety-weighted reward would have to move.

Usage:
    python benchmarks/safety_rates.py --data runs/pipeline-aggressive/data/aggressive --split test \
        --checkpoint w/o-FT=runs/pipeline-aggressive/pretrain/model \
        --checkpoint DPGRPO=runs/pipeline-aggressive/finetune/model [--scenes 256] [--k 8] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from tensordict import TensorDict

from trajhf_rl.data.dataset import SceneDataset
from trajhf_rl.keys import SCENE, TRAJECTORY_KEY
from trajhf_rl.modules.planner import load_planner
from trajhf_rl.safety import SAFETY_TERMS


def pass_rates(scenes: TensorDict, plans: torch.Tensor) -> dict[str, float]:
    """Share of plans [B, K, L, 3] (K plans per scene) passing each term."""
    b, k = plans.shape[:2]
    rows = scenes[torch.arange(b).repeat_interleave(k)].clone(False)
    rows.set(TRAJECTORY_KEY, plans.reshape(b * k, *plans.shape[2:]).to(torch.float32))
    passed = {name: make()(rows) for name, make in SAFETY_TERMS.items()}
    out = {name: float(v.mean()) for name, v in passed.items()}
    out["all"] = float(torch.stack(list(passed.values())).prod(0).mean())
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="dataset folder")
    ap.add_argument("--split", default="test")
    ap.add_argument("--checkpoint", action="append", default=[], metavar="NAME=FOLDER", help="a planner to score")
    ap.add_argument("--scenes", type=int, default=256)
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    ds = SceneDataset(a.data)
    scenes = ds.split(a.split)
    scenes = scenes[: min(a.scenes, scenes.batch_size[0])]
    table = {}
    if ds.card.get("source") != "closed-loop":  # closed-loop states have no recorded future (it is padding)
        table["recorded future"] = pass_rates(scenes, scenes.get(SCENE.future)[:, None])
    for spec in a.checkpoint:
        name, sep, folder = spec.partition("=")
        if not sep:
            raise SystemExit(f"--checkpoint expects NAME=FOLDER, got {spec!r}")
        planner = load_planner(folder).eval()
        g = torch.Generator().manual_seed(a.seed)
        out = planner.plan(scenes, a.k, generator=g)
        table[f"{name} samples"] = pass_rates(scenes, out.get("samples"))
        table[f"{name} EM plan"] = pass_rates(scenes, out.get("plan")[:, None])
    cols = [*SAFETY_TERMS, "all"]
    print(f"{a.data} ({a.split}, {scenes.batch_size[0]} scenes, K = {a.k}): share of plans passing each term")
    print("| plans | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    for name, r in table.items():
        print(f"| {name} | " + " | ".join(f"{r[c]:.3f}" for c in cols) + " |")
    if a.json:
        a.json.write_text(json.dumps(table, indent=2))
    return table


if __name__ == "__main__":
    main()
