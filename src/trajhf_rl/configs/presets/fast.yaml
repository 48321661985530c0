# The main job's preset (scripts/main.sh): every stage of the pipeline at a budget meant for about 10
# minutes on a 2-core CPU with a fresh install: smaller data, fewer pretraining steps, epochs and RL
# iterations, one safety round on fewer episodes, a short closed-loop table. The results log names the
# preset of each figure it holds; the full recipe is `preset=full` (the pipeline config's defaults).
data:
  mixture_scenes: 1200
  style_scenes: 800
  normal_scenes: 480
pretrain:
  steps: 1000
  eval: {every: 500}
reward_model:
  epochs: 8
judge_model:
  epochs: 5
finetune:
  iterations: 40
safety_rounds:
  rounds: 1
  episodes: 16
closed_loop:
  episodes: 4
evaluate:
  max_scenes: 100
