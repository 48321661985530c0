#!/usr/bin/env bash
# The main job: install, then run the whole TrajHF pipeline for one driving style on generated
# highway data (data, pretraining, preference mining, autoencoder + reward model, judge reward
# model, DPGRPO finetuning, a safety round, evaluation) and print its results table. Stages resume.
#   STYLE=defensive bash scripts/main.sh        # another style
#   PRESET=full bash scripts/main.sh            # the full recipe the results log reports (about 25 min),
#                                               # into runs/pipeline-STYLE-full
#   bash scripts/main.sh finetune.alpha=0.2     # extra key=value overrides pass through
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS="${EXTRAS-}" bash scripts/setup.sh
STYLE="${STYLE:-aggressive}"
PRESET="${PRESET:-fast}"
DEFAULT_OUT="runs/pipeline-$STYLE"; [ "$PRESET" = fast ] || DEFAULT_OUT="$DEFAULT_OUT-$PRESET"
"${VENV:-.venv}/bin/trajhf-rl" pipeline --style "$STYLE" --out "${OUT:-$DEFAULT_OUT}" "preset=$PRESET" "$@"
