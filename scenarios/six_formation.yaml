# Six QUAVs assemble a formation without obstacles (the paper's Table 1, Fig. 7).
#
# Values are the paper's unless a comment says ASSUMPTION. Section 7 gives the limits and
# gains once for both simulations; they are repeated here. The readings of the paper's
# equations are those of eleven_spheres.yaml: under the literal reading of the clamp
# (20)-(21) the formation assembles within about 0.7 s; under a true 1 m/s^2 limit
# (clamp_reading: physical, and the QP filter) protocol (26)'s high gain overshoots and
# the formation keeps swinging.
name: six_formation
description: >
  Table 1: five followers and a leader start on a grid at z = 0 and form the desired
  formation around the leader.

agents:
  - {name: F1, role: follower, initial_position: [2, 6, 0], offset: [-2, 0, 0]}
  - {name: F2, role: follower, initial_position: [6, 2, 0], offset: [0, -2, 0]}
  - {name: F3, role: follower, initial_position: [2, 4, 0], offset: [-4, 0, 0]}
  - {name: F4, role: follower, initial_position: [2, 2, 0], offset: [-2, -2, 0]}
  - {name: F5, role: follower, initial_position: [4, 2, 0], offset: [0, -4, 0]}
  - {name: L,  role: leader,   initial_position: [4, 4, 0], offset: [0, 0, 0]}

topology:
  # ASSUMPTION: the paper's topology figure is missing. The formation of Table 1 is
  # 5.7 m across (F3 at (-4,0,0), F5 at (0,-4,0)) and cannot keep every pair within
  # R_C = 3.5 m, so only links can: we link each agent to neighbours that are within
  # R_C both at the start and in the formation (F1-F4 and F2-F4 start 4 m apart).
  edges: [[L, F1], [L, F2], [L, F4], [F1, F3], [F2, F5], [F3, F4], [F4, F5]]

# ASSUMPTION: Table 1 is a pure assembly test (Fig. 7 shows no goal). The leader's goal
# is its own start, so it holds position while the followers assemble around it.
goal: [4, 4, 0]

obstacles: []

limits:
  v_max: [3, 3, 3]
  a_max: [1, 1, 1]
  R_S: 0.25
  R_C: 3.5
  # The paper's "any two QUAVs within R_C" cannot hold for this formation (see topology).
  range_pairs: edges

planner:
  kind: paper
  protocol: 26
  apf: improved
  segmentation: true
  alpha: 0.5
  gamma: 4
  beta: 4               # ASSUMPTION: protocol (5) only; equal to gamma
  tau: 0.01
  k_att: 2
  k_rep: 0.0002
  d0: 2
  d_max: 1
  v_min: 0.01           # ASSUMPTION (not given)
  lambda: 0.05          # ASSUMPTION (not given)
  subgoal_tolerance: 0.5
  repel_agents: true
  seed: 0

simulation:
  dt: 0.001
  t_max: 10
  goal_tolerance: 0.1
  stop_at_arrival: false   # the leader starts at its goal; the run is about assembly

filter:
  kind: qp

# What the paper reports (section 7, Fig. 7), for `safeform reproduce`: no number, only
# that the formation forms quickly and is kept, and the QUAVs keep R = 2 R_S apart.
paper_claims:
  - {variant: paper, quantity: formation_kept, equals: true, source: "Fig. 7: each QUAV quickly forms the desired formation ... and maintains it"}
  - {variant: paper, quantity: min_pair_distance, above: 0.5, source: "Section 7: the safety radius between two QUAVs is R = 2 R_S = 0.5 m"}
