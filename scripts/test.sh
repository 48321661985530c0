#!/usr/bin/env bash
# Install, then run ruff, the test suite (slow- and gpu-marked tests are excluded by default) and the
# strict docs build (the guide, the results log and the API reference).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
V="${VENV:-.venv}"
"$V/bin/ruff" check src tests benchmarks recipes examples
"$V/bin/python" -m pytest -q --durations=15 --doctest-modules src tests "$@"
VENV="$V" bash scripts/docs.sh
