"""The ROS 2 export: one MCAP file (ros2 profile, CDR) that Foxglove and ``ros2 bag`` open.

Topics (frame ``world``: the plan's ENU frame, m; times from the start of the record):

* ``/safeform/trajectory``: ``trajectory_msgs/msg/MultiDOFJointTrajectory``, one message;
  a joint per drone (its name), a point per sample at :data:`safeform.flight.formats.PX4_RATE`
  Hz with each drone's transform (translation; identity rotation), velocity and acceleration.
* ``/safeform/<agent>/path``: ``nav_msgs/msg/Path``, one message per drone, a pose per sample.
* ``/safeform/obstacles``: ``visualization_msgs/msg/MarkerArray``, one message: the obstacles
  (sphere, cube, cylinder, mesh resource) and, translucent, each inflated by R_S.
* ``/safeform/safety_spheres``: ``visualization_msgs/msg/MarkerArray`` per sample: a sphere
  of radius R_S around each drone.

The message definitions are ROS 2 Humble's, written out below (the file carries them, so
a reader needs no ROS installation).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from safeform.world.scenario import Scenario

if TYPE_CHECKING:
    from safeform.flight.export import Stream

TOPICS = {"trajectory": "/safeform/trajectory", "path": "/safeform/{agent}/path",
          "obstacles": "/safeform/obstacles", "safety_spheres": "/safeform/safety_spheres"}
FRAME = "world"

_DEFS = {
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "builtin_interfaces/Duration": "int32 sec\nuint32 nanosec",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x\nfloat64 y\nfloat64 z\nfloat64 w",
    "geometry_msgs/Transform": "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose",
    "std_msgs/ColorRGBA": "float32 r\nfloat32 g\nfloat32 b\nfloat32 a",
    "trajectory_msgs/MultiDOFJointTrajectoryPoint": (
        "geometry_msgs/Transform[] transforms\ngeometry_msgs/Twist[] velocities\n"
        "geometry_msgs/Twist[] accelerations\nbuiltin_interfaces/Duration time_from_start"),
    "trajectory_msgs/MultiDOFJointTrajectory": (
        "std_msgs/Header header\nstring[] joint_names\ntrajectory_msgs/MultiDOFJointTrajectoryPoint[] points"),
    "nav_msgs/Path": "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses",
    "visualization_msgs/Marker": (
        "int32 SPHERE=2\nint32 CUBE=1\nint32 CYLINDER=3\nint32 MESH_RESOURCE=10\nint32 ADD=0\n"
        "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\n"
        "geometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\n"
        "bool frame_locked\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring text\n"
        "string mesh_resource\nbool mesh_use_embedded_materials"),
    "visualization_msgs/MarkerArray": "visualization_msgs/Marker[] markers",
}
_DEPS = {
    "trajectory_msgs/MultiDOFJointTrajectory": [
        "std_msgs/Header", "builtin_interfaces/Time", "trajectory_msgs/MultiDOFJointTrajectoryPoint",
        "geometry_msgs/Transform", "geometry_msgs/Vector3", "geometry_msgs/Quaternion", "geometry_msgs/Twist",
        "builtin_interfaces/Duration"],
    "nav_msgs/Path": ["std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/PoseStamped", "geometry_msgs/Pose",
                      "geometry_msgs/Point", "geometry_msgs/Quaternion"],
    "visualization_msgs/MarkerArray": [
        "visualization_msgs/Marker", "std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Pose",
        "geometry_msgs/Point", "geometry_msgs/Quaternion", "geometry_msgs/Vector3", "std_msgs/ColorRGBA",
        "builtin_interfaces/Duration"],
}


def msgdef(name: str) -> str:
    """The concatenated ROS 2 message definition of ``name`` ('pkg/Type') with its dependencies."""
    sep = "=" * 80
    parts = [_DEFS[name]] + [f"{sep}\nMSG: {dep}\n{_DEFS[dep]}" for dep in _DEPS[name]]
    return "\n".join(parts) + "\n"


def _stamp(t: float) -> dict:
    ns = int(round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _vec(x) -> dict:
    return {"x": float(x[0]), "y": float(x[1]), "z": float(x[2])}


def _header(t: float) -> dict:
    return {"stamp": _stamp(t), "frame_id": FRAME}


_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _quat(rpy) -> dict:
    r, p, y = (float(a) / 2 for a in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return {"x": float(sr * cp * cy - cr * sp * sy), "y": float(cr * sp * cy + sr * cp * sy),
            "z": float(cr * cp * sy - sr * sp * cy), "w": float(cr * cp * cy + sr * sp * sy)}


def _marker(t: float, ns: str, mid: int, kind: int, pos, scale, rgba, quat=None, mesh: str = "") -> dict:
    return {"header": _header(t), "ns": ns, "id": mid, "type": kind, "action": 0,
            "pose": {"position": _vec(pos), "orientation": quat or _IDENTITY}, "scale": _vec(scale),
            "color": dict(zip("rgba", map(float, rgba))), "lifetime": {"sec": 0, "nanosec": 0},
            "frame_locked": False, "points": [], "colors": [], "text": "", "mesh_resource": mesh,
            "mesh_use_embedded_materials": False}


def obstacle_markers(sc: Scenario) -> list[dict]:
    """Markers of every obstacle (opaque) and of it inflated by R_S (translucent), at t = 0."""
    R_S = float(sc.limits.R_S)
    out: list[dict] = []
    solid, halo = (0.55, 0.55, 0.6, 1.0), (1.0, 0.4, 0.2, 0.25)
    for k, ob in enumerate(sc.obstacles):
        if ob.type == "sphere":
            out.append(_marker(0.0, "obstacles", k, 2, ob.center, [2 * ob.radius] * 3, solid))
            out.append(_marker(0.0, "obstacles_inflated", k, 2, ob.center, [2 * (ob.radius + R_S)] * 3, halo))
        elif ob.type == "box":
            q = _quat(ob.rpy)
            out.append(_marker(0.0, "obstacles", k, 1, ob.center, ob.size, solid, q))
            out.append(_marker(0.0, "obstacles_inflated", k, 1, ob.center, [s + 2 * R_S for s in ob.size], halo, q))
        elif ob.type == "cylinder":
            out.append(_marker(0.0, "obstacles", k, 3, ob.center, [2 * ob.radius, 2 * ob.radius, ob.height], solid))
            out.append(_marker(0.0, "obstacles_inflated", k, 3, ob.center,
                               [2 * (ob.radius + R_S), 2 * (ob.radius + R_S), ob.height + 2 * R_S], halo))
        else:  # mesh: the file itself (no inflated copy; the audit measures it exactly)
            out.append(_marker(0.0, "obstacles", k, 10, ob.position, [ob.scale] * 3, solid, _quat(ob.rpy),
                               mesh=Path(ob.file).resolve().as_uri()))
    return out


def write_mcap(path: Path, s: "Stream", sc: Scenario) -> None:
    """Write the MCAP file of the sampled record ``s`` (see the module docstring)."""
    from mcap_ros2.writer import Writer

    names = list(sc.names)
    R_S = float(sc.limits.R_S)
    zero = {"x": 0.0, "y": 0.0, "z": 0.0}
    with open(path, "wb") as fh:
        w = Writer(fh)
        traj_schema = w.register_msgdef("trajectory_msgs/msg/MultiDOFJointTrajectory",
                                        msgdef("trajectory_msgs/MultiDOFJointTrajectory"))
        path_schema = w.register_msgdef("nav_msgs/msg/Path", msgdef("nav_msgs/Path"))
        marker_schema = w.register_msgdef("visualization_msgs/msg/MarkerArray", msgdef("visualization_msgs/MarkerArray"))
        t0 = float(s.t[0])
        points = [{"transforms": [{"translation": _vec(s.p[k, i]), "rotation": _IDENTITY} for i in range(len(names))],
                   "velocities": [{"linear": _vec(s.v[k, i]), "angular": zero} for i in range(len(names))],
                   "accelerations": [{"linear": _vec(s.a[k, i]), "angular": zero} for i in range(len(names))],
                   "time_from_start": _stamp(float(s.t[k]) - t0)} for k in range(len(s.t))]
        w.write_message(TOPICS["trajectory"], traj_schema,
                        {"header": _header(t0), "joint_names": names, "points": points}, log_time=0, publish_time=0)
        for i, name in enumerate(names):
            poses = [{"header": _header(float(s.t[k])),
                      "pose": {"position": _vec(s.p[k, i]), "orientation": _IDENTITY}} for k in range(len(s.t))]
            w.write_message(TOPICS["path"].format(agent=name), path_schema, {"header": _header(t0), "poses": poses},
                            log_time=0, publish_time=0)
        w.write_message(TOPICS["obstacles"], marker_schema, {"markers": obstacle_markers(sc)}, log_time=0,
                        publish_time=0)
        for k in range(len(s.t)):
            tk = float(s.t[k])
            ns = int(round((tk - t0) * 1e9))
            markers = [_marker(tk, "safety_spheres", i, 2, s.p[k, i], [2 * R_S] * 3, (0.2, 0.6, 1.0, 0.35))
                       for i in range(len(names))]
            w.write_message(TOPICS["safety_spheres"], marker_schema, {"markers": markers}, log_time=ns,
                            publish_time=ns, sequence=k)
        w.finish()
