"""The plots of a sweep campaign: the violation rate per filter kind and the time histograms.

Drawn from ``safeform.workflows.sweep``'s summary and rows; here because matplotlib lives in
``safeform.present`` only.
"""

from __future__ import annotations

import io
from pathlib import Path

from safeform.sim.trajectory import atomic_write


def write_plots(out: Path, s: dict, rows: list[dict]) -> list[Path]:
    """``violation_rate.png`` (per filter kind) and ``times.png`` (histograms)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def save(fig, name):
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        plt.close(fig)
        atomic_write(out / name, lambda fh: fh.write(buf.getvalue()))
        return out / name

    paths = []
    kinds = list(s["per_filter"])
    fig, ax = plt.subplots(figsize=(5, 3.4))
    rates = [s["per_filter"][k]["violation_rate"] or 0.0 for k in kinds]
    bars = ax.bar(kinds, rates, color=["#4c72b0" if k == "qp" else "#c44e52" for k in kinds])
    for b, k in zip(bars, kinds):
        f = s["per_filter"][k]
        ax.annotate(f"{f['violated']}/{f['completed']}", (b.get_x() + b.get_width() / 2, b.get_height()),
                    ha="center", va="bottom", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("violation rate (audit failed)")
    ax.set_xlabel("filter")
    ax.set_title("hard-limit violations per filter kind")
    fig.tight_layout()
    paths.append(save(fig, "violation_rate.png"))

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    times_axes(axes, kinds, rows)
    fig.tight_layout()
    paths.append(save(fig, "times.png"))
    return paths


def times_axes(axes, kinds: list[str], rows: list[dict]) -> None:
    """Draw the assembly and arrival time histograms of ``times.png`` on two axes.

    Counts are whole runs (integer ticks). A filter kind with no run where it happened
    still gets its legend entry, "(0 of N)", and a note on the axis, so a group where
    nothing arrived is shown, not dropped."""
    from matplotlib.ticker import MaxNLocator

    for ax, key in zip(axes, ("assembly_time", "arrival_time")):
        empty = []
        for k in kinds:
            done = [r for r in rows if r["status"] == "ok" and r.get("filter") == k]
            vals = [r[key] for r in done if r.get(key) is not None]
            if vals:
                ax.hist(vals, bins=20, alpha=0.6, label=f"{k} ({len(vals)} of {len(done)})")
            else:
                ax.bar([], [], label=f"{k} (0 of {len(done)})")  # a legend entry for the empty group
                empty.append(f"{k}: never in {len(done)} run{'s' if len(done) != 1 else ''}")
        if empty:
            ax.text(0.5, 0.5, "\n".join(empty), transform=ax.transAxes, ha="center", va="center", fontsize=9,
                    gid="zero-group")
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel(f"{key.replace('_', ' ')} (s)")
        ax.set_ylabel("runs")
        ax.set_title(key.replace("_", " ") + " (runs where it happened)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
