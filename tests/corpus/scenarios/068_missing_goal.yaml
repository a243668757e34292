name: eleven_spheres
description: 'Table 2: a leader and three followers assemble into an L-shaped formation
  and fly to (20, 20, 10) through eleven spheres of radius 0.25 m.

  '
agents:
- name: F1
  role: follower
  initial_position:
  - 1
  - 2
  - 1
  offset:
  - -2
  - 0
  - 0
- name: F2
  role: follower
  initial_position:
  - 1
  - 1
  - 0.7
  offset:
  - -1
  - -1
  - 0
- name: F3
  role: follower
  initial_position:
  - 2
  - 1
  - 0.3
  offset:
  - 0
  - -2
  - 0
- name: L
  role: leader
  initial_position:
  - 2
  - 2
  - 0
  offset:
  - 0
  - 0
  - 0
topology:
  edges:
  - - F1
    - F2
  - - F2
    - F3
  - - F1
    - L
  - - F2
    - L
  - - F3
    - L
obstacles:
- type: sphere
  center:
  - 6
  - 8
  - 3
  radius: 0.25
- type: sphere
  center:
  - 8
  - 6
  - 3
  radius: 0.25
- type: sphere
  center:
  - 9
  - 8
  - 4
  radius: 0.25
- type: sphere
  center:
  - 9
  - 10
  - 5
  radius: 0.25
- type: sphere
  center:
  - 11
  - 8
  - 5
  radius: 0.25
- type: sphere
  center:
  - 11
  - 9
  - 5
  radius: 0.25
- type: sphere
  center:
  - 11
  - 11
  - 6
  radius: 0.25
- type: sphere
  center:
  - 12
  - 11
  - 6
  radius: 0.25
- type: sphere
  center:
  - 12
  - 13
  - 7
  radius: 0.25
- type: sphere
  center:
  - 13
  - 11
  - 7
  radius: 0.25
- type: sphere
  center:
  - 13
  - 14
  - 8
  radius: 0.25
limits:
  v_max:
  - 3
  - 3
  - 3
  a_max:
  - 1
  - 1
  - 1
  R_S: 0.25
  R_C: 3.5
  range_pairs: all
planner:
  kind: paper
  protocol: 26
  apf: improved
  segmentation: true
  alpha: 0.5
  gamma: 4
  beta: 4
  tau: 0.01
  k_att: 2
  k_rep: 0.0002
  d0: 2
  d_max: 1
  v_min: 0.01
  lambda: 0.05
  subgoal_tolerance: 0.5
  subgoal_clearance: 0.0
  repel_agents: true
  follower_attraction: true
  seed: 0
simulation:
  dt: 0.001
  t_max: 25
  goal_tolerance: 0.1
  stop_at_arrival: true
filter:
  kind: qp
  clamp_reading: physical
paper_claims:
- variant: paper
  quantity: assembly_time
  about: 1.6
  source: 'Fig. 12(c): the multi-QUAVs complete the desired formation at about 1.6
    s'
- variant: paper
  quantity: arrival_time
  about: 11.3
  source: 'Fig. 12: the leader arrives at the target position at about 11.3 s'
- variant: paper
  quantity: min_obstacle_centre_distance
  above: 0.5
  source: 'Fig. 9: QUAV-obstacle centre distances always greater than 0.5 m'
- variant: paper
  quantity: min_pair_distance
  above: 0.5
  source: 'Fig. 11: any two QUAVs farther apart than the safe radius 2 R_S = 0.5 m'
- variant: paper
  quantity: max_pair_distance
  below: 3.5
  source: 'Fig. 11: any two QUAVs closer than the communication radius R_C = 3.5 m'
- variant: paper
  quantity: formation_kept
  equals: true
  source: 'Fig. 13: the multi-QUAVs form and maintain the desired formation'
- variant: traditional
  quantity: formation_kept
  equals: false
  source: 'Fig. 10: with the traditional APF the QUAVs cannot maintain the desired
    formation'
- variant: protocol4
  quantity: assembly_time
  about: 8.0
  source: 'Fig. 14: without segmentation and improved consensus, formation at about
    8 s'
- variant: protocol4
  quantity: arrival_time
  about: 12.3
  source: 'Fig. 14: ... and the leader reaches the target at about 12.3 s'
- variant: paper
  quantity: assembly_time
  earlier_than: protocol4
  source: 'Fig. 14: the finite-time protocol assembles the formation faster'
- variant: paper
  quantity: arrival_time
  earlier_than: protocol4
  source: 'Fig. 14: segmentation improves task execution efficiency (earlier arrival)'
