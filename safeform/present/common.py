"""What the outputs share without matplotlib: the colours and the figures' file names.

Kept apart from :mod:`safeform.present.figures` so that the playback page and the report
can be written without importing matplotlib (``safeform plan`` draws the figures in
another process, :mod:`safeform.present.figure_jobs`).
"""

from __future__ import annotations

#: The colour of a violating sample, everywhere.
RED = "#e00000"
#: Colour-blind-safe agent colours (Okabe & Ito's palette without its vermillion and
#: yellow, plus Tol's indigo and olive): every two of them, and each against RED, stay
#: apart under simulated protanopia, deuteranopia and tritanopia (tests/test_figures_report.py).
AGENT_COLORS = ["#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#332288", "#999933"]


def agent_color(i: int) -> str:
    """Colour of agent ``i`` (no agent is ever red: red means violation)."""
    return AGENT_COLORS[i % len(AGENT_COLORS)]


#: The run folder's figures, in the order the report shows them
#: (:func:`safeform.present.figures.write_figures` says what each one draws).
FIGURE_FILES = (
    "flight_3d.png",
    "obstacle_distance.png",
    "pair_distance.png",
    "positions.png",
    "formation_error.png",
    "velocity.png",
)
