# Driving-style profile: the parameters of the IDM (longitudinal) and MOBIL (lateral) models
# that drive the ego vehicle. Copy this file under a new name to add a style.
name: normal
description: Average driving; highway-env's default IDM/MOBIL behaviour at a moderate speed.
idm:
  target_speed: 25.0        # desired speed v0 [m/s]
  time_wanted: 1.5          # desired time headway T [s]
  distance_wanted: 10.0     # minimum (jam) gap s0, incl. a vehicle length [m]
  acc_max: 6.0              # hard acceleration limit [m/s^2]
  comfort_acc_max: 3.0      # maximum acceleration a [m/s^2]
  comfort_acc_min: -5.0     # comfortable deceleration -b [m/s^2]
  delta: 4.0                # velocity exponent
mobil:
  politeness: 0.2           # weight of the other drivers' acceleration change p
  lane_change_min_acc_gain: 0.2       # acceleration threshold a_th [m/s^2]
  lane_change_max_braking_imposed: 2.0  # safe deceleration b_safe [m/s^2]
  lane_change_delay: 1.0    # minimum time between lane-change decisions [s]
