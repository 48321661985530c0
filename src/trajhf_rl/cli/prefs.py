"""``trajhf-rl prefs``: preference scenes (D_p) and normal driving from datasets."""

from __future__ import annotations

import argparse

from trajhf_rl import stages
from trajhf_rl.cli.common import POS_INT


def cmd_prefs_mine(args: argparse.Namespace) -> int:
    card = stages.mine(
        args.data,
        args.style,
        args.out,
        planner=args.planner,
        split=args.split,
        reject_below=args.reject_below,
        k=args.k,
        seed=args.seed,
        threads=args.threads,
        overwrite=args.overwrite,
    )
    print(f"wrote {args.out}: {card['num_scenes']} preference scenes ({args.style}, {card.get('source')})")
    for k, v in card.get("counts", {}).items():
        print(f"  {k}: {v}")
    return 0


def cmd_prefs_normal(args: argparse.Namespace) -> int:
    card = stages.normal_driving(args.data, args.out, split=args.split, seed=args.seed, overwrite=args.overwrite)
    counts = card.get("counts", {})
    print(f"wrote {args.out}: {card['num_scenes']} normal-driving scenes of {counts.get('input')}")
    for k, v in counts.items():
        print(f"  {k}: {v}")
    return 0


def add_prefs_commands(sub) -> None:
    pr = sub.add_parser("prefs", help="preference data").add_subparsers(dest="prefs_cmd", required=True)
    pm = pr.add_parser("mine", help="mine the preference scenes D_p of a style from a dataset")
    pm.add_argument("--style", required=True, help="aggressive, defensive, or a profile in envs/styles")
    pm.add_argument("--data", required=True, help="a dataset (highway with --counterfactual, or NGSIM)")
    pm.add_argument(
        "--split",
        default="train",
        choices=("train", "val", "test", "all"),
        help="which split to mine (default train, so the dataset's test scenes stay unseen; 'all' for small sources)",
    )
    pm.add_argument("--planner", default=None, help="pretrained planner for model rejection (omit to skip it)")
    pm.add_argument(
        "--reject-below", type=float, default=0.3, help="drop scenes the planner covers (minADE@K below, m)"
    )
    pm.add_argument("--k", type=POS_INT, default=8)
    pm.add_argument("--out", required=True)
    pm.add_argument("--seed", type=int, default=0)
    pm.add_argument("--threads", type=POS_INT, default=2)
    pm.add_argument("--overwrite", action="store_true")
    pm.set_defaults(func=cmd_prefs_mine)
    pn = pr.add_parser(
        "normal",
        help="recorded scenes that are a preference scenario of no style: pretraining data for a normal planner",
    )
    pn.add_argument("--data", required=True, help="a recorded-driving dataset (trajhf-rl data commonroad)")
    pn.add_argument("--split", default="all", choices=("train", "val", "test", "all"))
    pn.add_argument("--out", required=True)
    pn.add_argument("--seed", type=int, default=0, help="split seed of the written dataset")
    pn.add_argument("--overwrite", action="store_true")
    pn.set_defaults(func=cmd_prefs_normal)
