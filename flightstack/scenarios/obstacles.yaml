name: obstacles
description: >
  A cluttered arena: random cylinders and boxes between the spawn region on the west side and the
  goal on the east side.
seed: 0
profile: cf21
areas: 1
episode_s: 40.0
physics: {rate_hz: 240, policy_rate_hz: 48, ground_effect: true, drag: true, downwash: true}
sensors: {noise: true, rays: true, ray_max_range_m: 2.0}
arena:
  size_m: [10.0, 6.0]
  height_m: 2.5
  boundary: true
  obstacles: {count: 14, kinds: [cylinder, box], size_m: [0.1, 0.3], height_m: 2.5, clearance_m: 0.6, min_gap_m: 0.5}
swarm:
  drones: 6
  spawn: {center_m: [-3.8, 0.0], size_m: [1.4, 2.0], altitude_m: 1.0, min_separation_m: 0.4}
  zones: {too_close_m: 0.15, good_inner_m: 0.3, good_outer_m: 0.6, sense_m: 2.0}
mission:
  waypoints_m: [[0.0, 0.0, 1.0], [4.0, 0.0, 1.0]]
  speed_m_s: 0.5
leader: {enabled: true, speed_m_s: 0.25, waypoints: mission}
rewards: {leader_group: 20.0}  # the good region "around the leader" (docs/reward-design.md, Leader group)
