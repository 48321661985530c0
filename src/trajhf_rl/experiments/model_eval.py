"""Scoring the models of a comparison experiment: every finetuned run and w/o FT on the style, the
normal-future and the normal-episode test splits with the same sampling seed per experiment seed
(cached per model under ``OUT/eval``), then the mean and 95 % t-interval over seeds. Recorded driving
(a style split whose data card's ``source`` is not ``highway``) has no normal counterfactual future, so
its models are scored on the style and normal-episode splits only.

Examples:
    >>> runs = [{"splits": {"style": {"min_ade": 1.0}}}, {"splits": {"style": {"min_ade": 3.0}}}]
    >>> aggregate(runs, "style")["min_ade"]["mean"]
    2.0
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from trajhf_rl.evaluation.stats import ci95
from trajhf_rl.experiments import provenance
from trajhf_rl.experiments.jobs import job_dir, last_of, style_entry

SPLITS = (
    "style",
    "counterfactual",
    "normal",
)  # the style test split, its scenes with the normal future, normal driving


def evaluate_job(cfg: dict, style: str, tag: str, seed: int) -> dict:
    """Metrics of one model (``tag`` "wo_ft" = the pretrained planner) on the test splits (``SPLITS``); cached."""
    from trajhf_rl.data.dataset import SceneDataset, counterfactual_scenes
    from trajhf_rl.evaluation.boe import boe, reward_model_judge, style_oracle_judge
    from trajhf_rl.evaluation.comparison import compare_planners, judgment_figures
    from trajhf_rl.evaluation.metrics import displacement_metrics
    from trajhf_rl.keys import SCENE
    from trajhf_rl.modules.planner import load_planner
    from trajhf_rl.modules.reward_model import load_reward_model

    torch.set_num_threads(1)
    base, target = style_entry(cfg, style)
    cache = Path(cfg["out"]) / "eval" / style / tag / f"seed{seed}.json"
    src = last_of(cfg, tag)  # a last_of row: the last iterate of another row's run
    jd = job_dir(cfg, {"style": style, "tag": src or tag, "seed": seed})
    weights = "last_model" if src else "model"
    key = (
        (jd / "args.json").read_text() + weights
        if tag != "wo_ft"
        else json.dumps([str(base), provenance.code_key(), provenance.inputs_fingerprint(str(base))])
    )
    key += json.dumps([cfg["evaluate"], SPLITS])
    ref_files = [
        Path(cfg["out"]) / "eval" / style / "wo_ft" / f"plans_seed{seed}_{sp}.pt" for sp in ("style", "normal")
    ]
    if cache.is_file() and (tag != "wo_ft" or all(f.is_file() for f in ref_files)):
        cached = json.loads(cache.read_text())
        if cached.get("key") == key:  # evaluated with these finetune arguments
            return cached
    name = tag if tag != "wo_ft" else "w/o FT"
    if tag == "wo_ft":
        model = load_planner(base / "pretrain" / "model", safety_select=False)
    else:
        if not (jd / weights).is_dir():
            raise FileNotFoundError(f"rows.{tag}: {jd / weights} is missing (last_of needs the selection on)")
        model = load_planner(jd / weights, safety_select=False)
    judge = load_reward_model(base / "judge_model" / "model")
    ec = cfg["evaluate"]
    res: dict = {"style": style, "tag": tag, "seed": seed, "splits": {}, "key": key}
    if tag != "wo_ft":
        summary = json.loads((jd / "summary.json").read_text())
        res["train_final"] = summary.get("train_final", {})
        if summary.get("selection") and not src:  # the checkpoint the validation selection kept (docs/dpgrpo.md)
            res["train_final"]["selected_iteration"] = summary["selection"]["selected_iteration"]
    for split in SPLITS:
        ds = base / "data" / ("normal" if split == "normal" else target)
        if split == "counterfactual" and recorded_split(ds):
            continue  # recorded driving: no normal counterfactual future to score
        test = SceneDataset(ds).split("test")[: int(ec["max_scenes"])]
        if split == "counterfactual":  # the style split's scenes with their normal future
            test = counterfactual_scenes(test, str(ds / "test"))
        rows, plans = compare_planners({name: model}, test, k=int(ec["k"]), seed=seed)
        # the tail the mean hides: the share of scenes whose K samples all miss the ground truth by > MISSED_M
        per_scene = displacement_metrics(plans[name][1], test.get(SCENE.future))["min_ade"]
        rows[name]["missed"] = float((per_scene > MISSED_M).float().mean())
        if split == "counterfactual":  # no BOE: the judges score the target style, which this future is not
            res["splits"][split] = {k: v for k, v in rows[name].items() if k != "scenes"}
            continue
        ref_file = Path(cfg["out"]) / "eval" / style / "wo_ft" / f"plans_seed{seed}_{split}.pt"
        if tag == "wo_ft":  # the reference plans, sampled once per style, seed and split
            ref_file.parent.mkdir(parents=True, exist_ok=True)
            torch.save(plans[name][0], ref_file.with_suffix(".tmp"))
            ref_file.with_suffix(".tmp").replace(ref_file)  # atomic: readers never see half a file
        else:  # BOE against w/o FT's plans on the same scenes with the same sampling seed
            ref = _wait_for(ref_file)
            for key, j in (
                ("boe_oracle", style_oracle_judge(test, plans[name][0], ref)),
                ("boe_rm_judge", reward_model_judge(judge, test, plans[name][0], ref)),
            ):
                rows[name].update(judgment_figures(key, boe(j)))
        r = {k: v for k, v in rows[name].items() if k != "scenes"}
        r["speed_gt_mean"] = rows["speed_gt_mean"]
        if split == "style":  # the velocity distribution of the plans (and the ground truth) on the style split
            from trajhf_rl.data.style_stats import style_statistics

            r["plan_speeds"] = style_statistics(test, plans[name][0])["speed"].tolist()
            r["gt_speeds"] = style_statistics(test)["speed"].tolist()
        res["splits"][split] = r
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(res))
    return res


def recorded_split(ds: Path) -> bool:
    """Whether the dataset folder ``ds`` holds recorded driving (its ``card.json`` names a ``source``
    other than ``highway``): no normal counterfactual future exists for its scenes. A folder without a
    card is generated data (the counterfactual check then names what is missing)."""
    card = Path(ds) / "card.json"
    if not card.is_file():
        return False
    from trajhf_rl.jsonio import read_json

    meta = read_json(card)
    return isinstance(meta, dict) and meta.get("source", "highway") not in ("highway", None)


def _wait_for(path: Path, timeout_s: float = 3600.0) -> torch.Tensor:
    """The w/o FT plans, written by the reference evaluation (queued first, maybe in another thread)."""
    t0 = time.perf_counter()
    while not path.is_file():
        if time.perf_counter() - t0 > timeout_s:
            raise TimeoutError(f"{path} did not appear within {timeout_s:.0f} s")
        time.sleep(0.5)
    return torch.load(path, weights_only=True)


MISSED_M = 1.0  # a scene counts as missed when its best sample's ADE exceeds this (m)


AGG_KEYS = (
    "min_ade",
    "missed",
    "em_ade",
    "mean_ade",
    "min_fde",
    "mean_fde",
    "diversity",
    "boe_oracle",
    "boe_oracle_wins",
    "boe_oracle_losses",
    "boe_oracle_ties",
    "boe_oracle_decisive",
    "boe_oracle_sign_p",
    "boe_rm_judge",
    "boe_rm_judge_wins",
    "boe_rm_judge_losses",
    "boe_rm_judge_ties",
    "boe_rm_judge_decisive",
    "boe_rm_judge_sign_p",
    "speed_mean",
)


TRAIN_KEYS = ("kl_ref", "reward_group_std", "reward_mean", "selected_iteration")


def aggregate(evals: list[dict], split: str) -> dict:
    """Mean, 95 % t-interval half-width and count over the runs (seeds) of each score on ``split`` and
    of the last RL iterations' diagnostics; {} when no run was scored on ``split`` (recorded driving has
    no normal-future split)."""
    out: dict = {}
    if not any(split in e["splits"] for e in evals):
        return out
    for key in AGG_KEYS:
        vals = [e["splits"].get(split, {}).get(key) for e in evals]
        if any(v is not None for v in vals):
            m, h = ci95([v for v in vals if v is not None])
            out[key] = {"mean": m, "ci95": h, "n": sum(v is not None for v in vals)}
    for key in TRAIN_KEYS:  # the last RL iterations' diagnostics (from the finetune's summary.json)
        vals = [(e.get("train_final") or {}).get(key) for e in evals]
        if any(v is not None for v in vals):
            m, h = ci95([v for v in vals if v is not None])
            out[key] = {"mean": m, "ci95": h, "n": sum(v is not None for v in vals)}
    return out
