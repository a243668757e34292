"""The obstacle models of a scenario file, and the strict base every schema model uses.

Kept apart from :mod:`safeform.world.scenario` so that the geometry can be built from
them without importing the whole scenario schema (which itself checks scenarios with
the geometry).
"""

from __future__ import annotations

from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field
from pydantic import Strict as _StrictType

#: The largest magnitude a coordinate or length may have, m (1000 km). Beyond it the
#: geometry and the figures lose every digit (1e308 m overflows to infinity on squaring).
MAX_COORD = 1.0e6
#: The largest magnitude any other number may have (gains, weights, times in s).
MAX_NUMBER = 1.0e9

#: A real number: booleans and strings are refused (``dt: true`` is not 1.0); ints pass.
Number = Annotated[float, _StrictType(), Field(ge=-MAX_NUMBER, le=MAX_NUMBER)]
#: A whole number: booleans, strings and floats (even 3.0) are refused.
Integer = Annotated[int, _StrictType()]
#: A true/false switch: only ``true`` or ``false``.
Boolean = Annotated[bool, _StrictType()]
Coord = Annotated[float, _StrictType(), Field(ge=-MAX_COORD, le=MAX_COORD)]
PositiveCoord = Annotated[float, _StrictType(), Field(gt=0, le=MAX_COORD)]
Vec3 = tuple[Coord, Coord, Coord]
PositiveVec3 = tuple[PositiveCoord, PositiveCoord, PositiveCoord]
Positive = Annotated[float, _StrictType(), Field(gt=0, le=MAX_NUMBER)]
NonNegative = Annotated[float, _StrictType(), Field(ge=0, le=MAX_NUMBER)]


class Strict(BaseModel):
    """The base of every schema model: unknown keys, NaN and infinity are errors; frozen."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, populate_by_name=True)


class SphereObstacle(Strict):
    """A sphere of radius R_O (the obstacle's own radius, without R_S)."""

    type: Literal["sphere"]
    name: str | None = None
    center: Vec3
    radius: PositiveCoord


class BoxObstacle(Strict):
    """A box: ``size`` the full edge lengths (m) along its own axes, turned by ``rpy``.

    ``rpy`` = (roll, pitch, yaw) in radians; the box's axes in the world are the columns
    of R = Rz(yaw) Ry(pitch) Rx(roll).
    """

    type: Literal["box"]
    name: str | None = None
    center: Vec3
    size: PositiveVec3
    rpy: Vec3 = (0.0, 0.0, 0.0)


class CylinderObstacle(Strict):
    """A vertical cylinder: axis along z through ``center`` (the axis' midpoint), m."""

    type: Literal["cylinder"]
    name: str | None = None
    center: Vec3
    radius: PositiveCoord
    height: PositiveCoord


class MeshObstacle(Strict):
    """A triangle mesh read from an STL or OBJ file, scaled, turned by ``rpy``, moved to ``position``.

    A file vertex x lands at position + R (scale x), R = Rz(yaw) Ry(pitch) Rx(roll).
    ``file`` is relative to the scenario file's folder (to the working directory for a
    scenario given as a mapping); once loaded it holds the resolved absolute path, so the
    copy of the scenario in a run folder still finds the mesh.
    """

    type: Literal["mesh"]
    name: str | None = None
    file: Annotated[str, Field(min_length=1)]
    position: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)
    scale: Annotated[float, _StrictType(), Field(gt=0, le=MAX_COORD)] = 1.0


#: Obstacle types a scenario may use (the ``type`` key).
OBSTACLE_TYPES = ("sphere", "box", "cylinder", "mesh")

Obstacle = Annotated[Union[SphereObstacle, BoxObstacle, CylinderObstacle, MeshObstacle], Field(discriminator="type")]
