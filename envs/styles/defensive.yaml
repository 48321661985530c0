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
finetune:                         # the DPGRPO settings measured for this style (docs/results.md, the alpha sweep):
                                  # 0.1 moves the style most; no alpha holds the normal split within 1.5x while
                                  # moving the EM plan by 20 % (the defensive reward model is the weaker one)
  alpha: 0.1
