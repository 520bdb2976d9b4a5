name: default
description: >
  The design's two-phase curriculum (free formation, then waypoint navigation behind a leader),
  extended with the harder scenarios. A phase is left once every threshold holds on the evaluation
  episodes run after at least min_steps of training in it.
phases:
  - name: formation
    scenario: formation
    min_steps: 200000
    promote_when: {formation_success: 0.9, intra_swarm_collisions: 0.0}
  - name: waypoints
    scenario: waypoints
    min_steps: 200000
    promote_when: {formation_success: 0.9, followers_in_good_region_fraction: 0.85}
  - name: obstacles
    scenario: obstacles
    min_steps: 200000
    promote_when: {formation_success: 0.8, drones_lost_fraction: 0.05}
  - name: narrow_alley
    scenario: narrow_alley
    min_steps: 200000
    promote_when: {alley_passage_fraction: 0.9, intra_swarm_collisions: 0.0}
  - name: leader_failure
    scenario: leader_failure
    min_steps: 200000
    promote_when: {mission_completed: 0.9}
