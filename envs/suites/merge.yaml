# highway-env's merge scenario: a main road with an on-ramp joining it.
name: merge
env_id: merge-v0
config: {}
simulation_frequency: 10
warmup_s: 3.0
scene_stride_s: 3.0
scenes_per_episode: 2
prune: {behind: 60.0, ahead: 200.0}
end_in_view_m: 90.0   # a closed-loop episode (and a profile's run on it) ends when the road's end comes within
                      # 90 m ahead of the ego's front: the farthest a scene's lanes reach, so past it the
                      # planner would plan toward a road it is not shown (docs/closed_loop.md)
