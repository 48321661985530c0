name: highway-dense
env_id: highway-v0
config:
  lanes_count: 3
  vehicles_count: 50
  vehicles_density: 1.6
  duration: 40
simulation_frequency: 10
warmup_s: 3.0
scene_stride_s: 2.0
scenes_per_episode: 4
prune: {behind: 50.0, ahead: 150.0}
