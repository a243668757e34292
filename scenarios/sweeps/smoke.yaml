# A smoke sweep: a few short runs of head_on_swap (the QUAVs collide without the filter
# and with the paper's clamp; the QP filter keeps them 2 R_S apart). Seconds, not minutes:
#   safeform sweep scenarios/sweeps/smoke.yaml --out sweeps/smoke
name: smoke
description: head_on_swap with every filter kind and two planner seeds, 2 s each
base: ../head_on_swap.yaml
grid:
  seeds: [0, 1]
  filter: [qp, clamp, none]
t_max: 2.0
