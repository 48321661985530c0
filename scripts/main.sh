#!/usr/bin/env bash
# The main job: install, then build the default datasets (highway normal/aggressive/defensive,
# 1,000 scenes each, plus the NGSIM scenes when ../shared/data/ngsim-commonroad exists) and print
# their cards. Extra arguments go to `trajhf-rl data defaults`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
NGSIM="${NGSIM_DIR:-../shared/data/ngsim-commonroad}"
extra=()
[ -d "$NGSIM" ] && extra+=(--ngsim "$NGSIM")
"${VENV:-.venv}/bin/trajhf-rl" data defaults --out "${DATA_DIR:-data}" "${extra[@]}" "$@"
