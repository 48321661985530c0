"""Experiments over the framework: what a result needs to be trusted, and the experiments themselves.

- provenance (the code version and config hash a result was made with), statistics (t-intervals,
  binomial intervals, the sign test) and the closed-loop acceptance targets;
- the comparison experiment (:mod:`~trajhf_rl.experiments.comparison`: rows x seeds, ablations,
  closed loop, the report) and its parts: :mod:`~trajhf_rl.experiments.jobs` (runs, cached and
  locked), :mod:`~trajhf_rl.experiments.model_eval` (scores over seeds),
  :mod:`~trajhf_rl.experiments.closed_loop_rows`, :mod:`~trajhf_rl.experiments.tables` and
  :mod:`~trajhf_rl.experiments.records` (styles run apart, merged by code and config);
- closed-loop style figures over seeds (:mod:`~trajhf_rl.experiments.closed_loop_styles`).

The command lines over them (``recipes/experiments/*.py``) are thin mains; they import this package,
never each other.

Examples:
    >>> from trajhf_rl.experiments import ci95, binomial_ci
    >>> round(ci95([1.0, 2.0, 3.0])[1], 3)
    2.484
    >>> [round(x, 3) for x in binomial_ci(2, 150)]
    [0.004, 0.047]
"""

from trajhf_rl.evaluation.stats import binomial_ci, ci95, sign_test
from trajhf_rl.experiments.provenance import code_key, code_version, config_hash, inputs_fingerprint

__all__ = ["binomial_ci", "ci95", "code_key", "code_version", "config_hash", "inputs_fingerprint", "sign_test"]
