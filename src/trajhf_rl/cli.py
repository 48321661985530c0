"""The ``trajhf-rl`` command line: data generation and inspection, preference mining, the training
recipes (``train pretrain|finetune|reward-model|experiment``), the one-command pipeline, evaluation
and human labeling. Heavy imports (torch, highway-env) happen only once a command runs, so ``--help``
answers at once."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from pathlib import Path

from trajhf_rl import __version__, jsonio, stages
from trajhf_rl.stages import MIXTURE, TRAIN_RECIPES

log = logging.getLogger("trajhf_rl")


def _import_data_api() -> None:
    """Import the dataset layer (torch, tensordict) into this module's namespace: called once a
    command runs, so that parsing and ``--help`` stay light."""
    global DatasetError, SceneDataset, RasterConfig, SceneSchema
    from trajhf_rl.data.dataset import DatasetError, SceneDataset
    from trajhf_rl.data.schema import RasterConfig, SceneSchema


DEFAULT_STYLES = ("normal", "aggressive", "defensive")


def _schema(args: argparse.Namespace) -> SceneSchema:
    r = RasterConfig(rows=args.raster_rows, cols=args.raster_cols, resolution=args.raster_resolution)
    return SceneSchema(max_agents=args.max_agents, raster=r)


def _bounded(kind, lo=None, hi=None, *, strict_lo=False):
    """An argparse type: ``kind`` with bounds, and a message naming them."""

    def parse(raw: str):
        try:
            v = kind(raw)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {'an integer' if kind is int else 'a number'}, got {raw!r}"
            ) from None
        if isinstance(v, float) and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {raw!r}")
        if lo is not None and (v <= lo if strict_lo else v < lo):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict_lo else '>='} {lo}, got {raw}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"must be <= {hi}, got {raw}")
        return v

    parse.__name__ = kind.__name__
    return parse


POS_INT = _bounded(int, 1)
NONNEG_INT = _bounded(int, 0)
POS_FLOAT = _bounded(float, 0.0, strict_lo=True)
PORT = _bounded(int, 0, 65535)
FRACTION = _bounded(float, 0.0, 1.0)


def _add_schema_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-agents", type=POS_INT, default=16, help="neighbour agents kept per scene (nearest first)")
    p.add_argument("--raster-rows", type=POS_INT, default=80, help="BEV raster cells along x")
    p.add_argument("--raster-cols", type=POS_INT, default=32, help="BEV raster cells along y")
    p.add_argument("--raster-resolution", type=POS_FLOAT, default=1.25, help="BEV raster metres per cell")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _card_summary(card: dict) -> str:
    st = card.get("statistics", {}).get("style", {})

    def med(k: str) -> str:
        v = st.get(k, {})
        return f"{v['median']:.2f} [{v['q25']:.2f}, {v['q75']:.2f}]" if v.get("n") else "n/a"

    suite = card.get("suite", {}).get("name", "-") if isinstance(card.get("suite"), dict) else "-"
    secs = card.get("seconds", float("nan"))
    lines = [
        f"source: {card.get('source')}   style: {card.get('style')}   suite: {suite}",
        f"scenes: {card['num_scenes']} from {card['num_recordings']} recordings   splits: {card['splits']}",
        f"schema v{card['schema_version']}   seed: {card.get('seed', '-')}   generated in {secs:.1f} s",
        f"speed m/s median [IQR]: {med('speed')}   headway s: {med('headway')}",
        f"|acc| m/s^2: {med('acc_abs')}   jerk m/s^3: {med('jerk')}",
    ]
    return "\n".join(lines)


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
    ds = SceneDataset(args.path)
    if args.json:
        print(json.dumps(ds.card))
    else:
        print(f"{ds.path}\n{_card_summary(ds.card)}")
    return 0


def cmd_data_defaults(args: argparse.Namespace) -> int:
    """The current main job: highway datasets per style and the pretraining mixture, NGSIM scenes, their cards."""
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


def cmd_eval_planner(args: argparse.Namespace) -> int:
    import torch

    from trajhf_rl.evaluation.planner_eval import evaluate_constant_velocity, evaluate_planner
    from trajhf_rl.modules.planner import load_planner

    torch.set_num_threads(args.threads)
    ds = SceneDataset(args.data)
    planner = load_planner(args.checkpoint)
    if planner.schema != ds.schema:
        raise DatasetError(f"{args.data}: scene schema differs from the checkpoint's ({args.checkpoint})")
    split = ds.split(args.split)

    def batches():
        return (split[i : i + args.batch_size] for i in range(0, split.batch_size[0], args.batch_size))

    n = args.max_scenes
    res = {"checkpoint": str(args.checkpoint), "data": str(args.data), "split": args.split, "k": args.k}
    res["diffusion"] = evaluate_planner(
        planner, batches(), k=args.k, seed=args.seed, progress=not args.quiet, max_scenes=n
    )
    res["constant_velocity"] = evaluate_constant_velocity(batches(), max_scenes=n)
    if args.regression:
        reg = load_planner(args.regression)
        res["regression"] = evaluate_planner(reg, batches(), max_scenes=n)
    if args.plots:
        from trajhf_rl.evaluation.plots import save_scene_grid

        speed = split.get(("ego", "state"))[:, 0]
        moving = torch.nonzero(speed > 2.0).flatten()
        pool = moving if len(moving) >= 12 else torch.arange(split.batch_size[0])
        sub = split[pool[torch.linspace(0, len(pool) - 1, min(12, len(pool))).long()]]  # spread, moving scenes first
        out = planner.plan(sub, args.k, generator=torch.Generator().manual_seed(args.seed))
        p = save_scene_grid(
            sub,
            Path(args.plots) / f"samples_{args.split}.png",
            ds.schema,
            samples=out.get("samples"),
            plans=out.get("plan"),
        )
        res["plot"] = str(p)
    if args.json:
        print(jsonio.dumps(res))
        return 0
    d, cv = res["diffusion"], res["constant_velocity"]
    print(f"{args.data} [{args.split}], {d['scenes']} scenes, K={args.k}")
    print("| model | minADE | meanADE | minFDE | meanFDE | Diversity | ADE (selected) | FDE (selected) |")
    print("|---|---|---|---|---|---|---|---|")
    print(
        f"| diffusion (EM) | {d['min_ade']:.3f} | {d['mean_ade']:.3f} | {d['min_fde']:.3f} | {d['mean_fde']:.3f} | "
        f"{d['diversity']:.3f} | {d['em_ade']:.3f} | {d['em_fde']:.3f} |"
    )
    if "regression" in res:
        r = res["regression"]
        print(f"| regression | - | - | - | - | - | {r['ade']:.3f} | {r['fde']:.3f} |")
    print(f"| constant velocity | - | - | - | - | - | {cv['ade']:.3f} | {cv['fde']:.3f} |")
    if "plot" in res:
        print(f"plot: {res['plot']}")
    return 0


def _safety_select(names: list[str] | None, named: dict) -> list[str]:
    """``--safety-select`` names: planners of ``--checkpoint`` (``all``: every one)."""
    names = list(names or [])
    if "all" in names:
        return list(named)
    unknown = sorted(set(names) - set(named))
    if unknown:
        raise ValueError(f"--safety-select {', '.join(unknown)}: not a planner of --checkpoint ({sorted(named)})")
    return names


def cmd_eval_closed_loop(args: argparse.Namespace) -> int:
    import torch

    from trajhf_rl.evaluation.closed_loop_eval import (
        closed_loop_table,
        compare_closed_loop,
        save_closed_loop_plot,
        style_table,
    )

    torch.set_num_threads(args.threads)
    named = dict(_named_checkpoint(item, "--checkpoint") for item in args.checkpoint)
    style: str | dict[str, str] | None = None
    if args.style:
        from trajhf_rl.data.profiles import StyleProfile

        if len(args.style) == 1 and "=" not in args.style[0]:
            style = args.style[0]
        else:
            style = {}
            for item in args.style:
                name, eq, target = item.partition("=")
                if not eq or name not in named:
                    raise ValueError(
                        f"--style {item}: with several --style flags each is PLANNER=STYLE, PLANNER one of "
                        f"{sorted(named)}"
                    )
                style[name] = target
        for name in [style] if isinstance(style, str) else style.values():
            StyleProfile.load(name)  # an unknown style fails before any episode runs
    out, runs, profiles = compare_closed_loop(
        named,
        style=style,
        baseline=args.baseline,
        episodes=args.episodes,
        suite=args.suite,
        replan_hz=args.replan_hz,
        duration_s=args.duration,
        seed=args.seed,
        k=args.k,
        workers=args.workers,
        progress=not args.quiet,
        safety_select=_safety_select(args.safety_select, named),
        cache_dir=args.cache,
    )
    table = closed_loop_table({n: r["summary"] for n, r in out["planners"].items()})
    styled = style_table(out)
    if args.out:
        od = Path(args.out)
        od.mkdir(parents=True, exist_ok=True)
        (od / "closed_loop.json").write_text(jsonio.dumps(out, indent=2))
        (od / "closed_loop.md").write_text(table + "\n" + (f"\n{styled}\n" if styled else ""))
        out["plot"] = str(save_closed_loop_plot(runs, od / "closed_loop_distributions.png", profiles))
    if args.json:
        print(jsonio.dumps(out))
        return 0
    print(
        f"closed loop on {args.suite}: {args.episodes} episodes, replanning at {args.replan_hz} Hz, "
        f"{args.duration} s each"
    )
    print(table)
    if styled:
        print()
        print(styled)
    if "plot" in out:
        print(f"plot: {out['plot']}")
    return 0


def _named_checkpoint(item: str, flag: str) -> tuple[str, str]:
    name, _, path = item.rpartition("=") if "=" in item else (Path(item).parent.name or item, "", item)
    if not (Path(path) / "config.json").is_file():
        raise FileNotFoundError(f"{flag} {item}: no planner checkpoint (config.json) in {path}")
    return name, path


def cmd_label_create(args: argparse.Namespace) -> int:
    import torch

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


def cmd_train(args: argparse.Namespace) -> int:
    """Run a training recipe: ``trajhf-rl train finetune [key=value ...]`` (``--help``, ``--print-config``)."""
    from trajhf_rl.training.recipes import load_recipe, recipe_flags, show_result

    mod = load_recipe(TRAIN_RECIPES[args.recipe])
    if recipe_flags(mod, args.overrides, prog=f"trajhf-rl train {args.recipe}"):
        return 0
    show_result(mod.main(list(args.overrides)))
    return 0


def cmd_pipeline(args: argparse.Namespace) -> int:
    from trajhf_rl.training.recipes import load_recipe, recipe_flags

    mod = load_recipe("pipeline/pipeline")
    out = args.out or f"runs/pipeline-{args.style}"
    argv = [f"style={args.style}", f"out={out}", *args.overrides]
    if args.print_config:
        recipe_flags(mod, ["--print-config", *argv])
        return 0
    mod.main(argv)
    return 0


def _weights(items: list[str] | None) -> dict[str, float] | None:
    """``--weight NAME=W`` items as {name: w} (None: the rounds' default weights)."""
    if not items:
        return None
    out = {}
    for item in items:
        name, eq, w = item.partition("=")
        try:
            out[name] = float(w)
        except ValueError:
            raise ValueError(f"--weight {item}: expected NAME=NUMBER, e.g. collision=2") from None
        if not eq or not name:
            raise ValueError(f"--weight {item}: expected NAME=NUMBER, e.g. collision=2")
    return out


def cmd_safety_rounds(args: argparse.Namespace) -> int:
    res = stages.safety_rounds(
        args.out,
        args.base,
        list(args.finetune_args),
        rounds=args.rounds,
        episodes=args.episodes,
        keep_passing=args.keep_passing,
        share=args.share,
        weights=_weights(args.weight),
        first_seed=args.seed,
        suite=args.suite,
        duration_s=args.duration,
        k=args.k,
        workers=args.workers,
        progress=not args.quiet,
    )
    for r in res["rounds"]:
        h = r["hard_states"] or {}
        print(
            f"round {r['round']}: {h.get('kept')} hard states of {h.get('collected')} from {r['collected_with']} "
            f"-> {r['finetune']}"
        )
    print(f"final planner: {res['model']}")
    return 0


class _Parser(argparse.ArgumentParser):
    """Argument parser whose help texts show each option's default (the sub-commands inherit it)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*args, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="trajhf-rl", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true", help="tracebacks and INFO logging")
    p.add_argument("--version", action="version", version=f"trajhf-rl {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    data = sub.add_parser("data", help="generate and inspect scene datasets").add_subparsers(
        dest="data_cmd", required=True
    )

    h = data.add_parser("highway", help="scenes from highway-env with a styled IDM/MOBIL ego")
    h.add_argument(
        "--style",
        required=True,
        help="style name in envs/styles, a YAML path, or a mixture 'normal:0.7,aggressive:0.3'",
    )
    h.add_argument("--scenes", type=POS_INT, required=True)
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
    c.add_argument("--stride", type=POS_FLOAT, default=0.5, help="seconds between scenes of one ego")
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
    d.add_argument("--scenes", type=POS_INT, default=1000, help="scenes per style")
    d.add_argument(
        "--mixture-scenes", type=int, default=4000, help="scenes of the 70/15/15 pretraining mixture (0: none)"
    )
    d.add_argument("--workers", type=POS_INT, default=2)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--ngsim", default=None, help="folder of CommonRoad XML files to add as an 'ngsim' dataset")
    _add_schema_args(d)
    d.set_defaults(func=cmd_data_defaults)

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

    pl = sub.add_parser("pipeline", help="the whole pipeline for one style (data .. finetuning .. report)")
    pl.add_argument("--style", required=True)
    pl.add_argument("--out", default=None, help="run folder (default runs/pipeline-STYLE)")
    pl.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    pl.add_argument("overrides", nargs="*", help="config overrides key=value (recipes/pipeline/config.yaml)")
    pl.set_defaults(func=cmd_pipeline)

    sr = sub.add_parser(
        "safety-rounds",
        help="closed-loop hardening of a finetuned planner: hard states, then finetunes that see them (docs/safety.md)",
        description="Round r drives the planner of round r-1 (round 0: --base) in closed loop, keeps its hard states "
        "(the scenes where not all K samples pass the collision / drivable-area / TTC checks, plus --keep-passing "
        "of the rest) and runs the finetune recipe with FINETUNE_ARGS (key=value: the pretrained planner, data, "
        "reward, ...), the safety terms and every round's hard states at --share of each RL batch.",
    )
    sr.add_argument("--base", required=True, help="the round-0 planner checkpoint (e.g. the DPGRPO finetune's model)")
    sr.add_argument("--out", required=True, help="folder of the rounds (OUT/round{r}/states, OUT/round{r}/finetune)")
    sr.add_argument("--rounds", type=POS_INT, default=2)
    sr.add_argument("--episodes", type=POS_INT, default=100, help="closed-loop episodes per round")
    sr.add_argument("--keep-passing", type=FRACTION, default=0.15)
    sr.add_argument("--share", type=FRACTION, default=0.5, help="share of every RL batch drawn from the hard states")
    sr.add_argument(
        "--weight",
        action="append",
        default=[],
        metavar="NAME=W",
        help="a safety term's weight (repeat; default collision=2 ttc=1 drivable_area=1)",
    )
    sr.add_argument("--seed", type=int, default=100_000, help="first episode seed (round r: seed + (r-1) x episodes)")
    sr.add_argument("--suite", default="highway")
    sr.add_argument("--duration", type=POS_FLOAT, default=20.0)
    sr.add_argument("--k", type=POS_INT, default=8)
    sr.add_argument("--workers", type=POS_INT, default=1)
    sr.add_argument("--quiet", action="store_true")
    sr.add_argument("finetune_args", nargs="*", metavar="FINETUNE_ARGS", help="key=value of recipes/finetune")
    sr.set_defaults(func=cmd_safety_rounds)

    tr = sub.add_parser(
        "train",
        help="run a training recipe: pretrain | finetune | reward-model | experiment",
        description="Run a training recipe with key=value overrides of its config. "
        "`trajhf-rl train NAME --help` lists the recipe's keys and defaults; --print-config prints the "
        "resolved config.",
    )
    tr.add_argument("recipe", choices=tuple(TRAIN_RECIPES), help="which recipe")
    tr.add_argument("overrides", nargs=argparse.REMAINDER, help="key=value overrides, --help, --print-config")
    tr.set_defaults(func=cmd_train)

    ev = sub.add_parser("eval", help="evaluate models").add_subparsers(dest="eval_cmd", required=True)
    ep = ev.add_parser("planner", help="open-loop metrics of a planner beside the baselines")
    ep.add_argument("--checkpoint", required=True, help="planner checkpoint folder (model.safetensors + config.json)")
    ep.add_argument("--data", required=True)
    ep.add_argument("--split", default="test", choices=("train", "val", "test"))
    ep.add_argument("--regression", default=None, help="a regression-head checkpoint to evaluate beside it")
    ep.add_argument("--k", type=POS_INT, default=8)
    ep.add_argument("--seed", type=int, default=0)
    ep.add_argument("--batch-size", type=POS_INT, default=64)
    ep.add_argument("--max-scenes", type=POS_INT, default=None)
    ep.add_argument("--plots", default=None, help="folder for a PNG of scenes with samples and the EM plan")
    ep.add_argument("--threads", type=POS_INT, default=2)
    ep.add_argument("--json", action="store_true")
    ep.add_argument("--quiet", action="store_true")
    ep.set_defaults(func=cmd_eval_planner)
    cl = ev.add_parser("closed-loop", help="drive highway-env with a planner in the loop; PDMS-style score")
    cl.add_argument(
        "--checkpoint",
        required=True,
        action="append",
        help="planner checkpoint folder, or NAME=FOLDER; repeat to compare planners on the same seeds",
    )
    cl.add_argument("--episodes", type=POS_INT, default=50)
    cl.add_argument("--suite", default="highway", help="scenario suite in envs/suites")
    cl.add_argument("--replan-hz", type=POS_FLOAT, default=2.0, help="replanning frequency (1-2 Hz)")
    cl.add_argument("--duration", type=POS_FLOAT, default=20.0, help="planner-driven seconds per episode")
    cl.add_argument("--seed", type=int, default=0, help="first episode seed (episodes use seed .. seed+N-1)")
    cl.add_argument("--k", type=POS_INT, default=8, help="samples per plan (EM-aggregated)")
    cl.add_argument("--workers", type=POS_INT, default=1, help="episode worker processes")
    cl.add_argument("--threads", type=POS_INT, default=1)
    cl.add_argument(
        "--style",
        action="append",
        default=None,
        help="target style (envs/styles) of every planner, or PLANNER=STYLE (repeat): the style's IDM/MOBIL "
        "profile drives the same episodes and the closed-loop style oracle scores the planner (the share of "
        "episodes whose mean speed and median headway move toward the profile's)",
    )
    cl.add_argument(
        "--baseline",
        default=None,
        help="with --style: the planner NAME the oracle measures the move from (default: the normal profile)",
    )
    cl.add_argument(
        "--safety-select",
        action="append",
        default=[],
        metavar="PLANNER",
        help="this planner (a --checkpoint NAME; 'all': every one) drives with safety selection: its K samples "
        "pass the collision, drivable-area and TTC checks before the EM aggregation (docs/safety.md); repeat; "
        "the same folder under two names compares with and without",
    )
    cl.add_argument("--out", default=None, help="folder for closed_loop.json/.md and the distributions plot")
    cl.add_argument(
        "--cache",
        default=None,
        metavar="DIR",
        help="keep each planner's and profile's episodes in DIR and reuse them when the checkpoint files, "
        "settings and code are unchanged (a rerun with one planner more drives only that one)",
    )
    cl.add_argument("--json", action="store_true")
    cl.add_argument("--quiet", action="store_true")
    cl.set_defaults(func=cmd_eval_closed_loop)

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
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except BrokenPipeError:  # e.g. `trajhf-rl data info --json | head`: the reader left; exit quietly
        try:
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115  (no flush error at interpreter exit)
        except OSError:
            pass
        return 0


def _main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _import_data_api()
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:  # data, schema, profile, config and checkpoint errors
        if args.verbose:
            raise
        print(f"trajhf-rl: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("trajhf-rl: interrupted; nothing partial was left behind", file=sys.stderr)
        return 130
    except BrokenPipeError:
        raise
    except Exception as e:  # anything unforeseen: one line, the traceback only with -v
        if args.verbose:
            raise
        print(f"trajhf-rl: error: {type(e).__name__}: {e} (run with -v for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
