# A triangle mesh from a file: the paper's four QUAVs and planner (Table 2 values) meet a
# ring (a torus, non-convex) standing across their path. Not in the paper; a scenario for
# the shapes of issue #6.
#
# Choices:
# * meshes/torus.stl (made with trimesh.creation.torus(major_radius=0.8, minor_radius=0.3,
#   major_sections=16, minor_sections=8): 256 triangles, closed) is scaled by 1.5 (ring
#   radius 1.2 m, tube radius 0.45 m, hole 0.75 m: 0.5 m once inflated by R_S, too narrow
#   for the formation) and stood up across the leader's diagonal (roll 90 deg turns the
#   ring's axis from z to -y, yaw -45 deg turns it onto the flight direction), its hole
#   0.2 m off the leader's straight line.
# * planner.segmentation: false: the leader flies straight at the ring and only the
#   repulsion and the filter keep the QUAVs off it (the followers' slots, 1.41 m to either
#   side of the leader, fall right on the ring's tube). With segmentation the sub-goal on
#   the ring's enclosing sphere (radius 1.65 m + R_S) steers the formation clear of it.
# * The torus is not convex: the filter's row, linearised at the nearest point of the
#   mesh, is then only the local first-order barrier, not an exact bound; the audit checks
#   the exact mesh. Segmentation works on the enclosing sphere of its vertices.
# * A box beside the ring makes the scenario mix shapes (mesh, box, sphere).
# * t_max = 6 s, dt = 5 ms (a test flies it in seconds): the ring is met after about 2.5 s at a_max = 1 m/s^2 per axis.
name: mesh_obstacle
description: >
  Four QUAVs (Table 2's formation and planner) meet a torus-shaped ring read from an STL
  file, standing across their path, with a box and a sphere beside it.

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
  # file relative to this file's folder; vertex x lands at position + R (scale x)
  - {type: mesh, name: ring, file: ../../../scenarios/meshes/torus.stl, position: [6.5, 6.3, 1.1], rpy: [1.570796, 0.0, -0.785398], scale: 1.5}
  - {type: box, name: block, center: [9.5, 7.0, 1.0], size: [1.0, 1.0, 2.0], rpy: [0.0, 0.0, 0.3]}
  - {type: sphere, name: ball, center: [7.0, 9.8, 2.0], radius: 0.4}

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
  segmentation: false   # see the header: the ring is met by the repulsion and the filter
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

