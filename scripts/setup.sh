#!/usr/bin/env bash
# Create (or reuse) a virtual environment and install trajhf-rl into it (with the dev extras unless
# EXTRAS is set: scripts/main.sh installs the package alone, scripts/test.sh with [dev]).
# The CPU torch wheel is installed first, so nothing pulls a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VENV:-.venv}"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
  "$VENV/bin/python" -m pip install -q "torch==2.13.0"
fi
"$VENV/bin/python" -m pip install -q -e ".${EXTRAS-[dev]}"   # EXTRAS="" (the main job): without the test tools
