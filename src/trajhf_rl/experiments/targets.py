"""Acceptance targets of the closed-loop style figures, per style, and the check of a group of
seeds against them (the figures of :func:`trajhf_rl.evaluation.closed_loop_eval.seed_figures`).

Examples:
    >>> [c["met"] for c in check_targets({"pdms": {"mean": 0.91, "ci95": 0.01}}, "defensive")]
    [False, False, False, True]
"""

from __future__ import annotations

# (figure, test, threshold, what the closed-loop issue asks)
TARGETS = {
    "aggressive": [
        ("delta_speed", ">=", 1.0, "mean speed at least +1.0 m/s over the pretrained planner"),
        ("delta_headway", "<=", -0.3, "median headway at least 0.3 s shorter"),
        ("collision_rate", "<=", 0.02, "at-fault collision rate <= 2 %"),
        ("offroad_rate", "<=", 0.02, "off-road rate <= 2 %"),
        ("pdms", ">=", 0.95, "PDMS >= 0.95"),
    ],
    "defensive": [
        ("delta_speed", "<", 0.0, "slower than the pretrained planner"),
        ("delta_headway", ">", 0.0, "longer headways"),
        ("collision_rate", "<=", 0.0, "no at-fault collisions"),
        ("pdms", ">=", 0.90, "PDMS >= 0.90"),
    ],
}


def _met(value: float, op: str, threshold: float) -> bool:
    return {">=": value >= threshold, "<=": value <= threshold, "<": value < threshold, ">": value > threshold}[op]


def check_targets(figs: dict, style: str) -> list[dict]:
    """Each closed-loop target of ``style`` against a group's ``figs`` (``seed_figures``' output).

    A dict per target: its text, the figure's key, mean and 95 % half-width (NaN for one seed), whether
    the figure was measured (a planner without an oracle has no style deltas; NaN counts as not) and
    whether it meets the threshold (never when not measured). A style without targets: an empty list.
    """
    checks = []
    for key, op, thr, text in TARGETS.get(style, []):
        f = figs.get(key) or {}
        mean, half = float(f.get("mean", float("nan"))), float(f.get("ci95", float("nan")))
        measured = mean == mean
        checks.append(
            {
                "target": text,
                "figure": key,
                "mean": mean,
                "ci95": half,
                "measured": measured,
                "met": measured and _met(mean, op, thr),
            }
        )
    return checks
