name: demo
description: >
  The main job's mission: the swarm follows its leader from the west through a 2.4 m long, 0.5 m wide
  alley; the leader's motors cut out once it is through, a follower takes over and flies the remaining
  waypoints. Used by `flightstack demo` (SITL vehicles, one onboard process per drone) and by evaluation.
  Six drones: the classical baseline loses followers at the alley's mouth (two drones arriving side by
  side); the trained policy (policies/swarm-v3) files through.
seed: 0
profile: cf21
areas: 1
episode_s: 60.0
physics: {rate_hz: 240, policy_rate_hz: 48, ground_effect: true, drag: true, downwash: true}
sensors: {noise: true, rays: true, ray_max_range_m: 2.0}
arena:
  size_m: [10.0, 5.0]
  height_m: 2.5
  boundary: true
  alleys:
    - {center_m: [0.0, 0.0], gap_m: 0.5, length_m: 2.4, wall_thickness_m: 0.05, block_sides: true}
swarm:
  drones: 6
  spawn: {center_m: [-3.6, 0.0], size_m: [1.6, 2.4], altitude_m: 1.0, min_separation_m: 0.45}
  zones: {too_close_m: 0.15, good_inner_m: 0.3, good_outer_m: 0.6, sense_m: 2.0}
mission:
  waypoints_m: [[-1.6, 0.0, 1.0], [1.6, 0.0, 1.0], [3.6, 0.0, 1.0], [3.6, 1.2, 1.0]]
  speed_m_s: 0.5
leader: {enabled: true, speed_m_s: 0.25, waypoints: mission, timeout_s: 0.5}
events: {leader_failure_s: [24.0, 26.0]}
rewards: {leader_group: 20.0}  # the good region "around the leader" (docs/reward-design.md, Leader group)
