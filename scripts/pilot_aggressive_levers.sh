#!/usr/bin/env bash
# The pilot of docs/closed_loop.md, "Towards the aggressive collision target": two levers on the
# aggressive safety-rounds planners' collisions, on the experiment's runs (recipes/pipeline/experiment.py
# with the defaults of code 6429c90 must have run: runs/experiments/runs/aggressive/{rl_alone,alpha-0.4}/seed0).
#   bash scripts/pilot_aggressive_levers.sh levers      # seed 0: rounds on alpha 0.4; rounds at collision 5, TTC 2
#   bash scripts/pilot_aggressive_levers.sh alpha-seeds # alpha 0.4 + rounds on seeds 1 and 2, then seeds 0-2 driven
#   bash scripts/pilot_aggressive_levers.sh open-loop   # open-loop metrics of w/o FT and both rounds recipes, 3 seeds
# Every finetune takes the experiment's arguments of that run (its args.json); one torch thread per job.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}; CLI=${CLI:-.venv/bin/trajhf-rl}
R=runs/experiments/runs/aggressive; OUT=${OUT:-runs/pilot}; P=runs/pipeline-aggressive/pretrain/model
args() {  # the experiment's finetune arguments of a run, without out/progress (and seed, with a 2nd argument)
  "$PY" -c "import json,sys;drop=('out=','progress=')+(('seed=',) if len(sys.argv)>2 else ());print('\n'.join(a for a in json.load(open(sys.argv[1]))['args'] if not a.startswith(drop)))" "$@"
}
alpha_of() {  # the KL weight a run trained with (the last grpo.alpha in its args.json: the last one wins)
  "$PY" -c "import json,sys;print([a for a in json.load(open(sys.argv[1]))['args'] if a.startswith('grpo.alpha=')][-1].split('=')[1])" "$1"
}
# The pilot compared against the default of its time, alpha 0.2 (`RL alone` = rl_alone at code 6429c90). Its
# finding made 0.4 the aggressive default (aee5ccc): at that code rl_alone is alpha 0.4 and the default
# rounds are the pilot's `alpha 0.4 + rounds`, so the comparison below no longer holds; refuse to relabel.
BASE_ALPHA=$([ -f $R/rl_alone/seed0/args.json ] && alpha_of $R/rl_alone/seed0/args.json || echo 0.2)
if [ "${1:-}" != "" ] && [ "$BASE_ALPHA" != "0.2" ]; then
  echo "$R/rl_alone trained with alpha $BASE_ALPHA: this pilot needs the experiment of code" \
       "6429c90 (alpha 0.2 default; git checkout 6429c90 -- envs/styles/aggressive.yaml). Its figures:" \
       "docs/figures/results/pilot_aggressive_*" >&2
  exit 2
fi
ROUNDS=(--rounds 2 --episodes 100 --keep-passing 0.15 --share 0.5 --duration 20 --workers 1 --quiet)
case "${1:-}" in
levers)
  mapfile -t A04 < <(args $R/alpha-0.4/seed0/args.json)
  mapfile -t A02 < <(args $R/rl_alone/seed0/args.json)
  "$CLI" safety-rounds --base $R/alpha-0.4/seed0/model --out $OUT/alpha04 "${ROUNDS[@]}" "${A04[@]}" &
  "$CLI" safety-rounds --base $R/rl_alone/seed0/model --out $OUT/w5 "${ROUNDS[@]}" \
      --weight collision=5 --weight ttc=2 --weight drivable_area=1 "${A02[@]}" &
  wait
  "$PY" benchmarks/closed_loop_styles.py --pretrained $P --tags --styles aggressive \
      --planner "alpha 0.4 + rounds=aggressive=$OUT/alpha04/round2/finetune/model" \
      --planner "alpha 0.4 + rounds + selection=aggressive=$OUT/alpha04/round2/finetune/model" \
      --planner "rounds at collision 5, TTC 2=aggressive=$OUT/w5/round2/finetune/model" \
      --planner "rounds at collision 5, TTC 2 + selection=aggressive=$OUT/w5/round2/finetune/model" \
      --safety-select "alpha 0.4 + rounds + selection" "rounds at collision 5, TTC 2 + selection" \
      --episodes 50 --workers 2 --out $OUT/closed_loop.json
  ;;
alpha-seeds)
  mapfile -t FA < <(args $R/alpha-0.4/seed0/args.json noseed)
  for SD in 1 2; do
    ( "$PY" recipes/finetune/finetune.py "${FA[@]}" seed=$SD out=$OUT/alpha04-rl/seed$SD progress=false \
        > $OUT/alpha04-rl-seed$SD.log 2>&1 \
      && "$CLI" safety-rounds --base $OUT/alpha04-rl/seed$SD/model --out $OUT/alpha04-seed$SD "${ROUNDS[@]}" \
        "${FA[@]}" seed=$SD ) &
  done
  wait
  PL=()
  for SD in 0 1 2; do
    M=$OUT/alpha04-seed$SD/round2/finetune/model; [ $SD = 0 ] && M=$OUT/alpha04/round2/finetune/model
    PL+=(--planner "alpha 0.4 + rounds seed$SD=aggressive=$M" --planner "alpha 0.4 + rounds + selection seed$SD=aggressive=$M")
  done
  "$PY" benchmarks/closed_loop_styles.py --pretrained $P --tags --styles aggressive "${PL[@]}" \
      --safety-select "alpha 0.4 + rounds + selection" --episodes 50 --workers 2 \
      --out $OUT/closed_loop_alpha04_3seeds.json
  ;;
open-loop)  # the style split and the normal-episode split (test, 150 scenes, K = 8) of w/o FT and both rounds recipes
  D=runs/pipeline-aggressive/data
  declare -A M=([w/o FT]=$P)
  for SD in 0 1 2; do
    M["default rounds seed$SD"]=$R/rl_rounds/seed$SD/model
    M["alpha 0.4 + rounds seed$SD"]=$OUT/alpha04-seed$SD/round2/finetune/model
  done
  M["alpha 0.4 + rounds seed0"]=$OUT/alpha04/round2/finetune/model
  for NAME in "${!M[@]}"; do
    for SPLIT in aggressive normal; do
      F="$OUT/open_loop/$(printf %s "$NAME" | tr ' /' '__')_$SPLIT.json"; mkdir -p "$OUT/open_loop"
      [ -s "$F" ] || "$CLI" eval planner --checkpoint "${M[$NAME]}" --data $D/$SPLIT --split test --k 8 \
          --max-scenes 150 --threads 1 --json --quiet > "$F" &
      while [ "$(jobs -rp | wc -l)" -ge 2 ]; do sleep 1; done
    done
  done
  wait
  "$PY" - "$OUT/open_loop" <<'PYEOF' | tee "$OUT/open_loop/table.md"
import json, sys
from trajhf_rl.training.recipes import load_recipe
d, ci95 = sys.argv[1], load_recipe("pipeline/experiment").ci95  # the experiment's Student-t interval
def ci(v):
    m, h = ci95(v)
    return f"{m:.3f}" if h != h else f"{m:.3f} ± {h:.3f}"
rows = {"w/o FT": ["w_o_FT"], "default rounds (alpha 0.2)": [f"default_rounds_seed{s}" for s in range(3)],
        "alpha 0.4 + rounds": [f"alpha_0.4_+_rounds_seed{s}" for s in range(3)]}
print("| planners | seeds | aggressive split EM ADE | minADE | meanADE | normal-episode minADE | EM ADE |")
print("|---|---|---|---|---|---|---|")
for n, fs in rows.items():
    a = [json.load(open(f"{d}/{f}_aggressive.json"))["diffusion"] for f in fs]
    b = [json.load(open(f"{d}/{f}_normal.json"))["diffusion"] for f in fs]
    print(f"| {n} | {len(fs)} | {ci([x['em_ade'] for x in a])} | {ci([x['min_ade'] for x in a])} | "
          f"{ci([x['mean_ade'] for x in a])} | {ci([x['min_ade'] for x in b])} | {ci([x['em_ade'] for x in b])} |")
PYEOF
  ;;
*) echo "usage: $0 levers | alpha-seeds | open-loop" >&2; exit 2 ;;
esac
