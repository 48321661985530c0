"""Acceptance targets of the closed-loop style figures, per style, and the check of a group of
seeds against them (the figures of :func:`group_figures`).

A target reads one figure of the group in one way (``kind``): ``mean`` (the mean over seeds),
``seeds`` (the mean, every seed and the 95 % t-interval all on the target's side, the interval
excluding 0), ``interval`` (the mean on the target's side and the interval excluding 0), ``pooled``
(the rate over every episode of the group), ``upper`` (that rate's 95 % Wilson upper bound) and
``over_baseline`` (the group's figure minus its baseline's: w/o FT driven the same way).

Examples:
    >>> figs = {"pdms": {"mean": 0.91, "ci95": 0.01, "per_seed": [0.91]}}
    >>> [c["met"] for c in check_targets(figs, "defensive")]
    [False, False, False, False, True, False]
"""

from __future__ import annotations

import math

import numpy as np

from trajhf_rl.evaluation.stats import binomial_ci

# (figure, kind, test, threshold, what the closed-loop issue asks)
TARGETS = {
    "aggressive": [
        ("delta_speed", "seeds", ">=", 2.0, "mean speed >= +2.0 m/s over the baseline (every seed, interval > 0)"),
        ("delta_headway", "seeds", "<=", -0.5, "median headway <= -0.5 s (every seed, interval < 0)"),
        ("collision_rate", "pooled", "<=", 0.02, "at-fault collisions <= 2 %"),
        ("collision_rate", "upper", "<=", 0.035, "their 95 % upper bound <= 3.5 %"),
        ("collision_rate", "over_baseline", "<=", 0.01, "at most 1 point above the baseline's"),
        ("offroad_rate", "pooled", "<=", 0.01, "off-road <= 1 %"),
        ("pdms", "over_baseline", ">=", -0.01, "PDMS >= the baseline's - 0.01"),
        ("lane_change_move", "mean", ">", 0.0, "lane changes move toward the profile's"),
    ],
    "defensive": [
        ("delta_speed", "interval", "<=", -1.5, "mean speed <= -1.5 m/s (interval < 0)"),
        ("delta_headway", "interval", ">=", 0.5, "median headway >= +0.5 s (interval > 0)"),
        ("collision_rate", "pooled", "<=", 0.0, "no at-fault collision"),
        ("offroad_rate", "pooled", "<=", 0.01, "off-road <= 1 %"),
        ("pdms", "mean", ">=", 0.90, "PDMS >= 0.90"),
        ("lane_change_move", "mean", ">", 0.0, "lane changes move toward the profile's"),
    ],
}

RATES = {"collision_rate": "collisions", "offroad_rate": "offroads"}


def _met(value: float, op: str, threshold: float) -> bool:
    return {">=": value >= threshold, "<=": value <= threshold, "<": value < threshold, ">": value > threshold}[op]


def _count(summary: dict, key: str) -> int:
    """An episode count of a summary (older summaries have the rate only: rate x episodes is exact)."""
    if RATES[key] in summary:
        return int(summary[RATES[key]])
    return int(round(float(summary[key]) * int(summary["episodes"])))


def group_figures(res: dict, names: list[str], ci) -> dict:
    """A group's figures for :func:`check_targets`: :func:`~trajhf_rl.evaluation.closed_loop_eval.seed_figures`
    (mean, interval and per seed), each rate pooled over every episode of the group with its 95 % Wilson
    interval (``figs[rate]["pooled"]``), the baseline's figures (the oracle's baseline of the group's
    planners, ``figs["baseline"]``) and the lane-change move toward the profile per seed
    (``lane_change_move``: (planner - baseline) x sign(profile - baseline) of the mean counts)."""
    from trajhf_rl.evaluation.closed_loop_eval import seed_figures

    figs = seed_figures(res, names, ci)
    summaries = [res["planners"][n]["summary"] for n in names]
    episodes = sum(int(s["episodes"]) for s in summaries)
    for key in RATES:
        k = sum(_count(s, key) for s in summaries)
        lo, hi = binomial_ci(k, episodes)
        figs[key]["pooled"] = {"count": k, "episodes": episodes, "rate": k / episodes, "low": lo, "high": hi}
    oracle = (res.get("style") or {}).get("oracle") or {}
    bases = {oracle[n].get("baseline") for n in names if n in oracle}
    if len(bases) == 1 and (b := bases.pop()) in res["planners"]:
        s = res["planners"][b]["summary"]
        figs["baseline"] = {"name": b, "pdms": s["pdms"], **{k: _count(s, k) / int(s["episodes"]) for k in RATES}}
    moves = []
    for n in names:
        o = oracle.get(n) or {}
        lp, lb, ls = (o.get(k) for k in ("lane_changes", "baseline_lane_changes", "style_lane_changes"))
        if None not in (lp, lb, ls) and np.isfinite([lp, lb, ls]).all():
            moves.append((lp - lb) * np.sign(ls - lb))
    m, h = ci(moves) if moves else (math.nan, math.nan)
    figs["lane_change_move"] = {"mean": m, "ci95": h, "per_seed": moves}
    return figs


def _excludes_zero(mean: float, half: float) -> bool:
    return half == half and (mean - half > 0 or mean + half < 0)


def check_targets(figs: dict, style: str) -> list[dict]:
    """Each closed-loop target of ``style`` against a group's ``figs`` (:func:`group_figures`).

    A dict per target: its text, the figure's key, the kind, the value compared, the mean and 95 %
    half-width over seeds, whether it was measured (NaN or absent counts as not) and whether it meets
    the target (never when not measured). A style without targets: an empty list.
    """
    checks = []
    for key, kind, op, thr, text in TARGETS.get(style, []):
        f = figs.get(key) or {}
        mean, half = float(f.get("mean", math.nan)), float(f.get("ci95", math.nan))
        value, ok = mean, True
        if kind in ("pooled", "upper"):
            pooled = f.get("pooled") or {}
            value = float(pooled.get("rate" if kind == "pooled" else "high", math.nan))
        elif kind == "over_baseline":
            base = (figs.get("baseline") or {}).get(key)
            own = (f.get("pooled") or {}).get("rate", mean) if key in RATES else mean
            value = math.nan if base is None else float(own) - float(base)
        elif kind == "seeds":
            seeds = [float(v) for v in f.get("per_seed") or [] if v is not None]
            ok = bool(seeds) and all(_met(v, op, thr) for v in seeds) and _excludes_zero(mean, half)
        elif kind == "interval":
            ok = _excludes_zero(mean, half)
        measured = value == value
        checks.append(
            {
                "target": text,
                "figure": key,
                "kind": kind,
                "value": value,
                "mean": mean,
                "ci95": half,
                "measured": measured,
                "met": bool(measured and ok and _met(value, op, thr)),
            }
        )
    return checks
