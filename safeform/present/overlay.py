"""Overlaid figures of a comparison and of sensitivity studies (matplotlib, Agg).

Each ``*_png`` function takes measured results and returns PNG bytes; ``write_overlays``
writes them atomically. Units: s, m. Curves are decimated to about MAX_POINTS points
per variant, keeping each bin's extremes.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from safeform.present.figures import AGENT_COLORS  # noqa: E402
from safeform.world.geometry import ObstacleSet  # noqa: E402
from safeform.analysis.metrics import formation_errors, obstacle_clearances, pair_distances  # noqa: E402
from safeform.sim.trajectory import atomic_write  # noqa: E402

if TYPE_CHECKING:  # the results it draws are made a layer up, in workflows
    from safeform.workflows.compare import Comparison, SensitivityStudy

MAX_POINTS = 2000
OVERLAY_FILES = ("compare_formation_error.png", "compare_z_error.png", "compare_leader_path.png",
                 "compare_distances.png")


def _decimate(t: np.ndarray, y: np.ndarray, fn=np.max) -> tuple[np.ndarray, np.ndarray]:
    if len(t) <= MAX_POINTS:
        return t, y
    k = int(np.ceil(len(t) / MAX_POINTS))
    m = len(t) // k * k
    return t[:m:k], fn(y[:m].reshape(-1, k), axis=1)


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


#: The one style of a limit line, as in the run figures (never used for data).
LIMIT_STYLE = dict(color="black", linestyle="--", linewidth=1.0)
#: The paper's Fig. 14 compares these two variants, under these names.
Z_ERROR_VARIANTS = {"paper": "with segmentation (paper)", "protocol4": "without segmentation (protocol (4))"}


def _palette(axes) -> None:
    """The run figures' colour-blind-safe colours, in order, on every axis given."""
    for ax in np.atleast_1d(axes):
        ax.set_prop_cycle(color=AGENT_COLORS)


def _limit(ax, y: float, text: str) -> None:
    """A horizontal limit line in LIMIT_STYLE, labelled with its value at the axis' left."""
    ax.axhline(y, **LIMIT_STYLE)
    ax.annotate(f" {text}", xy=(0.0, y), xycoords=("axes fraction", "data"), va="bottom", fontsize=8,
                gid="limit-label", annotation_clip=False)


def _per_variant(comp: Comparison, series, ylabel: str, title: str, log: bool = False, extra=None,
                 only: dict[str, str] | None = None):
    """One curve per variant of ``series(trajectory) -> (T,)`` against time (a Figure).
    ``only`` maps the variants to draw to their legend names (default: all, by name)."""
    from matplotlib.ticker import FormatStrFormatter

    fig, ax = plt.subplots(figsize=(9, 4.5))
    _palette(ax)
    outcomes = [o for o in comp.outcomes if only is None or o.variant.name in only]
    for o in outcomes:
        tr = o.result.trajectory
        t, y = _decimate(tr.t, series(tr))
        label = o.variant.name if only is None else only[o.variant.name]
        (ax.semilogy if log else ax.plot)(t, np.maximum(y, 1e-4) if log else y, label=label, lw=1.2)
    if log:
        ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    if extra is not None:
        extra(ax)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(f"{comp.scenario.name}: {title}")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    return fig


def formation_error_figure(comp: Comparison):
    """Max follower formation error vs time per variant (log scale), 0.05 m marked."""
    return _per_variant(comp, lambda tr: formation_errors(tr).max(axis=1), "max_i ||e_i|| (m, log)",
                        "formation error (paper Figs. 10, 13)", log=True,
                        extra=lambda ax: _limit(ax, 0.05, "assembly tolerance 0.05 m"))


def formation_error_png(comp: Comparison) -> bytes:
    """PNG of :func:`formation_error_figure`."""
    return _png(formation_error_figure(comp))


def z_error_figure(comp: Comparison):
    """The paper's Fig. 14: the followers' largest z-axis error to the leader, with and
    without segmentation (variants ``paper`` and ``protocol4``; every variant if either
    did not run)."""
    def dz(tr):
        return np.abs(tr.p[:, :, 2] - tr.p[:, [tr.leader], 2] - tr.offsets[None, :, 2]).max(axis=1)

    names = {o.variant.name for o in comp.outcomes}
    only = Z_ERROR_VARIANTS if set(Z_ERROR_VARIANTS) <= names else None
    return _per_variant(comp, dz, "max_i |z_i - z_L - o_iz| (m)", "z-axis position error, with and without "
                        "segmentation (paper Fig. 14)", only=only)


def z_error_png(comp: Comparison) -> bytes:
    """PNG of :func:`z_error_figure`."""
    return _png(z_error_figure(comp))


def leader_path_png(comp: Comparison) -> bytes:
    """The leader's path per variant in the x-y and x-z planes; obstacles as their
    bounding spheres grown by R_S (exact for spheres), projected."""
    sc = comp.scenario
    obs = ObstacleSet.from_scenario(sc)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    _palette(axes)
    for ax, (a, b, lab) in zip(axes, [(0, 1, "y"), (0, 2, "z")]):
        for c, r in zip(obs.centers, obs.radii + sc.limits.R_S):
            ax.add_patch(plt.Circle((c[a], c[b]), r, color="0.6", alpha=0.5))
        for o in comp.outcomes:
            p = o.result.trajectory.p[:, o.result.trajectory.leader]
            k = max(1, len(p) // MAX_POINTS)
            ax.plot(p[::k, a], p[::k, b], label=o.variant.name, lw=1.1)
        ax.plot(*np.asarray(sc.goal)[[a, b]], "k*", ms=12, label="goal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel(f"{lab} (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{sc.name}: leader paths (obstacles' bounding spheres grown by R_S, projected)")
    return _png(fig)


def distances_figure(comp: Comparison):
    """Min obstacle clearance, min and max pair distance vs time per variant, with their
    limits as black dashed lines labelled with their values, and one legend for all."""
    sc = comp.scenario
    obs = ObstacleSet.from_scenario(sc)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.8))
    fig.subplots_adjust(left=0.05, right=0.99, top=0.84, bottom=0.22, wspace=0.25)
    _palette(axes)
    for o in comp.outcomes:
        tr = o.result.trajectory
        if len(obs):
            d = obstacle_clearances(tr, obs, sc.limits.R_S)  # exact for every shape
            t, y = _decimate(tr.t, d.reshape(tr.T, -1).min(axis=1), np.min)
            axes[0].plot(t, y, label=o.variant.name, lw=1.1)
        pd, _ = pair_distances(tr)
        if pd.size:
            t, y = _decimate(tr.t, pd.min(axis=1), np.min)
            line, = axes[1].plot(t, y, lw=1.1, label=o.variant.name)
            t, y = _decimate(tr.t, pd.max(axis=1), np.max)
            axes[2].plot(t, y, lw=1.1, color=line.get_color())
    _limit(axes[0], 0.0, "clearance 0 m (surface distance = R_S)")
    axes[0].set_title("least obstacle clearance")
    axes[0].set_ylabel("surface distance - R_S (m)")
    _limit(axes[1], 2 * sc.limits.R_S, f"2 R_S = {2 * sc.limits.R_S:g} m")
    axes[1].set_title("least pair distance")
    axes[1].set_ylabel("pair distance (m)")
    _limit(axes[2], sc.limits.R_C, f"R_C = {sc.limits.R_C:g} m")
    axes[2].set_title("largest pair distance")
    axes[2].set_ylabel("pair distance (m)")
    for ax in axes:
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
    handles, labels = axes[1].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 5), fontsize=8, frameon=False)
    fig.suptitle(f"{sc.name}: distances against their limits (black dashed)", fontsize=10)
    return fig


def distances_png(comp: Comparison) -> bytes:
    """PNG of :func:`distances_figure`."""
    return _png(distances_figure(comp))


def sensitivity_figure(studies: list[SensitivityStudy], bound: float | None = None, xlabel: str = ""):
    """Assembly and arrival time and the late formation error vs the swept value, one
    line per study. A run that never assembled or arrived is a marker ("never") on the
    axis' top edge, not a value on the time axis."""
    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.6))
    fig.subplots_adjust(left=0.05, right=0.99, top=0.84, bottom=0.15, wspace=0.25)
    _palette(axes)
    xs = [p.value for s in studies for p in s.points]
    logx = bool(xs) and min(xs) > 0 and max(xs) / min(xs) > 50
    for s in studies:
        x = np.array([p.value for p in s.points], dtype=float)
        for ax, key in zip(axes[:2], ("assembly_time", "arrival_time")):
            y = np.array([np.nan if getattr(p, key) is None else getattr(p, key) for p in s.points], dtype=float)
            line, = ax.plot(x, y, "o-", label=s.variant)
            never = np.isnan(y)
            if never.any():
                ax.plot(x[never], np.full(never.sum(), 0.97), linestyle="none", marker="v", ms=8, mfc="none",
                        mec=line.get_color(), mew=1.5, transform=ax.get_xaxis_transform(), clip_on=False,
                        gid="never", label=f"{s.variant}: never")
        axes[2].semilogy(x, [max(p.late_formation_error_max, 1e-4) for p in s.points], "o-", label=s.variant)
    for ax in axes[:2]:
        if not any(np.isfinite(ln.get_ydata()).any() for ln in ax.get_lines() if ln.get_gid() != "never"):
            ax.set_ylim(0, 1)
            ax.set_yticks([])
            ax.text(0.5, 0.5, "never, in every run", transform=ax.transAxes, ha="center", va="center", fontsize=10)
    axes[2].yaxis.set_major_locator(LogLocator(base=10, numticks=6))
    axes[2].yaxis.set_major_formatter(FormatStrFormatter("%g"))
    axes[2].yaxis.set_minor_formatter(NullFormatter())
    for ax, (title, ylab) in zip(axes, (("formation assembled", "time (s); \u25bd never"),
                                        ("leader arrival", "time (s); \u25bd never"),
                                        ("max formation error in the last second", "error (m, log)"))):
        if bound is not None:
            ax.axvline(bound, **LIMIT_STYLE, label=f"delay bound = {bound:.3g}")
        if logx:
            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylab)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"Sensitivity to {xlabel or 'the swept value'}" + (" (log axis)" if logx else ""), fontsize=11)
    return fig


def sensitivity_png(studies: list[SensitivityStudy], bound: float | None = None, xlabel: str = "") -> bytes:
    """PNG of :func:`sensitivity_figure`."""
    return _png(sensitivity_figure(studies, bound, xlabel))


def write_overlays(comp: Comparison, folder: str | Path) -> list[Path]:
    """Write the comparison's overlaid figures (OVERLAY_FILES) into ``folder``."""
    folder = Path(folder)
    makers = (formation_error_png, z_error_png, leader_path_png, distances_png)
    out = []
    for name, make in zip(OVERLAY_FILES, makers):
        path = folder / name
        data = make(comp)
        atomic_write(path, lambda fh, data=data: fh.write(data))
        out.append(path)
    return out
