"""The paper's comparisons and ablations from finished pipeline folders, with seeds and intervals.

Top to bottom: the config (``recipes/experiments/results.yaml`` documents every key) -> the job list
(per style: the comparison rows x seeds; on chosen styles the ablation points and the DPO beta sweep;
:mod:`~trajhf_rl.experiments.jobs`) -> the runs, in worker processes -> the scores of every model and
of w/o FT on the style, normal-future and normal-episode test splits with the same sampling seed per
seed (:mod:`~trajhf_rl.experiments.model_eval`) -> the closed-loop section
(:mod:`~trajhf_rl.experiments.closed_loop_rows`) -> mean and 95 % t-interval over seeds, velocity
distributions, ``results.json``, ``results.md`` and plots (:mod:`~trajhf_rl.experiments.tables`).
Every number in the report is computed here; its header names the code version and config hash.

Examples:
    Run as ``python recipes/experiments/results.py [key=value ...]``, or from Python::

        from trajhf_rl.experiments.comparison import load_comparison_config, run_comparison
        results = run_comparison(load_comparison_config("recipes/experiments/results.yaml", ["seeds=2"]))
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from trajhf_rl import jsonio
from trajhf_rl.experiments import provenance
from trajhf_rl.experiments.closed_loop_rows import closed_loop_lines, run_closed_loop
from trajhf_rl.experiments.frontier import frontier_section, groups
from trajhf_rl.experiments.jobs import (
    WO_FT,
    ablation_styles,
    build_jobs,
    build_round_jobs,
    flatten,
    last_of,
    point_tag,
    retrained_reward_models,
    row_spec,
    run_finetune,
    run_reward_model,
    run_rounds,
    style_entry,
)
from trajhf_rl.experiments.model_eval import MISSED_M, SPLITS, aggregate, evaluate_job
from trajhf_rl.experiments.records import _rel, config_hash, load_record, write_record
from trajhf_rl.experiments.tables import (
    ablation_plot,
    change,
    fmt,
    ratio,
    reward_model_lines,
    row_doc,
    shown_name,
    table,
    velocity_plot,
    wasserstein_table,
)

PIPELINE_NEEDS = ("pretrain/model", "dp", "reward_model/model", "data/{style}", "data/normal")


log = logging.getLogger("trajhf_rl.experiments")


def _say(msg: str) -> None:
    log.info("[experiment] %s", msg)


def load_comparison_config(path: str | Path, overrides: list[str] | None = None) -> dict:
    """The experiment's config with ``key=value`` overrides (``rl`` takes any finetune key)."""
    from trajhf_rl.training.config import load_config

    return load_config(path, list(overrides or []), open_sections=("rl",))


def check_styles(cfg: dict) -> tuple[list[str], dict, list[str]]:
    """The styles this run runs, the records of the others and the styles without a record yet; every
    run style's pipeline folder must hold what the jobs reuse."""
    run_styles = list(cfg.get("run_styles") or cfg["styles"])
    unknown = [s for s in run_styles if s not in cfg["styles"]]
    if unknown:
        raise ValueError(f"run_styles: {unknown} are not among styles {list(cfg['styles'])}")
    loaded = {name: load_record(cfg, name) for name in cfg["styles"] if name not in run_styles}
    missing = [name for name, rec in loaded.items() if rec is None]
    for name in run_styles:
        base, style = style_entry(cfg, name)
        for need in (n.format(style=style) for n in PIPELINE_NEEDS):
            if not (Path(base) / need).exists():
                raise FileNotFoundError(
                    f"styles.{name}: {base}/{need} is missing; "
                    f"run `trajhf-rl pipeline --style {style} --out {base}` first"
                )
    return run_styles, {n: r for n, r in loaded.items() if r is not None}, missing


def _pool(workers: int, fn: Callable, items: Iterable, done: Callable[[dict], str]) -> list[dict]:
    """``fn(*item)`` for every item on ``workers`` threads (the runs are subprocesses, the scoring
    releases the GIL in torch), a progress line per finished one."""
    items = list(items)
    out = []
    with ThreadPoolExecutor(workers) as ex:
        futs = [ex.submit(fn, *it) for it in items]
        for i, f in enumerate(as_completed(futs), 1):
            r = f.result()
            out.append(r)
            _say(f"{i}/{len(items)} {done(r)}")
    return out


def run_jobs(cfg: dict, run_styles: list[str]) -> tuple[list[dict], list[dict], list[dict]]:
    """The reward models some rows retrain, then the finetune runs, then the safety rounds on their rows'
    finished runs; returns (finetune jobs, round jobs, timings)."""
    workers = int(cfg["workers"])
    jobs = [j for j in build_jobs(cfg) if j["style"] in run_styles]
    rm_jobs = {
        json.dumps([j["style"], j["rm"]], sort_keys=True): (cfg, j["style"], j["rm"]) for j in jobs if j.get("rm")
    }
    if rm_jobs:
        _say(f"{len(rm_jobs)} reward models to retrain, {workers} workers")
        _pool(workers, run_reward_model, rm_jobs.values(), lambda r: f"reward model {r['style']} {r['settings']}")
    _say(f"{len(jobs)} finetune runs, {workers} workers")
    timings = _pool(
        workers,
        run_finetune,
        [(cfg, j) for j in jobs],
        lambda r: f"{r['style']}/{r['tag']}/seed{r['seed']} {r['seconds']:.0f} s",
    )
    round_jobs = [j for j in build_round_jobs(cfg) if j["style"] in run_styles]
    if round_jobs:
        _say(f"{len(round_jobs)} safety-rounds runs, {workers} workers")
        timings += _pool(
            workers,
            run_rounds,
            [(cfg, j) for j in round_jobs],
            lambda r: f"rounds {r['style']}/{r['tag']}/seed{r['seed']}",
        )
    return jobs, round_jobs, timings


def evaluate_all(cfg: dict, run_styles: list[str], jobs: list[dict]) -> dict:
    """Scores of every run, of w/o FT per style and seed, and of the ``last_of`` rows' last iterates:
    ``{(style, tag, seed): scores}``; the references first (the others wait on their cached plans)."""
    seeds = range(int(cfg["seeds"]))
    keys = {(s, "wo_ft", sd) for s in run_styles for sd in seeds} | {(j["style"], j["tag"], j["seed"]) for j in jobs}
    for tag in cfg["rows"]:
        if last_of(cfg, tag):
            r = row_spec(cfg, tag)
            keys |= {(s, tag, sd) for s in r["styles"] if s in run_styles for sd in range(r["seeds"])}
    evals: dict = {}
    with ThreadPoolExecutor(int(cfg["workers"])) as ex:
        futs = {ex.submit(evaluate_job, cfg, *k): k for k in sorted(keys, key=lambda k: (k[1] != "wo_ft", k))}
        for f in as_completed(futs):
            evals[futs[f]] = f.result()
    _say(f"evaluated {len(evals)} models")
    return evals


def style_store(cfg: dict, style: str, suites: list[str]) -> dict:
    """What a style's report reads besides the scores: its closed-loop results per suite, the reward-model
    lines (the pipeline's and the ablations' retrained ones) and its folder."""
    folder = style_entry(cfg, style)[0]
    st = {"closed_loop": {su: run_closed_loop(cfg, style, su) for su in suites}, "folder": str(folder)}
    st["rm_lines"] = {"pipeline": reward_model_lines(folder)}
    for ab_name, ab in (cfg.get("ablations") or {}).items():
        retrained = retrained_reward_models(cfg, style, ab) if style in ablation_styles(cfg, ab) else {}
        if retrained:
            st["rm_lines"][ab_name] = reward_model_lines(folder, retrained)
    return st


class _Groups:
    """The scores of a row's seeds."""

    def __init__(self, evals: dict, seeds: int):
        self.evals, self.seeds = evals, range(seeds)

    def __call__(self, style: str, tag: str, n: int | None = None) -> list[dict]:
        return [
            self.evals[(style, tag, sd)]
            for sd in self.seeds
            if (style, tag, sd) in self.evals and (n is None or sd < n)
        ]


def header_lines(cfg: dict, results: dict, loaded: dict, missing: list[str]) -> list[str]:
    """The report's header: code version, config hash, where every figure comes from, the rows."""
    records = "".join(
        f"; the {s} style's from its record `{Path(cfg['records']) / f'{s}.json'}` (written {r['written']} by a run "
        f"of the same code and config, pipeline inputs `{r['inputs']}`)"
        for s, r in loaded.items()
    )
    left_out = (
        f" (no record yet, so not in this report: {', '.join(missing)}; run_styles=[...] runs them)" if missing else ""
    )
    return [
        "# Results: TrajHF comparisons and ablations on our data",
        "",
        f"Written by `recipes/experiments/results.py` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; code "
        f"version `{results['code_version']}`; config hash `{results['config_hash']}`.",
        "",
        "Every run and evaluation "
        "cache is keyed by the code, its arguments and a hash of the pipeline folder's planner, reward models and "
        f"data cards, so every figure below comes from this code. From the runs in `{cfg['out']}`{records}{left_out}; "
        f"every figure is the mean over {int(cfg['seeds'])} "
        "seeds with a 95 % Student-t interval (± half-width). BOE is against w/o FT on the same scenes: BOE = "
        "wins + ties, with both shares beside it. `KL to ref` and `group reward std` are the means over the last "
        "10 RL iterations.",
        "",
        "Rows: " + "; ".join(f"`{row_spec(cfg, t)['name']}` ({row_doc(cfg, t)})" for t in cfg["rows"]) + ".",
        "",
    ]


STYLE_SPLITS = (
    ("style", "{target} (style)"),
    ("counterfactual", "normal-future (the style split's scenes, the normal counterfactual future)"),
    ("normal", "normal-episode"),
)
RECORDED_NOTE = (
    "Recorded driving: the style split's scenes have no normal counterfactual future (nobody drove them "
    "twice), so there is no normal-future split; the normal-episode split (the normal-driving dataset's "
    "test split) is the normal-driving figure."
)


def _shown_splits(st: dict) -> list[tuple[str, str]]:
    """The splits of ``STYLE_SPLITS`` that any row was scored on (recorded driving has no normal-future split)."""
    return [(sp, label) for sp, label in STYLE_SPLITS if any(st.get(sp, {}).values())]


def _versus_line(name: str, target: str, st: dict) -> str:
    a, base, nm = st["style"][name], st["style"][WO_FT], st["normal"]
    cf = st["counterfactual"] if any(st.get("counterfactual", {}).values()) else None
    future = (
        f"normal-future minADE {fmt(cf[name].get('min_ade'))} against w/o FT's {fmt(cf[WO_FT].get('min_ade'))} "
        f"({ratio(cf[name], cf[WO_FT], 'min_ade')}), "
        if cf
        else ""
    )
    missed = f"normal-future {fmt(cf[name].get('missed'))} (w/o FT {fmt(cf[WO_FT].get('missed'))}), " if cf else ""
    return (
        f"- {name} vs w/o FT on the {target} split: EM ADE {change(a, base, 'em_ade')}, meanADE "
        f"{change(a, base, 'mean_ade')}, minADE {change(a, base, 'min_ade')}; oracle BOE {fmt(a.get('boe_oracle'))} "
        f"(wins {fmt(a.get('boe_oracle_wins'))}); {future}normal-episode minADE "
        f"{fmt(nm[name].get('min_ade'))} against {fmt(nm[WO_FT].get('min_ade'))} "
        f"({ratio(nm[name], nm[WO_FT], 'min_ade')}), meanADE {fmt(nm[name].get('mean_ade'))} against "
        f"{fmt(nm[WO_FT].get('mean_ade'))} ({ratio(nm[name], nm[WO_FT], 'mean_ade')}); scenes missed by more than "
        f"{MISSED_M:g} m: {missed}normal-episode {fmt(nm[name].get('missed'))} ({fmt(nm[WO_FT].get('missed'))})."
    )


def style_section(cfg: dict, style: str, group: _Groups, store: dict, figs: Path, results: dict) -> list[str]:
    """One style's tables (every split), the comparison lines against w/o FT, the velocity plot and the
    closed-loop tables; fills ``results["styles"][style]``."""
    _, target = style_entry(cfg, style)
    tags = ["wo_ft", *[t for t in cfg["rows"] if style in row_spec(cfg, t)["styles"]]]
    names = {"wo_ft": WO_FT}
    for t in tags[1:]:
        iters = flatten(row_spec(cfg, t)["set"]).get("online.iterations")
        names[t] = shown_name(row_spec(cfg, t)["name"], group(style, t), None if iters is None else int(iters))
    st = {split: {names[t]: aggregate(group(style, t), split) for t in tags} for split, _ in STYLE_SPLITS}
    results["styles"][style] = st
    md = [f"## {style}", "", f"Pipeline folder: `{store['folder']}`; target style `{target}`.", ""]
    md += store["rm_lines"]["pipeline"] + [""]
    if len(_shown_splits(st)) < len(STYLE_SPLITS):
        md += [RECORDED_NOTE, ""]
    for split, label in _shown_splits(st):
        md += [f"### {label.format(target=target)} test split", "", *table(st[split], "model"), ""]
    md += [_versus_line(n, target, st) for n in names.values() if n != WO_FT and st["style"][n].get("min_ade")]
    md.append("")
    by_row = {names[t]: group(style, t) for t in tags}
    fig = figs / f"velocity_{style.replace('@', '_')}.png"
    velocity_plot(by_row, target, fig)
    md += [f"Velocity distributions ({target} split, EM plans): ![velocity]({_rel(fig, cfg)})", ""]
    md += wasserstein_table(by_row) + [""]
    for suite, res_cl in store["closed_loop"].items():
        results.setdefault("closed_loop", {}).setdefault(style, {})[suite] = res_cl
        md += closed_loop_lines(cfg, style, suite, res_cl) + [""]
    return md


def pooled_section(cfg: dict, group: _Groups, shown: list[str], results: dict) -> list[str]:
    """Per data source and style with several pipeline instances (``styles`` entries of one target and
    ``source``): every row's runs of all instances together, so the intervals hold the variance of the
    whole pipeline (fresh data, pretraining and reward model per instance) besides the seeds'."""
    md: list[str] = []
    for (source, target), entries in groups(cfg).items():
        entries = [e for e in entries if e in shown]
        if len(entries) < 2:
            continue
        tags = ["wo_ft", *[t for t in cfg["rows"] if all(e in row_spec(cfg, t)["styles"] for e in entries)]]
        names = {t: WO_FT if t == "wo_ft" else row_spec(cfg, t)["name"] for t in tags}
        runs = {t: [r for e in entries for r in group(e, t)] for t in tags}
        st = {split: {names[t]: aggregate(runs[t], split) for t in tags} for split, _ in STYLE_SPLITS}
        results.setdefault("pooled", {})[f"{target}@{source}"] = st
        md += [
            f"## {target}, {source}: {len(entries)} pipeline instances pooled ({', '.join(entries)})",
            "",
            "Every row's runs of every instance (seeds x instances); mean ± 95 % t-interval over all of them.",
            "",
        ]
        for split, label in _shown_splits(st):
            md += [f"### {label.format(target=target)} test split", "", *table(st[split], "model"), ""]
    return md


def _split_rows(rows: dict) -> list[str]:
    cells = ("min_ade", "missed", "mean_ade")
    return [
        "| point | normal-future minADE | normal-future missed | normal-future meanADE | normal-episode minADE | "
        "normal-episode missed | normal-episode meanADE |",
        "|---|---|---|---|---|---|---|",
        *[
            "| " + " | ".join([k, *(fmt(v[sp].get(c)) for sp in ("counterfactual", "normal") for c in cells)]) + " |"
            for k, v in rows.items()
        ],
    ]


def ablation_section(
    cfg: dict, ab_name: str, ab: dict, style: str, group: _Groups, store: dict, figs: Path, results: dict
) -> list[str]:
    """One ablation on one style: its points' tables, their reward models, and a plot of numeric points."""
    rows, numeric = {}, []
    for label in ab["points"]:
        tag = point_tag(cfg, ab_name, ab, label, style)
        shown = f"{label} ({row_spec(cfg, tag)['name']})" if tag in cfg["rows"] else label
        n = int(ab.get("seeds", cfg["seeds"]))  # every point on the same seeds, the base row's too
        rows[shown] = {sp: aggregate(group(style, tag, n), sp) for sp in SPLITS}
        if ab.get("plot"):
            numeric.append((float(label), rows[shown]))
    results["ablations"].setdefault(ab_name, {})[style] = rows
    title = ab.get("title", ab_name)
    md = [
        f"### Ablation: {title} ({style})",
        "",
        f"Each point is the `{row_spec(cfg, ab['base'])['name']}` row with: "
        + "; ".join(f"{lb}: `{ov}`" for lb, ov in ab["points"].items())
        + f". Seeds: {int(ab.get('seeds', cfg['seeds']))}. Style split, then minADE and meanADE on the normal-future "
        "split (the style split's scenes) and the normal-episode split.",
        "",
        *table({k: v["style"] for k, v in rows.items()}, title),
        "",
        *_split_rows(rows),
        "",
    ]
    if ab_name in store["rm_lines"]:
        md += ["The reward models of the points (the pipeline's first):", "", *store["rm_lines"][ab_name], ""]
    if numeric:
        fig = figs / f"ablation_{ab_name}_{style.replace('@', '_')}.png"
        ablation_plot(sorted(numeric, key=lambda p: p[0]), ab["plot"], fig, logx=bool(ab.get("logx")))
        md += [f"![{title}]({_rel(fig, cfg)})", ""]
    return md


def beta_section(cfg: dict, evals: dict, shown_styles: list[str], results: dict) -> list[str]:
    """The Diffusion-DPO beta sweep (seed 0 of one style)."""
    bs = cfg.get("dpo_beta_sweep")
    if not bs or bs["style"] not in shown_styles:
        return []
    s = bs["style"]
    rows = {
        f"beta = {b}": aggregate([evals[(s, f"beta{b}", 0)]], "style")
        for b in bs["values"]
        if (s, f"beta{b}", 0) in evals
    }
    results["ablations"]["dpo_beta"] = rows
    return [f"## Diffusion-DPO beta sweep ({s} split, seed 0)", "", *table(rows, "beta"), ""]


def run_comparison(cfg: dict) -> dict:
    """Run (or resume) the experiment of ``cfg`` and write its report: ``OUT/results.json``,
    ``OUT/results.md`` (copied to ``docs`` when set) and the plots; returns the results."""
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    run_styles, loaded, missing = check_styles(cfg)
    shown_styles = [name for name in cfg["styles"] if name not in missing]
    figs = Path(cfg["figures"] or out / "figures")
    provenance.code_version(), provenance.code_key()  # the code the runs start with (the report's header names it)
    t0 = time.perf_counter()
    jobs, round_jobs, timings = run_jobs(cfg, run_styles)
    evals = evaluate_all(cfg, run_styles, jobs + round_jobs)
    clc = cfg.get("closed_loop") or {}
    suites = list(clc.get("suites") or []) if clc.get("rows") and int(clc.get("episodes", 0)) > 0 else []
    store = {}
    for style in run_styles:
        store[style] = style_store(cfg, style, suites)
        if cfg.get("records"):  # this style's raw results, for a report that merges styles run apart
            mine = [e for k, e in evals.items() if k[0] == style]
            write_record(cfg, style, store[style], mine, [t for t in timings if t["style"] == style])
    for style, rec in loaded.items():
        store[style] = {k: rec[k] for k in ("closed_loop", "rm_lines", "folder")}
        evals.update({(e["style"], e["tag"], e["seed"]): e for e in rec["evals"]})
        timings += rec["timings"]
    group = _Groups(evals, int(cfg["seeds"]))
    results: dict = {"config": cfg, "code_version": provenance.code_version(), "styles": {}, "ablations": {}}
    results["config_hash"] = config_hash(cfg)
    md = header_lines(cfg, results, loaded, missing)
    for style in shown_styles:
        md += style_section(cfg, style, group, store[style], figs, results)
    for ab_name, ab in (cfg.get("ablations") or {}).items():
        results["ablations"][ab_name] = {}
        for style in [s for s in ablation_styles(cfg, ab) if s in shown_styles]:
            md += ablation_section(cfg, ab_name, ab, style, group, store[style], figs, results)
    md += beta_section(cfg, evals, shown_styles, results)
    md += pooled_section(cfg, group, shown_styles, results)
    md += frontier_section(cfg, figs, results, lambda p: _rel(p, cfg))
    wall = time.perf_counter() - t0
    results["seconds"] = wall
    results["finetune_seconds"] = {f"{r['style']}/{r['tag']}/seed{r['seed']}": r["seconds"] for r in timings}
    md += [
        f"Wall time of this run: {wall / 60:.1f} min ({cfg['workers']} workers); skipped finished runs count 0 s.",
        "",
    ]
    (out / "results.json").write_text(jsonio.dumps(results, indent=2))
    text = "\n".join(md)
    (out / "results.md").write_text(text)
    if cfg.get("docs"):
        Path(cfg["docs"]).write_text(text)
    return results
