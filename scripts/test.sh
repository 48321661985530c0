#!/usr/bin/env bash
# Install, then run the test suite (slow- and gpu-marked tests are excluded by default) and ruff.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
V="${VENV:-.venv}"
"$V/bin/ruff" check src tests benchmarks recipes examples
"$V/bin/python" -m pytest -q --durations=15 --doctest-modules src tests "$@"
