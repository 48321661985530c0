# Does RL earn its place on recorded driving? anchored.yaml's comparison (w/o FT, DPGRPO at three alphas,
# anchored SL, PPO) on the NGSIM pipeline of each style (both NGSIM folders, `trajhf-rl pipeline
# source=commonroad`), 3 seeds; mean and best-of-K figures on the style test split (D_p's own, never trained
# on) and on the normal-driving test split (docs/objectives.md, "Anchored offline objectives").
#   trajhf-rl pipeline --style aggressive --out runs/anchored/ngsim/pipeline-aggressive source=commonroad until=judge_model
#   python recipes/experiments/results.py --config recipes/experiments/anchored_ngsim.yaml [key=value ...]
styles:                             # one NGSIM pipeline per style (the recordings are the data; a fresh instance
                                    # is another seed of the same recordings)
  aggressive@ngsim: {folder: runs/anchored/ngsim/pipeline-aggressive, style: aggressive, source: ngsim}
  defensive@ngsim: {folder: runs/anchored/ngsim/pipeline-defensive, style: defensive, source: ngsim}
out: runs/anchored/ngsim/experiment
docs: null                          # e.g. docs/results/anchored_ngsim.md
figures: null                       # e.g. docs/figures/anchored_ngsim
seeds: 3
workers: 2
run_styles: null                    # e.g. [aggressive@ngsim]: one session's share; the others from records
records: null                       # e.g. docs/results/records/anchored_ngsim
rl:                                 # every run: the pipeline's finetune recipe, then these
  select.max_ratio: 1.2             # the exported weights: the best style-val check within 1.2x normal-val minADE
  select.test_figures: true         # every check also records the test figures (the frontier's points)
rows:                               # anchored.yaml's rows without the SL and DPO points whose validation choice kept
                                    # the pretrained weights in every generated aggressive run (the CPU's budget)
  rl_a04: {name: DPGRPO alpha 0.4, objective: grpo, set: {grpo.alpha: 0.4}}
  sl_1e4_w004: {name: anchored SL lr 1e-4 w 0.04, objective: sl, set: {offline.steps: 80, offline.anchor_scenes: 16, offline.anchor_weight: 0.04}}
  sl_1e4_w04: {name: anchored SL lr 1e-4 w 0.4, objective: sl, set: {offline.steps: 80, offline.anchor_scenes: 16, offline.anchor_weight: 0.4}}
  sl_3e4_w04: {name: anchored SL lr 3e-4 w 0.4, objective: sl, set: {offline.steps: 80, train.lr: 3.0e-4, offline.anchor_scenes: 16, offline.anchor_weight: 0.4}}
  ppo: {name: PPO, objective: ppo}
  rl_a10: {name: DPGRPO alpha 1.0, objective: grpo, set: {grpo.alpha: 1.0}}
  rl_a02: {name: DPGRPO alpha 0.2, objective: grpo, set: {grpo.alpha: 0.2}}
ablations: {}
frontier:
  bounds: [1.2, 1.5]                # normal-driving retention bounds of the table (validation chooses; test reports)
  families:
    DPGRPO: [rl_a02, rl_a04, rl_a10]
    anchored SL: [sl_1e4_w004, sl_1e4_w04, sl_3e4_w04]
    PPO: [ppo]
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
