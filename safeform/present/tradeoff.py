"""The formation-tightness/arrival trade-off figure of the optimal planner (matplotlib, Agg).

Draws a :class:`safeform.workflows.tradeoff.TradeoffStudy` (measured a layer up): the
leader's settled_time against the swept parameter, with the stopping bound and the
issue's targets as black dashed lines labelled with their values.
"""

from __future__ import annotations

import io
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

if TYPE_CHECKING:  # the study is measured a layer up, in workflows
    from safeform.workflows.tradeoff import TradeoffStudy

#: Issue #13's targets drawn beside the points: settled_time <= 9.5 s (eleven_spheres) is
#: scenario-specific, so only the general ones are drawn: the formation error max 0.10 m
#: and settled within 1.1 x the stopping bound.
ERROR_TARGET = 0.10
SETTLED_FACTOR = 1.1


def tradeoff_png(study: TradeoffStudy, xlabel: str = "formation tube eps_f (m)") -> bytes:
    """PNG bytes: settled_time (s) and the formation error after the plan's t_a (m) against the
    swept value; runs that never settled or fell back are marked and say so in the legend."""
    pts = sorted(study.points, key=lambda p: p.value)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    ok = [p for p in pts if p.settled_time is not None and p.fallback is None]
    ax.plot([p.value for p in ok], [p.settled_time for p in ok], "o-", color="C0", label="settled_time (flown)")
    planned = [p for p in pts if p.plan_T is not None]
    ax.plot([p.value for p in planned], [p.plan_T for p in planned], "s:", color="C1", ms=4, label="plan's T")
    bad = [p for p in pts if p not in ok]
    if bad:
        top = max([p.settled_time or 0.0 for p in pts] + [study.stopping_bound * SETTLED_FACTOR]) * 1.02
        ax.plot([p.value for p in bad], [top] * len(bad), "x", color="r", label="never settled / fell back")
    b = study.stopping_bound
    ax.axhline(b, color="k", ls="--", lw=0.9, label=f"stopping bound {b:.3g} s")
    ax.axhline(SETTLED_FACTOR * b, color="k", ls="--", lw=0.6,
               label=f"{SETTLED_FACTOR:g} x bound = {SETTLED_FACTOR * b:.3g} s")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("leader settled_time (s)")
    ax.set_title(f"{study.variant}: arrival at rest against {study.parameter}")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    mx = [p for p in pts if p.error_after_plan_max is not None]
    ax2.plot([p.value for p in mx], [p.error_after_plan_max for p in mx], "o-", color="C2", label="max after the plan's t_a")
    ax2.plot([p.value for p in mx], [p.error_after_plan_rms for p in mx], "s-", color="C3", ms=4,
             label="RMS after the plan's t_a")
    xs = [p.value for p in pts]
    ax2.plot(xs, xs, color="0.5", lw=0.8, label="eps_f (the tube)")
    ax2.axhline(ERROR_TARGET, color="k", ls="--", lw=0.9, label=f"target max {ERROR_TARGET:g} m")
    ax2.set_xlabel(xlabel)
    ax2.set_ylabel("formation error (m)")
    ax2.set_title("formation error (max over followers) after the plan's t_a")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


__all__ = ["tradeoff_png"]
