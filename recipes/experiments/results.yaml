# The paper's comparisons and ablations on our data.
#   python recipes/experiments/results.py [key=value ...]
# Every style points at a finished pipeline folder (`trajhf-rl pipeline --style S --out DIR`): its
# pretrained planner, D_p (RL's half, dp_rl, when the pipeline split it), reward model (the RL reward)
# and judge reward model (another seed and split) are reused; only finetuning and evaluation run here.
# Results: OUT/results.json and OUT/results.md (and the Markdown copied to `docs`), plots under
# `figures`. Runs resume; a job whose arguments changed runs again.
styles:
  aggressive: runs/pipeline-aggressive
  defensive: runs/pipeline-defensive
out: runs/experiments
docs: null                          # e.g. docs/results/experiment.md: where the Markdown report is copied
figures: null                       # e.g. docs/figures/experiments (default: OUT/figures)
seeds: 3                            # rows and ablations may use fewer (their `seeds`): the 2-core CPU's budget
workers: 2                          # finetune/evaluation processes (one torch thread each)
run_styles: null                    # the styles this invocation runs (null: all); the others are read from
                                    # their records (same code and config), e.g. one style per session
records: null                       # e.g. docs/results/records/experiment: each run style's raw results
                                    # (STYLE.json: evaluations, closed loop, reward-model lines, run times)
rl: {}                              # every finetune run: the pipeline's finetune recipe (the finetune section of
                                    # trajhf_rl/configs/pipeline.yaml, with its checkpoint selection and RL alone),
                                    # then these overrides (any finetune key), then a style file's `finetune` section
                                    # (envs/styles: what was measured for that style) for the DPGRPO rows, and a
                                    # row's or point's `set` last
rows:                               # the comparison rows besides w/o FT: name, objective, overrides of `rl`
                                    # (optional `seeds: N` / `styles: [...]`: a row run on fewer; `last_of: ROW`:
                                    # that row's runs, their last iterate instead of the selected weights)
  rl_alone: {name: RL alone, objective: grpo}
  rl_refresh: {name: RL + refresh, objective: grpo, set: {refresh.steps: 50}}
  refresh_only: {name: refresh only, objective: grpo, set: {online.iterations: 0, refresh.steps: 50}}
  sl: {name: SL, objective: sl, set: {offline.steps: 80}}        # RL alone's gradient steps and lr
  sl_refresh: {name: SL (refresh budget), objective: sl, set: {offline.steps: 50, offline.batch_size: 64, train.lr: 5.0e-5}}
                                    # the refresh's steps, batch and lr (refresh only's budget, with the selection)
  ppo: {name: PPO, objective: ppo}
  dpo: {name: DPO, objective: dpo, set: {offline.steps: 80}}
  # without the selection: the last iterate of the same runs (their last_model/), no run of their own
  rl_safety: {name: RL alone + safety terms (D_p), objective: grpo, set: {safety.collision: 2.0, safety.ttc: 1.0, safety.drivable_area: 1.0}}
  rl_rounds: {name: RL alone + safety rounds (2), after: rl_alone}   # closed-loop hardening of each rl_alone run
                                    # (docs/safety.md): `rounds:` {rounds, episodes, keep_passing, share} overrides
                                    # the defaults 2, 100, 0.15, 0.5; the pipeline's default finetune
  rl_last: {name: RL alone (last iterate), last_of: rl_alone}
  sl_last: {name: SL (last step), last_of: sl}
  ppo_last: {name: PPO (last iterate), last_of: ppo}
  dpo_last: {name: DPO (last step), last_of: dpo}
ablations:                          # each point: the base row with these overrides (a point equal to the base, or to
                                    # another row, is that row's job); `seeds: N` runs it on the first N seeds only
  alpha:
    title: regulariser weight alpha
    base: rl_alone
    plot: alpha (KL weight)          # numeric points: a plot of the style split and the normal split against alpha
    logx: true
    seeds: 1
    points: {"0.1": {grpo.alpha: 0.1}, "0.2": {grpo.alpha: 0.2}, "0.4": {grpo.alpha: 0.4}, "1.0": {grpo.alpha: 1.0}}
  reward_form:
    title: reward form
    base: rl_alone
    styles: [aggressive]
    seeds: 1
    points: {sigmoid: {reward_form: sigmoid}, raw: {reward_form: raw}, peak: {reward_form: peak}}
  reward_on:
    title: reward on
    base: rl_alone
    styles: [aggressive]
    seeds: 1
    points: {mean: {online.reward_on: mean}, sample: {online.reward_on: sample}}
  std_floor:
    title: group std floor
    base: rl_alone
    styles: [aggressive]
    seeds: 1
    points: {"0.05": {grpo.adv_std_floor: 0.05}, "0": {grpo.adv_std_floor: 0.0}}
  regularizer:
    title: regulariser
    base: rl_alone
    styles: [aggressive]
    seeds: 1
    points:
      kl: {grpo.regularizer: kl}
      bc: {grpo.regularizer: bc}
  mixed_batch:
    title: regulariser batch
    base: rl_alone
    styles: [aggressive]
    seeds: 1
    points: {"D_p + 16 normal": {grpo.regularizer_scenes: 16}, "D_p only": {grpo.regularizer_scenes: 0}}
  data_scale:
    title: data scale (share of D_p)
    base: rl_alone
    styles: [aggressive]
    seeds: 1
    plot: share of D_p (RL scenes and the reward model's pairs)
    points:                         # RL's half of D_p subset (data_fraction) and the reward model retrained on the
                                    # same share of its half (retrain_reward_model: the pipeline's reward-model
                                    # settings with these keys; 1.0 is the pipeline's own reward model)
      "0.25": {data_fraction: 0.25, retrain_reward_model: {data_fraction: 0.25}}
      "0.5": {data_fraction: 0.5, retrain_reward_model: {data_fraction: 0.5}}
      "1.0": {}
  settings:                         # the pipeline's finetune settings one at a time from the defaults (docs/pipeline.md)
    title: "settings sweep: one finetune setting at a time from the defaults"
    base: rl_alone
    seeds: 1
    points:
      default: {}
      lr 3e-4: {train.lr: 3.0e-4}
      no lr warm-up: {online.lr_warmup: 0}
      policy gradient on all 10 steps: {grpo.rl_steps: null}
      160 iterations: {online.iterations: 160}
      with the 50-step refresh: {refresh.steps: 50}   # the `RL + refresh` row's seed-0 runs
  paper:
    title: the paper's DPGRPO
    base: rl_alone
    styles: [aggressive]
    seeds: 1
    points:
      ours: {}
      paper: {grpo.regularizer: bc, grpo.alpha: 0.1, grpo.regularizer_scenes: 0, online.reward_on: sample,
              reward_form: raw, grpo.adv_std_floor: 0.0, grpo.rl_steps: null}
closed_loop:                        # the rows' planners driven in closed loop, every seed, beside w/o FT, with the
                                    # style oracle toward the target (docs/closed_loop.md); rows: [] skips it
  rows: [rl_alone, rl_safety, rl_rounds, sl, ppo, dpo]   # those of these rows the experiment runs (a last_of row
                                    # drives its last iterate)
  safety_select: [wo_ft, rl_rounds]   # these rows drive again with safety selection of their samples
                                    # (wo_ft: the pretrained planner; docs/safety.md)
  fallback: []                      # these rows drive again with safety selection and its braking fallback, against
                                    # w/o FT with the same (added; docs/safety.md)
  seeds: {sl: 1, ppo: 1, dpo: 1}    # a row driven on its first N seeds only (the 2-core CPU's budget); others: all
  suite_rows: null                  # e.g. {merge: [rl_rounds]}: a suite that drives only these rows (and w/o FT)
  episode_seeds: test               # test: the seeds no setting was chosen on (500000 ..) | tuning (0 ..)
  episodes: 50                      # per planner (about 1.2 min per planner on 2 workers)
  duration_s: 20.0
  suites: [highway]                 # highway | highway-dense | merge (envs/suites)
dpo_beta_sweep: null                # e.g. {style: aggressive, values: [5.0, 50.0, 500.0]}: Diffusion-DPO beta, one seed
evaluate:
  k: 8
  max_scenes: 150                   # test scenes per split
