# DPGRPO's parts one at a time, every point over 3 seeds (not the best one), on the first pipeline instance
# of each style: the regulariser, the normal scenes in its batch, the reward's form and what it scores, the
# group std floor, the denoising steps with the policy gradient, the supervised refresh, and the paper's form
# (docs/dpgrpo.md; the keys are those of results.yaml).
#   python recipes/experiments/results.py --config recipes/experiments/ablations.yaml [key=value ...]
styles:
  aggressive@i0: {folder: runs/anchored/i0/pipeline-aggressive, style: aggressive}
  defensive@i0: {folder: runs/anchored/i0/pipeline-defensive, style: defensive}
out: runs/anchored/experiment
docs: null                          # e.g. docs/results/ablations.md
figures: null                       # e.g. docs/figures/ablations
seeds: 3
workers: 2
run_styles: null                    # e.g. [aggressive@i0]: one session's share; the others from records
records: null                       # e.g. docs/results/records/ablations
rl:                                 # every run: the pipeline's finetune recipe, then these
  select.max_ratio: 1.2             # the exported weights: the best style-val check within 1.2x normal-val minADE
  select.test_figures: true         # every check also records the test figures (the frontier's points)
rows:
  rl_a04: {name: DPGRPO alpha 0.4, objective: grpo, set: {grpo.alpha: 0.4}}
ablations:
  dpgrpo:
    title: "DPGRPO one part at a time, from alpha 0.4 toward the paper's form"
    base: rl_a04
    points:                         # each: the base row with one setting as the paper has it (docs/dpgrpo.md)
      ours: {}
      BC regulariser: {grpo.regularizer: bc}
      D_p only in the regulariser: {grpo.regularizer_scenes: 0}
      reward of the sampled x_0: {online.reward_on: sample}
      raw reward score: {reward_form: raw}
      no group std floor: {grpo.adv_std_floor: 0.0}
      policy gradient on all 10 steps: {grpo.rl_steps: null}
      with the 50-step refresh: {refresh.steps: 50}
      the paper form alpha 0.1: {grpo.regularizer: bc, grpo.alpha: 0.1, grpo.regularizer_scenes: 0,
                                 online.reward_on: sample, reward_form: raw, grpo.adv_std_floor: 0.0, grpo.rl_steps: null}
frontier: null                      # the trade-off frontier is anchored.yaml's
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
