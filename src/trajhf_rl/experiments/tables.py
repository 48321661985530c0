"""The Markdown tables and plots of a comparison experiment's report.

Examples:
    >>> fmt({"mean": 1.2345, "ci95": 0.01})
    '1.234 ± 0.010'
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from trajhf_rl.evaluation.stats import ci95
from trajhf_rl.experiments.jobs import flatten, row_spec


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
    ("oracle decisive wins", "boe_oracle_decisive", 2),
    ("oracle sign-test p", "boe_oracle_sign_p", 3),
    ("oracle wins / losses / ties", ("boe_oracle_wins", "boe_oracle_losses", "boe_oracle_ties"), 2),
    ("BOE (oracle, wins + ties)", "boe_oracle", 2),
    ("RM judge decisive wins", "boe_rm_judge_decisive", 2),
    ("BOE (RM judge)", "boe_rm_judge", 2),
    ("mean speed", "speed_mean", 2),
    ("KL to ref", "kl_ref", 2),
    ("group reward std", "reward_group_std", 3),
    ("selected iteration", "selected_iteration", 0),
)


def table(rows: dict[str, dict], first: str) -> list[str]:
    lines = [f"| {first} | " + " | ".join(c[0] for c in COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for name, a in rows.items():
        lines.append(f"| {name} | " + " | ".join(_cell(a, k, d) for _, k, d in COLUMNS) + " |")
    return lines


def _cell(a: dict, key, digits: int) -> str:
    """A table cell: one figure, or several (a tuple of keys) as ``x / y / z`` means."""
    if isinstance(key, tuple):
        cells = [a.get(k) for k in key]
        return "-" if not any(cells) else " / ".join("-" if c is None else f"{c['mean']:.{digits}f}" for c in cells)
    return fmt(a.get(key), digits)


def change(a: dict, b: dict, key: str) -> str:
    """Relative change of ``key`` from b to a, in %."""
    if not a.get(key) or not b.get(key):
        return "-"
    return f"{100 * (a[key]['mean'] - b[key]['mean']) / b[key]['mean']:+.1f} %"


def ratio(a: dict, b: dict, key: str) -> str:
    if not a.get(key) or not b.get(key) or not b[key]["mean"]:
        return "-"
    return f"{a[key]['mean'] / b[key]['mean']:.2f}x"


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
