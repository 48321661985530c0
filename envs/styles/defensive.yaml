# Defensive: low desired speed, long headways and gaps, gentle acceleration, polite and
# reluctant lane changes.
name: defensive
description: Slow, long headways, gentle and polite, reluctant to change lanes.
idm:
  target_speed: 20.0
  time_wanted: 2.6
  distance_wanted: 14.0
  acc_max: 4.0
  comfort_acc_max: 1.5
  comfort_acc_min: -3.0
  delta: 4.0
mobil:
  politeness: 0.6
  lane_change_min_acc_gain: 0.5
  lane_change_max_braking_imposed: 1.0
  lane_change_delay: 2.0
finetune:                         # the DPGRPO settings measured for this style (docs/dpgrpo.md): with the lr
                                  # warm-up and the selection on the normal minADE within 1.5x, alpha 0.4 moved the
                                  # EM plan 31 % on 2 seeds (0.5: 20 % on one); 3 seeds in docs/results/experiment.md
  alpha: 0.4
reward_model:                     # the reward-model settings measured for this style (docs/reward_model.md):
  raw_negatives: true             # without them its reward model ranks held-out x_c above the raw planner
                                  # samples at chance (0.47), and RL alone moved the EM plan 6 %
