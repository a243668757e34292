# Optimal-planner campaign (issue #13): 40 runs = 20 generated worlds x 2 formations.
#
# Worlds: forest and urban at densities 5 and 10 (obstacles per 100 m^2 of ground),
# spheres at density 20 (per 1000 m^3), world seeds 0-3 each (5 x 4 = 20 worlds), 20 m
# from start to goal; each world is flown by 4 QUAVs in a wedge and by 10 in a grid, with
# planner optimal (planners/optimal.py, a cold casadi/IPOPT solve at reset, no cache)
# behind the QP filter, and audited at every control step (dt = 1 ms, record_every 1).
#
# What it measures: does the minimum-time plan arrive *and stop* near its limit in worlds
# it was not tuned on? Per run: settled_time against stopping_bound (safeform.bounds'
# arrival_stop, 9.63 s for 20 m from rest at 1 m/s^2 and 3 m/s; the target is
# settled_over_bound <= 1.25), audit violations, and planner_fallback (a fallback to the
# paper planner counts as a failure). t_max = 24 s is 2.5 x that bound; runs stop once
# the leader has settled (stop_at_arrival), so t_max only caps the ones that do not.
#
# Cost: one cold IPOPT solve per run (no cache; limited to 120 s of CPU time, see
# planners/optimal.py OptimalParams.max_cpu_time; a feasible point at that limit is
# flown, flagged converged: false; a point at the limit within 1e-3 of feasibility gets
# the polish (P) of the cold solve, at most polish_cpu_time = 20 s more: run 24) plus the
# flight, its re-plans and the audit. Measured
# at a6996ec on the shared 2-core machine (load average 3-5: a helper session and two
# `reproduce` runs alongside), two workers, nice'd: all 40 runs in 31 min; four-agent
# runs 8-73 s each, ten-agent runs 42-260 s each.
# reports/sweeps/optimal/ holds that run. Run it nice'd (the machine is shared):
#   nice -n 10 safeform sweep scenarios/sweeps/optimal.yaml --workers 2 --out /tmp/sweep_optimal
name: optimal
description: planner optimal + qp filter through 20 generated worlds, 4 QUAVs (wedge) and 10 (grid)
generator:
  kind: forest
  agents: 4
  formation: wedge
  spacing: 1.0
  length: 20
  min_gap: 1.0
grid:
  seeds: [0, 1, 2, 3]
  planner: [optimal]
  filter: [qp]
  cases:
    - {kind: forest, density: 5, agents: 4, formation: wedge}
    - {kind: forest, density: 10, agents: 4, formation: wedge}
    - {kind: urban, density: 5, agents: 4, formation: wedge}
    - {kind: urban, density: 10, agents: 4, formation: wedge}
    - {kind: spheres, density: 20, agents: 4, formation: wedge}
    - {kind: forest, density: 5, agents: 10, formation: grid}
    - {kind: forest, density: 10, agents: 10, formation: grid}
    - {kind: urban, density: 5, agents: 10, formation: grid}
    - {kind: urban, density: 10, agents: 10, formation: grid}
    - {kind: spheres, density: 20, agents: 10, formation: grid}
t_max: 24.0
# The issue's done-when, checked per run in summary.md (the targets do not change run ids):
targets:
  - {column: settled_over_bound, max: 1.25}
  - {column: audit_passed, equals: true}
  - {column: planner_fallback, equals: ""}
