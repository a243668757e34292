"""The OSQP safety filter: one QP per control step for all agents' next velocities.

:mod:`safeform.filter.qp.filter` builds the rows and the QP and runs the filter (its
docstring has the problem and every formulation choice); :mod:`safeform.filter.qp.kernels`
holds the compiled per-step arithmetic.
"""

from safeform.filter.qp.filter import (FilterLimits, QPFilter, RowLayout, SafetyQP, SafetyRows, braking_fallback,
                                       build_safety_qp, safety_rows)

__all__ = ["FilterLimits", "QPFilter", "RowLayout", "SafetyQP", "SafetyRows", "braking_fallback", "build_safety_qp",
           "safety_rows"]
