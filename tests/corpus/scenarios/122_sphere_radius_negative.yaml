# The paper's reference scenario: four QUAVs through eleven spheres (Table 2, section 7).
#
# Zhang et al., "Research on multiple quadrotor UAV formation obstacle avoidance based on
# finite-time consensus", Aeronautical Journal 2024. Values are the paper's unless a
# comment says otherwise; every value the paper leaves open is marked ASSUMPTION.
#
# Readings of the garbled equations (decisions; the code says the same beside it):
# * (24), the leader: Delta x_i0 is follower i's formation error (x_i - o_i) - x_0 on
#   delayed states. As the raw relative position it would pull the leader back forever.
# * (26), the followers: w_ij multiplies each link's term (one weight per link and axis);
#   F_i is the "combined force" of (17)-(18), attraction to the follower's slot at the
#   leader's target plus repulsion (planner.follower_attraction: false gives (25)'s
#   repulsion-only reading, under which the followers lag a moving leader by ~0.15 m).
# * (14)-(16): d_obs is the distance to the obstacle surface inflated by R_S (the QUAV
#   is a point after Fig. 2); measured to the centre the repulsion could not keep R.
# * (20)-(21), the clamp: two readings (filter.clamp_reading). "physical" limits the
#   change of the applied velocity to a dt per step: a true 1 m/s^2 limit. "literal"
#   limits the change of the planner's command between samples, so the applied velocity
#   jumps to the command (thousands of m/s^2). Only the literal reading assembles fast
#   (well before the paper's 1.6 s); under the physical one the high-gain protocol (26)
#   (gamma = 4, sig^0.5 with unbounded slope at 0, w up to 2) overshoots: a follower
#   cannot brake its motion relative to a leader that itself accelerates at a_max, the
#   errors swing by ~1-2 m and the 0.05 m assembly criterion is never met. This is the
#   paper's protocol under the paper's own limit, not a tuning issue, and we keep the
#   paper's gains. `safeform plan` prints the limits' lower bounds beside the times.
# * Section 5.4: each (merged) sphere yields at most one sub-goal; touching spheres are
#   merged into an enclosing sphere first (the paper's envelope idea).
name: eleven_spheres
description: >
  Table 2: a leader and three followers assemble into an L-shaped formation and fly to
  (20, 20, 10) through eleven spheres of radius 0.25 m.

agents:
  # Table 2 "desired position" = offset from the leader in the formation.
  - {name: F1, role: follower, initial_position: [1, 2, 1],   offset: [-2, 0, 0]}
  - {name: F2, role: follower, initial_position: [1, 1, 0.7], offset: [-1, -1, 0]}
  - {name: F3, role: follower, initial_position: [2, 1, 0.3], offset: [0, -2, 0]}
  - {name: L,  role: leader,   initial_position: [2, 2, 0],   offset: [0, 0, 0]}

topology:
  # ASSUMPTION: the paper's Fig. 4 (network topology) is missing from the text. We take
  # the followers in a line F1-F2-F3, each follower also linked to the leader (a_i0 = 1).
  edges: [[F1, F2], [F2, F3], [F1, L], [F2, L], [F3, L]]

goal: [20, 20, 10]

obstacles:
  # The printed list "(683), (863), (984), (9105), (1185), (1195), (11116), (12116),
  # (12137), (13117), (13148)" lost its separators. ASSUMPTION (SPEC.md's decoding):
  # single-digit y and z where the digits allow it, so "9105" = (9, 10, 5) and
  # "11116" = (11, 11, 6). R_O = 0.25 m, so R = R_O + R_S = 0.5 m.
  - {type: sphere, center: [6, 8, 3],   radius: -0.25}
  - {type: sphere, center: [8, 6, 3],   radius: 0.25}
  - {type: sphere, center: [9, 8, 4],   radius: 0.25}
  - {type: sphere, center: [9, 10, 5],  radius: 0.25}
  - {type: sphere, center: [11, 8, 5],  radius: 0.25}
  - {type: sphere, center: [11, 9, 5],  radius: 0.25}
  - {type: sphere, center: [11, 11, 6], radius: 0.25}
  - {type: sphere, center: [12, 11, 6], radius: 0.25}
  - {type: sphere, center: [12, 13, 7], radius: 0.25}
  - {type: sphere, center: [13, 11, 7], radius: 0.25}
  - {type: sphere, center: [13, 14, 8], radius: 0.25}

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
  dt: 0.001             # s
  t_max: 25             # s
  # ASSUMPTION: "the leader reaches the target" = within 0.1 m of (20, 20, 10).
  goal_tolerance: 0.1
  stop_at_arrival: true # "the end of the mission is signaled when the leader reaches the target"

filter:
  kind: qp              # the safety filter; --filter clamp gives the paper's own (20)-(21)
  clamp_reading: physical

# What the paper reports for this scenario (section 7), for `safeform reproduce`. The
# variant names are those of safeform.compare.VARIANTS. "about" claims hold within 20 %.
# The paper does not say how its clamp reads, so its claims are judged against the
# physical reading ("paper", a true 1 m/s^2 limit); the report shows the literal one too.
paper_claims:
  - {variant: paper, quantity: assembly_time, about: 1.6, source: "Fig. 12(c): the multi-QUAVs complete the desired formation at about 1.6 s"}
  - {variant: paper, quantity: arrival_time, about: 11.3, source: "Fig. 12: the leader arrives at the target position at about 11.3 s"}
  - {variant: paper, quantity: min_obstacle_centre_distance, above: 0.5, source: "Fig. 9: QUAV-obstacle centre distances always greater than 0.5 m"}
  - {variant: paper, quantity: min_pair_distance, above: 0.5, source: "Fig. 11: any two QUAVs farther apart than the safe radius 2 R_S = 0.5 m"}
  - {variant: paper, quantity: max_pair_distance, below: 3.5, source: "Fig. 11: any two QUAVs closer than the communication radius R_C = 3.5 m"}
  - {variant: paper, quantity: formation_kept, equals: true, source: "Fig. 13: the multi-QUAVs form and maintain the desired formation"}
  - {variant: traditional, quantity: formation_kept, equals: false, source: "Fig. 10: with the traditional APF the QUAVs cannot maintain the desired formation"}
  - {variant: protocol4, quantity: assembly_time, about: 8.0, source: "Fig. 14: without segmentation and improved consensus, formation at about 8 s"}
  - {variant: protocol4, quantity: arrival_time, about: 12.3, source: "Fig. 14: ... and the leader reaches the target at about 12.3 s"}
  - {variant: paper, quantity: assembly_time, earlier_than: protocol4, source: "Fig. 14: the finite-time protocol assembles the formation faster"}
  - {variant: paper, quantity: arrival_time, earlier_than: protocol4, source: "Fig. 14: segmentation improves task execution efficiency (earlier arrival)"}
