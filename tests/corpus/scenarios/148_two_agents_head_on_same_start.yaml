# A formation that must reorder itself head-on: the APF alone lets two QUAVs collide.
#
# Not from the paper. The follower starts 2 m ahead of the leader (0.2 m to the side of
# the line to the goal),
# but its slot is 2 m behind it: consensus drives it straight back through the leader.
# The inter-QUAV repulsion (section 5.2) is made weak (k_rep = 1e-7 instead of the
# paper's 0.0002): its barrier at 2 R_S is then thinner than one step of the closing
# motion, and the APF alone lets the two QUAVs pass through each other, with `--filter
# none` and with the paper's `clamp` (which, limited to 1 m/s^2, cannot brake the
# follower either). The QP filter keeps them at least 2 R_S apart. All other gains and
# limits are the paper's (section 7).
name: head_on_swap
description: The follower's slot is behind the leader, the follower starts ahead of it.

agents:
  - {name: F1, role: follower, initial_position: [2.0, 0.2, 0.0], offset: [-2, 0, 0]}
  - {name: L,  role: leader,   initial_position: [2.0, 0.2, 0.0], offset: [0, 0, 0]}

topology:
  edges: [[F1, L]]

goal: [12, 0, 0]

obstacles: []

limits:
  v_max: [3, 3, 3]
  a_max: [1, 1, 1]
  R_S: 0.25
  R_C: 3.5
  range_pairs: all

planner:
  kind: paper
  protocol: 26
  apf: improved
  segmentation: false
  alpha: 0.5
  gamma: 4
  beta: 4
  tau: 0.01
  k_att: 2
  k_rep: 1.0e-7         # weak on purpose (the paper: 0.0002), see the header
  d0: 2
  d_max: 1
  v_min: 0.01
  lambda: 0.05
  subgoal_tolerance: 0.5
  repel_agents: true
  seed: 0

simulation:
  dt: 0.001
  t_max: 6
  goal_tolerance: 0.1
  stop_at_arrival: true

filter:
  kind: qp
