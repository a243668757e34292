# Rotated boxes: the paper's four QUAVs and planner (Table 2 values) fly into a corridor of
# boxes instead of through spheres. Not in the paper; a scenario for the shapes of issue #6.
#
# Choices:
# * The leader flies from (2, 2, 0) towards (14, 14, 3), along the diagonal of the x-y plane.
#   Two walls of three boxes each line that diagonal 2 m to either side (yaw 45 deg puts
#   a box's long axis along the flight; some have roll or pitch as well), so the corridor
#   is 3.6 m wide between the wall faces; F1 and F3 fly 1.41 m to either side of the
#   leader, 0.14 m beyond R_S from the walls if the formation holds.
# * A small crate tumbling in every axis (rpy all non-zero) sits on the leader's line at
#   (7.5, 7.5, 1.4): the leader's detour pushes a follower towards a wall.
# * planner.segmentation: false. Segmentation works on enclosing spheres, and a wall's
#   (half its diagonal, 1.8 m, + R_S) reaches across the corridor: the walls' spheres
#   overlap and merge into one sphere around the whole corridor, whose sub-goal sends the
#   formation around the outside. Without it the leader flies down the corridor on the
#   attraction and the repulsion from the exact boxes, and the QP filter keeps the exact
#   boxes R_S away.
# * t_max = 6 s, dt = 5 ms (a test flies it in seconds): the formation reaches the crate after about 3 s at a_max = 1 m/s^2 per
#   axis; the run stops before the goal (the point is the obstacles, not the arrival).
name: box_corridor
description: >
  Four QUAVs (Table 2's formation and planner) fly into a corridor lined by rotated boxes
  with a tumbling crate inside it.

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
  # size = full edge lengths (m); rpy = (roll, pitch, yaw) in rad, R = Rz(yaw) Ry(pitch) Rx(roll)
  - {type: box, name: left1,  center: [2.79, 5.61, 1.0],  size: [2.0, 0.4, 3.0], rpy: [0.0, 0.0, 0.785398]}
  - {type: box, name: left2,  center: [4.99, 7.81, 1.2],  size: [2.0, 0.4, 3.0], rpy: [0.15, 0.0, 0.785398]}
  - {type: box, name: left3,  center: [7.19, 10.01, 1.4], size: [2.0, 0.4, 3.0], rpy: [0.0, 0.1, 0.785398]}
  - {type: box, name: right1, center: [5.61, 2.79, 1.0],  size: [2.0, 0.4, 3.0], rpy: [0.0, 0.0, 0.785398]}
  - {type: box, name: right2, center: [7.81, 4.99, 1.2],  size: [2.0, 0.4, 3.0], rpy: [-0.15, 0.0, 0.785398]}
  - {type: box, name: right3, center: [10.01, 7.19, 1.4], size: [2.0, 0.4, 3.0], rpy: [0.0, -0.1, 0.785398]}
  - {type: box, name: crate,  center: [7.5, 7.5, 1.4], size: [0.5, 0.5, 0.5], rpy: [0.4, 0.3, 0.6]}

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
  segmentation: false   # see the header: enclosing spheres of the walls would block the corridor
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

