# Scenario suite: which highway-env scenario, its traffic, and how scenes are cut from episodes.
name: highway
env_id: highway-v0
config:                      # passed to highway-env (see its docs for every field)
  lanes_count: 4
  vehicles_count: 40
  vehicles_density: 1.0
  duration: 40
simulation_frequency: 10     # Hz; scenes are sampled from these frames at 2 Hz
warmup_s: 3.0                # seconds simulated before the first scene (>= 2 s of history)
scene_stride_s: 2.0          # seconds between scenes cut from one episode (split is by episode)
scenes_per_episode: 4
prune: {behind: 50.0, ahead: 150.0}   # drop vehicles outside this x-window around the ego [m]
