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


def _per_variant(comp: Comparison, series, ylabel: str, title: str, log: bool = False, extra=None) -> bytes:
    """One curve per variant of ``series(trajectory) -> (T,)`` against time."""
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for o in comp.outcomes:
        tr = o.result.trajectory
        t, y = _decimate(tr.t, series(tr))
        (ax.semilogy if log else ax.plot)(t, np.maximum(y, 1e-4) if log else y, label=o.variant.name, lw=1.2)
    if extra is not None:
        extra(ax)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(f"{comp.scenario.name}: {title}")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    return _png(fig)


def formation_error_png(comp: Comparison) -> bytes:
    """Max follower formation error vs time per variant (log scale), 0.05 m marked."""
    return _per_variant(comp, lambda tr: formation_errors(tr).max(axis=1), "max_i e_i (m)",
                        "formation error (paper Figs. 10, 13)", log=True,
                        extra=lambda ax: ax.axhline(0.05, color="k", ls="--", lw=0.8, label="assembly tolerance 0.05 m"))


def z_error_png(comp: Comparison) -> bytes:
    """Followers' z-axis error to the leader (the paper's Fig. 14 comparison), per variant."""
    def dz(tr):
        return np.abs(tr.p[:, :, 2] - tr.p[:, [tr.leader], 2] - tr.offsets[None, :, 2]).max(axis=1)

    return _per_variant(comp, dz, "max_i |z_i - z_L - o_iz| (m)", "z-axis position error (paper Fig. 14)")


def leader_path_png(comp: Comparison) -> bytes:
    """The leader's path per variant in the x-y and x-z planes; obstacles as their
    bounding spheres grown by R_S (exact for spheres), projected."""
    sc = comp.scenario
    obs = ObstacleSet.from_scenario(sc)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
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


def distances_png(comp: Comparison) -> bytes:
    """Min obstacle clearance, min and max pair distance vs time per variant, with limits."""
    sc = comp.scenario
    obs = ObstacleSet.from_scenario(sc)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    for o in comp.outcomes:
        tr = o.result.trajectory
        if len(obs):
            d = obstacle_clearances(tr, obs, sc.limits.R_S)  # exact for every shape
            t, y = _decimate(tr.t, d.reshape(tr.T, -1).min(axis=1), np.min)
            axes[0].plot(t, y, label=o.variant.name, lw=1.1)
        pd, _ = pair_distances(tr)
        if pd.size:
            t, y = _decimate(tr.t, pd.min(axis=1), np.min)
            axes[1].plot(t, y, lw=1.1)
            t, y = _decimate(tr.t, pd.max(axis=1), np.max)
            axes[2].plot(t, y, lw=1.1, label=o.variant.name)
    axes[0].axhline(0, color="r", lw=0.8)
    axes[0].set_title("min obstacle clearance (m), limit 0")
    axes[1].axhline(2 * sc.limits.R_S, color="r", lw=0.8)
    axes[1].set_title(f"min pair distance (m), limit 2 R_S = {2 * sc.limits.R_S:g}")
    axes[2].axhline(sc.limits.R_C, color="r", lw=0.8)
    axes[2].set_title(f"max pair distance (m), limit R_C = {sc.limits.R_C:g}")
    for ax in axes:
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
    (axes[0] if len(obs) else axes[2]).legend(fontsize=7)
    return _png(fig)


def sensitivity_png(studies: list[SensitivityStudy], bound: float | None = None, xlabel: str = "") -> bytes:
    """Assembly and arrival time vs the swept value, one line per study; 'never' on top."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    top = 0.0
    for s in studies:
        for p in s.points:
            for v in (p.assembly_time, p.arrival_time):
                if v is not None:
                    top = max(top, v)
    never = 1.1 * top if top > 0 else 1.0
    for s in studies:
        x = [p.value for p in s.points]
        for ax, key in zip(axes[:2], ("assembly_time", "arrival_time")):
            y = [getattr(p, key) for p in s.points]
            ax.plot(x, [never if v is None else v for v in y], "o-", label=s.variant)
        axes[2].semilogy(x, [max(p.late_formation_error_max, 1e-4) for p in s.points], "o-", label=s.variant)
    for ax, title in zip(axes, ("formation assembled (s); top row = never", "leader arrival (s); top row = never",
                                "max formation error in the last second (m)")):
        if bound is not None:
            ax.axvline(bound, color="r", ls="--", lw=0.8, label="pi / (2 lambda_n)")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].axhline(never, color="0.5", lw=0.6)
    axes[1].axhline(never, color="0.5", lw=0.6)
    axes[0].legend(fontsize=7)
    return _png(fig)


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
