"""Intervals and tests for published figures (scipy): means get Student-t intervals, rates binomial
(Wilson) intervals, paired win/loss counts the two-sided sign test.

Examples:
    >>> m, h = ci95([0.9, 1.1])
    >>> round(m, 2), round(h, 3)
    (1.0, 1.271)
    >>> round(sign_test(15, 5), 4)
    0.0414
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from scipy import stats


def ci95(values: Iterable[float | None], level: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of a Student-t interval (``level``) over the finite ``values`` (None and NaN
    are left out); the half-width is NaN for a single value, both are NaN for none."""
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], float)
    if len(v) == 0:
        return float("nan"), float("nan")
    if len(v) == 1:
        return float(v[0]), float("nan")
    t = stats.t.ppf(0.5 + level / 2, df=len(v) - 1)
    return float(v.mean()), float(t * v.std(ddof=1) / math.sqrt(len(v)))


def binomial_ci(successes: int, trials: int, level: float = 0.95) -> tuple[float, float]:
    """The Wilson interval (``level``) of a rate ``successes / trials``; (nan, nan) for no trials."""
    if trials <= 0:
        return float("nan"), float("nan")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, trials={trials}], got {successes}")
    ci = stats.binomtest(int(successes), int(trials)).proportion_ci(confidence_level=level, method="wilson")
    return float(ci.low), float(ci.high)


def sign_test(wins: int, losses: int) -> float:
    """Two-sided sign-test p-value of ``wins`` against ``losses`` (ties left out); 1.0 when both are 0."""
    n = int(wins) + int(losses)
    if n == 0:
        return 1.0
    return float(stats.binomtest(int(wins), n, 0.5).pvalue)
