"""Figures of a recorded run, after the paper's Figs. 8, 9, 11, 12, 13 and 15.

Everything here reads a :class:`~safeform.sim.trajectory.Trajectory` and its
:class:`~safeform.world.scenario.Scenario` and draws; nothing here feeds back into planning.
Matplotlib is used through :class:`matplotlib.figure.Figure` objects on the Agg canvas
only (no ``pyplot``, so no global figure state), and each PNG is rendered to memory,
then written atomically.

Violations are judged from the trajectory and the scenario alone, by the one per-sample
checker (:func:`safeform.analysis.limits.limits_of`, shared with the summary and the
playback), never from the audit: every sample beyond a hard limit is drawn in red, and a
red banner names the worst one. Long runs are decimated for plotting with a
min/max-per-bin rule (:func:`decimate_indices`), so the extreme samples (and with them a
violation lasting a single step) always survive.

Units: SI (m, s, m/s). Shapes: T rows (time), n agents, K obstacles, P pairs.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import FormatStrFormatter, NullFormatter

from safeform.world.geometry import BOX, CYLINDER, SPHERE, ObstacleSet, Shape
from safeform.analysis.limits import (Limits, Violations, limits_of, obstacle_distance_series,
                                      pair_distance_series)
from safeform.analysis.metrics import ASSEMBLY_HOLD, ASSEMBLY_TOL, first_sustained, formation_errors
from safeform.world.scenario import Scenario
from safeform.sim.trajectory import Trajectory, atomic_write
from safeform.present.common import AGENT_COLORS, FIGURE_FILES, RED, agent_color  # noqa: F401 - re-exported

#: Formation error below which the formation counts as assembled (m).
ASSEMBLY_THRESHOLD = ASSEMBLY_TOL
#: Default cap on plotted points per curve (min/max per bin are kept).
MAX_POINTS = 2000
#: Beyond this many curves in a panel, they are drawn together as one collection ...
MANY_CURVES = 24
#: ... of about this many vertices in all.
COLLECTION_VERTICES = 100_000
#: Beyond this many curves a panel draws the swarm as bands over the curves (the min-max
#: envelope, the 10-90 % band and the median, per sample), not one line per curve.
BAND_CURVES = 100
#: Colour of those bands (the first agent colour: never red).
BAND_COLOR = AGENT_COLORS[0]

#: The one style of a limit line (never used for data); each carries its value in a label
#: (:func:`_limit_line`).
LIMIT_STYLE = dict(color="black", linestyle="--", linewidth=1.2)


# ---- what the figures draw from the one limit checker ------------------------------------

#: Most (agent, obstacle) curves drawn one by one in obstacle_distance.png; beyond it the
#: upper panel shows each obstacle's closest approach instead.
MAX_OBSTACLE_CURVES = 60
#: Most pairs drawn one by one in pair_distance.png; beyond it each agent's nearest
#: neighbour and the largest range-pair distance are drawn.
MAX_PAIR_CURVES = 45


def _worst_per_entity(v: Violations, key: np.ndarray) -> dict[int, int]:
    """For each distinct key of the violations, the index of its smallest margin."""
    out: dict[int, int] = {}
    if not len(v):
        return out
    order = np.lexsort((v.rows, v.margin, key))
    ks = key[order]
    first = order[np.r_[0, np.flatnonzero(np.diff(ks)) + 1]]
    for j in first:
        out[int(key[j])] = int(j)
    return out


# ---- decimation ---------------------------------------------------------------------------


def decimate_indices(y: np.ndarray, max_points: int = MAX_POINTS) -> np.ndarray:
    """Row indices to plot a long series without losing its extremes.

    ``y`` is (T,) or (T, m) (m curves sharing one time axis). The rows are cut into about
    ``max_points / 2`` bins; each bin keeps the rows of its minimum and its maximum (over
    every curve), plus the first and last row. The result is sorted and at most about
    ``max_points * m`` long; for T <= max_points all rows are returned.
    """
    y = np.asarray(y, dtype=float)
    T = y.shape[0]
    if T <= max_points:
        return np.arange(T)
    y2 = y.reshape(T, -1)
    nb = max(1, max_points // 2)
    b = int(np.ceil(T / nb))
    nb = int(np.ceil(T / b))
    pad = nb * b - T
    yp = np.concatenate([y2, np.repeat(y2[-1:], pad, axis=0)], axis=0) if pad else y2
    yp = yp.reshape(nb, b, -1)
    base = (np.arange(nb) * b)[:, None]
    amin = base + np.nanargmin(np.where(np.isfinite(yp), yp, np.inf), axis=1)
    amax = base + np.nanargmax(np.where(np.isfinite(yp), yp, -np.inf), axis=1)
    idx = np.concatenate([amin.ravel(), amax.ravel(), [0, T - 1]])
    return np.unique(np.clip(idx, 0, T - 1))


# ---- drawing helpers ----------------------------------------------------------------------


def _new_figure(figsize: tuple[float, float]) -> Figure:
    # fixed margins: a layout engine (constrained/tight) would double the drawing time
    fig = Figure(figsize=figsize, dpi=100)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.08, right=0.97, bottom=0.07, top=0.91, hspace=0.28, wspace=0.22)
    return fig


def _png_bytes(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, pil_kwargs={"compress_level": 2})
    return buf.getvalue()


def _plot_curve(ax, t: np.ndarray, y: np.ndarray, bad: np.ndarray | None, color: str, label: str | None,
                max_points: int, lw: float = 1.2) -> bool:
    """Plot one curve decimated, with the samples flagged ``bad`` in red. True if any was."""
    idx = decimate_indices(y, max_points)
    if bad is not None and bad.any():
        # keep every violating row when few, otherwise the decimated ones (extremes kept)
        bad_rows = np.flatnonzero(bad)
        if len(bad_rows) <= max_points:
            idx = np.union1d(idx, bad_rows)
    ts, ys = t[idx], y[idx]
    ax.plot(ts, ys, color=color, lw=lw, label=label)
    if bad is None or not bad.any():
        return False
    b = bad[idx]
    seg = b.copy()  # segments into and out of a violating sample are drawn red as well
    seg[1:] |= b[:-1]
    seg[:-1] |= b[1:]
    ax.plot(ts, np.where(seg, ys, np.nan), color=RED, lw=lw + 1.0)
    ax.plot(ts[b], ys[b], linestyle="none", marker="o", markersize=3.5, color=RED)
    return True


def _plot_curves(ax, t: np.ndarray, Y: np.ndarray, bad: np.ndarray | None, colors: list[str],
                 labels: "Sequence[str | None] | None", max_points: int, lw: float = 1.2) -> None:
    """Plot the curves Y (T, m), the samples flagged in ``bad`` (T, m) in red.

    Up to MANY_CURVES curves one by one (:func:`_plot_curve`, each decimated on its
    own); up to BAND_CURVES as one LineCollection on rows decimated over all curves
    together, no legend entries; beyond that as bands over the curves
    (:func:`band_series`: a swarm's hundreds of lines are read as a band, not one by
    one). Either way beyond MANY_CURVES the red samples are one scatter.
    """
    T, m = Y.shape
    if m <= MANY_CURVES:
        for q in range(m):
            _plot_curve(ax, t, Y[:, q], None if bad is None else bad[:, q], colors[q],
                        None if labels is None else labels[q], max_points, lw=lw)
        return
    if m > BAND_CURVES:
        _plot_band(ax, t, Y, max_points, lw)
    else:
        from matplotlib.collections import LineCollection

        # about COLLECTION_VERTICES vertices in all: each bin keeps the rows of the extremes
        # over every curve, and the red samples are drawn on their own below
        idx = decimate_indices(Y, max(64, min(max_points, COLLECTION_VERTICES // m)))
        seg = np.stack([np.broadcast_to(t[idx, None], (len(idx), m)), Y[idx]], axis=2).transpose(1, 0, 2)
        ax.add_collection(LineCollection(seg, colors=colors, linewidths=0.6 * lw, antialiaseds=False))
        ax.autoscale_view()
    if bad is not None and bad.any():
        rr, qq = np.nonzero(bad)
        if len(rr) > 20 * max_points:
            keep = np.linspace(0, len(rr) - 1, 20 * max_points).astype(int)
            rr, qq = rr[keep], qq[keep]
        ax.plot(t[rr], Y[rr, qq], linestyle="none", marker="o", markersize=3, color=RED)


def band_series(Y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """The rows and the bands a swarm panel draws from Y (T, m): (rows (R,), Q (5, R)),
    Q holding the min, 10 %, median, 90 % and max over the m curves at each row.

    The rows are those of :func:`decimate_indices` applied to the per-row min and max, so
    the extremes over every curve and every bin survive; non-finite values are left out
    (a row with none finite is NaN).
    """
    Y = np.asarray(Y, dtype=float)
    F = np.where(np.isfinite(Y), Y, np.nan)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows stay NaN
        envelope = np.column_stack([np.nanmin(F, axis=1), np.nanmax(F, axis=1)])
        idx = decimate_indices(envelope, max_points)
    S = np.sort(F[idx], axis=1)  # NaN sorts last
    k = np.isfinite(S).sum(axis=1)  # finite values per row
    pos = np.array([0.0, 0.1, 0.5, 0.9, 1.0])[:, None] * np.maximum(k - 1, 0)[None, :]  # linear interpolation
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, np.maximum(k - 1, 0)[None, :])
    r = np.arange(len(idx))[None, :]
    w = pos - lo
    Q = S[r, lo] * (1.0 - w) + S[r, hi] * w
    Q[:, k == 0] = np.nan
    return idx, Q


def _plot_band(ax, t: np.ndarray, Y: np.ndarray, max_points: int, lw: float) -> None:
    """A swarm's curves Y (T, m) as bands: min-max, 10-90 % and the median (see BAND_CURVES)."""
    idx, Q = band_series(Y, max_points)
    ts = t[idx]
    m = Y.shape[1]
    ax.fill_between(ts, Q[0], Q[4], color=BAND_COLOR, alpha=0.22, linewidth=0, label=f"min-max over {m} QUAVs")
    ax.fill_between(ts, Q[1], Q[3], color=BAND_COLOR, alpha=0.45, linewidth=0, label="10-90 %")
    ax.plot(ts, Q[2], color=BAND_COLOR, lw=lw, label="median")


def _limit_view(ax, t: np.ndarray, Y: np.ndarray, lo: float, hi: float, floor: float | None = None) -> None:
    """Y limits that keep the limit band [lo, hi] readable even when a few samples are
    wildly off: the view extends to the data but not past half a band beyond the limits;
    samples outside the view are marked in red at its edge ("off scale")."""
    span = hi - lo
    vlo, vhi = lo - 0.5 * span, hi + 0.5 * span
    dmin, dmax = float(np.min(Y)), float(np.max(Y))
    top = min(max(hi, dmax), vhi)
    bot = max(min(lo, dmin), vlo)
    if floor is not None:
        bot = max(bot, floor)
    m = 0.08 * (top - bot)
    ax.set_ylim(bot - m, top + m)
    Y2 = Y.reshape(len(t), -1)
    for side, mask, edge, marker in (("max", Y2 > top + m, top + m, "^"), ("min", Y2 < bot - m, bot - m, "v")):
        rows = np.flatnonzero(mask.any(axis=1))
        if not len(rows):
            continue
        if len(rows) > MAX_POINTS:
            rows = rows[:: int(np.ceil(len(rows) / MAX_POINTS))]
        ax.plot(t[rows], np.full(len(rows), edge), linestyle="none", marker=marker, color=RED, ms=7, clip_on=False)
        extreme = dmax if side == "max" else dmin
        ax.annotate(f"off scale: {side} {extreme:.4g}", xy=(t[rows[0]], edge), color=RED, fontsize=8,
                    xytext=(4, -10 if side == "max" else 4), textcoords="offset points", annotation_clip=False)


def _limit_line(ax, y: float, text: str, t0: float | None = None, va: str = "bottom") -> None:
    """A horizontal limit line in :data:`LIMIT_STYLE` at ``y``, labelled ``text`` (which
    names its value, e.g. ``2 R_S = 0.5 m``) at the left end of the axis."""
    ax.axhline(y, **LIMIT_STYLE)
    ax.annotate(f" {text}", xy=(0.0, y), xycoords=("axes fraction", "data"), va=va, fontsize=8,
                gid="limit-label", annotation_clip=False)


def _legend(ax, **kw) -> None:
    """A legend, if anything on ``ax`` has a label (matplotlib warns otherwise)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def _banner(fig: Figure, lines: list[str]) -> None:
    if lines:
        fig.suptitle("VIOLATION: " + "; ".join(lines[:3]) + (" ..." if len(lines) > 3 else ""),
                     color=RED, fontsize=10, fontweight="bold")


# ---- the figures --------------------------------------------------------------------------


def _sphere_mesh(c, r, nu: int = 13, nv: int = 8):
    u = np.linspace(0, 2 * np.pi, nu)
    w = np.linspace(0, np.pi, nv)
    x = c[0] + r * np.outer(np.cos(u), np.sin(w))
    y = c[1] + r * np.outer(np.sin(u), np.sin(w))
    z = c[2] + r * np.outer(np.ones_like(u), np.cos(w))
    return x, y, z


def shape_faces(shape: Shape, segments: int = 24) -> list[np.ndarray]:
    """Polygons (each (m, 3), world, m) that draw a box, cylinder or mesh obstacle exactly
    (a cylinder's round side as ``segments`` flat strips)."""
    if shape.kind == BOX:
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        V = shape.center + (s * shape.half) @ shape.rotation.T
        quads = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
        return [V[list(q)] for q in quads]
    if shape.kind == CYLINDER:
        r, hz = float(shape.half[0]), float(shape.half[2])
        a = np.linspace(0, 2 * np.pi, segments + 1)
        ring = np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)]) + shape.center
        lo, hi = ring - [0, 0, hz], ring + [0, 0, hz]
        side = [np.array([lo[j], lo[j + 1], hi[j + 1], hi[j]]) for j in range(segments)]
        return side + [lo[:-1], hi[:-1]]
    assert shape.vertices is not None and shape.faces is not None  # a mesh keeps both
    return list(shape.vertices[shape.faces])


def shape_points(shape: Shape, segments: int = 24) -> np.ndarray:
    """Points (m, 3) whose convex hull is the shape (a mesh: its vertices), m."""
    return np.concatenate(shape_faces(shape, segments)) if shape.kind != SPHERE else shape.center[None]


#: Most violation markers per agent in flight_3d.png (every violating span keeps its first).
MAX_VIOLATION_MARKS = 80
#: A side view whose axes' extents differ by more than this is drawn not to scale.
MAX_ASPECT = 3.0


def _fig_flight_3d(traj: Trajectory, sc: Scenario, chk: Limits, max_points: int) -> Figure:
    """Fig. 8: one 3-D view and the three projections.

    A sphere is drawn with radius R_O + R_S (it projects to a circle); a box, cylinder or
    mesh as its exact shape (its projections as the convex hull of its silhouette), the
    keep-out being R_S around it.
    """
    from matplotlib.patches import Circle, Polygon
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    from scipy.spatial import ConvexHull

    p = traj.p
    T, n = p.shape[:2]
    names = [str(s) for s in traj.names]
    fig = _new_figure((12, 10))
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.06, top=0.93, hspace=0.25, wspace=0.28)
    pts = [p.reshape(-1, 3), np.array([sc.goal])]
    obstacles = ObstacleSet.from_scenario(sc)
    C = obstacles.centers
    Rd = np.where(obstacles.kind == SPHERE, chk.obstacle_R, 0.0)  # drawn sphere radius
    outlines = {int(k): shape_points(obstacles.shapes[k]) for k in obstacles.non_spheres}
    if len(C):
        sph = obstacles.kind == SPHERE
        pts += [C[sph] - Rd[sph, None], C[sph] + Rd[sph, None]] + list(outlines.values())
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.05 * max(float((hi - lo).max()), 1.0)
    lo, hi = lo - pad, hi + pad
    # rows to draw: a uniform stride, plus each bin's closest approach to any obstacle
    stride = max(1, T // max_points)
    idx = np.arange(0, T, stride)
    if chk.K:
        idx = np.union1d(idx, decimate_indices(chk.obstacle_margin, max_points))
    idx = np.union1d(idx, [T - 1])
    obst_hit = np.asarray(chk.obstacle_rows_bad.any(axis=0))  # (K,) bool
    bad_rows = []
    for i in range(n):
        bad = np.flatnonzero(chk.agent_bad[:, i])
        if len(bad) > MAX_VIOLATION_MARKS:
            # thin out long runs of violating samples, but keep the first of every span
            starts = bad[np.r_[True, np.diff(bad) > 1]]
            bad = np.union1d(bad[:: int(np.ceil(len(bad) / MAX_VIOLATION_MARKS))], starts[:MAX_VIOLATION_MARKS])
        bad_rows.append(bad)
    sg = np.asarray(traj.subgoals, dtype=float).reshape(-1, 3)
    goal = np.asarray(sc.goal, dtype=float)

    ax = fig.add_subplot(2, 2, 1, projection="3d")
    for q in range(len(C)):
        color, alpha = (RED, 0.5) if obst_hit[q] else ("#808080", 0.3)
        if obstacles.kind[q] == SPHERE:
            x, y, z = _sphere_mesh(C[q], chk.obstacle_R[q])
            ax.plot_surface(x, y, z, color=color, alpha=alpha, linewidth=0, shade=False)
        else:
            ax.add_collection3d(Poly3DCollection(shape_faces(obstacles.shapes[q]), facecolor=color, alpha=alpha,
                                                 edgecolor="none"))
    colors = [agent_color(i) for i in range(n)]
    many = n > MANY_CURVES  # a swarm: one collection per kind of mark, no legend per agent
    bad_pts = np.concatenate([p[b, i] for i, b in enumerate(bad_rows)]) if any(len(b) for b in bad_rows) else None
    if many:
        from mpl_toolkits.mplot3d.art3d import Line3DCollection

        # about COLLECTION_VERTICES vertices in all (the red samples are drawn apart)
        thin = max(1, len(idx) * n // COLLECTION_VERTICES)
        idx = np.union1d(idx[::thin], [T - 1])
        ax.add_collection3d(Line3DCollection(p[idx].transpose(1, 0, 2), colors=colors, linewidths=0.7,
                                             antialiaseds=False))
        ax.scatter(p[0, :, 0], p[0, :, 1], p[0, :, 2], c=colors, marker="o", s=6)
        ax.scatter(p[-1, :, 0], p[-1, :, 1], p[-1, :, 2], c=colors, marker="s", s=6)
        if bad_pts is not None:
            ax.scatter(bad_pts[:, 0], bad_pts[:, 1], bad_pts[:, 2], color=RED, s=8, depthshade=False)
    for i in range(0 if many else n):
        c = colors[i]
        ax.plot(p[idx, i, 0], p[idx, i, 1], p[idx, i, 2], color=c, lw=1.2, label=names[i])
        ax.scatter(*p[0, i], color=c, marker="o", s=25)
        ax.scatter(*p[-1, i], color=c, marker="s", s=25)
        b = bad_rows[i]
        if len(b):  # thin red rings filled with the QUAV's colour: whose path it is stays visible
            ax.scatter(p[b, i, 0], p[b, i, 1], p[b, i, 2], facecolors=c, edgecolors=RED, linewidths=0.6, s=7,
                       depthshade=False)
    if len(sg):
        ax.scatter(sg[:, 0], sg[:, 1], sg[:, 2], color="black", marker="x", s=30, label="sub-goals")
    ax.scatter(*goal, color="gold", edgecolor="black", marker="*", s=180, label="goal")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ext = hi - lo
    # equal scale on every axis, unless a long world would flatten the box to a strip
    ax.set_box_aspect(tuple(np.maximum(ext, ext.max() / MAX_ASPECT)), zoom=1.0)
    ax.view_init(elev=25, azim=-60)
    from matplotlib.ticker import MaxNLocator

    for axis, e in zip((ax.xaxis, ax.yaxis, ax.zaxis), ext):
        # few ticks on short axes: a 3-D axis seen at a slant has little room for labels
        axis.set_major_locator(MaxNLocator(max(2, min(5, int(round(4 * e / ext.max())) + 1)), steps=[1, 2, 5, 10]))
    ax.set_xlabel("x (m)", labelpad=8)
    ax.set_ylabel("y (m)", labelpad=8)
    ax.set_zlabel("z (m)", labelpad=4)
    ax.set_title("3-D view" + ("" if (ext.max() / ext.min() <= MAX_ASPECT) else " (not to scale)"), fontsize=10)
    _legend(ax, loc="upper left", fontsize=7)

    for k, (a, b_, title) in enumerate([(0, 1, "top view (x-y)"), (0, 2, "side view (x-z)"), (1, 2, "side view (y-z)")]):
        ax = fig.add_subplot(2, 2, k + 2)
        for q in range(len(C)):
            style = dict(facecolor=RED if obst_hit[q] else "#808080", alpha=0.5 if obst_hit[q] else 0.3, edgecolor="none")
            if obstacles.kind[q] == SPHERE:
                ax.add_patch(Circle((C[q, a], C[q, b_]), chk.obstacle_R[q], **style))
            else:
                xy = outlines[q][:, [a, b_]]
                try:
                    xy = xy[ConvexHull(xy).vertices]
                except Exception:  # noqa: BLE001 - a degenerate (flat) silhouette: draw its points' outline as is
                    pass
                ax.add_patch(Polygon(xy, closed=True, **style))
        if many:
            from matplotlib.collections import LineCollection

            ax.add_collection(LineCollection(p[idx][:, :, [a, b_]].transpose(1, 0, 2), colors=colors, linewidths=0.7,
                                             antialiaseds=False))
            ax.scatter(p[0, :, a], p[0, :, b_], c=colors, marker="o", s=6)
            ax.scatter(p[-1, :, a], p[-1, :, b_], c=colors, marker="s", s=6)
            if bad_pts is not None:
                ax.plot(bad_pts[:, a], bad_pts[:, b_], linestyle="none", marker="o", ms=3, color=RED)
        for i in range(0 if many else n):
            c = colors[i]
            ax.plot(p[idx, i, a], p[idx, i, b_], color=c, lw=1.2)
            ax.plot(p[0, i, a], p[0, i, b_], "o", color=c, ms=5)
            ax.plot(p[-1, i, a], p[-1, i, b_], "s", color=c, ms=5)
            b = bad_rows[i]
            if len(b):
                ax.plot(p[b, i, a], p[b, i, b_], linestyle="none", marker="o", ms=3, mfc=c, mec=RED, mew=0.6)
        if len(sg):
            ax.plot(sg[:, a], sg[:, b_], linestyle="none", marker="x", color="black", ms=6)
        ax.plot(goal[a], goal[b_], marker="*", color="gold", mec="black", ms=14)
        ax.set_xlim(lo[a], hi[a])
        ax.set_ylim(lo[b_], hi[b_])
        ratio = max(ext[a], ext[b_]) / max(min(ext[a], ext[b_]), 1e-9)
        if ratio <= MAX_ASPECT:
            ax.set_aspect("equal", adjustable="box")
        else:
            title += f" (not to scale: {'xyz'[b_]} stretched)"
        ax.set_xlabel(f"{'xyz'[a]} (m)")
        ax.set_ylabel(f"{'xyz'[b_]} (m)")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    lines = []
    if any(len(b) for b in bad_rows):
        lines.append("samples beyond a limit in red")
    if obst_hit.any():
        lines.append("obstacle(s) entered: " + ", ".join(_obstacle_names(sc)[q] for q in np.flatnonzero(obst_hit)))
    if lines:
        _banner(fig, lines)
    else:
        kinds = set(obstacles.kind.tolist()) if len(C) else set()
        drawn = ("spheres drawn with radius R_O + R_S" if kinds == {SPHERE} else
                 "obstacles drawn exact (keep-out R_S around them)" if SPHERE not in kinds else
                 "spheres drawn with radius R_O + R_S, other shapes exact (keep-out R_S)")
        fig.suptitle(f"Flight (paper Fig. 8): {drawn if kinds else 'no obstacles'}; o start, square end, x sub-goals",
                     fontsize=10)
    return fig


def _obstacle_names(sc: Scenario) -> list[str]:
    # "$" would start matplotlib mathtext
    return [(o.name or f"O{k + 1}").replace("$", r"\$") for k, o in enumerate(sc.obstacles)]


def _obstacle_limit_texts(chk: Limits, obstacles: ObstacleSet) -> list[tuple[float, str]]:
    """(limit, label with its value) of each distinct obstacle-distance limit: R_O + R_S
    for spheres (centre distance), R_S for the other shapes (surface distance)."""
    out = []
    sph = obstacles.kind == SPHERE
    for R in np.unique(chk.obstacle_R[sph]):
        out.append((float(R), f"R = R_O + R_S = {R:.4g} m (centre distance)"))
    if (~sph).any():
        out.append((float(chk.R_S), f"R_S = {chk.R_S:.4g} m (surface distance)"))
    return out


def _fig_obstacle_distance(traj, sc, chk: Limits, max_points) -> Figure:
    """Fig. 9: the distance of each QUAV to each obstacle (upper panel; beyond
    MAX_OBSTACLE_CURVES curves, each obstacle's closest approach), and each QUAV's nearest
    obstacle zoomed on the limit (lower panel)."""
    t = traj.t
    n, K = traj.n, chk.K
    names = [str(s) for s in traj.names]
    onames = _obstacle_names(sc)
    fig = _new_figure((10, 7.5))
    ax1, ax2 = fig.subplots(2, 1, sharex=bool(K and n * K <= MAX_OBSTACLE_CURVES))
    lines = []
    v = chk.obstacles
    for j in sorted(_worst_per_entity(v, v.a * max(K, 1) + v.b).values(), key=lambda j: v.margin[j])[:6]:
        lines.append(f"{names[v.a[j]]} in {onames[v.b[j]]} by {-v.margin[j]:.3g} m at t={t[v.rows[j]]:.3f} s")
    spheres = np.array([o.type == "sphere" for o in sc.obstacles], dtype=bool)
    obstacles_all = ObstacleSet.from_scenario(sc) if K else None
    limit_texts = _obstacle_limit_texts(chk, obstacles_all) if obstacles_all is not None else []
    if K and n * K <= MAX_OBSTACLE_CURVES:
        obstacles = ObstacleSet.from_scenario(sc)
        agents, ks = np.divmod(np.arange(n * K), K)
        D = obstacle_distance_series(traj.p, obstacles, agents, ks, chk.R_S)
        bad = np.zeros(D.shape, dtype=bool)
        bad[v.rows, v.a * K + v.b] = True
        per_curve = max(150, max_points // max(1, K))
        for m, (i, k) in enumerate(zip(agents, ks)):
            _plot_curve(ax1, t, D[:, m], bad[:, m], agent_color(i), names[i] if k == 0 else None, per_curve, lw=0.8)
        for R, text in limit_texts:
            _limit_line(ax1, R, text)
        ax1.set_ylabel("centre distance (m)" if spheres.all() else "centre or surface distance (m)")
        ax1.set_title("Distance of each QUAV centre to each obstacle centre (paper Fig. 9)" if spheres.all() else
                      "Distance of each QUAV centre to each obstacle: to a sphere's centre, to the surface of any "
                      "other shape (paper Fig. 9)", fontsize=10)
        _legend(ax1, fontsize=8, loc="upper right")
    elif K:
        # too many curves to read: each obstacle's closest approach over the run, as a clearance
        hit = chk.obstacle_rows_bad.any(axis=0)
        ax1.plot(np.arange(K), chk.obstacle_worst, linestyle="none", marker="o", ms=3, color="#5F6368")
        ax1.plot(np.flatnonzero(hit), chk.obstacle_worst[hit], linestyle="none", marker="o", ms=5, color=RED)
        _limit_line(ax1, 0.0, "clearance 0 m (surface distance = R_S)")
        ax1.set_xlabel("obstacle (index in the scenario)")
        ax1.set_ylabel("least clearance (m)")
        ax1.set_title(f"Closest approach of any QUAV to each obstacle, surface distance - R_S (paper Fig. 9; "
                      f"{n} x {K} curves)", fontsize=10)
        ax1.set_xlim(-0.5, K - 0.5)
    else:
        ax1.text(0.5, 0.5, "no obstacles in this scenario", transform=ax1.transAxes, ha="center")
    if K:
        # nearest obstacle per agent, zoomed on the limit
        _plot_curves(ax2, t, chk.obstacle_dist, chk.obstacle_bad, [agent_color(i) for i in range(n)], names, max_points)
        for R, text in limit_texts:
            _limit_line(ax2, R, text)
        top = float(chk.obstacle_R.max()) * 4 + 0.5
        lowest = float(np.min(chk.obstacle_dist)) if chk.obstacle_dist.size else 0.0
        ax2.set_ylim(min(0.0, lowest - 0.05), top)
    ax2.set_ylabel("nearest obstacle, centre distance (m)" if spheres.all() else
                   "nearest obstacle, centre or surface distance (m)", fontsize=9)
    ax2.set_xlabel("t (s)")
    ax2.set_title("Nearest obstacle, zoomed on the limit", fontsize=10)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    _banner(fig, lines)
    return fig


def _fig_pair_distance(traj, sc, chk: Limits, max_points) -> Figure:
    """Fig. 11: the distance of every pair (beyond MAX_PAIR_CURVES pairs: each agent's
    nearest neighbour, and the largest distance of a range pair), with 2 R_S and R_C."""
    t = traj.t
    n = traj.n
    names = [str(s) for s in traj.names]
    lim = sc.limits
    fig = _new_figure((10, 6))
    ax = fig.add_subplot(1, 1, 1)
    lines = []
    for vv, word in ((chk.close, "< 2 R_S"), (chk.range, "> R_C")):
        worst = sorted(_worst_per_entity(vv, vv.a * n + vv.b).values(), key=lambda j: vv.margin[j])[:4]
        lines += [f"{names[vv.a[j]]}-{names[vv.b[j]]} {vv.value[j]:.3g} m {word} at t={t[vv.rows[j]]:.3f} s"
                  for j in worst]
    iu, ju = np.triu_indices(n, k=1)
    hi_data = chk.max_pair_distance or 0.0
    if len(iu) <= MAX_PAIR_CURVES:
        pairs = np.column_stack([iu, ju])
        D = pair_distance_series(traj.p, pairs)
        close_bad, range_bad = chk.pair_flags(pairs)
        rset = {(int(a), int(b)) for a, b in chk.range_pairs}
        for q, (i, j) in enumerate(pairs):
            color = AGENT_COLORS[q % len(AGENT_COLORS)]
            style_lbl = f"D {names[i]}-{names[j]}" + ("" if (i, j) in rset else " (no R_C limit)")
            _plot_curve(ax, t, D[:, q], close_bad[:, q] | range_bad[:, q], color, style_lbl, max_points)
        ax.set_title("Distance between every pair of QUAVs (paper Fig. 11)", fontsize=10)
    elif n > 1:
        _plot_curves(ax, t, chk.pair_nn, chk.close_bad, [agent_color(i) for i in range(n)], None, max_points, lw=0.8)
        rbad = np.zeros(len(t), dtype=bool)
        rbad[chk.range.rows] = True
        if len(chk.range_pairs):
            _plot_curve(ax, t, chk.range_max, rbad, "black", "largest range-pair distance", max_points)
        ax.set_title(f"Each QUAV's nearest neighbour; largest distance of a pair that must keep R_C "
                     f"(paper Fig. 11; {len(iu)} pairs)", fontsize=10)
        hi_data = max(float(chk.range_max.max()) if len(chk.range_pairs) else 0.0, float(chk.pair_nn.max()))
    _limit_line(ax, 2 * lim.R_S, f"2 R_S = {2 * lim.R_S:g} m")
    _limit_line(ax, lim.R_C, f"R_C = {lim.R_C:g} m")
    ax.set_ylim(0, max(lim.R_C * 1.1, hi_data * 1.05))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("pair distance (m)")
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=8, loc="upper right", ncol=2)
    _banner(fig, lines)
    return fig


def _fig_positions(traj, sc, chk, max_points) -> Figure:
    t, p = traj.t, traj.p
    names = [str(s) for s in traj.names]
    fig = _new_figure((10, 9))
    axes = fig.subplots(3, 1, sharex=True)
    bad_any = chk.agent_bad
    for c, ax in enumerate(axes):
        _plot_curves(ax, t, p[:, :, c], bad_any, [agent_color(i) for i in range(traj.n)], names, max_points)
        ax.axhline(sc.goal[c], color="gold", linestyle="--", linewidth=1.0)
        ax.set_ylabel(f"{'xyz'[c]} (m)")
        ax.grid(alpha=0.3)
    _legend(axes[0], fontsize=8, loc="lower right")
    axes[0].set_title("Positions (paper Fig. 12); dashed: goal; red: samples breaking a limit", fontsize=10)
    axes[-1].set_xlabel("t (s)")
    if bad_any.any():
        _banner(fig, ["red samples break a limit (see the other figures)"])
    return fig


def _fig_formation_error(traj, sc, chk, max_points) -> Figure:
    """Fig. 13: the formation error of every follower, as the norm ||e_i|| (linear and
    log, with the assembly threshold) and, as the paper plots it, signed per axis
    (e_i = p_i - p_leader - offset_i, x, y, z)."""
    t = traj.t
    fe = formation_errors(traj)
    names = [str(s) for s in traj.names]
    fig = _new_figure((12, 9))
    gs = fig.add_gridspec(3, 3, hspace=0.38, wspace=0.25)
    ax1 = fig.add_subplot(gs[0, :])
    ax2 = fig.add_subplot(gs[1, :], sharex=ax1)
    lead = int(traj.leader)
    foll = [i for i in range(traj.n) if i != lead]
    cols = [agent_color(i) for i in foll]
    _plot_curves(ax1, t, fe[:, foll], None, cols, [names[i] for i in foll], max_points)
    _plot_curves(ax2, t, np.maximum(fe[:, foll], 1e-6), None, cols, None, max_points)
    for ax in (ax1, ax2):
        _limit_line(ax, ASSEMBLY_THRESHOLD, f"{ASSEMBLY_THRESHOLD:g} m (assembled)")
        ax.grid(alpha=0.3)
    ax2.set_yscale("log")
    # plain tick labels: mathtext labels ("10^-2") cost a parser run each
    ax2.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax2.yaxis.set_minor_formatter(NullFormatter())
    # the project's one definition (safeform.analysis.metrics): max_i e_i <= 0.05 m held for 0.5 s
    ta = first_sustained(fe.max(axis=1) <= ASSEMBLY_TOL, t, ASSEMBLY_HOLD)
    if ta is not None:
        for ax in (ax1, ax2):
            ax.axvline(ta, color="green", linestyle="-.", linewidth=1.0)
        ax1.text(ta, ax1.get_ylim()[1], f" assembled t={ta:.2f} s", va="top", fontsize=8, color="green")
    ax1.set_ylabel("||e_i|| (m)")
    ax2.set_ylabel("||e_i|| (m, log)")
    ax1.set_title("Formation error, the norm ||e_i|| = ||p_i - p_leader - offset_i|| (paper Fig. 13 plots it "
                  "signed per axis: below)", fontsize=10)
    _legend(ax1, fontsize=8, loc="upper right")
    E = traj.p[:, foll, :] - traj.p[:, lead : lead + 1, :] - np.asarray(traj.offsets)[foll][None]
    for c in range(3):
        ax = fig.add_subplot(gs[2, c], sharex=ax1)
        _plot_curves(ax, t, E[:, :, c], None, cols, None, max_points, lw=1.0)
        ax.axhline(0.0, color="#999999", linewidth=0.8)
        ax.set_title(f"signed e_{'xyz'[c]} (paper Fig. 13)", fontsize=9)
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
        if c == 0:
            ax.set_ylabel("e (m)")
    return fig


def _fig_velocity(traj, sc, chk: Limits, max_points) -> Figure:
    t = traj.t
    v = np.asarray(traj.v, dtype=float)
    names = [str(s) for s in traj.names]
    fig = _new_figure((12, 8))
    axes = fig.subplots(2, 2, sharex=True).ravel()
    lines = []
    for c in range(3):
        ax = axes[c]
        vm = chk.v_max[c]
        _plot_curves(ax, t, v[:, :, c], chk.v_bad[:, :, c], [agent_color(i) for i in range(traj.n)], names, max_points)
        for i in np.flatnonzero(chk.v_bad[:, :, c].any(axis=0)):
            r = int(np.argmax(np.abs(v[:, i, c])))
            lines.append(f"{names[i]} |v{'xyz'[c]}| = {abs(v[r, i, c]):.4g} > {vm:g} m/s at t={t[r]:.3f} s")
        _limit_line(ax, vm, f"+v_max = {vm:g} m/s", va="top")
        _limit_line(ax, -vm, f"-v_max = {-vm:g} m/s")
        ax.set_ylabel(f"v{'xyz'[c]} (m/s)")
        ax.set_title(f"({'abc'[c]}) v{'xyz'[c]}, limit ±{vm:g} m/s", fontsize=10)
        _limit_view(ax, t, v[:, :, c], -vm, vm)
    ax = axes[3]
    _plot_curves(ax, t, chk.speed, chk.speed_bad, [agent_color(i) for i in range(traj.n)], names, max_points)
    for i in np.flatnonzero(chk.speed_bad.any(axis=0)):
        r = int(np.argmax(chk.speed[:, i]))
        lines.append(f"{names[i]} speed {chk.speed[r, i]:.4g} > {chk.speed_max:.4g} m/s at t={t[r]:.3f} s")
    _limit_line(ax, chk.speed_max, f"||v_max|| = {chk.speed_max:.4g} m/s", va="top")
    _limit_view(ax, t, chk.speed, 0.0, chk.speed_max, floor=0.0)
    ax.set_ylabel("||v|| (m/s)")
    ax.set_title(f"(d) speed, limit ||v_max|| = {chk.speed_max:.4g} m/s", fontsize=10)
    for ax in axes:
        ax.grid(alpha=0.3)
    for ax in axes[2:]:
        ax.set_xlabel("t (s)")
    _legend(axes[0], fontsize=8, loc="upper right")
    if lines:
        _banner(fig, lines)
    else:
        fig.suptitle("Velocities (paper Fig. 15)", fontsize=10)
    return fig


def build_figures(traj: Trajectory, scenario: Scenario, max_points: int = MAX_POINTS,
                  limits: Limits | None = None, names: "Iterable[str] | None" = None) -> dict[str, Figure]:
    """Every figure as a matplotlib ``Figure`` (no pyplot state), keyed by file name
    (see :data:`FIGURE_FILES`).


    ``limits`` is the run's :class:`~safeform.analysis.limits.Limits` if already computed
    (default: :func:`~safeform.analysis.limits.limits_of`, computed once per trajectory).
    ``names`` builds only those of :data:`FIGURE_FILES` (default all).
    """
    chk = limits if limits is not None else limits_of(traj, scenario)
    builders = {
        "flight_3d.png": _fig_flight_3d,
        "obstacle_distance.png": _fig_obstacle_distance,
        "pair_distance.png": _fig_pair_distance,
        "positions.png": _fig_positions,
        "formation_error.png": _fig_formation_error,
        "velocity.png": _fig_velocity,
    }
    wanted = None if names is None else set(names)  # a subset, e.g. one figure per worker process
    return {name: build(traj, scenario, chk, max_points) for name, build in builders.items()
            if wanted is None or name in wanted}


def render_figures(traj: Trajectory, scenario: Scenario, max_points: int = MAX_POINTS,
                   limits: Limits | None = None, names: "Iterable[str] | None" = None) -> dict[str, bytes]:
    """Render every figure of :func:`build_figures` (or those in ``names``) to PNG bytes, keyed by file name."""
    return {name: _png_bytes(fig) for name, fig in build_figures(traj, scenario, max_points, limits, names).items()}


def write_figures(traj: Trajectory, scenario: Scenario, out_dir: str | Path, max_points: int = MAX_POINTS,
                  limits: Limits | None = None) -> list[Path]:
    """Write the run's figures as PNG files into ``out_dir``; return their paths.

    Files (in this order): ``flight_3d.png`` (Fig. 8: the flight in 3-D, four views,
    obstacles as spheres of radius R_O + R_S, trails, start, end, sub-goals and goal),
    ``obstacle_distance.png`` (Fig. 9), ``pair_distance.png`` (Fig. 11, with 2 R_S and
    R_C), ``positions.png`` (Fig. 12), ``formation_error.png`` (Fig. 13, with the
    0.05 m assembly threshold) and ``velocity.png`` (Fig. 15, with ±v_max and ||v_max||).

    Every sample beyond a hard limit is drawn in red, as the one per-sample checker
    (:mod:`safeform.analysis.limits`) finds it from ``traj`` and ``scenario``. Curves are
    decimated to about ``max_points`` points, keeping each bin's minimum and maximum.
    Each file is rendered in memory, then written atomically.

    Args:
        traj: the recorded run.
        scenario: the scenario it flew (limits, obstacles, goal).
        out_dir: folder to write into (created if missing).
        max_points: plotted points per curve (before the extremes are added back).
        limits: the run's limit checks, if already computed.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, data in render_figures(traj, scenario, max_points, limits).items():
        path = out_dir / name
        atomic_write(path, lambda fh, data=data: fh.write(data))
        paths.append(path)
    return paths
