"""Closed-loop style figures over finetune seeds: does a style-finetuned planner drive, and in its style?

Every planner (the pretrained one and, per style, the finetuned runs of several seeds) drives the
same seeded highway-env episodes (docs/closed_loop.md), the test seeds by default, each as its
checkpoint loads (``--safety-select`` / ``--bare`` force the selection on or off), against w/o FT
driven the same way. Per seed: PDMS and its parts, the at-fault
collision and off-road rates, and the closed-loop style oracle against the pretrained planner
(mean speed and median headway differences, the share of episodes that move toward the style's
IDM/MOBIL profile). Then the mean over seeds with a 95 % Student-t interval, the rates pooled over
every episode with 95 % Wilson intervals, and each target of ``trajhf_rl.experiments.targets``
checked against them.

Several experiment rows (``--tags rl_alone sl ppo dpo``: the closed-loop table per objective) and
planners from anywhere (``--planner NAME=STYLE=PATH``, e.g. a pilot finetune; ``NAME`` groups the
seeds of one configuration when it ends in ``seedN``) drive the same episodes.

The JSON's ``record`` and the Markdown's first line say when it was written, the code version, the
episode seeds and the command that wrote them.

Usage:
    python recipes/experiments/closed_loop_styles.py --pretrained runs/pipeline-aggressive/pretrain/model \
        --runs runs/experiments/runs --tags rl_alone --styles aggressive defensive --seeds 3 \
        --episodes 50 --workers 2 --out docs/results/records/closed_loop_seeds.json [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from datetime import datetime, timezone
from pathlib import Path

from trajhf_rl import jsonio
from trajhf_rl.evaluation.closed_loop_eval import episode_seed
from trajhf_rl.experiments.closed_loop_rows import episode_seed_line
from trajhf_rl.experiments.closed_loop_styles import (
    collect_planners,
    select_planners,
    styles_closed_loop,
    styles_report,
)
from trajhf_rl.experiments.provenance import code_key, code_version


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
        help="planners (names, group names, or 'all') that drive with safety selection of their samples, "
        "whatever their checkpoints say (the others drive as they load)",
    )
    ap.add_argument(
        "--bare",
        nargs="+",
        default=[],
        metavar="NAME",
        help="planners (names, group names, or 'all') that drive without safety selection",
    )
    ap.add_argument(
        "--seeds-set",
        default="test",
        help="the episode seeds: test (500000 ..: the published figures'), tuning (0 ..) or a first seed",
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
    try:
        ckpts, targets, groups, mine = collect_planners(
            args.pretrained, args.runs, args.tags, args.styles, args.seeds, args.planner
        )
        selected = select_planners(args.safety_select, ckpts, groups)
        bare = select_planners(args.bare, ckpts, groups)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    seeds = int(args.seeds_set) if args.seeds_set.isdigit() else args.seeds_set
    res = styles_closed_loop(
        ckpts,
        targets,
        groups,
        mine,
        selected=selected,
        tags=args.tags,
        episodes=args.episodes,
        suite=args.suite,
        duration_s=args.duration,
        workers=args.workers,
        cache=args.cache,
        until_end_in_view_m=args.until_end_in_view,
        bare=bare,
        seeds=seeds,
    )
    res["tags"], res["seeds"] = args.tags, args.seeds
    stamp = {
        "code": code_version(),
        "code_key": code_key(),
        "written": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "command": shlex.join(["python", "recipes/experiments/closed_loop_styles.py", *(argv or sys.argv[1:])]),
        "episode_seeds": episode_seed_line(episode_seed(seeds), args.episodes),
    }
    res = {"record": stamp, **res}
    others = [p.split("=", 1)[0] for p in args.planner]
    md = styles_report(
        res,
        tags=args.tags,
        seeds=args.seeds,
        others=others,
        suite=args.suite,
        episodes=args.episodes,
        duration_s=args.duration,
    )
    md = (
        f"Written by `recipes/experiments/closed_loop_styles.py` on {stamp['written']}; code version "
        f"`{stamp['code']}`; {stamp['episode_seeds']}. Command: `{stamp['command']}`\n\n" + md
    )
    print(md)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(jsonio.dumps(res, indent=2))
        out.with_suffix(".md").write_text(md + "\n")
    return json.loads(jsonio.dumps(res))


if __name__ == "__main__":
    main()
