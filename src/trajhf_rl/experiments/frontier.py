"""The style / normal-driving trade-off of each objective, from every checkpoint-selection check.

Every finetune run of a comparison experiment with ``select.every`` and ``select.test_figures``
records, per check, the validation figures the selection reads (style-val EM ADE, normal-val minADE)
and, never to select by, the test split's style EM ADE and normal-future minADE (the style test
scenes against their normal counterfactual future). This module turns them into:

- the frontier plot per style and data source: style test EM ADE against the normal-future minADE
  ratio (to the run's own check 0, the pretrained weights), one point per check, every seed and
  pipeline instance, one colour per objective family;
- the table of each family at each normal-retention bound (``frontier.bounds``, e.g. 1.2x and 1.5x):
  per run, the check a user would export (the best style-val figure among the checks whose normal-val
  ratio is within the bound); per family, the row (a setting of the family: an alpha, an lr x anchor
  weight) with the best mean style-val figure over its runs; its *test* figures then, with 95 %
  t-intervals over every run (seeds x instances). No choice reads a test figure;
- the verdict: does one family (``frontier.versus``: DPGRPO) beat the other (anchored SL) by more than
  both 95 % half-widths at the same bound;
- the direct judgment: the two families' exported planners (selected at the runs' own
  ``select.max_ratio``) on the same style test scenes, the style oracle and the judge reward model
  deciding per scene, pooled over the runs: decisive win rate and sign-test p-value.

Examples:
    >>> checks = [{"iteration": 0, "style": 5.0, "normal": 1.0}, {"iteration": 5, "style": 4.0, "normal": 1.1},
    ...           {"iteration": 10, "style": 3.0, "normal": 1.4}]
    >>> chosen_check(checks, 1.2)["iteration"], chosen_check(checks, 1.5)["iteration"]
    (5, 10)
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from trajhf_rl.evaluation.stats import ci95
from trajhf_rl.experiments.jobs import job_dir, row_spec, style_entry
from trajhf_rl.experiments.tables import fmt


def chosen_check(checks: list[dict], bound: float) -> dict:
    """The check a run exports at ``bound``: the lowest style-val figure among the checks whose
    normal-val figure is within ``bound`` x check 0's (check 0, the pretrained weights, always is)."""
    ref = checks[0]["normal"]
    ok = [c for c in checks if c["normal"] <= bound * ref + 1e-12]
    return min(ok, key=lambda c: (c["style"], c["iteration"]))


# the test figure of normal retention, in order of preference: the style scenes' normal counterfactual
# future (generated data), else the normal-driving test split (recorded driving has no counterfactual)
RETENTION_KEYS = {"test_normal_future": "normal-future minADE", "test_normal": "normal-driving test minADE"}


def retention_key(checks: list[dict]) -> str | None:
    """The key of ``RETENTION_KEYS`` the run's check 0 carries (None: neither).

    >>> retention_key([{"test_normal": 0.5}]), retention_key([{"test_normal_future": 1.0, "test_normal": 0.5}])
    ('test_normal', 'test_normal_future')
    """
    return next((k for k in RETENTION_KEYS if checks and checks[0].get(k)), None)


def with_ratios(checks: list[dict]) -> list[dict]:
    """The checks with ``normal_ratio`` (val) and ``test_ratio`` (the test retention figure,
    ``RETENTION_KEYS``) to check 0's."""
    c0 = checks[0]
    key = retention_key(checks)
    out = []
    for c in checks:
        r = dict(c)
        r["normal_ratio"] = c["normal"] / c0["normal"] if c0["normal"] > 0 else math.nan
        if key and c.get(key) is not None:
            r["test_ratio"] = c[key] / c0[key]
        out.append(r)
    return out


def run_checks(cfg: dict, entry: str, tag: str, seed: int) -> list[dict] | None:
    """The recorded checks of one run (None: the run has no summary or no selection)."""
    f = job_dir(cfg, {"style": entry, "tag": tag, "seed": seed}) / "summary.json"
    if not f.is_file():
        return None
    sel = json.loads(f.read_text()).get("selection") or {}
    checks = sel.get("checks") or []
    if not checks or "test_style" not in checks[0]:
        raise ValueError(f"{f}: the checks carry no test figures; run the rows with select.test_figures=true")
    return with_ratios(checks)


def groups(cfg: dict) -> dict[tuple[str, str], list[str]]:
    """``{(source, target style): [styles entries]}``: the pipeline instances of one style and data
    source (an entry's ``source``, default ``highway``) pooled together."""
    out: dict = {}
    for name, v in cfg["styles"].items():
        _, target = style_entry(cfg, name)
        source = v.get("source", "highway") if isinstance(v, dict) else "highway"
        out.setdefault((source, target), []).append(name)
    return out


def _mean_ci(values: list[float]) -> dict:
    m, h = ci95(values)
    return {"mean": m, "ci95": h, "n": len([v for v in values if v == v])}


def family_figures(cfg: dict, entries: list[str]) -> dict:
    """Per family and bound: every row's runs' chosen checks, the row chosen on validation, its test
    figures; plus every check (the plot's points) and w/o FT's test figures (check 0)."""
    fc = cfg["frontier"]
    bounds = [float(b) for b in fc["bounds"]]
    out: dict = {"families": {}, "points": {}, "wo_ft": {}}
    wo: dict[str, dict] = {}  # per entry (pipeline instance): its pretrained planner's check-0 test figures
    for family, rows in fc["families"].items():
        fam: dict = {"bounds": {}}
        pts = []
        runs: dict = {}
        for tag in rows:
            r = row_spec(cfg, tag)
            for entry in entries:
                if entry not in r["styles"]:
                    continue
                for sd in range(r["seeds"]):
                    checks = run_checks(cfg, entry, tag, sd)
                    if checks is None:
                        continue
                    runs.setdefault(tag, []).append((entry, sd, checks))
                    pts += [{"row": tag, "entry": entry, "seed": sd, **c} for c in checks]
                    wo.setdefault(entry, checks[0])
        out["points"][family] = pts
        for b in bounds:
            per_row = {}
            for tag, rs in runs.items():
                chosen = [(e, sd, chosen_check(cs, b), cs[0]) for e, sd, cs in rs]
                per_row[tag] = {
                    "name": row_spec(cfg, tag)["name"],
                    "val_style": _mean_ci([c["style"] for _, _, c, _ in chosen]),
                    "test_style": _mean_ci([c["test_style"] for _, _, c, _ in chosen]),
                    "test_ratio": _mean_ci([c.get("test_ratio", math.nan) for _, _, c, _ in chosen]),
                    "val_ratio": _mean_ci([c["normal_ratio"] for _, _, c, _ in chosen]),
                    "change": _mean_ci([c["test_style"] / c0["test_style"] - 1 for _, _, c, c0 in chosen]),
                    "runs": [
                        {
                            "entry": e,
                            "seed": sd,
                            "iteration": c["iteration"],
                            "test_style": c["test_style"],
                            "wo_ft_test_style": c0["test_style"],
                            "test_ratio": c.get("test_ratio"),
                        }
                        for e, sd, c, c0 in chosen
                    ],
                }
            best = min(per_row, key=lambda t: per_row[t]["val_style"]["mean"]) if per_row else None
            fam["bounds"][str(b)] = {"rows": per_row, "chosen": best}
        out["families"][family] = fam
    key = next((k for k in RETENTION_KEYS if any(c.get(k) for c in wo.values())), "test_normal_future")
    out["retention"] = RETENTION_KEYS[key]
    out["wo_ft"] = {
        "test_style": _mean_ci([c["test_style"] for c in wo.values()]),
        "test_normal": _mean_ci([c.get(key, math.nan) for c in wo.values()]),
    }
    return out


def verdict(figs: dict, versus: list[str], bound: float) -> dict | None:
    """Whether family ``versus[0]`` beats ``versus[1]`` at ``bound``: its style test EM ADE lower by more
    than both 95 % half-widths (None when either family has no run there)."""
    a_name, b_name = versus
    sides = []
    for fam in (a_name, b_name):
        entry = figs["families"].get(fam, {}).get("bounds", {}).get(str(bound))
        if not entry or entry["chosen"] is None:
            return None
        sides.append(entry["rows"][entry["chosen"]])
    a, b = sides
    gap = b["test_style"]["mean"] - a["test_style"]["mean"]
    need = a["test_style"]["ci95"] + b["test_style"]["ci95"]
    return {
        "bound": bound,
        "a": a_name,
        "b": b_name,
        "a_row": a["name"],
        "b_row": b["name"],
        "gap": gap,
        "half_widths": need,
        "beats": bool(gap > need) if need == need else None,
    }


def direct_judgment(cfg: dict, entries: list[str], tag_a: str, tag_b: str) -> dict:
    """``tag_a``'s exported planners against ``tag_b``'s, run by run (same entry and seed), on the same
    style test scenes with the same sampling seed: the style oracle's and the judge reward model's
    per-scene judgments pooled over the runs (wins of ``tag_a``)."""
    import torch

    from trajhf_rl.data.dataset import SceneDataset
    from trajhf_rl.evaluation.boe import boe, reward_model_judge, style_oracle_judge
    from trajhf_rl.evaluation.comparison import compare_planners
    from trajhf_rl.modules.planner import load_planner
    from trajhf_rl.modules.reward_model import load_reward_model

    torch.set_num_threads(1)
    judged: dict = {"oracle": [], "rm_judge": []}
    runs = []
    for entry in entries:
        base, target = style_entry(cfg, entry)
        n = min(row_spec(cfg, tag_a)["seeds"], row_spec(cfg, tag_b)["seeds"])
        for sd in range(n):
            da = job_dir(cfg, {"style": entry, "tag": tag_a, "seed": sd}) / "model"
            db = job_dir(cfg, {"style": entry, "tag": tag_b, "seed": sd}) / "model"
            if not (da.is_dir() and db.is_dir()):
                continue
            test = SceneDataset(base / "data" / target).split("test")[: int(cfg["evaluate"]["max_scenes"])]
            models = {"a": load_planner(da, safety_select=False), "b": load_planner(db, safety_select=False)}
            _, plans = compare_planners(models, test, k=int(cfg["evaluate"]["k"]), seed=sd)
            judged["oracle"].append(style_oracle_judge(test, plans["a"][0], plans["b"][0]))
            judge = load_reward_model(base / "judge_model" / "model")
            judged["rm_judge"].append(reward_model_judge(judge, test, plans["a"][0], plans["b"][0]))
            runs.append({"entry": entry, "seed": sd, "scenes": int(test.batch_size[0])})
    out: dict = {"a": tag_a, "b": tag_b, "runs": runs}
    for key, js in judged.items():
        if not js:
            continue
        j = torch.cat([x if x.ndim == 2 else x[None] for x in js], dim=1)  # [E, scenes of every run]
        r = boe(j)
        out[key] = {**r, "win_count": int((j > 0).sum()), "loss_count": int((j < 0).sum())}
    return out


def frontier_plot(figs: dict, title: str, path: Path, bounds: list[float]) -> Path:
    """Style test EM ADE against the normal-future minADE ratio: one point per check, a family per
    colour; the chosen rows' means with their intervals on top; dashed lines at the bounds."""
    import matplotlib.pyplot as plt

    from trajhf_rl.evaluation.plots import save_figure

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (family, pts) in enumerate(figs["points"].items()):
        xs = [p.get("test_ratio", math.nan) for p in pts]
        ys = [p["test_style"] for p in pts]
        ax.scatter(xs, ys, s=10, alpha=0.35, color=colours[i % len(colours)], label=f"{family} (every check)")
        for b in bounds:
            entry = figs["families"][family]["bounds"][str(b)]
            if entry["chosen"] is None:
                continue
            r = entry["rows"][entry["chosen"]]
            ax.errorbar(
                r["test_ratio"]["mean"],
                r["test_style"]["mean"],
                xerr=r["test_ratio"]["ci95"] if r["test_ratio"]["ci95"] == r["test_ratio"]["ci95"] else None,
                yerr=r["test_style"]["ci95"] if r["test_style"]["ci95"] == r["test_style"]["ci95"] else None,
                fmt="o" if b == bounds[0] else "s",
                color=colours[i % len(colours)],
                markeredgecolor="black",
                markersize=7,
            )
    wo = figs["wo_ft"]["test_style"]["mean"]
    ax.axhline(wo, color="grey", linewidth=1, label="w/o FT")
    # the bounds' neighbourhood: checks far past the widest bound (lost normal driving) are counted, not drawn
    right = max(3.0, 2.0 * max(bounds))
    beyond = sum(p.get("test_ratio", 0.0) > right for pts in figs["points"].values() for p in pts)
    ax.set_xlim(0.9, right)
    if beyond:
        ax.text(
            0.99, 0.02, f"{beyond} checks beyond {right:g}x not shown", transform=ax.transAxes, ha="right", fontsize=7
        )
    for b in bounds:
        ax.axvline(b, color="grey", linestyle="--", linewidth=1)
    ax.set_xlabel(f"{figs.get('retention', 'normal-future minADE')} / the run's pretrained planner's (test split)")
    ax.set_ylabel("style EM ADE, test split (m)")
    ax.set_title(title + " (large markers: the row chosen on validation; o: first bound, s: second)", fontsize=9)
    ax.legend(fontsize=7)
    return save_figure(fig, path)


def frontier_lines(cfg: dict, key: tuple[str, str], figs: dict, judged: dict | None, plot: str | None) -> list[str]:
    """The Markdown of one (source, style) group: the table per bound, per-run targets, the verdict and
    the direct judgment."""
    source, target = key
    fc = cfg["frontier"]
    bounds = [float(b) for b in fc["bounds"]]
    wo = figs["wo_ft"]
    lines = [
        f"### Trade-off frontier: {target}, {source}",
        "",
        f"w/o FT: style test EM ADE {fmt(wo['test_style'])}, {figs['retention']} {fmt(wo['test_normal'])} "
        "(check 0 of the runs, one value per pipeline instance; the mean over the instances). Per run the "
        "exported check at a bound is the best style-val "
        "EM ADE among the checks whose normal-val minADE is within the bound of the run's pretrained planner's; "
        "per family the row with the best mean style-val figure is chosen. Test figures: mean ± 95 % t-interval "
        "over every run (seeds x pipeline instances).",
        "",
    ]
    if plot:
        lines += [f"![frontier {target} {source}]({plot})", ""]
    lines += [
        "| family | bound | row (chosen on validation) | runs | style test EM ADE | change vs w/o FT | "
        f"{figs['retention']} ratio | rows tried (val EM ADE) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for family, fam in figs["families"].items():
        for b in bounds:
            e = fam["bounds"][str(b)]
            if e["chosen"] is None:
                lines.append(f"| {family} | {b:g}x | - | 0 | - | - | - | - |")
                continue
            r = e["rows"][e["chosen"]]
            tried = "; ".join(f"{v['name']} {fmt(v['val_style'])}" for v in e["rows"].values())
            lines.append(
                f"| {family} | {b:g}x | {r['name']} | {r['test_style']['n']} | {fmt(r['test_style'])} | "
                f"{_pct(r['change'])} | {fmt(r['test_ratio'])} | {tried} |"
            )
    lines.append("")
    a = fc["versus"][0]
    for b in bounds:
        e = figs["families"].get(a, {}).get("bounds", {}).get(str(b))
        if e and e["chosen"] is not None:
            runs = e["rows"][e["chosen"]]["runs"]
            per = ", ".join(f"{r['test_style'] / r['wo_ft_test_style'] - 1:+.0%}" for r in runs)
            hit = sum(r["test_style"] <= 0.8 * r["wo_ft_test_style"] for r in runs)
            lines.append(
                f"- {a} at {b:g}x, style test EM ADE per run against its w/o FT: {per} ({hit} of {len(runs)} runs "
                "at least 20 % lower)."
            )
    for b in bounds:
        v = verdict(figs, list(fc["versus"]), b)
        if v is None:
            lines.append(f"- Verdict at {b:g}x: not measured (a family has no run).")
            continue
        word = {True: "beats", False: "does not beat", None: "cannot be judged (one run)"}[v["beats"]]
        lines.append(
            f"- Verdict at {b:g}x: {v['a']} ({v['a_row']}) {word} {v['b']} ({v['b_row']}) by more than both 95 % "
            f"half-widths: gap {v['gap']:+.3f} m (b - a) against {v['half_widths']:.3f} m."
        )
    if judged:
        for key_, label in (("oracle", "style oracle"), ("rm_judge", "judge reward model")):
            j = judged.get(key_)
            if not j:
                continue
            lines.append(
                f"- Direct judgment, {label}: {row_spec(cfg, judged['a'])['name']} against "
                f"{row_spec(cfg, judged['b'])['name']} on the same {j['scenes']} style test scenes "
                f"({len(judged['runs'])} runs): decisive win rate {j['decisive']:.3f} (sign-test p {j['sign_p']:.2g}), "
                f"wins / losses / ties {j['wins']:.2f} / {j['losses']:.2f} / {j['ties']:.2f}."
            )
    lines.append("")
    return lines


def _pct(cell: dict) -> str:
    m, h = cell.get("mean"), cell.get("ci95")
    if m is None or m != m:
        return "-"
    return f"{m:+.0%}" + ("" if h != h else f" ± {h:.0%}")


def frontier_section(cfg: dict, figs_dir: Path, results: dict, rel) -> list[str]:
    """Every (source, style) group of the experiment: figures, plot, table, verdict, direct judgment."""
    fc = cfg.get("frontier")
    if not fc:
        return []
    md = ["## Does RL earn its place? The trade-off frontier", ""]
    results["frontier"] = {}
    for key, entries in groups(cfg).items():
        figs = family_figures(cfg, entries)
        if not any(figs["points"].values()):
            continue
        bounds = [float(b) for b in fc["bounds"]]
        plot = figs_dir / f"frontier_{key[1]}_{key[0]}.png"
        frontier_plot(figs, f"{key[1]}, {key[0]}", plot, bounds)
        judged = None
        if fc.get("direct"):
            judged = direct_judgment(cfg, entries, *fc["direct"])
        results["frontier"][f"{key[1]}@{key[0]}"] = {
            "families": figs["families"],
            "wo_ft": figs["wo_ft"],
            "direct": judged,
            "verdicts": [verdict(figs, list(fc["versus"]), b) for b in bounds],
        }
        md += frontier_lines(cfg, key, figs, judged, rel(plot))
    return md
