# A user-defined style that is not "faster or slower than normal": normal speed and headway, gentle on
# the pedals, rarely changes lane. Put the folder on TRAJHF_STYLE_PATH and name the style:
#   TRAJHF_STYLE_PATH=examples/styles trajhf-rl pipeline --style smooth
# (docs/howto.md, "Add a style").
name: smooth
description: Normal pace, gentle on the pedals, rarely changes lane.
idm:
  target_speed: 25.0
  time_wanted: 1.5
  distance_wanted: 10.0
  acc_max: 3.0
  comfort_acc_max: 0.8
  comfort_acc_min: -1.5
  delta: 4.0
mobil:
  politeness: 0.5
  lane_change_min_acc_gain: 1.0
  lane_change_max_braking_imposed: 1.0
  lane_change_delay: 3.0
mining:                       # preference scenes: the smooth future against the normal counterfactual of the
                              # same scene (recorded driving: below the recordings' P25)
  - {statistic: acc_abs, direction: lower, min_diff: 0.1}
  - {statistic: jerk, direction: lower, min_diff: 0.1}
oracle:                       # what the style oracle compares (BOE and closed loop), with its scale
  acc_abs: 0.2
  jerk: 0.3
