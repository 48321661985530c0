#!/usr/bin/env bash
# The pipeline's finetune settings one at a time from the defaults (DPGRPO alone, both styles, seed 0),
# written by recipes/pipeline/experiment.py to docs/settings_sweep.md (tables, header with the code
# version and config hash). Needs the two pipeline folders (bash scripts/main.sh; STYLE=defensive ...).
#   bash scripts/settings_sweep.sh [SEEDS]        # about 20 minutes on 2 cores with SEEDS=1
set -euo pipefail
cd "$(dirname "$0")/.."
SEEDS="${1:-1}"
"${VENV:-.venv}/bin/python" recipes/pipeline/experiment.py out=runs/settings-sweep docs=docs/settings_sweep.md \
  figures=docs/figures/settings_sweep seeds="$SEEDS" workers=2 dpo_beta_sweep=null 'ablations={}' \
  "rows={rl_alone: {name: 'default (RL alone)'}, \
lr3: {name: 'lr 3e-4', set: {grpo.lr: 3.0e-4}}, \
nowarm: {name: 'no lr warm-up', set: {grpo.lr_warmup: 0}}, \
allsteps: {name: 'policy gradient on all 10 steps', set: {grpo.rl_steps: null}}, \
long: {name: '160 iterations', set: {grpo.iterations: 160}}, \
refresh: {name: 'with the 50-step refresh', set: {refresh.steps: 50}}, \
noselect: {name: 'without the checkpoint selection (last iterate)', last_of: rl_alone}}"
