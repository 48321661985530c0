"""What experiment drivers share: provenance (the code version and config hash a result was made
with), statistics (t-intervals, binomial intervals, the sign test) and acceptance targets.

The drivers themselves (the results experiment, safety-round sweeps) live in ``recipes/experiments/``;
they import this package, never each other.

Examples:
    >>> from trajhf_rl.experiments import ci95, binomial_ci
    >>> round(ci95([1.0, 2.0, 3.0])[1], 3)
    2.484
    >>> [round(x, 3) for x in binomial_ci(2, 150)]
    [0.004, 0.047]
"""

from trajhf_rl.experiments.provenance import code_key, code_version, config_hash, inputs_fingerprint
from trajhf_rl.experiments.stats import binomial_ci, ci95, sign_test

__all__ = ["binomial_ci", "ci95", "code_key", "code_version", "config_hash", "inputs_fingerprint", "sign_test"]
