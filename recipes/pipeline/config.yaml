# The whole TrajHF pipeline for one driving style on generated highway data:
#   trajhf-rl pipeline --style aggressive [--out DIR] [key=value ...]
# Stages (each resumes; a finished stage is not redone): data, pretrain, mine, reward_model,
# judge_model, finetune, evaluate, report.
style: aggressive                   # aggressive | defensive | a user style in envs/styles (the target)
out: runs/pipeline-aggressive
seed: 0
until: null                         # stop after this stage (data | pretrain | mine | reward_model | judge_model | finetune)
threads: 2
source: highway                     # highway (generated) | commonroad (recorded driving, e.g. NGSIM)
commonroad_dir: ../shared/data/ngsim-commonroad   # for source=commonroad: a folder of CommonRoad XML files
data:
  setting: switch                   # switch: the paper's setting (docs/pipeline.md): the pretraining set mixes
                                    # normal driving (70 %) with scenes whose ego drives normal through the history
                                    # and aggressive / defensive after the key frame (15 % each), labels hidden; the
                                    # style split has the same normal history with the target style's future.
                                    # normal: normal driving only, the style split whole style episodes.
                                    # mixture: whole episodes of each profile (the 2 s history gives the style away)
  mixture: null                     # an explicit pretraining mixture (overrides the setting's), e.g. normal:1.0
  commonroad_pretrain: normal       # source=commonroad: pretrain on the recorded scenes no style's rules select
                                    # (normal), or on all recorded driving (all; the planner then already reads
                                    # the style from the history, and D_p barely differs from its samples)
  mixture_scenes: 3000              # pretraining set size
  style_scenes: 2000                # target-style scenes (with the normal counterfactual, for mining)
  normal_scenes: 500                # the normal test split
  workers: 2
pretrain:
  steps: 2500
mine:
  reject_below: 0.3                 # model rejection: drop scenes the planner covers (minADE@8, m)
  split: all                        # source=commonroad: which split of the recordings to mine (all: the data are few)
reward_model:
  epochs: 50                        # early stopping (patience 10) usually ends highway training within 15
  q:                                # planner samples x_raw per preference scene, by source
    highway: 3                      # the paper's q
    commonroad: 5                   # ~100 NGSIM preference scenes: 5 lifts the CV accuracy (docs/reward_model.md)
finetune:
  iterations: 80
  num_scenes: 16
  group_size: 8
  lr: 1.0e-4                        # with lr 3e-4 and alpha 0.1 the policy hacks the reward model (docs/pipeline.md)
  alpha: 1.0                        # BC weight; alpha 0.1 triples meanADE here (docs/pipeline.md)
  refresh_steps: 50                 # supervised eps-MSE refresh on D_p after RL
evaluate:
  k: 8
  max_scenes: 200                   # test scenes per split
