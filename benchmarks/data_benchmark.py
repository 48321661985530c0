"""Data-layer figures: generation throughput, NGSIM extraction, memmap loading, style statistics.

Usage:
    python benchmarks/data_benchmark.py [--scenes 120] [--data data] [--ngsim ../shared/data/ngsim-commonroad]
        [--json docs/figures/data_benchmark.json]

``--data`` points at the main job's output (data/highway-*, data/ngsim) for the style table; without
it the table is computed from the scenes generated here.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from trajhf_rl.data.commonroad import collect_xml, commonroad_scenes
from trajhf_rl.data.dataset import SceneDataset, stack_scenes, write_dataset
from trajhf_rl.data.highway import generate_highway
from trajhf_rl.data.profiles import ScenarioSuite, StyleProfile
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.data.style_stats import style_statistics, summarize

STYLES = ("aggressive", "normal", "defensive")


def gen_rate(style: str, n: int, workers: int, prune: bool) -> float:
    suite = ScenarioSuite.load("highway")
    generate_highway([(StyleProfile.load(style), 1.0)], suite, 4, seed=99, progress=False)  # warm imports
    t = time.perf_counter()
    generate_highway([(StyleProfile.load(style), 1.0)], suite, n, seed=1, workers=workers, prune=prune, progress=False)
    return n / (time.perf_counter() - t)


RAW: dict = {}


def style_row(name: str, td) -> dict:
    st = style_statistics(td)
    RAW[name] = st
    s = summarize(st)
    return {
        "dataset": name,
        "scenes": int(td.batch_size[0]),
        **{k: s[k] for k in ("speed", "headway", "acc_abs", "jerk")},
        "lane_change_rate": s["lane_change"]["mean"],
    }


def fmt(v: dict) -> str:
    return f"{v['median']:.2f} [{v['q25']:.2f}, {v['q75']:.2f}]" if v.get("n") else "n/a"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=120)
    ap.add_argument("--data", default=None)
    ap.add_argument("--ngsim", default="../shared/data/ngsim-commonroad")
    ap.add_argument("--json", default=None)
    ap.add_argument("--plot", default=None, help="PNG of the speed and headway distributions per dataset")
    args = ap.parse_args()
    torch.set_num_threads(1)
    res: dict = {"scenes": args.scenes}
    res["highway_scenes_per_s"] = {
        "1 worker, pruned": gen_rate("normal", args.scenes, 1, True),
        "2 workers, pruned": gen_rate("normal", args.scenes, 2, True),
        "1 worker, no pruning": gen_rate("normal", max(args.scenes // 3, 8), 1, False),
    }
    for k, v in res["highway_scenes_per_s"].items():
        print(f"highway generation, {k}: {v:.1f} scenes/s")
    rows = []
    ngsim = Path(args.ngsim)
    if ngsim.is_dir():
        files = collect_xml([ngsim])
        t = time.perf_counter()
        scenes, meta = commonroad_scenes(files, progress=False)
        el = time.perf_counter() - t
        res["ngsim"] = {
            "files": len(files),
            "scenes": len(scenes),
            "seconds": el,
            "seconds_per_file": el / len(files),
            "per_file": meta["files"],
        }
        print(f"NGSIM: {len(scenes)} scenes from {len(files)} files in {el:.1f} s ({el / len(files):.2f} s/file)")
        ng_td = stack_scenes(scenes, SceneSchema())
        # memmap load throughput
        with tempfile.TemporaryDirectory() as tmp:
            write_dataset(
                Path(tmp) / "ds", ng_td, schema=SceneSchema(), meta={"source": "commonroad", "style": "human"}
            )
            ds = SceneDataset(Path(tmp) / "ds")
            n, t = 0, time.perf_counter()
            for b in ds.dataloader("train", batch_size=64):
                n += b.batch_size[0]
            dl = n / (time.perf_counter() - t)
            rb = ds.replay_buffer("train", batch_size=64)
            t = time.perf_counter()
            for _ in range(20):
                rb.sample()
            rbs = 20 * 64 / (time.perf_counter() - t)
        res["memmap_load_scenes_per_s"] = {"dataloader batch 64": dl, "replay buffer batch 64": rbs}
        print(f"memmap load: DataLoader {dl:.0f} scenes/s, ReplayBuffer {rbs:.0f} scenes/s")
    if args.data:
        for style in STYLES:
            ds = SceneDataset(Path(args.data) / f"highway-{style}")
            rows.append(style_row(f"highway {style}", torch.cat([ds.split(s)[:] for s in ("train", "val", "test")])))
        if (Path(args.data) / "ngsim").exists():
            ds = SceneDataset(Path(args.data) / "ngsim")
            rows.append(style_row("NGSIM (human)", torch.cat([ds.split(s)[:] for s in ("train", "val", "test")])))
    else:
        for style in STYLES:
            sc, _ = generate_highway(
                [(StyleProfile.load(style), 1.0)],
                ScenarioSuite.load("highway"),
                args.scenes,
                seed=7,
                workers=2,
                progress=False,
            )
            rows.append(style_row(f"highway {style}", stack_scenes(sc, SceneSchema())))
        if ngsim.is_dir():
            rows.append(style_row("NGSIM (human)", ng_td))
    res["style_table"] = rows
    print("\n| dataset | scenes | speed m/s | time headway s | abs. long. acc. m/s^2 | jerk RMS m/s^3 | lane changes |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['dataset']} | {r['scenes']} | {fmt(r['speed'])} | {fmt(r['headway'])} | {fmt(r['acc_abs'])} | "
            f"{fmt(r['jerk'])} | {r['lane_change_rate']:.3f} |"
        )
    print("(median [25th, 75th percentile]; headway over scenes with a leader)")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
        for name, st in RAW.items():
            for ax, key, rng in ((axes[0], "speed", (0, 35)), (axes[1], "headway", (0, 8))):
                v = st[key][torch.isfinite(st[key])].numpy()
                ax.hist(v, bins=50, range=rng, density=True, histtype="step", label=name)
        axes[0].set_xlabel("mean speed over the 4 s future [m/s]")
        axes[1].set_xlabel("time headway to the leader [s]")
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=120)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
