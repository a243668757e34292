"""``flown_vs_plan.png``: a flight of ``safeform fly`` beside its plan.

Four panels, on the plan's clock (0 = the common start time; take-off before, landing
after): the top view (x, y in m) of plan (dashed) and flight (solid); the position error
||p_flown - p_plan|| (m) with the tolerance; the collective thrust as a share of T_max;
the tilt (deg) with the airframe's tilt limit. Samples beyond a limit are drawn in red.
Matplotlib through :class:`~matplotlib.figure.Figure` on the Agg canvas, written atomically.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from safeform.flight.fly import position_error
from safeform.flight.run import FlyResult
from safeform.present.figures import RED, agent_color
from safeform.sim.trajectory import atomic_write

FILE = "flown_vs_plan.png"


def flown_vs_plan_figure(result: FlyResult) -> Figure:
    """The figure (see the module docstring); not written."""
    fl, sch = result.flight, result.flight.schedule
    names = [str(x) for x in np.asarray(result.plan.names)]
    t = sch.t - sch.t_start
    err = np.where(np.isfinite(position_error(fl)), position_error(fl), np.nan)
    fig = Figure(figsize=(13, 9), dpi=100)
    FigureCanvasAgg(fig)
    ax_xy, ax_e, ax_f, ax_t = (fig.add_subplot(2, 2, k) for k in range(1, 5))
    for i, name in enumerate(names):
        c = agent_color(i)
        ax_xy.plot(result.plan.p[:, i, 0], result.plan.p[:, i, 1], "--", color=c, linewidth=1.0)
        ax_xy.plot(fl.p[:, i, 0], fl.p[:, i, 1], "-", color=c, linewidth=0.8, label=name)
        ax_e.plot(t[sch.plan_rows], err[sch.plan_rows, i], color=c, linewidth=0.8, label=name)
        ax_f.plot(t, fl.thrust[:, i] / fl.envelope.thrust_max, color=c, linewidth=0.8, label=name)
        ax_t.plot(t, np.degrees(fl.tilt[:, i]), color=c, linewidth=0.8, label=name)
        bad = sch.plan_rows & (err[:, i] > result.tolerance)
        if bad.any():
            ax_e.plot(t[bad], err[bad, i], ".", color=RED, markersize=3)
    ax_xy.set(title="top view: plan dashed, flight solid", xlabel="x (m, east)", ylabel="y (m, north)", aspect="equal")
    ax_xy.legend(fontsize=8)
    ax_e.axhline(result.tolerance, color="black", linestyle="--", linewidth=1.2, label=f"tolerance {result.tolerance:g} m")
    ax_e.set(title=f"position error over the plan's span (max {result.tracking['max_error']:.4f} m)",
             xlabel="t (s, plan clock)", ylabel="||p_flown - p_plan|| (m)")
    ax_e.legend(fontsize=8)
    ax_f.axhline(1.0, color="black", linestyle="--", linewidth=1.2, label=f"T_max = {fl.envelope.thrust_max:.3g} N")
    ax_f.set(title="collective thrust / T_max (take-off and landing included)", xlabel="t (s, plan clock)",
             ylabel="share of T_max")
    ax_f.legend(fontsize=8)
    ax_t.axhline(math.degrees(fl.envelope.tilt_max), color="black", linestyle="--", linewidth=1.2,
                 label=f"tilt limit {math.degrees(fl.envelope.tilt_max):.3g} deg")
    ax_t.set(title="tilt", xlabel="t (s, plan clock)", ylabel="deg")
    ax_t.legend(fontsize=8)
    for ax in (ax_e, ax_f, ax_t):
        ax.grid(alpha=0.3)
    verdict = "PASSED" if result.passed else "FAILED"
    fig.suptitle(f"{result.scenario.name} flown on rotorpy's {fl.vehicle.name}: {verdict}",
                 color="black" if result.passed else RED)
    fig.tight_layout()
    return fig


def write_flown_vs_plan(result: FlyResult, folder: str | Path) -> Path:
    """Render :func:`flown_vs_plan_figure` to ``folder/flown_vs_plan.png`` atomically; its path."""
    buf = io.BytesIO()
    flown_vs_plan_figure(result).savefig(buf, format="png")
    path = Path(folder) / FILE
    atomic_write(path, lambda fh: fh.write(buf.getvalue()))
    return path
