# A style that survives closed loop at equal safety (docs/closed_loop.md, docs/safety.md): the
# pipeline's planners and the levers toward style with safety, every row over 3 finetune seeds, each
# planner on >= 100 test-seed episodes per suite, against w/o FT driven the same way.
#   python recipes/experiments/results.py --config recipes/experiments/closed_loop.yaml [key=value ...]
# (the keys are those of results.yaml, which documents each)
styles:
  aggressive: {folder: runs/anchored/i0/pipeline-aggressive, style: aggressive}
  defensive: {folder: runs/anchored/i0/pipeline-defensive, style: defensive}
out: runs/closed_loop/experiment
docs: null                          # e.g. docs/results/closed_loop_styles.md
figures: null
seeds: 3
workers: 2
run_styles: null
records: null                       # e.g. docs/results/records/closed_loop_styles
rl: {}                              # the pipeline's finetune recipe, as the pipeline runs it
rows:
  rl_alone: {name: RL alone, objective: grpo}
  rl_rounds: {name: RL alone + safety rounds (2), after: rl_alone}   # the pipeline's default finetune
  ppo: {name: PPO, objective: ppo}
  # anchored SL: per style the row anchored.yaml's frontier chose on validation at the pipeline's 1.5x bound
  sl_anchored_aggressive: {name: anchored SL, objective: sl, styles: [aggressive],
                           set: {offline.steps: 80, offline.anchor_scenes: 16, offline.anchor_weight: 0.04}}
  sl_anchored_defensive: {name: anchored SL, objective: sl, styles: [defensive],
                          set: {offline.steps: 80, offline.anchor_scenes: 16, offline.anchor_weight: 0.04}}
  # levers toward style with safety (each against the same w/o FT); the braking fallback is closed_loop.fallback
  rl_lookahead: {name: RL alone + safety terms with the safe distance (D_p), objective: grpo,
                 set: {safety.collision: 2.0, safety.ttc: 1.0, safety.drivable_area: 1.0, safety.safe_distance: 2.0}}
  rl_lookahead_rounds: {name: RL + safe distance + safety rounds (2), after: rl_lookahead,
                        rounds: {weights: {collision: 2.0, ttc: 1.0, drivable_area: 1.0, safe_distance: 2.0}}}
  # more RL budget (online.iterations: 160, with its rounds) is a row of the same form; at about 40 CPU
  # minutes a seed with the rounds it is left out of the default budget
ablations: {}
closed_loop:
  rows: [rl_alone, rl_rounds, ppo, sl_anchored_aggressive, sl_anchored_defensive, rl_lookahead, rl_lookahead_rounds]
  safety_select: [wo_ft, rl_rounds, rl_lookahead_rounds]   # these rows also drive with the selection
  fallback: [rl_alone, rl_rounds]   # and with the braking fallback (w/o FT with it added): does RL alone then need rounds?
  seeds: {}
  suite_rows: {highway-dense: [rl_rounds], merge: [rl_rounds]}   # the other suites: the shipped recipe only
  episode_seeds: test
  episodes: 100
  duration_s: 20.0
  suites: [highway, highway-dense, merge]
dpo_beta_sweep: null
evaluate:
  k: 8
  max_scenes: 150
