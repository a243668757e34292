"""The named variants a comparison flies: scenario overrides of the planner and the filter.

Pure data and one lookup, apart from :mod:`safeform.workflows.compare` so that the command
line can list the variants in its help without importing the simulation, the filter and
the audit (``safeform --help`` stays light).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from safeform.errors import UsageError


@dataclass(frozen=True)
class Variant:
    """One way of flying a scenario: ``overrides`` are ``Scenario.with_overrides`` sections."""

    name: str
    description: str
    overrides: dict[str, dict[str, Any]]


_PAPER = {"kind": "paper", "protocol": 26, "apf": "improved", "segmentation": True}
_CLAMP = {"kind": "clamp", "clamp_reading": "physical"}
_LITERAL = {"kind": "clamp", "clamp_reading": "literal"}

VARIANTS: dict[str, Variant] = {v.name: v for v in [
    Variant("paper", "the paper's method: protocol (26) + improved APF + segmentation + clamp (20)-(21) "
            "read physically (a true 1 m/s^2 limit)", {"planner": _PAPER, "filter": _CLAMP}),
    Variant("paper-literal", "the paper's method with the clamp read literally (the command's change is "
            "limited, the applied velocity jumps)", {"planner": _PAPER, "filter": _LITERAL}),
    Variant("traditional", "traditional APF instead of the improved one (paper Fig. 10), clamp physical",
            {"planner": {**_PAPER, "apf": "traditional"}, "filter": _CLAMP}),
    Variant("traditional-literal", "traditional APF, clamp read literally",
            {"planner": {**_PAPER, "apf": "traditional"}, "filter": _LITERAL}),
    Variant("protocol4", "protocol (4) without segmentation (paper Fig. 14), clamp physical",
            {"planner": {**_PAPER, "protocol": 4, "segmentation": False}, "filter": _CLAMP}),
    Variant("protocol4-literal", "protocol (4) without segmentation, clamp read literally",
            {"planner": {**_PAPER, "protocol": 4, "segmentation": False}, "filter": _LITERAL}),
    Variant("paper-qp", "the paper's planner behind safeform's QP safety filter instead of the clamp",
            {"planner": _PAPER, "filter": {"kind": "qp"}}),
    Variant("paper-aware", "the paper's planner made limit-aware (planner.limit_aware, equations (A1)-(A12) of "
            "planners/paper.py) behind the QP safety filter; segmentation's sub-goal spheres are R + 1 m "
            "(subgoal_clearance; with the paper's r_c = R the sub-goals on the merged spheres lead the formation "
            "into the sphere cluster, where the braking curve of every sphere ahead slows it)",
            {"planner": {**_PAPER, "limit_aware": True, "subgoal_clearance": 1.0}, "filter": {"kind": "qp"}}),
    Variant("optimal", "safeform's minimum-time formation plan (planners/optimal.py: the whole flight for all "
            "agents in casadi/IPOPT, inside the filter's braking rows), tracked with delay compensation, behind "
            "the QP safety filter", {"planner": {"kind": "optimal"}, "filter": {"kind": "qp"}}),
    Variant("mpc", "casadi receding-horizon MPC (planners/mpc.py) behind the same QP safety filter",
            {"planner": {"kind": "mpc"}, "filter": {"kind": "qp"}}),
]}

DEFAULT_VARIANTS = tuple(VARIANTS)


def get_variants(names: list[str] | tuple[str, ...]) -> list[Variant]:
    """The variants called ``names``; an unknown name is a UsageError listing the known ones."""
    out = []
    for name in names:
        if name not in VARIANTS:
            raise UsageError(f"--variants: unknown variant {name!r}; known: {', '.join(VARIANTS)}")
        out.append(VARIANTS[name])
    if len(set(names)) != len(names):
        raise UsageError("--variants: a variant is named twice")
    return out


def variants_for_planner(variants: list[Variant], planner: str) -> list[Variant]:
    """``--planner NAME`` of compare and reproduce: the variants of ``variants`` that fly
    planner ``NAME`` (``overrides["planner"]["kind"]``), in their order.

    ``--planner`` selects, it does not rewrite: a variant is a planner *and* its settings
    (the paper's protocol, its APF, limit_aware...), so ``--planner paper`` keeps every
    paper variant and drops ``optimal`` and ``mpc``. A registered planner that no named
    variant flies (one another package registers) is flown as one variant called ``NAME``:
    the scenario's planner section with ``kind: NAME``, behind the QP filter. An empty
    selection (``--variants optimal --planner mpc``) is a UsageError.
    """
    chosen = [v for v in variants if v.overrides.get("planner", {}).get("kind") == planner]
    if chosen:
        return chosen
    if any(v.overrides.get("planner", {}).get("kind") == planner for v in VARIANTS.values()):
        raise UsageError(f"--planner {planner}: none of the selected variants flies it; "
                         f"variants that do: {', '.join(v.name for v in VARIANTS.values() if v.overrides.get('planner', {}).get('kind') == planner)}")
    return [Variant(planner, f"the scenario's planner section with kind {planner}, behind the QP safety filter",
                    {"planner": {"kind": planner}, "filter": {"kind": "qp"}})]
