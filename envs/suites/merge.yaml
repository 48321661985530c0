# highway-env's merge scenario: a main road with an on-ramp joining it.
name: merge
env_id: merge-v0
config: {}
simulation_frequency: 10
warmup_s: 3.0
scene_stride_s: 3.0
scenes_per_episode: 2
prune: {behind: 60.0, ahead: 200.0}
