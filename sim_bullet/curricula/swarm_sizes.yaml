name: swarm_sizes
description: >
  The default curriculum's phases plus free formation with 3 and with 12 drones, so that one policy
  trains on the swarm sizes its model card evaluates it on (3, 6 and 12). Every phase keeps 5 neighbour
  slots (the 6-drone observation), so the phases share one observation spec; meant for `mixed: true`,
  where every phase trains at once.
phases:
  - name: formation
    scenario: formation
    min_steps: 200000
    promote_when: {formation_success: 0.9, intra_swarm_collisions: 0.0}
  - name: formation_3
    scenario: formation
    set: {swarm.drones: 3, observation.neighbour_slots: 5}
    min_steps: 200000
    promote_when: {formation_success: 0.9, intra_swarm_collisions: 0.0}
  - name: formation_12
    scenario: formation
    set: {swarm.drones: 12, observation.neighbour_slots: 5}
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
