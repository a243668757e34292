"""The obstacle models of a scenario file, and the strict base every schema model uses.

Kept apart from :mod:`safeform.world.scenario` so that the geometry can be built from
them without importing the whole scenario schema (which itself checks scenarios with
the geometry).
"""

from __future__ import annotations

from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field

Vec3 = tuple[float, float, float]
PositiveVec3 = tuple[
    Annotated[float, Field(gt=0)], Annotated[float, Field(gt=0)], Annotated[float, Field(gt=0)]
]
Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]


class Strict(BaseModel):
    """The base of every schema model: unknown keys, NaN and infinity are errors; frozen."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, populate_by_name=True)


class SphereObstacle(Strict):
    """A sphere of radius R_O (the obstacle's own radius, without R_S)."""

    type: Literal["sphere"]
    name: str | None = None
    center: Vec3
    radius: Positive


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
    radius: Positive
    height: Positive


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
    scale: Positive = 1.0


#: Obstacle types a scenario may use (the ``type`` key).
OBSTACLE_TYPES = ("sphere", "box", "cylinder", "mesh")

Obstacle = Annotated[Union[SphereObstacle, BoxObstacle, CylinderObstacle, MeshObstacle], Field(discriminator="type")]
