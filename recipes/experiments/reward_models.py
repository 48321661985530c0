"""Preference mining and reward models for both styles and both sources, with the evaluations.

    python recipes/experiments/reward_models.py data=data planner_highway=runs/pretrain-mix/model \
        planner_ngsim=runs/pretrain-ngsim/model out=runs/reward-models [profiles_data=DIR] [threads=2] \
        [cv_folds=5] [rm.KEY=VALUE ...]

``data`` holds highway-aggressive and highway-defensive (generated with ``--counterfactual normal``)
and ngsim; ``profiles_data`` (default ``data``) the three highway profiles' datasets for the ranking.

For style in (aggressive, defensive) and source in (highway, ngsim): mine D_p from the train
split (``trajhf-rl prefs mine``), build pairs and train the reward model
(:func:`trajhf_rl.training.reward_model.train_reward_model`). Then: held-out accuracy, cross-source accuracy (highway
model on NGSIM test pairs and the reverse), tell-classifier accuracy before/after the
autoencoder, and the mean reward that each highway style model gives to the three highway
profiles' own test trajectories. NGSIM reward models also report a ``cv_folds``-fold
cross-validated accuracy by recording (their D_p holds about a hundred scenes, so one 10 %
test split is noise). ``rm.KEY=VALUE`` passes ``KEY=VALUE`` to every reward-model training
(e.g. ``rm.autoencoder.smooth_weight=1.0``). Writes ``OUT/results.json`` and prints Markdown tables.
Finished steps are not redone.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

from trajhf_rl import jsonio
from trajhf_rl.cli import main as cli
from trajhf_rl.data.dataset import SceneDataset
from trajhf_rl.evaluation.reward_eval import pairwise_accuracy
from trajhf_rl.keys import SCENE
from trajhf_rl.modules.reward_model import load_reward_model
from trajhf_rl.training.reward_model import train_reward_model

STYLES = ("aggressive", "defensive")
SOURCES = {"highway": "highway-{style}", "ngsim": "ngsim"}


@torch.no_grad()
def mean_reward(model, scenes: TensorDict, batch_size: int = 256) -> float:
    out = [
        model(scenes[i : i + batch_size], scenes[i : i + batch_size].get(SCENE.future))
        for i in range(0, scenes.batch_size[0], batch_size)
    ]
    return float(torch.cat(out).mean())


def main(argv: list[str] | None = None) -> dict:
    opts = dict(a.split("=", 1) for a in (sys.argv[1:] if argv is None else argv))
    data, out = Path(opts.get("data", "data")), Path(opts.get("out", "runs/reward-models"))
    profiles = Path(opts.get("profiles_data", data))  # where highway-{aggressive,normal,defensive} test splits live
    planners = {
        "highway": opts.get("planner_highway", "runs/pretrain-mix/model"),
        "ngsim": opts.get("planner_ngsim", "runs/pretrain-ngsim/model"),
    }
    threads = opts.get("threads", "2")
    cv_folds = int(opts.get("cv_folds", 5))
    rm_over = [f"{k[3:]}={v}" for k, v in opts.items() if k.startswith("rm.")]
    torch.set_num_threads(int(threads))
    res: dict = {"mining": {}, "reward_models": {}}
    for source, pattern in SOURCES.items():
        for style in STYLES:
            name = f"{source}-{style}"
            dp = out / "dp" / name
            if not (dp / "card.json").exists():
                split = "train" if source == "highway" else "all"  # NGSIM is small: mine every split
                rc = cli(
                    [
                        "prefs",
                        "mine",
                        "--style",
                        style,
                        "--data",
                        str(data / pattern.format(style=style)),
                        "--split",
                        split,
                        "--planner",
                        planners[source],
                        "--out",
                        str(dp),
                        "--threads",
                        threads,
                    ]
                )
                if rc != 0:
                    raise RuntimeError(f"mining {name} failed")
            res["mining"][name] = SceneDataset(dp).card["counts"]
            rm = out / "rm" / name
            if not (rm / "results.json").exists():
                cv = [f"cv_folds={cv_folds}"] if source == "ngsim" and cv_folds else []
                train_reward_model(
                    [f"planner={planners[source]}", f"dp={dp}", f"out={rm}", f"threads={threads}", "progress=false"]
                    + cv
                    + rm_over
                )
            res["reward_models"][name] = json.loads((rm / "results.json").read_text())
    # cross-source accuracy
    res["cross_source"] = {}
    for style in STYLES:
        for a, b in (("highway", "ngsim"), ("ngsim", "highway")):
            model = load_reward_model(out / "rm" / f"{a}-{style}" / "model")
            pairs = TensorDict.load_memmap(out / "rm" / f"{b}-{style}" / "pairs" / "test")
            res["cross_source"][f"{a}-{style} on {b} pairs"] = pairwise_accuracy(model, pairs)
    # mean reward of the three highway profiles' own (test) trajectories
    res["profile_rewards"] = {}
    for style in STYLES:
        model = load_reward_model(out / "rm" / f"highway-{style}" / "model").eval()
        res["profile_rewards"][style] = {
            prof: mean_reward(model, SceneDataset(profiles / f"highway-{prof}").split("test")[:])
            for prof in ("aggressive", "normal", "defensive")
        }
    (out / "results.json").write_text(jsonio.dumps(res, indent=2))
    print_tables(res)
    return res


def print_tables(res: dict) -> None:
    keys = sorted({k for c in res["mining"].values() for k in c}, key=lambda k: (k != "input", k))
    print("| rule | " + " | ".join(res["mining"]) + " |")
    print("|---|" + "---|" * len(res["mining"]))
    for k in keys:
        vals = [res["mining"][n].get(k, "-") for n in res["mining"]]
        print(f"| {k} | " + " | ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in vals) + " |")
    print(
        "\n| reward model | pairs (train/val/test) | test accuracy: x_i / x_raw | k-fold CV accuracy: x_i / x_raw "
        "| tell (velocity stats): "
        "raw -> autoencoded | tell (+ acc/jerk): raw -> autoencoded | ECE |"
    )
    print("|---|---|---|---|---|---|---|")
    for n, r in res["reward_models"].items():
        p = r["pairs"]
        cv = (
            f"{r['cv_accuracy']:.3f} / {r['cv_accuracy_raw']:.3f} ({r['cv_pairs']} pairs)"
            if "cv_accuracy" in r
            else "-"
        )
        print(
            f"| {n} | {p['train']}/{p['val']}/{p['test']} | "
            f"{r['test_accuracy']:.3f} / {r['test_accuracy_raw']:.3f} | {cv} | "
            f"{r['tell_velocity_raw']:.3f} -> {r['tell_velocity_autoencoded']:.3f} | "
            f"{r['tell_motion_raw']:.3f} -> {r['tell_motion_autoencoded']:.3f} | {r['calibration']['ece']:.3f} |"
        )
    print("\n| cross-source | accuracy |\n|---|---|")
    for k, v in res["cross_source"].items():
        print(f"| {k} | {v:.3f} |")
    print("\n| reward model | aggressive profile | normal profile | defensive profile |\n|---|---|---|---|")
    for style, d in res["profile_rewards"].items():
        print(f"| highway-{style} | {d['aggressive']:.3f} | {d['normal']:.3f} | {d['defensive']:.3f} |")


if __name__ == "__main__":
    from trajhf_rl.training.entrypoints import run_script

    run_script(main)
