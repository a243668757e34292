# Forest campaign: 200 runs = 50 worlds x 2 densities x 2 filters {qp, none}.
#
# Each run generates its own forest (safeform.generate: vertical cylinders, radius
# 0.15-0.4 m, height 6-12 m, at least 1 m between trunks) from its seed, with 4 QUAVs in a
# wedge and the paper's gains and limits, flies 6 s of it (dt = 1 ms) and audits it.
# density = trees per 100 m^2 of ground in the obstacle zone. planner.seed = the world seed.
#
# Cost, measured with run_one on the 2-core development machine (load ~1): a 6 s run took
# 6.3-9.7 s with qp and 3.2-5.6 s with none (simulation plus audit; 6 runs of seeds 0-1),
# so the 200 runs need about 20 minutes of worker time, ~10-15 minutes on 2 local
# workers (not run in full: an estimate from those 6 runs):
#   safeform sweep scenarios/sweeps/forest.yaml --out sweeps/forest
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
