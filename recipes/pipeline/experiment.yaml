# The paper's comparisons and ablations on our data (issue: objectives and pipeline).
#   python recipes/pipeline/experiment.py [key=value ...]
# Every style points at a finished pipeline folder (`trajhf-rl pipeline --style S --out DIR`): its
# pretrained planner, D_p, reward model (the RL reward) and judge reward model (another seed and
# split) are reused; only finetuning and evaluation run here. Results: OUT/results.json and
# OUT/results.md (and the Markdown copied to `docs`), plots under `figures`. Runs resume.
styles:
  aggressive: runs/pipeline-aggressive
  defensive: runs/pipeline-defensive
out: runs/experiments
docs: null                          # e.g. docs/results.md: where the Markdown report is copied
figures: null                       # e.g. docs/figures/experiments (default: OUT/figures)
seeds: 3
workers: 2                          # finetune/evaluation processes (one torch thread each)
rows: [sl, grpo, ppo, dpo]          # Table 2 rows besides w/o FT
rl:                                 # the RL (DPGRPO) row; also the base of the ablations
  lr: 1.0e-4
  alpha: 1.0
  refresh_steps: 50
  iterations: 80
common:                             # every finetune run (any recipes/finetune key)
  grpo.num_scenes: 16
  grpo.group_size: 8
  offline.steps: 200
  ppo.kl_coef: 0.1
  dpo.beta: 50.0
alpha_ablation:                     # BC weight, on one style (the RL row supplies rl.alpha)
  style: aggressive
  values: [1.0, 0.5, 0.1, 0.01, 0.001]
scale_ablation:                     # share of D_p (the RL row supplies 1.0)
  style: aggressive
  fractions: [0.1, 0.5, 1.0]
dpo_beta_sweep:                     # Diffusion-DPO beta, one seed
  style: aggressive
  values: [5.0, 50.0, 500.0, 5000.0]
evaluate:
  k: 8
  max_scenes: 200                   # test scenes per split
