# Does RL earn its place? DPGRPO against equally anchored supervised and DPO finetunes, over the whole
# style / normal-driving trade-off, on two pipeline instances per style (docs/objectives.md, "Anchored
# offline objectives"; the experiment's keys are those of results.yaml, which documents each).
#   python recipes/experiments/results.py --config recipes/experiments/anchored.yaml [key=value ...]
# Every run records every checkpoint-selection check with the test split's figures beside the
# validation ones (select.test_figures); the frontier section plots them and chooses, on validation
# only, each family's row and each run's check at the normal-retention bounds. Recorded driving (NGSIM):
# anchored_ngsim.yaml; DPGRPO's parts one at a time over 3 seeds: ablations.yaml.
styles:                             # two pipeline instances per style: fresh data, pretraining and reward models
  aggressive@i0: {folder: runs/anchored/i0/pipeline-aggressive, style: aggressive}
  aggressive@i1: {folder: runs/anchored/i1/pipeline-aggressive, style: aggressive}
  defensive@i0: {folder: runs/anchored/i0/pipeline-defensive, style: defensive}
  defensive@i1: {folder: runs/anchored/i1/pipeline-defensive, style: defensive}
out: runs/anchored/experiment
docs: null                          # e.g. docs/results/anchored.md
figures: null                       # e.g. docs/figures/anchored
seeds: 3
workers: 2
run_styles: null                    # e.g. [aggressive@i0, aggressive@i1]: one session's share; the others from records
records: null                       # e.g. docs/results/records/anchored
rl:                                 # every run: the pipeline's finetune recipe, then these
  select.max_ratio: 1.2             # the exported weights: the best style-val check within 1.2x normal-val minADE
  select.test_figures: true         # every check also records the test figures (the frontier's points)
rows:                               # in the order they run (the main comparison first); the SL and DPO anchors span
                                    # 0.01-0.4: at 0.4 and 4 SL barely left the pretrained planner on validation
  rl_a04: {name: DPGRPO alpha 0.4, objective: grpo, set: {grpo.alpha: 0.4}}
  sl_1e4_w004: {name: anchored SL lr 1e-4 w 0.04, objective: sl, set: {offline.steps: 80, offline.anchor_scenes: 16, offline.anchor_weight: 0.04}}
  sl_1e4_w001: {name: anchored SL lr 1e-4 w 0.01, objective: sl, set: {offline.steps: 80, offline.anchor_scenes: 16, offline.anchor_weight: 0.01}}
  sl_1e4_w04: {name: anchored SL lr 1e-4 w 0.4, objective: sl, set: {offline.steps: 80, offline.anchor_scenes: 16, offline.anchor_weight: 0.4}}
  sl_3e4_w004: {name: anchored SL lr 3e-4 w 0.04, objective: sl, set: {offline.steps: 80, train.lr: 3.0e-4, offline.anchor_scenes: 16, offline.anchor_weight: 0.04}}
  sl_3e4_w001: {name: anchored SL lr 3e-4 w 0.01, objective: sl, set: {offline.steps: 80, train.lr: 3.0e-4, offline.anchor_scenes: 16, offline.anchor_weight: 0.01}}
  sl_3e4_w04: {name: anchored SL lr 3e-4 w 0.4, objective: sl, set: {offline.steps: 80, train.lr: 3.0e-4, offline.anchor_scenes: 16, offline.anchor_weight: 0.4}}
  ppo: {name: PPO, objective: ppo}
  dpo_w004: {name: anchored DPO w 0.04, objective: dpo, set: {offline.steps: 80, offline.anchor_scenes: 16, offline.anchor_weight: 0.04}}
  dpo_w04: {name: anchored DPO w 0.4, objective: dpo, set: {offline.steps: 80, offline.anchor_scenes: 16, offline.anchor_weight: 0.4}}
  rl_a10: {name: DPGRPO alpha 1.0, objective: grpo, set: {grpo.alpha: 1.0}}
  rl_a02: {name: DPGRPO alpha 0.2, objective: grpo, set: {grpo.alpha: 0.2}}
ablations: {}
frontier:
  bounds: [1.2, 1.5]                # normal-future retention bounds of the table (validation chooses; test reports)
  families:
    DPGRPO: [rl_a02, rl_a04, rl_a10]
    anchored SL: [sl_1e4_w001, sl_1e4_w004, sl_1e4_w04, sl_3e4_w001, sl_3e4_w004, sl_3e4_w04]
    PPO: [ppo]
    anchored DPO: [dpo_w004, dpo_w04]
  versus: [DPGRPO, anchored SL]     # the verdict: does the first beat the second by more than both half-widths
  direct: [rl_a04, sl_1e4_w004]     # the direct judgment: these rows' exported planners on the same scenes (fixed
                                    # before the runs: the pipeline's alpha, the middle of the SL grid)
closed_loop:
  rows: []                          # the closed-loop tables are the closed-loop experiment's (results.yaml)
  safety_select: []
  seeds: {}
  suite_rows: null
  episode_seeds: test
  episodes: 0
  duration_s: 20.0
  suites: []
dpo_beta_sweep: null
evaluate:
  k: 8
  max_scenes: 150                   # test scenes per split (the direct judgment's per run)
