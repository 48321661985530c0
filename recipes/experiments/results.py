"""The paper's comparisons and ablations, from finished pipeline folders, with seeds and intervals.

    python recipes/experiments/results.py [--config FILE] [key=value ...]   (see results.yaml)

A thin main over :func:`trajhf_rl.experiments.comparison.run_comparison`: the job list, the runs, the
scores over seeds with t-intervals, the closed-loop section and the report (OUT/results.md, copied to
``docs`` when set) all live there.
"""

from __future__ import annotations

import sys
from pathlib import Path

from trajhf_rl.experiments.comparison import load_comparison_config, run_comparison
from trajhf_rl.training.entrypoints import show_logs

DEFAULT_CONFIG = Path(__file__).with_name("results.yaml")


def main(argv: list[str] | None = None) -> dict:
    show_logs("trajhf_rl.experiments")  # the progress lines
    args = list(sys.argv[1:] if argv is None else argv)
    config = DEFAULT_CONFIG
    if args[:1] == ["--config"]:  # another experiment of the same keys (e.g. anchored.yaml)
        if len(args) < 2:
            raise SystemExit("--config needs a file")
        config, args = Path(args[1]), args[2:]
    cfg = load_comparison_config(config, args)
    results = run_comparison(cfg)
    print((Path(cfg["out"]) / "results.md").read_text())
    return results


if __name__ == "__main__":
    from trajhf_rl.training.entrypoints import run_script

    run_script(main)
