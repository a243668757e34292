"""The distributed safety filter (``filter: qp-distributed``): one tiny QP per agent.

:mod:`~safeform.filter.distributed.rows` builds one agent's rows from its local view (its
own state and the messages it holds), :mod:`~safeform.filter.distributed.solvers` solves
its QP (daqp, or OSQP for comparison), :mod:`~safeform.filter.distributed.filter` runs the
network (history, delay, lost messages) and the agents.
"""

from safeform.filter.distributed.filter import DistributedFilter, DistributedParams

__all__ = ["DistributedFilter", "DistributedParams"]
