"""The paper's comparisons and ablations, from finished pipeline folders, with seeds and intervals.

    python recipes/experiments/results.py [key=value ...]        (see results.yaml)

Top to bottom: config -> the job list (per style: the Table 2 rows SL / RL / PPO / DPO x seeds;
on one style: the BC-weight ablation, the data-scale ablation, the DPO beta sweep) -> finetune
jobs in worker processes (each one `recipes/finetune/finetune.py` run; finished jobs are skipped)
-> evaluation of every model and of w/o FT on the style, normal-future and normal-episode test splits, with the
same sampling seed per seed -> mean and 95 % t-interval over seeds -> velocity distributions ->
results.json, results.md and plots. Every number in the report is computed here.
"""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np
import torch

from trajhf_rl import jsonio
from trajhf_rl.experiments import ci95, code_key, code_version, inputs_fingerprint
from trajhf_rl.experiments import config_hash as _config_hash

RECIPES = Path(__file__).resolve().parents[1]  # recipes/
REPO = RECIPES.parent
DEFAULT_CONFIG = Path(__file__).with_name("results.yaml")
METRICS = ("min_ade", "mean_ade", "min_fde", "mean_fde", "diversity")
WO_FT = "w/o FT"


# ----------------------------------------------------------------------------- jobs


def style_entry(cfg: dict, name: str) -> tuple[Path, str]:
    """(pipeline folder, target style) of a ``styles`` entry: ``name: FOLDER`` or ``name: {folder, style}``
    (the second form lets one style appear twice, e.g. ``aggressive@mixture``)."""
    v = cfg["styles"][name]
    if isinstance(v, dict):
        return Path(v["folder"]), str(v.get("style", name))
    return Path(v), name


def finetune_args(cfg: dict, style: str, objective: str, seed: int, out: Path, extra: dict) -> list[str]:
    """The finetune recipe's command line of one job: the style's pipeline folder, ``rl`` (the
    settings every run shares) and the row's or ablation point's overrides (``extra``)."""
    base, target = style_entry(cfg, style)
    args = {
        "style": target,
        "pretrained": base / "pretrain" / "model",
        "data": base / "dp_rl" if (base / "dp_rl").exists() else base / "dp",
        "eval_data": base / "data" / target,
        "out": out,
        "objective": objective,
        "reward": "rm",
        "reward_model": base / "reward_model" / "model",
        "seed": seed,
        "eval.every": 100000,
        "eval.max_scenes": 16,
        "eval.test_max_scenes": 16,
        "checkpoint.every": 20,
        "threads": 1,
        "progress": "false",
        **rl_settings(cfg, style, objective),
        **flatten(extra),
    }
    if int(args.get("grpo.regularizer_scenes", 0) or 0) > 0 and not args.get("grpo.regularizer_data"):
        args["grpo.regularizer_data"] = base / "data" / "normal"  # the style's normal-driving train scenes
    elif int(args.get("select.every", 0) or 0) > 0 and not args.get("grpo.regularizer_data"):
        args["select.normal_data"] = base / "data" / "normal"  # the checkpoint selection's normal driving
    return [f"{k}={'null' if v is None else v}" for k, v in args.items()]


def rl_settings(cfg: dict, style: str, objective: str = "grpo") -> dict:
    """The finetune settings every run of a style shares: the pipeline's finetune recipe (its config's
    ``finetune`` section), ``rl``, then, for DPGRPO rows, the target style file's ``finetune`` section
    (the DPGRPO settings measured for that style), as finetune keys."""
    import yaml

    from trajhf_rl.data.profiles import style_settings
    from trajhf_rl.training.entrypoints import config_path, finetune_keys

    recipe = finetune_keys(yaml.safe_load(config_path("pipeline").read_text())["finetune"])
    own = finetune_keys(style_settings(style_entry(cfg, style)[1], "finetune")) if objective == "grpo" else {}
    return {**recipe, **finetune_keys(cfg.get("rl") or {}), **own}


def flatten(d: dict) -> dict:
    """Nested sections to dotted keys (see ``trajhf_rl.training.state.flatten_config``)."""
    from trajhf_rl.training.state import flatten_config

    return flatten_config(d)


def row_spec(cfg: dict, tag: str) -> dict:
    """A ``rows`` entry: {name, objective, set, seeds, styles} (``seeds``/``styles``: a row run on fewer)."""
    r = cfg["rows"][tag]
    return {
        "name": r.get("name", tag),
        "objective": r.get("objective", "grpo"),
        "set": dict(r.get("set") or {}),
        "seeds": int(r.get("seeds", cfg["seeds"])),
        "styles": ablation_styles(cfg, r),
        "last_of": r.get("last_of"),
        "after": r.get("after"),
        "rounds": {**ROUNDS_DEFAULTS, **dict(r.get("rounds") or {})},
    }


# docs/safety.md: rounds, closed-loop episodes a round, passing states kept, batch share, episode seconds
ROUNDS_DEFAULTS = {"rounds": 2, "episodes": 100, "keep_passing": 0.15, "share": 0.5, "duration_s": 20.0}


def rounds_of(cfg: dict, tag: str) -> str | None:
    """The row whose runs a safety-rounds row (``after: ROW``) hardens, checked: that row runs, on at
    least the rounds row's styles and seeds."""
    if tag not in cfg["rows"]:
        return None
    src = cfg["rows"][tag].get("after")
    if src is None:
        return None
    if src not in cfg["rows"] or cfg["rows"][src].get("last_of") or cfg["rows"][src].get("after"):
        raise ValueError(f"rows.{tag}.after: {src!r} is not a row that runs (rows: {sorted(cfg['rows'])})")
    a, b = row_spec(cfg, tag), row_spec(cfg, src)
    if a["seeds"] > b["seeds"] or not set(a["styles"]) <= set(b["styles"]):
        raise ValueError(f"rows.{tag}: its seeds and styles must be among those of rows.{src}, which it hardens")
    unknown = sorted(set(cfg["rows"][tag].get("rounds") or {}) - set(ROUNDS_DEFAULTS))
    if unknown:
        raise ValueError(f"rows.{tag}.rounds: unknown keys {unknown}, expected any of {sorted(ROUNDS_DEFAULTS)}")
    return src


def last_of(cfg: dict, tag: str) -> str | None:
    """The row whose runs a ``last_of`` row reads (their last iterate, ``last_model/``), checked: it
    needs no run of its own, only that row run with the checkpoint selection on its styles and seeds."""
    if tag not in cfg["rows"]:
        return None
    src = cfg["rows"][tag].get("last_of")
    if src is None:
        return None
    if src not in cfg["rows"] or cfg["rows"][src].get("last_of"):
        raise ValueError(f"rows.{tag}.last_of: {src!r} is not a row that runs (rows: {sorted(cfg['rows'])})")
    a, b = row_spec(cfg, tag), row_spec(cfg, src)
    if a["seeds"] > b["seeds"] or not set(a["styles"]) <= set(b["styles"]):
        raise ValueError(f"rows.{tag}: its seeds and styles must be among those of rows.{src}, which it reads")
    return src


def ablation_styles(cfg: dict, ab: dict) -> list[str]:
    st = ab.get("styles", "all")
    names = list(cfg["styles"]) if st == "all" else [st] if isinstance(st, str) else list(st)
    return [n for n in names if n in cfg["styles"]]


def build_jobs(cfg: dict) -> list[dict]:
    """Every finetune run: {style, tag, objective, seed, extra}; tags name the row or ablation point.

    An ablation point is its base row with the point's overrides; a point that changes nothing of
    the base row is that row's job (not run twice)."""
    jobs, seen = [], set()

    def add(style, tag, objective, extra, s):
        key = (style, tag, s)
        if key not in seen:
            seen.add(key)
            extra = dict(extra)
            rm = extra.pop(RETRAIN_RM, None)
            job = {"style": style, "tag": tag, "objective": objective, "seed": s, "extra": extra}
            if rm:  # the reward model retrained with these settings (e.g. on the same share of D_p) is the reward
                job["rm"] = dict(rm)
                extra["reward_model"] = str(rm_job_dir(cfg, style, job["rm"]) / "model")
            jobs.append(job)

    for style in cfg["styles"]:
        for tag in cfg["rows"]:
            r = row_spec(cfg, tag)
            if style not in r["styles"] or last_of(cfg, tag) or rounds_of(cfg, tag):
                continue  # a last_of row reads another row's runs; a rounds row runs after its row's
            for s in range(r["seeds"]):
                add(style, tag, r["objective"], r["set"], s)
    for ab_name, ab in (cfg.get("ablations") or {}).items():
        base = row_spec(cfg, ab["base"])
        for style in ablation_styles(cfg, ab):
            for label, ov in ab["points"].items():
                tag = point_tag(cfg, ab_name, ab, label, style)
                for s in range(int(ab.get("seeds", cfg["seeds"]))):
                    add(style, tag, base["objective"], {**base["set"], **(ov or {})}, s)
    bs = cfg.get("dpo_beta_sweep")
    if bs and bs["style"] in cfg["styles"]:
        dpo = row_spec(cfg, "dpo") if "dpo" in cfg["rows"] else {"set": {}}
        for b in bs["values"]:
            add(bs["style"], f"beta{b}", "dpo", {**dpo["set"], "dpo.beta": b}, 0)
    return jobs


def point_tag(cfg: dict, ab_name: str, ab: dict, label: str, style: str | None = None) -> str:
    """The job tag of an ablation point: the base row's tag when the point is the shared default, or
    another row's tag when the point's settings are that row's (same objective, run on the
    style, or all the ablation's styles, and at least its seeds); a new tag otherwise."""
    ov = ab["points"][label] or {}
    base = row_spec(cfg, ab["base"])
    styles = {style} if style else set(ablation_styles(cfg, ab))
    obj = base["objective"]
    rl = {k: v for s in sorted(styles) for k, v in rl_settings(cfg, s, obj).items()}
    if style is None:  # one tag for every style: only settings the styles share
        rl = {k: v for k, v in rl.items() if all(str(rl_settings(cfg, s, obj).get(k)) == str(v) for s in styles)}
    merged = {**rl, **flatten(base["set"])}
    if all(str(merged.get(k)) == str(v) for k, v in flatten(ov).items()):
        return ab["base"]
    point = {k: str(v) for k, v in {**merged, **flatten(ov)}.items()}
    n = int(ab.get("seeds", cfg["seeds"]))
    for tag in cfg["rows"]:
        r = row_spec(cfg, tag)
        same = {k: str(v) for k, v in {**rl, **flatten(r["set"])}.items()} == point  # rl: this objective's
        if same and r["objective"] == base["objective"] and r["seeds"] >= n and styles <= set(r["styles"]):
            return tag
    return f"{ab_name}-{label}"


RETRAIN_RM = "retrain_reward_model"  # a row's or point's section: settings of a reward model retrained for it


def rm_job_dir(cfg: dict, style: str, settings: dict) -> Path:
    """Where the reward model retrained with ``settings`` for ``style`` lives (one per distinct settings)."""
    key = hashlib.sha256(json.dumps(flatten(settings), sort_keys=True, default=str).encode()).hexdigest()[:10]
    return Path(cfg["out"]) / "reward_models" / style / key


def reward_model_args(cfg: dict, style: str, settings: dict, out: Path) -> list[str]:
    """The reward-model recipe's command line of a retrain: the pipeline's own reward model's recorded
    configuration (``reward_model/config.resolved.json``), its planner and D_p half from the folder,
    then ``settings`` (e.g. ``data_fraction``)."""
    base, _ = style_entry(cfg, style)
    recorded = base / "reward_model" / "config.resolved.json"
    if not recorded.is_file():
        raise FileNotFoundError(f"styles.{style}: {recorded} is missing (the pipeline's reward model stage records it)")
    rec = json.loads(recorded.read_text())
    rec.pop("resumed_from", None)
    args = {
        **flatten(rec),
        "planner": base / "pretrain" / "model",
        "dp": base / "dp_rm" if (base / "dp_rm").exists() else base / "dp",
        "out": out,
        "threads": 1,
        "progress": "false",
        "logger": "csv",
        **flatten(settings),
    }
    return [f"{k}={'null' if v is None else json.dumps(v) if isinstance(v, list) else v}" for k, v in args.items()]


def run_reward_model(cfg: dict, style: str, settings: dict) -> dict:
    """Train (or reuse) the reward model of ``settings`` for ``style``; cached like the finetunes (its
    arguments, the code and the pipeline folder's inputs)."""
    out = rm_job_dir(cfg, style, settings)
    args = reward_model_args(cfg, style, settings, out)
    base, _ = style_entry(cfg, style)
    record = {"args": args, "code": code_key(), "inputs": inputs_fingerprint(str(base))}
    recorded = out / "args.json"
    if recorded.is_file() and json.loads(recorded.read_text()) != record:
        import shutil

        shutil.rmtree(out)
    if (out / "model" / "config.json").is_file() and (out / "results.json").is_file():
        return {"style": style, "settings": settings, "seconds": 0.0, "skipped": True}
    out.mkdir(parents=True, exist_ok=True)
    recorded.write_text(json.dumps(record))
    t0 = time.perf_counter()
    with open(out / "stdout.log", "w") as log:
        r = subprocess.run(
            [sys.executable, str(RECIPES / "reward_model" / "train.py"), *args], stdout=log, stderr=subprocess.STDOUT
        )
    if r.returncode != 0:
        raise RuntimeError(f"reward model {style} {settings} failed: see {out / 'stdout.log'}")
    return {"style": style, "settings": settings, "seconds": time.perf_counter() - t0, "skipped": False}


def job_dir(cfg: dict, job: dict) -> Path:
    return Path(cfg["out"]) / "runs" / job["style"] / job["tag"] / f"seed{job['seed']}"


def run_finetune(cfg: dict, job: dict) -> dict:
    out = job_dir(cfg, job)
    args = finetune_args(cfg, job["style"], job["objective"], job["seed"], out, job["extra"])
    recorded = out / "args.json"
    base, _ = style_entry(cfg, job["style"])
    record = {"args": args, "code": code_key(), "inputs": inputs_fingerprint(str(base))}
    if recorded.is_file() and json.loads(recorded.read_text()) != record:  # the job, code or inputs changed: rerun
        import shutil

        shutil.rmtree(out)
    if (out / "summary.json").is_file():
        return {**job, "seconds": 0.0, "skipped": True}
    out.mkdir(parents=True, exist_ok=True)
    if not _take_lock(out / "run.lock"):  # another experiment process runs this job: wait for its result
        while not (out / "summary.json").is_file():
            if _take_lock(out / "run.lock"):
                break  # it died: run the job here (it resumes from its checkpoint)
            time.sleep(5)
        else:
            return {**job, "seconds": 0.0, "skipped": True}
    recorded.write_text(json.dumps(record))
    t0 = time.perf_counter()
    with open(out / "stdout.log", "w") as log:
        r = subprocess.run(
            [sys.executable, str(RECIPES / "finetune" / "finetune.py"), *args],
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    (out / "run.lock").unlink(missing_ok=True)
    if r.returncode != 0:
        raise RuntimeError(f"finetune {job['style']}/{job['tag']}/seed{job['seed']} failed: see {out / 'stdout.log'}")
    return {**job, "seconds": time.perf_counter() - t0, "skipped": False}


def build_round_jobs(cfg: dict) -> list[dict]:
    """Every safety-rounds run: {style, tag, seed, after, rounds} (a row with ``after: ROW``)."""
    jobs = []
    for style in cfg["styles"]:
        for tag in cfg["rows"]:
            src = rounds_of(cfg, tag)
            r = row_spec(cfg, tag)
            if src and style in r["styles"]:
                jobs += [
                    {"style": style, "tag": tag, "seed": s, "after": src, "rounds": r["rounds"]}
                    for s in range(r["seeds"])
                ]
    return jobs


def run_rounds(cfg: dict, job: dict) -> dict:
    """Safety rounds (``trajhf-rl safety-rounds``) on the ``after`` row's run of the same style and seed:
    its model is round 0 and its finetune arguments every round's. The run folder holds the rounds in
    ``rounds/``, ``model`` (a link to the last round's) and its ``summary.json``, as a finetune run's;
    cached on the code, the base run's record and the rounds' settings."""
    import shutil

    out = job_dir(cfg, job)
    base_dir = job_dir(cfg, {**job, "tag": job["after"]})
    base = json.loads((base_dir / "args.json").read_text())
    record = {"after": base, "rounds": job["rounds"], "code": code_key()}
    recorded = out / "args.json"
    if recorded.is_file() and json.loads(recorded.read_text()) != record:
        shutil.rmtree(out)
    if (out / "summary.json").is_file():
        return {**job, "seconds": 0.0, "skipped": True}
    out.mkdir(parents=True, exist_ok=True)
    recorded.write_text(json.dumps(record))
    rc = job["rounds"]
    fa = [a for a in base["args"] if not a.startswith(("out=", "progress="))]
    cmd = [sys.executable, "-m", "trajhf_rl.cli", "safety-rounds", "--base", str(base_dir / "model")]
    cmd += ["--out", str(out / "rounds"), "--rounds", str(rc["rounds"]), "--episodes", str(rc["episodes"])]
    cmd += ["--keep-passing", str(rc["keep_passing"]), "--share", str(rc["share"]), "--duration", str(rc["duration_s"])]
    cmd += ["--workers", "1", "--quiet", *fa]
    t0 = time.perf_counter()
    with open(out / "stdout.log", "w") as log:
        r = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT)
    if r.returncode != 0:
        raise RuntimeError(
            f"safety rounds {job['style']}/{job['tag']}/seed{job['seed']} failed: see {out / 'stdout.log'}"
        )
    final = out / "rounds" / f"round{rc['rounds']}" / "finetune"
    (out / "model").unlink(missing_ok=True)
    (out / "model").symlink_to(Path("rounds") / f"round{rc['rounds']}" / "finetune" / "model")
    shutil.copy(final / "summary.json", out / "summary.json")
    return {**job, "seconds": time.perf_counter() - t0, "skipped": False}


def _take_lock(path: Path) -> bool:
    """Create ``path`` holding this process's pid; False while another live process holds it."""
    import os

    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid = int(path.read_text().strip() or "0")
                os.kill(pid, 0)
                return pid == os.getpid()
            except (ValueError, ProcessLookupError, FileNotFoundError):
                path.unlink(missing_ok=True)  # a stale lock: its process is gone
                continue
            except PermissionError:
                return False
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return True
    return False


# ----------------------------------------------------------------------------- evaluation


SPLITS = (
    "style",
    "counterfactual",
    "normal",
)  # the style test split, its scenes with the normal future, normal driving


def evaluate_job(cfg: dict, style: str, tag: str, seed: int) -> dict:
    """Metrics of one model (``tag`` "wo_ft" = the pretrained planner) on the test splits (``SPLITS``); cached."""
    from trajhf_rl.data.dataset import SceneDataset, counterfactual_scenes
    from trajhf_rl.evaluation.boe import boe, reward_model_judge, style_oracle_judge
    from trajhf_rl.evaluation.comparison import compare_planners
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
        else json.dumps([str(base), code_key(), inputs_fingerprint(str(base))])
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
        model = load_planner(base / "pretrain" / "model")
    else:
        if not (jd / weights).is_dir():
            raise FileNotFoundError(f"rows.{tag}: {jd / weights} is missing (last_of needs the selection on)")
        model = load_planner(jd / weights)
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
                b = boe(j)
                rows[name][key], rows[name][f"{key}_wins"], rows[name][f"{key}_ties"] = b["boe"], b["wins"], b["ties"]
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


def _wait_for(path: Path, timeout_s: float = 3600.0) -> torch.Tensor:
    """The w/o FT plans, written by the reference evaluation (queued first, maybe in another thread)."""
    t0 = time.perf_counter()
    while not path.is_file():
        if time.perf_counter() - t0 > timeout_s:
            raise TimeoutError(f"{path} did not appear within {timeout_s:.0f} s")
        time.sleep(0.5)
    return torch.load(path, weights_only=True)


# ----------------------------------------------------------------------------- report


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
    "boe_oracle_ties",
    "boe_rm_judge",
    "boe_rm_judge_wins",
    "speed_mean",
)
TRAIN_KEYS = ("kl_ref", "reward_group_std", "reward_mean", "selected_iteration")


def aggregate(evals: list[dict], split: str) -> dict:
    out: dict = {}
    for key in AGG_KEYS:
        vals = [e["splits"][split].get(key) for e in evals]
        if any(v is not None for v in vals):
            m, h = ci95([v for v in vals if v is not None])
            out[key] = {"mean": m, "ci95": h, "n": sum(v is not None for v in vals)}
    for key in TRAIN_KEYS:  # the last RL iterations' diagnostics (from the finetune's summary.json)
        vals = [(e.get("train_final") or {}).get(key) for e in evals]
        if any(v is not None for v in vals):
            m, h = ci95([v for v in vals if v is not None])
            out[key] = {"mean": m, "ci95": h, "n": sum(v is not None for v in vals)}
    return out


def fmt(cell: dict | None, digits: int = 3) -> str:
    if not cell or cell.get("mean") is None or math.isnan(cell["mean"]):
        return "-"
    if math.isnan(cell["ci95"]):
        return f"{cell['mean']:.{digits}f}"
    return f"{cell['mean']:.{digits}f} ± {cell['ci95']:.{digits}f}"


COLUMNS = (
    ("minADE", "min_ade", 3),
    ("missed (minADE > 1 m)", "missed", 3),
    ("EM ADE", "em_ade", 3),
    ("meanADE", "mean_ade", 3),
    ("minFDE", "min_fde", 3),
    ("Diversity", "diversity", 3),
    ("BOE (oracle)", "boe_oracle", 2),
    ("oracle wins", "boe_oracle_wins", 2),
    ("oracle ties", "boe_oracle_ties", 2),
    ("BOE (RM judge)", "boe_rm_judge", 2),
    ("mean speed", "speed_mean", 2),
    ("KL to ref", "kl_ref", 2),
    ("group reward std", "reward_group_std", 3),
    ("selected iteration", "selected_iteration", 0),
)


def table(rows: dict[str, dict], first: str) -> list[str]:
    lines = [f"| {first} | " + " | ".join(c[0] for c in COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for name, a in rows.items():
        lines.append(f"| {name} | " + " | ".join(fmt(a.get(k), d) for _, k, d in COLUMNS) + " |")
    return lines


def change(a: dict, b: dict, key: str) -> str:
    """Relative change of ``key`` from b to a, in %."""
    if not a.get(key) or not b.get(key):
        return "-"
    return f"{100 * (a[key]['mean'] - b[key]['mean']) / b[key]['mean']:+.1f} %"


def wasserstein_table(evals_by_row: dict[str, list[dict]]) -> list[str]:
    from trajhf_rl.evaluation.comparison import wasserstein_1d

    lines = ["| model | W1(plan speeds, GT speeds) m/s | mean plan speed | mean GT speed |", "|---|---|---|---|"]
    for name, evs in evals_by_row.items():
        if not evs:
            continue
        w = [wasserstein_1d(e["splits"]["style"]["plan_speeds"], e["splits"]["style"]["gt_speeds"]) for e in evs]
        ps = [float(np.mean(e["splits"]["style"]["plan_speeds"])) for e in evs]
        gs = float(np.mean(evs[0]["splits"]["style"]["gt_speeds"]))
        wm, wh = ci95(w)
        pm, ph = ci95(ps)
        lines.append(f"| {name} | {fmt({'mean': wm, 'ci95': wh})} | {fmt({'mean': pm, 'ci95': ph}, 2)} | {gs:.2f} |")
    return lines


def velocity_plot(evals_by_row: dict[str, list[dict]], style: str, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    first = next(iter(evals_by_row.values()))[0]["splits"]["style"]
    gt = np.asarray(first["gt_speeds"])
    bins = np.linspace(min(gt.min(), 10), max(gt.max(), 32), 45)
    ax.hist(gt, bins=bins, density=True, color="#bbbbbb", label="ground truth")
    for name, evs in evals_by_row.items():
        if not evs:
            continue
        sp = np.concatenate([e["splits"]["style"]["plan_speeds"] for e in evs])
        ax.hist(sp, bins=bins, density=True, histtype="step", linewidth=1.6, label=name)
    ax.set_xlabel("mean speed of the plan over 4 s (m/s)")
    ax.set_ylabel("density")
    ax.set_title(f"{style} test split: predicted vs ground-truth speeds (all seeds)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def ablation_plot(points: list[tuple[float, dict]], xlabel: str, path: Path, logx: bool = False) -> None:
    """A numeric ablation: the style split's EM-plan ADE and meanADE, oracle BOE, and the normal
    split's minADE against the swept value (means with their 95 % intervals)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    xs = [p[0] for p in points]
    panels = (
        (axes[0], (("style", "em_ade", "EM ADE"), ("style", "mean_ade", "meanADE")), "style split (m)"),
        (axes[1], (("style", "boe_oracle", "BOE"), ("style", "boe_oracle_wins", "wins")), "oracle BOE vs w/o FT"),
        (
            axes[2],
            (("counterfactual", "min_ade", "style scenes, normal future"), ("normal", "min_ade", "normal episodes")),
            "normal-future minADE (m)",
        ),
    )
    for ax, series, ylabel in panels:
        for split, key, label in series:
            cells = [p[1][split].get(key) or {"mean": float("nan"), "ci95": float("nan")} for p in points]
            m = [c["mean"] for c in cells]
            e = [0 if math.isnan(c["ci95"]) else c["ci95"] for c in cells]
            ax.errorbar(xs, m, yerr=e, marker="o", capsize=3, label=label)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if len(series) > 1:
            ax.legend(fontsize=8)
        if logx:
            ax.set_xscale("log")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    from trajhf_rl.training.config import load_config

    argv = sys.argv[1:] if argv is None else argv
    cfg = load_config(DEFAULT_CONFIG, argv, open_sections=("rl",))  # rl: finetune keys, checked by finetune_keys
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    run_styles = list(cfg.get("run_styles") or cfg["styles"])
    unknown = [s for s in run_styles if s not in cfg["styles"]]
    if unknown:
        raise ValueError(f"run_styles: {unknown} are not among styles {list(cfg['styles'])}")
    loaded = {name: load_record(cfg, name) for name in cfg["styles"] if name not in run_styles}
    missing = [name for name, rec in loaded.items() if rec is None]  # not run yet: left out of the report
    loaded = {name: rec for name, rec in loaded.items() if rec is not None}
    shown_styles = [name for name in cfg["styles"] if name not in missing]
    for name in run_styles:
        base, style = style_entry(cfg, name)
        for need in ("pretrain/model", "dp", "reward_model/model", f"data/{style}", "data/normal"):
            if not (Path(base) / need).exists():
                raise FileNotFoundError(
                    f"styles.{name}: {base}/{need} is missing; "
                    f"run `trajhf-rl pipeline --style {style} --out {base}` first"
                )
    figs = Path(cfg["figures"] or out / "figures")
    code_version(), code_key()  # the code the runs start with (the report's header names it)
    t0 = time.perf_counter()
    jobs = [j for j in build_jobs(cfg) if j["style"] in run_styles]
    workers = int(cfg["workers"])
    timings = []
    rm_jobs = {json.dumps([j["style"], j["rm"]], sort_keys=True): (j["style"], j["rm"]) for j in jobs if j.get("rm")}
    if rm_jobs:  # the reward models that rows or points retrain, before the finetunes that use them
        print(f"[experiment] {len(rm_jobs)} reward models to retrain, {workers} workers", flush=True)
        with ThreadPoolExecutor(workers) as ex:
            for f in as_completed([ex.submit(run_reward_model, cfg, st, rs) for st, rs in rm_jobs.values()]):
                r = f.result()
                print(f"[experiment] reward model {r['style']} {r['settings']} {r['seconds']:.0f} s", flush=True)
    print(f"[experiment] {len(jobs)} finetune runs, {workers} workers", flush=True)
    with ThreadPoolExecutor(workers) as ex:  # finetunes are subprocesses; evaluation releases the GIL in torch
        futs = [ex.submit(run_finetune, cfg, j) for j in jobs]
        for i, f in enumerate(as_completed(futs), 1):
            r = f.result()
            timings.append(r)
            print(
                f"[experiment] {i}/{len(jobs)} {r['style']}/{r['tag']}/seed{r['seed']} {r['seconds']:.0f} s", flush=True
            )
    round_jobs = [j for j in build_round_jobs(cfg) if j["style"] in run_styles]
    if round_jobs:  # the safety rounds on their rows' finished runs
        print(f"[experiment] {len(round_jobs)} safety-rounds runs, {workers} workers", flush=True)
        with ThreadPoolExecutor(workers) as ex:
            for f in as_completed([ex.submit(run_rounds, cfg, j) for j in round_jobs]):
                r = f.result()
                timings.append(r)
                print(f"[experiment] rounds {r['style']}/{r['tag']}/seed{r['seed']} {r['seconds']:.0f} s", flush=True)
    # evaluation (w/o FT once per style and seed)
    seeds = range(int(cfg["seeds"]))
    ev_jobs = {(s, "wo_ft", sd) for s in run_styles for sd in seeds}
    ev_jobs |= {(j["style"], j["tag"], j["seed"]) for j in jobs + round_jobs}
    for tag in cfg["rows"]:  # the last_of rows: the last iterate of their source rows' runs
        if last_of(cfg, tag):
            r = row_spec(cfg, tag)
            ev_jobs |= {(s, tag, sd) for s in r["styles"] if s in run_styles for sd in range(r["seeds"])}
    evals: dict = {}
    with ThreadPoolExecutor(workers) as ex:  # finetunes are subprocesses; evaluation releases the GIL in torch
        order = sorted(ev_jobs, key=lambda k: (k[1] != "wo_ft", k))  # the references first: the others wait on them
        futs = {ex.submit(evaluate_job, cfg, *k): k for k in order}
        for f in as_completed(futs):
            evals[futs[f]] = f.result()
    print(f"[experiment] evaluated {len(evals)} models", flush=True)
    clc = cfg.get("closed_loop") or {}
    cl_suites = list(clc.get("suites") or []) if clc.get("rows") and int(clc.get("episodes", 0)) > 0 else []
    store: dict = {}  # per style: what the report reads besides the evaluations (computed here or from a record)
    for style in run_styles:
        folder = style_entry(cfg, style)[0]
        st = {"closed_loop": {su: run_closed_loop(cfg, style, su) for su in cl_suites}, "folder": str(folder)}
        st["rm_lines"] = {"pipeline": reward_model_lines(folder)}
        for ab_name, ab in (cfg.get("ablations") or {}).items():
            retrained = retrained_reward_models(cfg, style, ab) if style in ablation_styles(cfg, ab) else {}
            if retrained:  # the points' own reward models (their RL reward), beside the pipeline's
                st["rm_lines"][ab_name] = reward_model_lines(folder, retrained)
        store[style] = st
        if cfg.get("records"):  # this style's raw results, for a report that merges styles run apart
            write_record(
                cfg,
                style,
                st,
                [e for k, e in evals.items() if k[0] == style],
                [t for t in timings if t["style"] == style],
            )
    for style, rec in loaded.items():
        store[style] = {k: rec[k] for k in ("closed_loop", "rm_lines", "folder")}
        evals.update({(e["style"], e["tag"], e["seed"]): e for e in rec["evals"]})
        timings += rec["timings"]

    def group(style, tag, n=None):
        return [evals[(style, tag, sd)] for sd in seeds if (style, tag, sd) in evals and (n is None or sd < n)]

    results: dict = {"config": cfg, "code_version": code_version(), "styles": {}, "ablations": {}}
    results["config_hash"] = config_hash(cfg)
    md = [
        "# Results: TrajHF comparisons and ablations on our data",
        "",
        f"Code version `{results['code_version']}`, config hash `{results['config_hash']}` (every run and "
        "evaluation cache is keyed by the code, its arguments and a hash of the pipeline folder's planner, reward "
        "models and data cards, so every figure below comes from this code). Written by "
        f"`recipes/experiments/results.py` from the runs in `{out}`"
        + "".join(
            f"; the {s} style's from its record `{Path(cfg['records']) / f'{s}.json'}` (written {r['written']} "
            f"by a run of the same code and config, pipeline inputs `{r['inputs']}`)"
            for s, r in loaded.items()
        )
        + (
            f" (no record yet, so not in this report: {', '.join(missing)}; run_styles=[...] runs them)"
            if missing
            else ""
        )
        + f"; every figure is the mean over {len(seeds)} "
        "seeds with a 95 % Student-t interval (± half-width). BOE is against w/o FT on the same scenes: "
        "BOE = wins + ties, with both shares "
        "beside it. `KL to ref` and `group reward std` are the means over the last 10 RL iterations.",
        "",
        "Rows: " + "; ".join(f"`{row_spec(cfg, t)['name']}` ({row_doc(cfg, t)})" for t in cfg["rows"]) + ".",
        "",
    ]
    for style in shown_styles:
        folder, target = style_entry(cfg, style)
        tags = ["wo_ft", *[t for t in cfg["rows"] if style in row_spec(cfg, t)["styles"]]]
        names = {"wo_ft": WO_FT}
        for t in tags[1:]:
            iters = flatten(row_spec(cfg, t)["set"]).get("online.iterations")
            names[t] = shown_name(row_spec(cfg, t)["name"], group(style, t), None if iters is None else int(iters))
        splits = (
            ("style", f"{target} (style)"),
            ("counterfactual", "normal-future (the style split's scenes, the normal counterfactual future)"),
            ("normal", "normal-episode"),
        )
        st: dict = {}
        for split, _ in splits:
            st[split] = {names[t]: aggregate(group(style, t), split) for t in tags}
        results["styles"][style] = st
        md += [f"## {style}", "", f"Pipeline folder: `{store[style]['folder']}`; target style `{target}`.", ""]
        md += store[style]["rm_lines"]["pipeline"] + [""]
        for split, label in splits:
            md += [f"### {label} test split", "", *table(st[split], "model"), ""]
        base = st["style"][WO_FT]
        for name in names.values():
            if name == WO_FT or not st["style"][name].get("min_ade"):
                continue
            a = st["style"][name]
            md.append(
                f"- {name} vs w/o FT on the {target} split: EM ADE {change(a, base, 'em_ade')}, meanADE "
                f"{change(a, base, 'mean_ade')}, minADE {change(a, base, 'min_ade')}; "
                f"oracle BOE {fmt(a.get('boe_oracle'))} "
                f"(wins {fmt(a.get('boe_oracle_wins'))}); normal-future minADE "
                f"{fmt(st['counterfactual'][name].get('min_ade'))} against w/o FT's "
                f"{fmt(st['counterfactual'][WO_FT].get('min_ade'))} "
                f"({ratio(st['counterfactual'][name], st['counterfactual'][WO_FT], 'min_ade')}), normal-episode "
                f"minADE {fmt(st['normal'][name].get('min_ade'))} against {fmt(st['normal'][WO_FT].get('min_ade'))} "
                f"({ratio(st['normal'][name], st['normal'][WO_FT], 'min_ade')}); scenes missed by more than "
                f"{MISSED_M:g} m: normal-future {fmt(st['counterfactual'][name].get('missed'))} (w/o FT "
                f"{fmt(st['counterfactual'][WO_FT].get('missed'))}), normal-episode "
                f"{fmt(st['normal'][name].get('missed'))} ({fmt(st['normal'][WO_FT].get('missed'))})."
            )
        md.append("")
        by_row = {names[t]: group(style, t) for t in tags}
        fig = figs / f"velocity_{style.replace('@', '_')}.png"
        velocity_plot(by_row, target, fig)
        md += [f"Velocity distributions ({target} split, EM plans): ![velocity]({_rel(fig, cfg)})", ""]
        md += wasserstein_table(by_row) + [""]
        for suite, res_cl in store[style]["closed_loop"].items():
            results.setdefault("closed_loop", {}).setdefault(style, {})[suite] = res_cl
            md += closed_loop_lines(cfg, style, suite, res_cl) + [""]

    for ab_name, ab in (cfg.get("ablations") or {}).items():
        results["ablations"][ab_name] = {}
        base_name = row_spec(cfg, ab["base"])["name"]
        for style in [s for s in ablation_styles(cfg, ab) if s in shown_styles]:
            rows, numeric = {}, []
            for label in ab["points"]:
                tag = point_tag(cfg, ab_name, ab, label, style)
                shown = f"{label} ({row_spec(cfg, tag)['name']})" if tag in cfg["rows"] else label
                n = int(ab.get("seeds", cfg["seeds"]))  # every point on the same seeds, the base row's too
                rows[shown] = {sp: aggregate(group(style, tag, n), sp) for sp in SPLITS}
                if ab.get("plot"):
                    numeric.append((float(label), rows[shown]))
            results["ablations"][ab_name][style] = rows
            md += [
                f"### Ablation: {ab.get('title', ab_name)} ({style})",
                "",
                f"Each point is the `{base_name}` row with: "
                + "; ".join(f"{lb}: `{ov}`" for lb, ov in ab["points"].items())
                + f". Seeds: {int(ab.get('seeds', cfg['seeds']))}. Style split, then minADE and meanADE on the "
                "normal-future split (the style split's scenes) and the normal-episode split.",
                "",
                *table({k: v["style"] for k, v in rows.items()}, ab.get("title", ab_name)),
                "",
                "| point | normal-future minADE | normal-future missed | normal-future meanADE | normal-episode "
                "minADE | normal-episode missed | normal-episode meanADE |",
                "|---|---|---|---|---|---|---|",
                *[
                    f"| {k} | {fmt(v['counterfactual'].get('min_ade'))} | {fmt(v['counterfactual'].get('missed'))} | "
                    f"{fmt(v['counterfactual'].get('mean_ade'))} | {fmt(v['normal'].get('min_ade'))} | "
                    f"{fmt(v['normal'].get('missed'))} | {fmt(v['normal'].get('mean_ade'))} |"
                    for k, v in rows.items()
                ],
                "",
            ]
            if ab_name in store[style]["rm_lines"]:  # the points' own reward models (their RL reward)
                md += ["The reward models of the points (the pipeline's first):", ""]
                md += store[style]["rm_lines"][ab_name] + [""]
            if numeric:
                fig = figs / f"ablation_{ab_name}_{style.replace('@', '_')}.png"
                ablation_plot(sorted(numeric, key=lambda p: p[0]), ab["plot"], fig, logx=bool(ab.get("logx")))
                md += [f"![{ab.get('title', ab_name)}]({_rel(fig, cfg)})", ""]
    bs = cfg.get("dpo_beta_sweep")
    if bs and bs["style"] in shown_styles:
        s = bs["style"]
        rows = {}
        for b in bs["values"]:
            e = evals.get((s, f"beta{b}", 0))
            if e:
                rows[f"beta = {b}"] = aggregate([e], "style")
        results["ablations"]["dpo_beta"] = rows
        md += [f"## Diffusion-DPO beta sweep ({s} split, seed 0)", "", *table(rows, "beta"), ""]
    wall = time.perf_counter() - t0
    results["seconds"] = wall
    results["finetune_seconds"] = {f"{r['style']}/{r['tag']}/seed{r['seed']}": r["seconds"] for r in timings}
    md += [f"Wall time of this run: {wall / 60:.1f} min ({workers} workers); skipped finished runs count 0 s.", ""]
    (out / "results.json").write_text(jsonio.dumps(results, indent=2))
    text = "\n".join(md)
    (out / "results.md").write_text(text)
    if cfg.get("docs"):
        Path(cfg["docs"]).write_text(text)
    print(text)
    return results


SELECT = "+select"  # the closed-loop group suffix of a row driven with safety selection of its samples


def closed_loop_planners(cfg: dict, style: str) -> tuple[dict[str, str], dict[str, list[str]], list[str]]:
    """The planners the closed-loop section drives for ``style``: w/o FT and every seed of each row in
    ``closed_loop.rows`` (the first N of them for a row in ``closed_loop.seeds``, {row: N}; a ``last_of``
    row: its source runs' ``last_model/``), and again with safety
    selection of their samples each row of ``closed_loop.safety_select`` (``wo_ft``: the pretrained
    planner), as ``({name: checkpoint}, {row tag (+select): [names]}, [names with selection])``."""
    base, _ = style_entry(cfg, style)
    ckpts, groups = {WO_FT: str(base / "pretrain" / "model")}, {}
    seeds = cfg["closed_loop"].get("seeds") or {}
    for tag in cfg["closed_loop"]["rows"]:
        if tag not in cfg["rows"]:  # a row this experiment does not run (rows overridden)
            continue
        r = row_spec(cfg, tag)
        if style not in r["styles"]:
            continue
        src = last_of(cfg, tag)
        for sd in range(min(r["seeds"], int(seeds.get(tag, r["seeds"])))):
            run = job_dir(cfg, {"style": style, "tag": src or tag, "seed": sd})
            name = f"{r['name']} seed{sd}"
            ckpts[name] = str(run / ("last_model" if src else "model"))
            groups.setdefault(tag, []).append(name)
    selected = []
    for tag in cfg["closed_loop"].get("safety_select") or []:
        if tag == "wo_ft":
            name = f"{WO_FT} + safety selection"
            ckpts[name] = ckpts[WO_FT]
            groups[tag + SELECT] = [name]
            selected.append(name)
            continue
        for name in groups.get(tag, []):
            sel = name.replace(" seed", " + safety selection seed")
            ckpts[sel] = ckpts[name]
            groups.setdefault(tag + SELECT, []).append(sel)
            selected.append(sel)
    return ckpts, groups, selected


def closed_loop_row_name(cfg: dict, tag: str) -> str:
    """The closed-loop table's name of a group of :func:`closed_loop_planners`."""
    plain = tag[: -len(SELECT)] if tag.endswith(SELECT) else tag
    name = WO_FT if plain == "wo_ft" else row_spec(cfg, plain)["name"]
    return name + (" + safety selection" if tag.endswith(SELECT) else "")


def run_closed_loop(cfg: dict, style: str, suite: str) -> dict:
    """:func:`~trajhf_rl.evaluation.closed_loop_eval.compare_closed_loop` of :func:`closed_loop_planners`
    on ``suite``, the oracle toward the target style against w/o FT; cached under OUT/closed_loop, keyed
    by the code, the settings and each checkpoint's weights (a planner retrained drives again); each
    planner's and profile's episodes are kept under OUT/closed_loop/cache, so a config that adds a row
    drives only that row's planners."""
    from trajhf_rl.evaluation.closed_loop_eval import compare_closed_loop

    clc = cfg["closed_loop"]
    base, target = style_entry(cfg, style)
    ckpts, groups, selected = closed_loop_planners(cfg, style)
    weights = {
        n: hashlib.sha256((Path(p) / "model.safetensors").read_bytes()).hexdigest()[:16] for n, p in ckpts.items()
    }
    settings = {k: clc.get(k) for k in ("episodes", "duration_s")} | {"safety_select": selected}
    record = {"code": code_key(), "inputs": inputs_fingerprint(str(base)), "weights": weights, "settings": settings}
    f = Path(cfg["out"]) / "closed_loop" / style / f"{suite}.json"
    if f.is_file():
        old = json.loads(f.read_text())
        if old.get("record") == record:
            return old
    res, _, _ = compare_closed_loop(
        ckpts,
        style={n: target for n in ckpts if n != WO_FT},
        baseline=WO_FT,
        episodes=int(clc["episodes"]),
        suite=suite,
        duration_s=float(clc.get("duration_s", 20.0)),
        workers=int(cfg["workers"]),
        progress=False,
        safety_select=selected,
        cache_dir=Path(cfg["out"]) / "closed_loop" / "cache",  # per planner: a row added drives only that row
        cache_key=code_key(),
    )
    res = {**json.loads(jsonio.dumps(res)), "groups": groups, "record": record}
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(json.dumps(res, indent=1))
    return res


def closed_loop_lines(cfg: dict, style: str, suite: str, res: dict) -> list[str]:
    """The closed-loop table of the rows (mean over seeds, 95 % interval) beside w/o FT."""
    from trajhf_rl.evaluation.closed_loop_eval import seed_figures

    _, target = style_entry(cfg, style)
    wo = res["planners"][WO_FT]["summary"]
    lines = [
        f"### Closed loop ({suite}, {res['episodes']} episodes of {res['duration_s']:g} s per planner)",
        "",
        f"Every planner drives the same seeded episodes (docs/closed_loop.md); the style oracle moves from w/o FT "
        f"toward the `{target}` profile on the same episodes. w/o FT: PDMS {wo['pdms']:.3f}, at-fault collisions "
        f"{wo['collision_rate']:.3f}, off-road {wo['offroad_rate']:.3f}, {wo['mean_speed']:.2f} m/s, headway median "
        f"{wo['headway_median']:.2f} s. Profiles: "
        + ", ".join(
            f"{n} {p['mean_speed']:.2f} m/s, headway {p['headway_median']:.2f} s"
            for n, p in res["style"]["profiles"].items()
        )
        + ". Each row is the mean over the seeds it drives (`seeds`: every seed of the row, or the first N "
        "of a row in `closed_loop.seeds`) with a 95 % interval.",
        "",
        "| model | seeds | PDMS | DAC | at-fault collision rate | off-road rate | mean speed - w/o FT (m/s) "
        "| median headway - w/o FT (s) | lane changes / episode | toward the style (speed and headway) "
        "| toward (all) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for tag, names in res["groups"].items():
        f = seed_figures(res, names, ci95)

        def c(key, d=3, f=f):
            return fmt(f.get(key), d)

        lines.append(
            f"| {closed_loop_row_name(cfg, tag)} | {len(names)} | {c('pdms')} | {c('dac')} | {c('collision_rate')} | "
            f"{c('offroad_rate')} | {c('delta_speed', 2)} | {c('delta_headway', 2)} | {c('lane_changes', 2)} | "
            f"{c('toward_both', 2)} | {c('toward_all', 2)} |"
        )
    return lines


def reward_model_lines(folder: Path | None, runs: dict[str, Path] | None = None) -> list[str]:
    """The RL reward model's and the judge's (of a pipeline ``folder``), then any ``runs`` (name: a
    reward-model run folder), held-out accuracy beside their tell-classifier accuracy."""
    lines = [
        "| reward model | train pairs | test pairs | accuracy | vs raw samples | tell (velocity) raw -> AE | "
        "tell (motion) raw -> AE | hard: over-styled / off-lane / overlap |",
        "|---|---|---|---|---|---|---|---|",
    ]
    entries = [(n.replace("_", " "), Path(folder) / n) for n in ("reward_model", "judge_model")] if folder else []
    entries += [(n, Path(p)) for n, p in (runs or {}).items()]
    for name, run in entries:
        f = run / "results.json"
        if not f.is_file():
            continue
        r = json.loads(f.read_text())

        def g(k, r=r):
            v = r.get(k)
            return "-" if v is None else f"{v:.3f}"

        lines.append(
            f"| {name} | {r['pairs']['train']} | {r['pairs']['test']} | {g('test_accuracy')} | "
            f"{g('test_accuracy_raw')} | "
            f"{g('tell_velocity_raw')} -> {g('tell_velocity_autoencoded')} | {g('tell_motion_raw')} -> "
            f"{g('tell_motion_autoencoded')} | {g('test_accuracy_hard_overstyled')} / {g('test_accuracy_hard_offlane')}"
            f" / {g('test_accuracy_hard_overlap')} |"
        )
    return lines


def ratio(a: dict, b: dict, key: str) -> str:
    if not a.get(key) or not b.get(key) or not b[key]["mean"]:
        return "-"
    return f"{a[key]['mean'] / b[key]['mean']:.2f}x"


def shown_name(name: str, runs: list[dict], rl_iterations: int | None = None) -> str:
    """A row's name as the tables show it: with the seeds whose checkpoint selection exported the
    pretrained weights (its figures there are w/o FT's), so a row never reads as what did not run.

    Example:
        >>> shown_name("SL", [{"train_final": {"selected_iteration": 0}}] * 3)
        'SL (the selection kept the pretrained weights)'
        >>> shown_name("PPO", [{"train_final": {"selected_iteration": i}} for i in (0, 40, 0)])
        'PPO (pretrained weights kept in 2 of 3 seeds)'
        >>> shown_name("refresh only", [{"train_final": {"selected_iteration": 0}}], rl_iterations=0)
        'refresh only'

    A row without RL iterations (``rl_iterations`` 0, e.g. the refresh alone) has the pretrained
    weights as its only check: nothing was kept back, and its name stays.
    """
    if rl_iterations == 0:
        return name
    sel = [r["train_final"]["selected_iteration"] for r in runs if "selected_iteration" in r.get("train_final", {})]
    kept = sum(1 for i in sel if i == 0)
    if sel and kept == len(sel):
        return f"{name} (the selection kept the pretrained weights)"
    if kept:
        return f"{name} (pretrained weights kept in {kept} of {len(sel)} seeds)"
    return name


def row_doc(cfg: dict, tag: str) -> str:
    r = row_spec(cfg, tag)
    if r["last_of"]:
        return f"the last iterate of the `{row_spec(cfg, r['last_of'])['name']}` runs, without the selection"
    if r["after"]:
        rc = r["rounds"]
        return (
            f"{rc['rounds']} safety rounds on the `{row_spec(cfg, r['after'])['name']}` runs ({rc['episodes']} "
            f"closed-loop episodes a round, hard states with {rc['keep_passing']:g} of the passing ones kept, at "
            f"{rc['share']:g} of every RL batch; safety terms collision 2, TTC 1, drivable area 1; docs/safety.md)"
        )
    extra = ", ".join(f"{k}={v}" for k, v in flatten(r["set"]).items())
    return f"objective={r['objective']}" + (f", {extra}" if extra else "")


# the keys that say where things go, which styles and how many processes run them, not how each style is
# measured (a style's jobs do not depend on the other styles; its folder's contents: inputs_fingerprint)
PLACEMENT_KEYS = ("styles", "out", "docs", "figures", "records", "run_styles", "workers")


def config_hash(cfg: dict) -> str:
    """A short hash of how the experiment measures a style: its resolved config without the placement
    keys (``PLACEMENT_KEYS``); the report's header names it, and records of styles run apart must share
    it."""
    return _config_hash(cfg, exclude=PLACEMENT_KEYS)


def retrained_reward_models(cfg: dict, style: str, ab: dict) -> dict[str, Path]:
    """The reward models an ablation's points retrain (``retrain_reward_model``): {shown name: run folder}."""
    return {
        f"{label}: retrained {flatten(ov[RETRAIN_RM])}": rm_job_dir(cfg, style, ov[RETRAIN_RM])
        for label, ov in ab["points"].items()
        if (ov or {}).get(RETRAIN_RM)
    }


def record_path(cfg: dict, style: str) -> Path:
    return Path(cfg["records"]) / f"{style.replace('@', '_')}.json"


def write_record(cfg: dict, style: str, st: dict, evals: list[dict], timings: list[dict]) -> Path:
    """One style's raw results (its evaluations, closed-loop results, reward-model lines and run
    times) in ``records/STYLE.json``, with the code and config they come from: a later run of the same
    code and config with ``run_styles`` leaving this style out reports it from here (a style per
    session on a small machine, or per machine)."""
    folder = style_entry(cfg, style)[0]
    rec = {
        "style": style,
        "code_version": code_version(),
        "code_key": code_key(),
        "config_hash": config_hash(cfg),
        "inputs": inputs_fingerprint(str(folder)),
        "written": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "evals": evals,
        "timings": timings,
        **st,
    }
    f = record_path(cfg, style)
    f.parent.mkdir(parents=True, exist_ok=True)
    tmp = f.with_suffix(".tmp")
    tmp.write_text(jsonio.dumps(rec, indent=1))
    tmp.replace(f)
    return f


def load_record(cfg: dict, style: str) -> dict | None:
    """A style's record (:func:`write_record`), refused unless it comes from this code and config;
    None when there is none yet (the report leaves the style out and says so)."""
    if not cfg.get("records"):
        raise ValueError(
            f"run_styles leaves out {style!r} but records is not set: give records=DIR, the folder holding "
            f"{style}.json from a run with run_styles=[{style}]"
        )
    f = record_path(cfg, style)
    if not f.is_file():
        print(f"[experiment] {f}: no record of style {style!r} yet, left out of the report", flush=True)
        return None
    rec = json.loads(f.read_text())
    for key, now in (("code_key", code_key()), ("config_hash", config_hash(cfg))):
        if rec.get(key) != now:
            raise ValueError(
                f"{f}: {key} is {rec.get(key)!r}, this run's is {now!r}: a report mixes no code versions or "
                f"configs; run {style!r} again with run_styles=[{style}]"
            )
    return rec


def _rel(path: Path, cfg: dict) -> str:
    """Figure links relative to where the Markdown is copied (docs) or to OUT."""
    where = Path(cfg["docs"]).parent if cfg.get("docs") else Path(cfg["out"])
    try:
        return str(Path(path).resolve().relative_to(where.resolve()))
    except ValueError:
        return str(Path(path).resolve())


if __name__ == "__main__":
    from trajhf_rl.training.entrypoints import run_script

    run_script(main)
