# Vertical cylinders: the paper's four QUAVs and planner (Table 2 values) fly through a
# small forest of poles. Not in the paper; a scenario for the shapes of issue #6.
#
# Choices:
# * The leader flies from (2, 2, 0) towards (14, 14, 3). Seven vertical cylinders
#   (radius 0.2-0.35 m, 3-4 m tall, centres at mid-height) stand near that line, spaced so
#   that gaps are 1.5-2.5 m: the 2.8 m wide formation must give way, a single QUAV fits.
# * Segmentation works on the cylinders' enclosing spheres (sqrt(r^2 + (h/2)^2), about
#   1.5-2 m: larger than the poles, so the sub-goals detour widely); the repulsion, the QP
#   filter and the audit use the exact cylinders. planner.segmentation: false would fly
#   straight at the forest on the repulsion and the filter alone.
# * t_max = 6 s, dt = 5 ms (a test flies it in seconds): the forest is entered after about 2.5 s at a_max = 1 m/s^2 per axis.
name: cylinder_forest
description: >
  Four QUAVs (Table 2's formation and planner) fly into a forest of vertical cylinders.

agents:
  # Table 2's agents and formation (see eleven_spheres.yaml).
  - {name: F1, role: follower, initial_position: [1, 2, 1],   offset: [-2, 0, 0]}
  - {name: F2, role: follower, initial_position: [1, 1, 0.7], offset: [-1, -1, 0]}
  - {name: F3, role: follower, initial_position: [2, 1, 0.3], offset: [0, -2, 0]}
  - {name: L,  role: leader,   initial_position: [2, 2, 0],   offset: [0, 0, 0]}

topology:
  # ASSUMPTION as in eleven_spheres.yaml: followers in a line, each linked to the leader.
  edges: [[F1, F2], [F2, F3], [F1, L], [F2, L], [F3, L]]

goal: [14, 14, 3]

obstacles:
  # vertical axis along z; center = midpoint of the axis; radius, height in m
  - {type: cylinder, name: pole1, center: [5.0, 5.6, 1.5], radius: 0.3,  height: 3.0}
  - {type: cylinder, name: pole2, center: [6.2, 4.2, 1.5], radius: 0.25, height: 3.0}
  - {type: cylinder, name: pole3, center: [4.0, 7.4, 2.0], radius: 0.35, height: 4.0}
  - {type: cylinder, name: pole4, center: [7.4, 7.0, 2.0], radius: 0.2,  height: 4.0}
  - {type: cylinder, name: pole5, center: [8.0, 9.2, 1.5], radius: 0.3,  height: 3.0}
  - {type: cylinder, name: pole6, center: [9.4, 7.8, 2.0], radius: 0.25, height: 4.0}
  - {type: cylinder, name: pole7, center: [6.0, 8.8, 1.5], radius: 0.2,  height: 3.0}

limits:
  v_max: [3, 3, 3]      # m/s per axis (3 sqrt(3) m/s in all)
  a_max: [1, 1, 1]      # m/s^2 per axis
  R_S: 0.25             # m; QUAVs keep 2 R_S = 0.5 m apart
  R_C: 3.5              # m
  range_pairs: all      # the paper: "the distance between any two QUAVs" < R_C

planner:
  kind: paper
  protocol: 26
  apf: improved
  segmentation: true
  alpha: 0.5
  gamma: 4
  # ASSUMPTION: beta is protocol (5)'s gain, not given for the simulations; used only
  # when protocol: 5, set equal to gamma (the role gamma plays in (26)).
  beta: 4
  tau: 0.01             # s, equal communication and input delay
  k_att: 2
  k_rep: 0.0002
  d0: 2                 # m, attraction threshold of (12)
  d_max: 1              # m, obstacle influence distance of (14); measured from the
                        # surface of the obstacle inflated by R_S (see planners/apf.py)
  # ASSUMPTION: v_min and lambda of (19) are not given. A small threshold and amplitude:
  v_min: 0.01           # m/s
  lambda: 0.05          # m/s
  # ASSUMPTION: section 5.4 does not say when the leader "reaches" a sub-goal; the
  # sub-goal lies on the inflated sphere, where the repulsion is large, so "within 0.5 m".
  subgoal_tolerance: 0.5   # m
  subgoal_clearance: 0.0   # m added to R for the sub-goal sphere (paper: r_c = R)
  repel_agents: true    # section 5.2: QUAVs treat each other as dynamic obstacles
  follower_attraction: true  # F_i of (26) = attraction + repulsion (see the header)
  seed: 0

simulation:
  dt: 0.005             # s; ASSUMPTION: 5 ms instead of the paper's 1 ms, so that a test flies it in seconds
                        # (tau = 0.01 s is still a whole number of periods, 2)
  t_max: 6              # s: short, the obstacles are met in the first seconds
  goal_tolerance: 0.1
  stop_at_arrival: true # "the end of the mission is signaled when the leader reaches the target"

filter:
  kind: qp              # the safety filter; --filter clamp gives the paper's own (20)-(21)
  clamp_reading: physical

