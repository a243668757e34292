"""What the export formats share: names, tolerances, rates, the frames and the export's error.

Kept apart from :mod:`safeform.flight.export` so that the writer and
:mod:`safeform.flight.readback` both import it and not each other.
"""

from __future__ import annotations

import math

import numpy as np

from safeform.errors import SafeformError

FORMATS = ("crazyswarm2", "cflib", "px4", "ros2")
#: Fit tolerance per axis at every recorded sample, m (the promise is 1 cm; this leaves room).
FIT_TOLERANCE = 0.005
#: What the exported files must match the record within at every sample, m.
MATCH_TOLERANCE = 0.01
#: Rate of the PX4 setpoint stream and of the ROS 2 samples, Hz.
PX4_RATE = 50.0
#: Bytes of Crazyflie trajectory memory (cflib checks the pieces against this).
TRAJECTORY_MEMORY = 4096
#: Name of the manifest that marks a folder as written by ``safeform export``.
MANIFEST = "export.json"


class ExportError(SafeformError):
    """The run cannot be exported in this format (e.g. it does not fit the trajectory memory)."""


CSV_HEADER = ",".join(["duration"] + [f"{ax}^{j}" for ax in ("x", "y", "z", "yaw") for j in range(8)])
PX4_COLUMNS = ("timestamp", "x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az", "yaw")


# ---- frames -------------------------------------------------------------------------------


#: ENU -> NED: (north, east, down) = (y, x, -z); the matrix is its own inverse.
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def enu_to_ned(x_enu: np.ndarray, origin_enu: np.ndarray | None = None) -> np.ndarray:
    """Positions (..., 3) ENU m -> NED m about ``origin_enu`` (3,) ENU (None: vectors, no shift).

    PX4's local frame is NED with its origin where the vehicle's estimator started: the
    export takes each vehicle's origin on the ground below its start, (x0, y0, 0) ENU.
    """
    x = np.asarray(x_enu, dtype=float)
    if origin_enu is not None:
        x = x - np.asarray(origin_enu, dtype=float)
    return x @ ENU_TO_NED.T


def ned_to_enu(x_ned: np.ndarray, origin_enu: np.ndarray | None = None) -> np.ndarray:
    """The inverse of :func:`enu_to_ned`."""
    x = np.asarray(x_ned, dtype=float) @ ENU_TO_NED.T
    return x if origin_enu is None else x + np.asarray(origin_enu, dtype=float)


def enu_yaw_to_ned(yaw_enu: float) -> float:
    """Heading ENU (rad from east, counter-clockwise) -> NED (rad from north, clockwise)."""
    return float((math.pi / 2 - yaw_enu + math.pi) % (2 * math.pi) - math.pi)
