"""The safety-filter stage: its contract (:mod:`safeform.filter.base`) and its members by name.

``make_filter(kind)`` returns a new filter of a registered kind: ``qp`` (the OSQP safety
filter, :mod:`safeform.filter.qp`), ``clamp`` (the paper's (20)-(21)) or ``none``
(:mod:`safeform.filter.clamp`), or one that another package registered under the
``safeform.filters`` entry-point group.
"""

from __future__ import annotations

from safeform.filter.base import (REASON_NAMES, REASON_NONE, STATUS_FALLBACK, STATUS_NAMES, STATUS_OK, STATUS_SLACK,
                                  FilterInputError, FilterStep, SafetyFilter)
from safeform.filter.clamp import ClampFilter, NoFilter
from safeform.registry import FILTERS


def make_filter(kind: str) -> SafetyFilter:
    """A new filter of the kind named ``kind``, not yet reset.

    Raises:
        ValueError: no filter of that name is registered.
    """
    try:
        cls = FILTERS.load(kind)
    except KeyError as exc:
        raise ValueError(exc.args[0]) from None
    return cls()


__all__ = ["FILTERS", "REASON_NAMES", "REASON_NONE", "STATUS_FALLBACK", "STATUS_NAMES", "STATUS_OK", "STATUS_SLACK",
           "ClampFilter", "FilterInputError", "FilterStep", "NoFilter", "SafetyFilter", "make_filter"]
