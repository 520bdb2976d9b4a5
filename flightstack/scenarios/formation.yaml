name: formation
description: >
  Phase 1 of the design's curriculum (docs/reward-design.md, Curriculum): drones spawn at random in an
  open arena with a few obstacles and no leader; the swarm has to form.
seed: 0
profile: cf21
areas: 1
episode_s: 30.0
physics: {rate_hz: 240, policy_rate_hz: 48, ground_effect: true, drag: true, downwash: true}
sensors: {noise: true, rays: true, ray_max_range_m: 2.0}
arena:
  size_m: [6.0, 6.0]
  height_m: 2.5
  boundary: true
  obstacles: {count: 3, kinds: [cylinder, box], size_m: [0.1, 0.25], height_m: 2.5, clearance_m: 0.4}
swarm:
  drones: 6
  spawn: {center_m: [0.0, 0.0], size_m: [4.0, 4.0], altitude_m: 1.0, min_separation_m: 0.5}
  zones: {too_close_m: 0.15, good_inner_m: 0.3, good_outer_m: 0.6, sense_m: 2.0}
