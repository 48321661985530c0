#!/usr/bin/env bash
# The pilot of docs/closed_loop.md, "Towards the aggressive collision target": two levers on the
# aggressive safety-rounds planners' collisions, on the experiment's runs (recipes/pipeline/experiment.py
# with its defaults must have run: runs/experiments/runs/aggressive/{rl_alone,alpha-0.4}/seed0).
#   bash scripts/pilot_aggressive_levers.sh levers      # seed 0: rounds on alpha 0.4; rounds at collision 5, TTC 2
#   bash scripts/pilot_aggressive_levers.sh alpha-seeds # alpha 0.4 + rounds on seeds 1 and 2, then seeds 0-2 driven
# Every finetune takes the experiment's arguments of that run (its args.json); one torch thread per job.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}; CLI=${CLI:-.venv/bin/trajhf-rl}
R=runs/experiments/runs/aggressive; OUT=${OUT:-runs/pilot}; P=runs/pipeline-aggressive/pretrain/model
args() {  # the experiment's finetune arguments of a run, without out/progress (and seed, with a 2nd argument)
  "$PY" -c "import json,sys;drop=('out=','progress=')+(('seed=',) if len(sys.argv)>2 else ());print('\n'.join(a for a in json.load(open(sys.argv[1]))['args'] if not a.startswith(drop)))" "$@"
}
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
*) echo "usage: $0 levers | alpha-seeds" >&2; exit 2 ;;
esac
