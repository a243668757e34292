# Swarm campaign (issue #16, item 3): 1000 randomised flights on dask.distributed.
#
# Worlds: generated forest, urban and spheres worlds (safeform.world.generate), a new world
# seed per run, density 3-15 (obstacles per 100 m^2 of ground for forest and urban, per
# 1000 m^3 for spheres), 20 m from start to goal; 4-50 QUAVs in a line, wedge, grid or
# ring; the paper-aware variant (planner.limit_aware: true, equations (A1)-(A7)
# of planners/paper.py, sub-goal spheres R + 1 m, as safeform compare flies it; the
# paper's gains and protocol (26)) behind each of the four
# filters qp, qp-distributed, clamp and none. Limit-aware, because the paper's planner as
# written never settles at the goal (it circles it: eleven_spheres behind qp enters the
# goal tolerance at 14.65 s and never settles), so a settled rate of the reference
# planner would measure the planner, not the filters; the optimal planner's cold IPOPT
# solve at 50 agents would make 1000 flights days.
#
# Delay: tau_fraction draws tau as a fraction in [0, 0.99] of the delay bound validate
# checks for that run's own formation and graph (safeform.world.validate.delay_bound:
# pi/(2 lambda_max(gamma W L)) for (26)), rounded down to whole control periods. 0.99 is
# the largest fraction validate accepts (it refuses at 1x; it warns from 0.8x).
# Length: t_max_over_bound = 2, each flight lasts twice its own stopping bound
# (safeform.analysis.bounds' arrival_stop); runs stop once the leader has settled.
#
# What it measures, per filter (summary.md): the violation rate (the audit's, samples and
# swept steps), the settled rate, the arrival and settled-time quantiles, and the worst
# margin to each hard limit over all runs.
#
#   nice -n 10 safeform sweep scenarios/sweeps/campaign.yaml --workers 2 --out reports/sweeps/campaign
name: campaign
description: 1000 randomised flights, forest/urban/spheres, 4-50 QUAVs, tau up to validate's bound, qp/qp-distributed/clamp/none
generator:
  kind: forest
  agents: 4
  formation: wedge
  spacing: 1.0
  length: 20
  min_gap: 1.0
random:
  count: 1000
  seed: 16
  over:
    worlds: {low: 0, high: 999999}
    kind: [forest, urban, spheres]
    density: {low: 3, high: 15}
    agents: {low: 4, high: 50}
    formation: [line, wedge, grid, ring]
    tau_fraction: {low: 0.0, high: 0.99}
    filter: [qp, qp-distributed, clamp, none]
t_max_over_bound: 2.0
overrides:
  planner: {limit_aware: true, subgoal_clearance: 1.0}
# Issue #16's done-when, checked per run in summary.md (targets do not change run ids):
# both qp filters keep every limit, and >= 95 % of their flights settle at the goal.
targets:
  - {column: audit_passed, equals: true, filter: qp}
  - {column: audit_passed, equals: true, filter: qp-distributed}
  - {column: settled_time, filter: qp, rate: 0.95}
  - {column: settled_time, filter: qp-distributed, rate: 0.95}
