# The main job's preset (scripts/main.sh): the whole pipeline, every stage, at a budget that fits about
# 10 minutes on a 2-core CPU with a fresh install. Smaller data, fewer pretraining steps and epochs, one
# safety round on fewer episodes; the results log names the preset of each figure it holds.
data:
  mixture_scenes: 2000
  style_scenes: 1200
  normal_scenes: 1000
pretrain:
  steps: 1500
  eval: {every: 750}
reward_model:
  epochs: 10
judge_model:
  epochs: 8
finetune:
  iterations: 60
safety_rounds:
  rounds: 1
  episodes: 50
closed_loop:
  episodes: 6
evaluate:
  max_scenes: 150
