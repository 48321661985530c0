"""Closed-loop style figures over finetune seeds: does a style-finetuned planner drive, and in its style?

Every planner (the pretrained one and, per style, the finetuned runs of several seeds) drives the
same seeded highway-env episodes (docs/closed_loop.md). Per seed: PDMS and its parts, the at-fault
collision and off-road rates, and the closed-loop style oracle against the pretrained planner
(mean speed and median headway differences, the share of episodes that move toward the style's
IDM/MOBIL profile). Then the mean over seeds with a 95 % Student-t interval, and each target of the
closed-loop issue checked against it (aggressive: +1.0 m/s, headway -0.3 s, collisions and
off-road <= 2 %, PDMS >= 0.95; defensive: slower, longer headways, no collision, PDMS >= 0.90).

Several experiment rows (``--tags rl_alone sl ppo dpo``: the closed-loop table per objective) and
planners from anywhere (``--planner NAME=STYLE=PATH``, e.g. a pilot finetune; ``NAME`` groups the
seeds of one configuration when it ends in ``seedN``) drive the same episodes.

Usage:
    python recipes/experiments/closed_loop_styles.py --pretrained runs/pipeline-aggressive/pretrain/model \
        --runs runs/experiments/runs --tags rl_alone --styles aggressive defensive --seeds 3 \
        --episodes 50 --workers 2 --out docs/results/records/closed_loop_seeds.json [--cache DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from trajhf_rl import jsonio
from trajhf_rl.evaluation.closed_loop_eval import (
    closed_loop_table,
    compare_closed_loop,
    profile_summary,
    seed_figures,
    style_oracle,
    style_table,
)
from trajhf_rl.evaluation.pdms import summarize
from trajhf_rl.experiments import ci95
from trajhf_rl.experiments.targets import TARGETS, check_targets  # noqa: F401  (the drivers' shared checks)

WO_FT = "w/o FT"
def road_end(suite: str) -> float:
    """Where the suite's road ends (x in metres; highway-env's straight roads: 10 km)."""
    from trajhf_rl.data.highway import install_ego, make_env
    from trajhf_rl.data.profiles import ScenarioSuite, StyleProfile
    from trajhf_rl.envs.closed_loop import road_end_x

    env = make_env(ScenarioSuite.load(suite), 0)
    try:
        road, _ = install_ego(env, StyleProfile.load("normal"))
        return float(road_end_x(road))
    finally:
        env.close()


def cut_frames(x: np.ndarray, end: float, view: float) -> int:
    """How many frames to score: those before the first where the road's end lies within ``view`` metres
    ahead of the ego (``x + view >= end``); every frame when it never does.

    >>> cut_frames(np.array([300.0, 360.0, 375.0, 400.0]), 460.0, 90.0)
    2
    """
    seen = np.nonzero(np.asarray(x, float) + view >= end)[0]
    return int(seen[0]) if len(seen) else len(x)


def until_end_in_view(run, end: float, view: float):
    """An episode (an :class:`~trajhf_rl.envs.closed_loop.EpisodeLog`, or a profile's run: a dict of
    per-frame arrays with ``x``) cut at :func:`cut_frames`: its per-frame arrays shortened, and a log's
    planning steps (and plans) kept only where a step still has a frame after it."""
    if isinstance(run, dict):
        n = cut_frames(run["x"], end, view)
        frames = len(run["x"])
        return {k: v[:n] if isinstance(v, np.ndarray) and v.shape[:1] == (frames,) else v for k, v in run.items()}
    frames, n = run.num_frames, cut_frames(run.ego[:, 0], end, view)
    cut = {
        f.name: getattr(run, f.name)[:n]
        for f in dataclasses.fields(run)
        if isinstance(getattr(run, f.name), np.ndarray) and getattr(run, f.name).shape[:1] == (frames,)
    }
    steps = [i for i, f in enumerate(run.plan_frames) if f < n - 1]
    plans = [run.plans[i] for i in steps if i < len(run.plans)]
    return dataclasses.replace(run, **cut, plan_frames=[run.plan_frames[i] for i in steps], plans=plans)


def rescore_until_end_in_view(res: dict, runs: dict, profiles: dict, end: float, view: float, baseline: str) -> None:
    """Score every planner's episodes and the style oracle again, each episode cut where the road's end
    comes within ``view`` metres of the ego (:func:`until_end_in_view`); ``res`` is changed in place
    and records the cut under ``scored_until_end_in_view``."""
    first = {n: first_offroad(rs) for n, rs in runs.items()}
    runs = {n: [until_end_in_view(r, end, view) for r in rs] for n, rs in runs.items()}
    profiles = {n: [until_end_in_view(r, end, view) for r in rs] for n, rs in profiles.items()}
    for name, logs in runs.items():
        res["planners"][name]["summary"] = summarize(logs)
    if "style" in res:
        style = res["style"]
        style["oracle"] = {
            n: {"target": o["target"], **style_oracle(runs[n], profiles[o["target"]], runs[baseline])}
            for n, o in style["oracle"].items()
        }
        style["profiles"] = {n: profile_summary(p) for n, p in profiles.items()}
    res["scored_until_end_in_view"] = {
        "road_end_x": end,
        "view_m": view,
        "first_offroad": {  # before the cut: where each off-road episode first left the road
            n: {
                "episodes": len(runs[n]),
                "offroad": len(f),
                "with_end_in_view": sum(x + view >= end for x, _ in f),
                "positions": [[round(x, 1), round(y, 2)] for x, y in f],
            }
            for n, f in first.items()
        },
    }


def first_offroad(logs: list) -> list[tuple[float, float]]:
    """The ego's (x, y) at the first off-road frame the planner drove, for each episode that has one."""
    out = []
    for log in logs:
        off = np.nonzero(np.asarray(log.offroad)[log.start_frame :])[0]
        if len(off):
            f = log.start_frame + int(off[0])
            out.append((float(log.ego[f, 0]), float(log.ego[f, 1])))
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pretrained", required=True, help="the pretrained planner (the baseline)")
    ap.add_argument("--runs", default=None, help="the experiment's runs folder: RUNS/STYLE/TAG/seedN/model")
    ap.add_argument(
        "--tags", "--tag", nargs="*", default=["rl_alone"], help="the experiment rows whose runs drive (none: --tags)"
    )
    ap.add_argument(
        "--planner",
        action="append",
        default=[],
        metavar="NAME=STYLE=PATH",
        help="another planner checkpoint and its target style (repeatable); NAME 'x seedN' groups seeds of x",
    )
    ap.add_argument(
        "--safety-select",
        nargs="+",
        default=[],
        metavar="NAME",
        help="planners (names, group names, or 'all') that drive with safety selection of their samples",
    )
    ap.add_argument("--styles", nargs="+", default=["aggressive", "defensive"])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--suite", default="highway")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None, help="JSON file for the results (a Markdown twin beside it)")
    ap.add_argument(
        "--cache",
        default=None,
        metavar="DIR",
        help="keep each planner's episodes in DIR (compare_closed_loop's cache): a rerun, or one with another "
        "suite's planners added, drives only what is not there",
    )
    ap.add_argument(
        "--until-end-in-view",
        type=float,
        default=None,
        metavar="M",
        help="score each episode only up to the frame where the road's end (merge: x = 460 m, where every "
        "lane stops) comes within M metres ahead of the ego (90: the farthest a scene's lanes reach)",
    )
    args = ap.parse_args(argv)

    checkpoints, targets, groups, planner_groups = {WO_FT: args.pretrained}, {}, {}, set()
    if args.tags and args.runs is None:
        raise SystemExit("--tags needs --runs (the experiment's runs folder); pass --tags alone for none")
    for tag in args.tags:
        for style in args.styles:
            for s in range(args.seeds):
                path = Path(args.runs) / style / tag / f"seed{s}" / "model"
                if not (path / "config.json").is_file():
                    raise FileNotFoundError(f"{path}: no planner checkpoint (run recipes/experiments/results.py first)")
                name = f"{style} seed{s}" if args.tags == ["rl_alone"] else f"{style} {tag} seed{s}"
                checkpoints[name], targets[name] = str(path), style
                groups.setdefault((style, tag), []).append(name)
    for spec in args.planner:
        parts = spec.split("=", 2)
        if len(parts) != 3 or not all(parts):
            raise SystemExit(f"--planner {spec!r}: expected NAME=STYLE=PATH")
        name, style, path = parts
        if not (Path(path) / "config.json").is_file():
            raise FileNotFoundError(f"--planner {spec}: {path} holds no planner checkpoint")
        checkpoints[name], targets[name] = path, style
        group = name.rsplit(" seed", 1)[0] if " seed" in name else name
        groups.setdefault((style, group), []).append(name)
        planner_groups.add((style, group))
    selected: set[str] = set()
    for item in args.safety_select:
        names = (
            list(checkpoints)
            if item == "all"
            else [n for n in checkpoints if n == item] or [n for (_, g), ns in groups.items() if g == item for n in ns]
        )
        if not names:
            raise SystemExit(f"--safety-select {item}: no planner or group of that name ({sorted(checkpoints)})")
        selected.update(names)
    res, runs, profiles = compare_closed_loop(
        checkpoints,
        safety_select=sorted(selected),
        style=targets,
        baseline=WO_FT,
        episodes=args.episodes,
        suite=args.suite,
        duration_s=args.duration,
        workers=args.workers,
        cache_dir=args.cache,
    )
    end = road_end(args.suite) if args.until_end_in_view is not None else None
    if end is not None:
        rescore_until_end_in_view(res, runs, profiles, end, args.until_end_in_view, WO_FT)
    by_style: dict = {}
    for (style, tag), names in groups.items():
        figs = seed_figures(res, names, ci95)
        checks = check_targets(figs, style)
        if (style, tag) in planner_groups:
            key = tag  # a --planner group: its own name
        else:
            key = style if args.tags == ["rl_alone"] and tag == "rl_alone" else f"{style} {tag}"
        by_style[key] = {"style": style, "tag": tag, "planners": names, "figures": figs, "targets": checks}
    res["by_style"] = by_style
    res["tags"], res["seeds"], res["safety_select"] = args.tags, args.seeds, sorted(selected)

    others = [p.split("=", 1)[0] for p in args.planner]
    lines = [
        f"Closed loop, {args.suite}, {args.episodes} episodes of {args.duration:g} s per planner; finetuned: "
        + "; ".join(
            ([f"the {', '.join(f'`{t}`' for t in args.tags)} runs, seeds 0-{args.seeds - 1}"] if args.tags else [])
            + ([", ".join(f"`{n}`" for n in others)] if others else [])
        )
        + f"; baseline: {WO_FT}."
        + (f" With safety selection of the samples: {', '.join(f'`{n}`' for n in sorted(selected))}." * bool(selected))
        + (
            ""
            if end is None
            else f" Scored until the road's end (x = {end:g} m) comes within {args.until_end_in_view:g} m ahead of "
            "the ego: every episode (planners and profiles) cut at that frame."
        ),
        "",
        closed_loop_table({n: r["summary"] for n, r in res["planners"].items()}),
        "",
        style_table(res),
        "",
        "| planners | seeds | PDMS | collision rate | off-road rate | mean speed - w/o FT (m/s) "
        "| median headway - w/o FT (s) | lane changes / episode | toward the style (both) | toward (all) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def cell(f: dict, key: str, d: int = 3) -> str:
        if key not in f or f[key]["mean"] != f[key]["mean"]:  # absent or NaN
            return "-"
        if f[key]["ci95"] != f[key]["ci95"]:  # one seed: no interval
            return f"{f[key]['mean']:.{d}f}"
        return f"{f[key]['mean']:.{d}f} ± {f[key]['ci95']:.{d}f}"

    for key, b in by_style.items():
        f = b["figures"]
        lines.append(
            f"| {key} | {len(b['planners'])} | {cell(f, 'pdms')} | {cell(f, 'collision_rate')} | "
            f"{cell(f, 'offroad_rate')} | {cell(f, 'delta_speed', 2)} | {cell(f, 'delta_headway', 2)} | "
            f"{cell(f, 'lane_changes', 2)} | {cell(f, 'toward_both', 2)} | {cell(f, 'toward_all', 2)} |"
        )
    lines.append("")
    if end is not None:
        lines += [
            f"Off-road episodes before the cut, and those whose first off-road frame had the road's end within "
            f"{args.until_end_in_view:g} m ahead:",
            "",
            "| planner | episodes | off-road | with the end in view |",
            "|---|---|---|---|",
        ]
        for n, f in res["scored_until_end_in_view"]["first_offroad"].items():
            lines.append(f"| {n} | {f['episodes']} | {f['offroad']} | {f['with_end_in_view']} |")
        lines.append("")
    for key, b in by_style.items():
        for c in b["targets"]:
            shown = f"{c['mean']:.3f} -> {'met' if c['met'] else 'not met'}" if c["measured"] else "not measured"
            lines.append(f"- {key}: {c['target']}: {shown}")
    md = "\n".join(lines)
    print(md)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(jsonio.dumps(res, indent=2))
        out.with_suffix(".md").write_text(md + "\n")
    return json.loads(jsonio.dumps(res))


if __name__ == "__main__":
    main()
