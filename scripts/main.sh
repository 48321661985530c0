#!/usr/bin/env bash
# The main job: install, then run the whole TrajHF pipeline for one driving style on generated
# highway data (data, pretraining, preference mining, autoencoder + reward model, judge reward
# model, DPGRPO finetuning, evaluation) and print its results table. Stages resume.
#   STYLE=defensive bash scripts/main.sh        # another style;  extra key=value overrides pass through
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS="${EXTRAS-}" bash scripts/setup.sh
STYLE="${STYLE:-aggressive}"
"${VENV:-.venv}/bin/trajhf-rl" pipeline --style "$STYLE" --out "${OUT:-runs/pipeline-$STYLE}" "$@"
