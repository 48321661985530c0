"""``trajhf-rl data``: generate and inspect scene datasets."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from trajhf_rl import stages
from trajhf_rl.cli.common import (
    DEFAULT_STYLES,
    FRACTION,
    MAX_SCENES,
    POS_FLOAT,
    POS_INT,
    SCENES,
    STRIDE_S,
    _add_schema_args,
    _card_summary,
    _schema,
)
from trajhf_rl.stages import MIXTURE

log = logging.getLogger("trajhf_rl")


def cmd_data_highway(args: argparse.Namespace) -> int:
    card = stages.highway_dataset(
        args.out,
        args.style,
        args.scenes,
        suite=args.suite,
        seed=args.seed,
        workers=args.workers,
        schema=_schema(args),
        prune=not args.no_prune,
        counterfactual=getattr(args, "counterfactual", None),
        progress=not args.quiet,
        overwrite=args.overwrite,
    )
    print(f"wrote {args.out}\n{_card_summary(card)}")
    return 0


def cmd_data_closed_loop_states(args: argparse.Namespace) -> int:
    card = stages.closed_loop_states_dataset(
        args.out,
        args.checkpoint,
        args.episodes,
        seed=args.seed,
        suite=args.suite,
        duration_s=args.duration,
        k=args.k,
        workers=args.workers,
        progress=not args.quiet,
        overwrite=args.overwrite,
        hard=args.hard_states,
    )
    print(f"wrote {args.out}\n{_card_summary(card)}")
    if "hard_states" in card:
        h = card["hard_states"]
        print(
            f"hard states: kept {h['kept']} of {h['collected']} (all samples fail {h['all_fail']}, "
            f"mixed {h['mixed']}, all pass {h['all_pass']}, {h['keep_passing']:.0%} of those kept)"
        )
    return 0


def cmd_data_commonroad(args: argparse.Namespace) -> int:
    card = stages.commonroad_dataset(
        args.paths,
        args.out,
        stride_s=args.stride,
        seed=args.seed,
        schema=_schema(args),
        progress=not args.quiet,
        overwrite=args.overwrite,
    )
    print(f"wrote {args.out} ({len(card.get('files') or [])} files)\n{_card_summary(card)}")
    return 0


def cmd_data_info(args: argparse.Namespace) -> int:
    from trajhf_rl.data.dataset import SceneDataset

    ds = SceneDataset(args.path)
    for split in ds.card.get("splits") or {}:  # what training checks: sizes on disk, the card's counts, values
        ds.split(split)
    if args.json:
        print(json.dumps(ds.card))
    else:
        print(f"{ds.path}\n{_card_summary(ds.card)}")
    return 0


def cmd_data_defaults(args: argparse.Namespace) -> int:
    """The current main job: highway datasets per style and the pretraining mixture, NGSIM scenes, their cards."""
    from trajhf_rl.data.dataset import SceneDataset

    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    jobs: list[tuple[str, object, dict]] = [
        (
            f"highway-{style}",
            cmd_data_highway,
            {"style": style, "scenes": args.scenes, "counterfactual": None if style == "normal" else "normal"},
        )
        for style in DEFAULT_STYLES
    ]
    if args.mixture_scenes > 0:
        jobs.append(
            (
                "highway-mixture",
                cmd_data_highway,
                {"style": MIXTURE, "scenes": args.mixture_scenes, "seed": args.seed + 1},
            )
        )
    if args.ngsim:
        jobs.append(("ngsim", cmd_data_commonroad, {"paths": [args.ngsim], "stride": 0.5}))
    made = []
    for name, fn, extra in jobs:
        out = root / name
        if (out / "card.json").exists() and not args.overwrite:
            log.info("%s exists, kept", out)
        else:
            fn(argparse.Namespace(**{**vars(args), "out": str(out), "suite": "highway", "no_prune": False, **extra}))
        made.append(out)
    print("\n== dataset cards ==")
    for out in made:
        print(f"\n{out}\n{_card_summary(SceneDataset(out).card)}")
    return 0


def add_data_commands(sub) -> None:
    data = sub.add_parser("data", help="generate and inspect scene datasets").add_subparsers(
        dest="data_cmd", required=True
    )

    h = data.add_parser("highway", help="scenes from highway-env with a styled IDM/MOBIL ego")
    h.add_argument(
        "--style",
        required=True,
        help="style name in envs/styles, a YAML path, or a mixture 'normal:0.7,aggressive:0.3'",
    )
    h.add_argument("--scenes", type=SCENES, required=True, help=f"scenes to generate (at most {MAX_SCENES:,})")
    h.add_argument("--out", required=True)
    h.add_argument("--suite", default="highway", help="scenario suite in envs/suites (or a YAML path)")
    h.add_argument("--workers", type=POS_INT, default=1)
    h.add_argument("--seed", type=int, default=0)
    h.add_argument("--no-prune", action="store_true", help="keep far vehicles (slower)")
    h.add_argument(
        "--counterfactual",
        default=None,
        help="also roll each scene out with this profile (e.g. normal; for preference mining)",
    )
    _add_schema_args(h)
    h.set_defaults(func=cmd_data_highway)

    c = data.add_parser("commonroad", help="scenes from CommonRoad XML recordings (NGSIM)")
    c.add_argument("paths", nargs="+", help="XML files or folders of them")
    c.add_argument("--out", required=True)
    c.add_argument("--stride", type=STRIDE_S, default=0.5, help="seconds between scenes of one ego (0.05..600)")
    c.add_argument("--seed", type=int, default=0, help="seed of the train/val/test split")
    _add_schema_args(c)
    c.set_defaults(func=cmd_data_commonroad)

    cs = data.add_parser(
        "closed-loop-states",
        help="the scenes a planner plans from when it drives closed loop (RL scenes beyond D_p, docs/safety.md)",
    )
    cs.add_argument("--checkpoint", required=True, help="planner checkpoint folder")
    cs.add_argument("--out", required=True)
    cs.add_argument("--episodes", type=POS_INT, default=60)
    cs.add_argument("--seed", type=int, default=100_000, help="first episode seed (the evaluation uses 0 ..)")
    cs.add_argument("--suite", default="highway", help="scenario suite in envs/suites (or a YAML path)")
    cs.add_argument("--duration", type=POS_FLOAT, default=20.0, help="planner-driven seconds per episode")
    cs.add_argument("--k", type=POS_INT, default=8, help="samples per plan (EM aggregation)")
    cs.add_argument("--workers", type=POS_INT, default=1)
    cs.add_argument(
        "--hard-states",
        type=FRACTION,
        default=None,
        metavar="KEEP_PASSING",
        help="keep only the states where not all of the planner's K samples pass the collision/TTC/drivable-area "
        "checks, plus this fraction of the others (docs/safety.md)",
    )
    cs.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    cs.add_argument("--quiet", action="store_true", help="no progress bars")
    cs.set_defaults(func=cmd_data_closed_loop_states)

    i = data.add_parser("info", help="print a dataset's card")
    i.add_argument("path")
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=cmd_data_info)

    d = data.add_parser("defaults", help="the default datasets: highway normal/aggressive/defensive (+ NGSIM)")
    d.add_argument("--out", default="data")
    d.add_argument("--scenes", type=SCENES, default=1000, help="scenes per style")
    d.add_argument(
        "--mixture-scenes", type=int, default=4000, help="scenes of the 70/15/15 pretraining mixture (0: none)"
    )
    d.add_argument("--workers", type=POS_INT, default=2)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--ngsim", default=None, help="folder of CommonRoad XML files to add as an 'ngsim' dataset")
    _add_schema_args(d)
    d.set_defaults(func=cmd_data_defaults)
