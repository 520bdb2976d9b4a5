name: waypoints
description: >
  Phase 2 of the design's curriculum (docs/reward-design.md, Curriculum): a scripted leader flies
  random waypoints across an open arena and the followers keep formation around it.
seed: 0
areas: 1
episode_s: 40.0
physics: {rate_hz: 240, policy_rate_hz: 48, ground_effect: true, drag: true, downwash: true}
sensors: {noise: true, rays: true, ray_max_range_m: 2.0}
arena:
  size_m: [8.0, 8.0]
  height_m: 2.5
  boundary: true
swarm:
  drones: 6
  spawn: {center_m: [0.0, 0.0], size_m: [2.0, 2.0], altitude_m: 1.0, min_separation_m: 0.45}
  zones: {too_close_m: 0.15, good_inner_m: 0.3, good_outer_m: 0.6, sense_m: 2.0}
leader: {enabled: true, speed_m_s: 0.3, waypoints: random, random_count: 3, margin_m: 1.2}
rewards: {leader_group: 20.0}  # the good region "around the leader" (docs/reward-design.md, Leader group)
