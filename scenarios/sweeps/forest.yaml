# Forest campaign: 200 runs = 50 worlds x 2 densities x 2 filters {qp, none}.
#
# Each run generates its own forest (safeform.generate: vertical cylinders, radius
# 0.15-0.4 m, height 6-12 m, at least 1 m between trunks) from its seed, with 4 QUAVs in a
# wedge and the paper's gains and limits, flies 6 s of it (dt = 1 ms) and audits it.
# density = trees per 100 m^2 of ground in the obstacle zone. planner.seed = the world seed.
#
# Cost: the whole campaign took 14 min on the 2-core development machine with the
# default 2 local workers (1640 s of worker time, median 7.75 s per run, most of it the
# audit); its results are committed under reports/sweeps/forest/:
#   safeform sweep scenarios/sweeps/forest.yaml --out reports/sweeps/forest
# What it measures is safety, not arrival: 6 s is shorter than the 8.13 s a flight within
# the limits needs for the 20 m from rest (safeform.bounds: 3 s at 1 m/s^2, then 3 m/s),
# so no run that keeps the limits can arrive; runs without the filter ignore them and 9
# of 100 do.
name: forest
description: 4 QUAVs in a wedge through random forests, with and without the QP filter
generator:
  kind: forest
  agents: 4
  formation: wedge
  spacing: 1.0
  length: 20
  min_gap: 1.0
grid:
  seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24,
          25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49]
  density: [10, 20]
  filter: [qp, none]
t_max: 6.0
