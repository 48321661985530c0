"""``trajhf-rl label``: blind pairwise human judgments (BOE)."""

from __future__ import annotations

import argparse
from pathlib import Path

from trajhf_rl import jsonio
from trajhf_rl.cli.common import PORT, POS_INT, _named_checkpoint


def cmd_label_create(args: argparse.Namespace) -> int:
    import torch

    from trajhf_rl.data.dataset import DatasetError, SceneDataset
    from trajhf_rl.data.profiles import StyleProfile
    from trajhf_rl.labeling.study import create_study
    from trajhf_rl.modules.planner import load_planner

    torch.set_num_threads(args.threads)
    ds = SceneDataset(args.data)
    split = ds.split(args.split)
    n = min(args.scenes, split.batch_size[0])
    idx = torch.randperm(split.batch_size[0], generator=torch.Generator().manual_seed(args.seed))[:n].sort().values
    scenes = split[idx].clone()
    models, plans = [], []
    for flag, item in (("--model-1", args.model_1), ("--model-2", args.model_2)):
        name, path = _named_checkpoint(item, flag)
        planner = load_planner(path)
        if planner.schema != ds.schema:
            raise DatasetError(f"{args.data}: scene schema differs from the checkpoint's ({path})")
        g = torch.Generator().manual_seed(args.seed)
        with torch.no_grad():
            plans.append(planner.plan(scenes, args.k, generator=g).get("plan"))
        models.append({"name": name, "checkpoint": str(path)})
    profile = StyleProfile.load(args.style)
    instruction = args.instruction or (
        f"Target style: {profile.name}. {profile.description} "
        "Pick the plan that drives more like this, or Tie if neither does."
    )
    tokens = create_study(
        args.study,
        scenes,
        plans[0],
        plans[1],
        models=(models[0], models[1]),
        style=profile.name,
        instruction=instruction,
        annotators=args.annotators.split(","),
        seed=args.seed,
        meta={"data": str(args.data), "split": args.split, "scene_rows": idx.tolist(), "k": args.k},
    )
    print(f"study {args.study}: {n} pairs, {models[0]['name']} vs {models[1]['name']}, style {profile.name}")
    for name, tok in tokens.items():
        print(f"  {name}: token {tok}")
    print(
        f"tokens also in {Path(args.study) / 'tokens.json'} (mode 600); "
        f"start it with: trajhf-rl label serve --study {args.study}"
    )
    return 0


def cmd_label_serve(args: argparse.Namespace) -> int:
    from trajhf_rl.labeling.server import serve

    try:
        serve(
            args.study,
            host=args.host,
            port=args.port,
            quiet=not args.access_log,
            announce=lambda line: print(line, flush=True),
        )
    except OSError as e:
        raise ValueError(f"--host {args.host} --port {args.port}: cannot listen there ({e.strerror or e})") from None
    return 0


def cmd_label_boe(args: argparse.Namespace) -> int:
    from trajhf_rl.labeling.study import Study

    res = Study(args.study).boe()
    if args.json:
        print(jsonio.dumps(res))
        return 0
    print(f"BOE of {res['model_1']} vs {res['model_2']} (style {res['style']}), human judges")
    print("| annotator | answers | BOE |")
    print("|---|---|---|")
    for name, n in res["answers"].items():
        b = res["per_annotator"].get(name)
        print(f"| {name} | {n} | {'-' if b is None else f'{b:.3f}'} |")
    print(f"| mean over {res['annotators_with_answers']} annotators | - | {res['boe']:.3f} |")
    return 0


def cmd_label_export(args: argparse.Namespace) -> int:
    from trajhf_rl.labeling.study import Study

    n = Study(args.study).export_pairs(args.out)
    print(f"{n} preference pairs (ties left out) -> {args.out}")
    return 0


def add_label_commands(sub) -> None:
    lb = sub.add_parser("label", help="blind pairwise human judgments (BOE)").add_subparsers(
        dest="label_cmd", required=True
    )
    lc = lb.add_parser("create", help="create a study: scenes, two planners' plans, a style, annotators")
    lc.add_argument("--study", required=True, help="new study folder")
    lc.add_argument("--data", required=True, help="dataset folder the scenes come from")
    lc.add_argument("--split", default="test", choices=("train", "val", "test"))
    lc.add_argument("--scenes", type=POS_INT, default=50, help="pairs per annotator")
    lc.add_argument("--model-1", required=True, help="NAME=CHECKPOINT (BOE is reported for model 1)")
    lc.add_argument("--model-2", required=True, help="NAME=CHECKPOINT")
    lc.add_argument("--style", required=True, help="target style (envs/styles)")
    lc.add_argument("--annotators", required=True, help="comma-separated annotator names")
    lc.add_argument("--instruction", default=None, help="instruction shown on every page (default: from the style)")
    lc.add_argument("--k", type=POS_INT, default=8)
    lc.add_argument("--seed", type=int, default=0)
    lc.add_argument("--threads", type=int, default=2)
    lc.set_defaults(func=cmd_label_create)
    ls = lb.add_parser("serve", help="serve a study on a local web server")
    ls.add_argument("--study", required=True)
    ls.add_argument("--host", default="127.0.0.1")
    ls.add_argument("--port", type=PORT, default=8765, help="0 picks a free port")
    ls.add_argument("--access-log", action="store_true", help="log every request to stderr")
    ls.set_defaults(func=cmd_label_serve)
    lbo = lb.add_parser("boe", help="BOE per annotator and averaged, from the stored answers")
    lbo.add_argument("--study", required=True)
    lbo.add_argument("--json", action="store_true")
    lbo.set_defaults(func=cmd_label_boe)
    le = lb.add_parser("export", help="export non-tie answers as preference pairs for the reward model / DPO")
    le.add_argument("--study", required=True)
    le.add_argument("--out", required=True)
    le.set_defaults(func=cmd_label_export)
