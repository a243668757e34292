"""Meshcat playback of a run: a standalone offline page, and a live viewer on loopback.

The scene (paths under ``/meshcat/safeform``):

* ``obstacles/<name>/core``: the obstacle, a sphere of radius R_O; ``.../inflated``: the
  translucent sphere of radius R_O + R_S that a QUAV centre must stay out of. A box,
  cylinder or mesh core is the exact shape (meshcat ``Box``, ``Cylinder`` turned from
  meshcat's y axis onto z, ``TriangularMeshGeometry``); its ``inflated`` shell is drawn
  as an outline of the keep-out region that is not exact (FCL and meshcat have no
  Minkowski sum): the box grown by R_S on every side, the cylinder grown by R_S in radius
  and at both caps, the mesh itself (translucent, to turn red).
* ``quavs/<name>``: a group moved by the animation, holding ``body`` (a sphere drawn at
  scene scale, at least 1/160 of the scene's diagonal, so that a QUAV is visible in a
  30 m world) and ``safety`` (a translucent sphere of radius R_S, true to scale).
* ``paths/<name>``: the whole path, faint; ``trails/<name>/cNNN``: the path flown so far,
  in pieces that appear as the animation passes them (red where a limit was broken).
* ``goal`` and ``subgoals/S<k>``: markers; ``ground``: a grid under the scene.
* ``links/<i>-<j>``: a red segment between two QUAVs, shown only while that pair is too
  close (< 2 R_S) or out of range (> R_C).

Anything in violation is red at the frames where it happens: a QUAV's safety sphere when
it is inside an obstacle's R_O + R_S, too close to or out of range of another QUAV, or over
a velocity limit; an obstacle's inflated sphere while a QUAV is inside it; the pair links.
A frame stands for every control step up to the next frame, so a violation lasting one
step still shows. The scene is translated so that its centre sits at meshcat's origin
(the point the camera orbits); sizes and distances are in metres, unscaled.

**Offline page.** :func:`write_playback_html` needs no server and no network: the scene
commands are recorded through ``meshcat.Visualizer(window=...)`` with a recording window
(meshcat lowers and msgpack-encodes each command exactly as it would send it), then
written into one HTML file together with meshcat's own viewer bundle
(``meshcat/viewer/dist/main.min.js``, three.js included) inline. The page decodes the
base64 commands and hands them to ``viewer.handle_command_bytearray`` in order, objects
first and the animation last. The page carries its own controls over the canvas
(play/pause, a time slider, a clock in simulated seconds), frames the scene's bounding
sphere for the window's aspect (again on resize), and lists each violation by the limit
it breaks, a click seeking the animation to its first time. The page holds no ``http(s)`` resource; the only URLs in
the bundle are the XHTML namespace string and the websocket code the page never calls.

**Live viewer.** :func:`serve_playback` runs meshcat's ``ZMQWebSocketBridge`` in a
background thread with its web server bound to 127.0.0.1 only (meshcat's own server
listens on every interface, so the application's ``listen`` is overridden) and its
command socket on a private ``ipc://`` path (no TCP port), pushes the same scene through
a ``meshcat.Visualizer`` and returns a :class:`PlaybackServer`. Its ``/static/`` page is the
offline page's panel, controls and framing around meshcat's websocket client
(:func:`render_live_html`); meshcat's "opened:"/"closed:" lines and tornado's access log
are silenced.
"""

from __future__ import annotations

import asyncio
import errno
import base64
import json
import math
import shutil
import tempfile
import threading
import webbrowser
from dataclasses import dataclass, field
from html import escape
from pathlib import Path
from typing import Any

import numpy as np

from safeform.errors import RunDirError
from safeform.analysis.limits import Limits, limits_of
from safeform.present.common import agent_color
from safeform.world.geometry import BOX, CYLINDER, SPHERE, ObstacleSet, Shape
from safeform.world.scenario import Scenario, load_scenario
from safeform.sim.trajectory import Trajectory, atomic_write_text

#: Longest animation, in frames, unless told otherwise (~30 s at 30 fps).
MAX_FRAMES = 900
#: The flown trail of each QUAV appears in this many pieces ...
TRAIL_CHUNKS = 60
#: ... or fewer, so that the trail pieces of all QUAVs are at most about this many objects.
TRAIL_OBJECTS = 1200
#: Root of the scene in meshcat's tree.
ROOT = "safeform"

_INTERPOLATE_DISCRETE = 2300  # THREE.InterpolateDiscrete
_RED = 0xE00000
_LOOPBACK = "127.0.0.1"


def _import_meshcat():
    """Import meshcat, silencing the DeprecationWarning its server module raises on import
    (it imports ``zmq.eventloop.ioloop``, deprecated since pyzmq 17)."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning, message=".*zmq.eventloop.*")
        import meshcat
        import meshcat.servers.zmqserver  # noqa: F401
    return meshcat


def _hex(color: str) -> int:
    return int(color.lstrip("#"), 16)


# ---- recording meshcat commands without a server -----------------------------------------


_PACKER = None


def _packb(data) -> bytes:
    """msgpack bytes of a lowered meshcat command, as meshcat's own umsgpack would write
    them (byte for byte), by the C msgpack (meshcat depends on both; ~10x faster)."""
    global _PACKER
    if _PACKER is None:
        import msgpack
        import umsgpack

        def ext(o):
            if isinstance(o, umsgpack.Ext):
                return msgpack.ExtType(o.type, o.data)
            raise TypeError(f"cannot pack {type(o).__name__}")

        _PACKER = msgpack.Packer(use_bin_type=True, default=ext)
    return _PACKER.pack(data)


class _RecordingWindow:
    """Stands in for ``meshcat.visualizer.ViewerWindow``: keeps each command instead of
    sending it. ``packed`` holds the msgpack bytes meshcat would put on the wire."""

    def __init__(self) -> None:
        self.commands: list[dict] = []
        self.packed: list[bytes] = []

    def send(self, command) -> None:
        data = command.lower()
        self.commands.append(data)
        self.packed.append(_packb(data))


class _ZmqWindow:
    """A ``ViewerWindow`` that talks to a bridge over ``zmq_url`` (no server start, no
    printing); used for the live viewer."""

    def __init__(self, zmq_url: str, timeout_ms: int = 10000) -> None:
        import zmq

        self.zmq_url = zmq_url
        self.web_url: str | None = None  # set by start_viewer
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.REQ)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.RCVTIMEO, timeout_ms)
        self.socket.setsockopt(zmq.SNDTIMEO, timeout_ms)
        self.socket.connect(zmq_url)

    def send(self, command) -> None:
        data = command.lower()
        self.socket.send_multipart([data["type"].encode("utf-8"), data["path"].encode("utf-8"), _packb(data)])
        self.socket.recv()

    def close(self) -> None:
        self.socket.close(linger=0)
        self.context.term()


# ---- the scene ----------------------------------------------------------------------------


@dataclass
class SceneInfo:
    """What :func:`build_scene` put in the scene.

    Attributes:
        objects: meshcat paths of every object set (e.g. ``/meshcat/safeform/quavs/L/body``).
        frames: number of animation frames; fps: their rate (frames per simulated second).
        frame_times: (frames,) simulated time of each frame, s.
        center: (3,) world point placed at meshcat's origin, m.
        violations: human-readable list of the violations coloured red (the texts of
            ``entries``).
        entries: one dict per violation: ``text`` (who, which limit, when), ``limit``
            (the limit's name), ``who`` (agent, pair or obstacle) and ``t`` (s, the start
            of its first span, where the page's entry jumps to).
        radius: radius of the sphere (centred at meshcat's origin) that holds the whole
            scene, goal, obstacles and paths included, m.
        view: (3,) unit vector, world frame, from the scene centre towards the camera.
    """

    objects: list[str] = field(default_factory=list)
    frames: int = 0
    fps: float = 0.0
    frame_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    violations: list[str] = field(default_factory=list)
    entries: list[dict] = field(default_factory=list)
    radius: float = 1.0
    view: np.ndarray = field(default_factory=lambda: np.array([1.0, -1.0, 0.7]) / math.sqrt(2.49))


def _frame_rows(t: np.ndarray, fps: float, max_frames: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Rows shown at each frame, the frame times and the clip rate (frames per second)."""
    T = len(t)
    duration = float(t[-1] - t[0]) if T > 1 else 0.0
    if T < 2 or duration <= 0:
        return np.zeros(1, dtype=int), t[:1].astype(float), float(fps)
    F = int(min(max(2, max_frames), math.floor(duration * fps) + 1, T))
    F = max(F, 2)
    times = np.linspace(t[0], t[-1], F)
    rows = np.clip(np.searchsorted(t, times, side="left"), 0, T - 1)
    rows = np.maximum.accumulate(rows)
    return rows, times, (F - 1) / duration


def _window_any(mask: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """For each frame, True if ``mask`` (T, ...) is True on any row from this frame's row
    up to (not including) the next frame's row."""
    if mask.size == 0:
        return np.zeros((len(rows),) + mask.shape[1:], dtype=bool)
    return np.maximum.reduceat(mask.astype(np.uint8), rows, axis=0).astype(bool)


def _switch_keys(flags: np.ndarray) -> list[int]:
    """Frames at which a boolean series changes (always including frame 0)."""
    f = np.asarray(flags, dtype=bool)
    return [0] + [int(k) for k in np.flatnonzero(f[1:] != f[:-1]) + 1]


def _rotation_x_to(d: np.ndarray) -> list[float]:
    """Quaternion (x, y, z, w) turning the x axis onto unit vector ``d``."""
    x = np.array([1.0, 0.0, 0.0])
    c = float(np.clip(x @ d, -1.0, 1.0))
    axis = np.cross(x, d)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return [0.0, 0.0, 0.0, 1.0] if c > 0 else [0.0, 0.0, 1.0, 0.0]
    axis /= s
    half = math.atan2(s, c) / 2
    return [*(axis * math.sin(half)).tolist(), math.cos(half)]


def _obstacle_geometry(g, shape: Shape, R_S: float):
    """meshcat geometries (core, inflated outline) of an obstacle and their transform (4, 4).

    Sphere: radius R_O and R_O + R_S. Box: the box, and the box grown by R_S per side.
    Cylinder: meshcat's cylinder has its axis along y, turned onto z; grown by R_S in
    radius and height for the outline. Mesh: its triangles (world coordinates), twice.
    """
    tf = np.eye(4)
    tf[:3, 3] = shape.center
    if shape.kind == SPHERE:
        r = float(shape.half[0])
        return g.Sphere(r), g.Sphere(r + R_S), tf
    if shape.kind == BOX:
        tf[:3, :3] = shape.rotation
        size = 2.0 * shape.half
        return g.Box(size.tolist()), g.Box((size + 2 * R_S).tolist()), tf
    if shape.kind == CYLINDER:
        tf[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # y -> z
        r, h = float(shape.half[0]), float(2.0 * shape.half[2])
        return g.Cylinder(h, r), g.Cylinder(h + 2 * R_S, r + R_S), tf
    V = np.asarray(shape.vertices, dtype=np.float32)
    Fc = np.asarray(shape.faces, dtype=np.uint32)
    return g.TriangularMeshGeometry(V, Fc), g.TriangularMeshGeometry(V, Fc), np.eye(4)


def build_scene(vis, traj: Trajectory, scenario: Scenario, fps: float = 30, max_frames: int = MAX_FRAMES,
                camera: bool = True, limits: Limits | None = None) -> SceneInfo:
    """Draw the run into meshcat visualizer ``vis`` and set its animation.

    ``vis`` is a ``meshcat.Visualizer`` (live, or over a recording window). The animation
    has at most ``max_frames`` frames, played in real time (``fps`` frames per simulated
    second unless that would exceed ``max_frames``). See the module docstring for the
    scene's layout and colours.
    """
    _import_meshcat()
    import meshcat.geometry as g
    from meshcat.animation import Animation, AnimationClip, AnimationTrack

    class _Track(AnimationTrack):
        __slots__ = ["interpolation"]

        def __init__(self, name, jstype, frames, values, interpolation=None):
            super().__init__(name, jstype, list(frames), list(values))
            self.interpolation = interpolation

        def lower(self):
            out = super().lower()
            if self.interpolation is not None:
                out["interpolation"] = self.interpolation
            return out

    sc = scenario
    info = SceneInfo()
    p = np.asarray(traj.p, dtype=float)
    t = np.asarray(traj.t, dtype=float)
    T, n = p.shape[:2]
    names = [str(s) for s in traj.names]
    lim = sc.limits
    chk = limits if limits is not None else limits_of(traj, sc)  # the one per-sample checker
    rows, ftimes, clip_fps = _frame_rows(t, fps, max_frames)
    F = len(rows)
    info.frames, info.fps, info.frame_times = F, clip_fps, ftimes

    obst_names = [o.name or f"O{k + 1}" for k, o in enumerate(sc.obstacles)]  # for people
    obst_keys = _path_keys(obst_names)  # for meshcat paths
    obstacles = ObstacleSet.from_scenario(sc)
    C = obstacles.centers  # bounding spheres (the spheres themselves for sphere obstacles)
    RO = obstacles.radii
    sg = np.asarray(traj.subgoals, dtype=float).reshape(-1, 3)
    goal = np.asarray(sc.goal, dtype=float)
    pts = [p.reshape(-1, 3), goal[None]] + ([C - RO[:, None] - lim.R_S, C + RO[:, None] + lim.R_S] if len(C) else [])
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    center = (lo + hi) / 2
    info.center = center
    diag = float(np.linalg.norm(hi - lo)) or 1.0
    info.radius = diag / 2

    def entry(who: str, limit: str, text: str, flags: np.ndarray) -> None:
        first = int(np.argmax(flags))
        info.entries.append({"who": who, "limit": limit, "t": float(ftimes[first]),
                             "text": f"{text} at t = {_times(ftimes, flags)}"})

    root = vis[ROOT]

    def put(path: str, obj, material=None):
        node = root[path]
        node.set_object(obj, material) if material is not None else node.set_object(obj)
        info.objects.append(node.path.lower())
        return node

    root.set_transform(_translation(-center))

    # ground grid under the scene
    z0 = lo[2]
    step = _nice_step(max(hi[0] - lo[0], hi[1] - lo[1]) / 10)
    xs = np.arange(math.floor(lo[0] / step) * step, hi[0] + step, step)
    ys = np.arange(math.floor(lo[1] / step) * step, hi[1] + step, step)
    seg = []
    for x in xs:
        seg += [[x, ys[0], z0], [x, ys[-1], z0]]
    for y in ys:
        seg += [[xs[0], y, z0], [xs[-1], y, z0]]
    put("ground", g.LineSegments(g.PointsGeometry(np.array(seg, dtype=np.float32).T),
                                  g.LineBasicMaterial(color=0x9AA0A6, opacity=0.6, transparent=True)))

    # obstacles
    obst_bad = _window_any(chk.obstacle_rows_bad, rows) if len(C) else np.zeros((F, 0), bool)
    for k in range(len(C)):
        nm, key = obst_names[k], obst_keys[k]
        core_geom, inf_geom, tf = _obstacle_geometry(g, obstacles.shapes[k], lim.R_S)
        core = put(f"obstacles/{key}/core", core_geom, g.MeshLambertMaterial(color=0x5F6368))
        core.set_transform(tf)
        inf = put(f"obstacles/{key}/inflated", inf_geom,
                  g.MeshLambertMaterial(color=0xB0B4B8, opacity=_SAFETY_OPACITY, transparent=True, depthWrite=False))
        inf.set_transform(tf)
        if obst_bad[:, k].any():
            what = ("R_O + R_S" if shape_kind(obstacles, k) == SPHERE else "R_S of its surface")
            entry(nm, "obstacle clearance", f"a QUAV inside {nm} ({what}): obstacle clearance", obst_bad[:, k])

    # goal and sub-goals
    # markers and bodies are drawn at scene scale (at least ~1/100 of the scene's size),
    # the safety spheres stay true to R_S
    mark = max(0.1, 0.6 * lim.R_S, diag / 120)
    put("goal", g.Sphere(mark), g.MeshLambertMaterial(color=0xFFC400)).set_transform(_translation(goal))
    for k, s in enumerate(sg):
        put(f"subgoals/S{k + 1}", g.Box([0.7 * mark] * 3), g.MeshLambertMaterial(color=0x202124)).set_transform(_translation(s))

    # QUAVs and their trails
    agent_bad = _window_any(chk.agent_bad, rows)
    body_r = max(0.03, 0.35 * lim.R_S, diag / 160)
    fp = p[rows]  # (F, n, 3) positions shown at each frame
    n_chunks = min(TRAIL_CHUNKS, max(4, TRAIL_OBJECTS // max(n, 1)))  # a swarm: fewer, longer pieces
    edges = np.unique(np.linspace(0, F - 1, min(n_chunks, max(F - 1, 1)) + 1).round().astype(int))
    chunks = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])] or [(0, 0)]
    for i in range(n):
        nm = names[i]
        col = _hex(agent_color(i))
        put(f"quavs/{nm}/body", g.Sphere(body_r), g.MeshLambertMaterial(color=col))
        put(f"quavs/{nm}/safety", g.Sphere(float(lim.R_S)),
            g.MeshLambertMaterial(color=col, opacity=_SAFETY_OPACITY, transparent=True, depthWrite=False))
        root[f"quavs/{nm}"].set_transform(_translation(fp[0, i]))
        # the whole path, faint; then the flown part, in chunks that appear as they are flown
        # (three.js cannot animate a geometry's draw range through a clip), red where a limit broke
        put(f"paths/{nm}", g.Line(g.PointsGeometry(fp[:, i, :].astype(np.float32).T),
                                  g.LineBasicMaterial(color=col, opacity=0.25, transparent=True)))
        vcol = np.where(agent_bad[:, i, None], np.array(_RED_RGB), np.array(_rgb(agent_color(i)))).astype(np.float32)
        for c, (a, b) in enumerate(chunks):
            if agent_bad[a : b + 1, i].any():  # per-vertex colour only where a piece has red in it
                geom = g.PointsGeometry(fp[a : b + 1, i, :].astype(np.float32).T, color=vcol[a : b + 1].T)
                mat = g.LineBasicMaterial(vertexColors=True, linewidth=2)
            else:
                geom = g.PointsGeometry(fp[a : b + 1, i, :].astype(np.float32).T)
                mat = g.LineBasicMaterial(color=col, linewidth=2)
            put(f"trails/{nm}/c{c:03d}", g.Line(geom, mat))
            root[f"trails/{nm}/c{c:03d}"].set_property("visible", False)
        for limit, text, mask in _agent_limits(chk, i, obst_names):
            flags = _window_any(mask, rows)
            if flags.any():
                entry(nm, limit, f"{nm}: {text}", flags)

    # pair links, only for pairs that ever break the separation or range limit
    bad_pairs = chk.violating_pairs()  # (Q, 2): only these can get a link
    close_bad, range_bad = chk.pair_flags(bad_pairs)
    pair_bad = _window_any(close_bad | range_bad, rows) if len(bad_pairs) else np.zeros((F, 0), bool)
    link_pairs = [q for q in range(len(bad_pairs)) if pair_bad[:, q].any()]
    for q in link_pairs:
        i, j = bad_pairs[q]
        put(f"links/{names[i]}-{names[j]}", g.Line(g.PointsGeometry(np.array([[0, 0, 0], [1, 0, 0]], dtype=np.float32).T),
                                                   g.LineBasicMaterial(color=_RED, linewidth=3)))
        broken: list[str] = []
        if close_bad[:, q].any():
            broken.append(f"pair separation (closer than 2 R_S = {2 * lim.R_S:g} m)")
        if range_bad[:, q].any():
            broken.append(f"communication range (beyond R_C = {lim.R_C:g} m)")
        entry(f"{names[i]}-{names[j]}", " and ".join(broken), f"pair {names[i]}-{names[j]} breaks {' and '.join(broken)}",
              pair_bad[:, q])

    # the animation
    anim = Animation(default_framerate=clip_fps)
    frames = list(range(F))

    def clip(path: str) -> AnimationClip:
        c = AnimationClip(fps=clip_fps)
        anim.clips[root[path].path] = c
        return c

    for i in range(n):
        nm = names[i]
        rgb = _rgb(agent_color(i))
        clip(f"quavs/{nm}").tracks["position"] = _Track("position", "vector3", frames, fp[:, i, :].tolist())
        for c, (a, b) in enumerate(chunks):
            clip(f"trails/{nm}/c{c:03d}").tracks["visible"] = _Track(
                "visible", "boolean", [0, b] if b > 0 else [0], [False, True] if b > 0 else [True], _INTERPOLATE_DISCRETE)
        if agent_bad[:, i].any():
            keys = _switch_keys(agent_bad[:, i])
            c = clip(f"quavs/{nm}/safety/<object>")
            c.tracks["color"] = _Track(
                "material.color", "color", keys, [_RED_RGB if agent_bad[k, i] else rgb for k in keys], _INTERPOLATE_DISCRETE)
            c.tracks["opacity"] = _Track(
                "material.opacity", "number", keys, [_BAD_OPACITY if agent_bad[k, i] else _SAFETY_OPACITY for k in keys],
                _INTERPOLATE_DISCRETE)
    for k in range(len(C)):
        if obst_bad[:, k].any():
            keys = _switch_keys(obst_bad[:, k])
            c = clip(f"obstacles/{obst_keys[k]}/inflated/<object>")
            c.tracks["color"] = _Track(
                "material.color", "color", keys, [_RED_RGB if obst_bad[f, k] else _rgb("#B0B4B8") for f in keys],
                _INTERPOLATE_DISCRETE)
            c.tracks["opacity"] = _Track(
                "material.opacity", "number", keys, [_BAD_OPACITY if obst_bad[f, k] else _SAFETY_OPACITY for f in keys],
                _INTERPOLATE_DISCRETE)
    for q in link_pairs:
        i, j = bad_pairs[q]
        d = fp[:, j, :] - fp[:, i, :]
        L = np.linalg.norm(d, axis=1)
        u = d / np.where(L > 1e-12, L, 1.0)[:, None]
        c = clip(f"links/{names[i]}-{names[j]}")
        c.tracks["position"] = _Track("position", "vector3", frames, fp[:, i, :].tolist())
        c.tracks["quaternion"] = _Track("quaternion", "quaternion", frames, [_rotation_x_to(x) for x in u])
        c.tracks["scale"] = _Track("scale", "vector3", frames, [[float(max(x, 1e-6)), 1.0, 1.0] for x in L])
        keys = _switch_keys(pair_bad[:, q])
        c.tracks["visible"] = _Track("visible", "boolean", keys, [bool(pair_bad[f, q]) for f in keys], _INTERPOLATE_DISCRETE)
        root[f"links/{names[i]}-{names[j]}"].set_property("visible", False)

    # the view: meshcat's grid and axes sit at its origin, mid-scene here; hide them
    vis["/Grid"].set_property("visible", False)
    vis["/Axes"].set_property("visible", False)
    if camera:
        cam = g.PerspectiveCamera(fov=50, aspect=1, near=0.05, far=max(200.0, 20.0 * diag))
        vis["/Cameras/default/rotated"].set_object(cam)
        w = info.view * camera_distance(info.radius, 50.0, 1.0)
        # the camera's parent frame is y-up: world (X, Y, Z) is (X, Z, -Y) there
        vis["/Cameras/default/rotated/<object>"].set_property("position", [float(w[0]), float(w[2]), float(-w[1])])
    vis.set_animation(anim, play=True, repetitions=1)
    info.violations = [e["text"] for e in info.entries]
    return info


#: Room left around the scene's bounding sphere when it is framed (a factor on the distance).
FRAME_MARGIN = 1.12


def camera_distance(radius: float, fov_deg: float, aspect: float) -> float:
    """Distance (m) from the scene centre at which a perspective camera with vertical field
    of view ``fov_deg`` and ``aspect`` (width / height) sees the whole sphere of ``radius``
    (with :data:`FRAME_MARGIN`). The page recomputes it for the window's aspect."""
    half = math.radians(fov_deg) / 2
    half = min(half, math.atan(math.tan(half) * aspect))
    return FRAME_MARGIN * radius / math.sin(half)


def shape_kind(obstacles: ObstacleSet, k: int) -> int:
    """The kind (``SPHERE``, ``BOX``, ...) of obstacle ``k``."""
    return obstacles.shapes[k].kind


def _agent_limits(chk: Limits, i: int, obst_names: list[str]):
    """(limit name, text, (T,) flags) of each hard limit drawn red for agent ``i`` (the
    acceleration has no colour in the scene; the audit reports it)."""
    out = []
    ob = chk.obstacle_bad[:, i]
    if ob.any():
        near = np.unique(chk.obstacle_nearest[ob, i])
        which = ", ".join(obst_names[k] for k in near[:4] if 0 <= k < len(obst_names))
        out.append(("obstacle clearance", f"obstacle clearance (inside {which} + R_S)", ob))
    out.append(("pair separation", f"pair separation (closer than 2 R_S = {2 * chk.R_S:g} m)", chk.close_bad[:, i]))
    out.append(("communication range", f"communication range (beyond R_C = {chk.R_C:g} m)", chk.range_bad[:, i]))
    for c in range(3):
        out.append(("velocity", f"velocity |v_{'xyz'[c]}| > {chk.v_max[c]:g} m/s", chk.v_bad[:, i, c]))
    out.append(("speed", f"speed ||v|| > {chk.speed_max:.4g} m/s", chk.speed_bad[:, i]))
    out.append(("finite state", "non-finite position or velocity (a diverged run)", chk.nonfinite[:, i]))
    return out


_RED_RGB = [0.878, 0.0, 0.0]
_SAFETY_OPACITY = 0.3  # the translucent R_S and R_O + R_S spheres
_BAD_OPACITY = 0.8  # ... while in violation


def _path_keys(names: list[str]) -> list[str]:
    """Names made safe as meshcat path components (no '/'), unique."""
    import re

    out: list[str] = []
    for k, nm in enumerate(names):
        key = re.sub(r"[^A-Za-z0-9_.-]", "_", nm) or f"O{k + 1}"
        if key in out:
            key = f"{key}_{k + 1}"
        out.append(key)
    return out


def _rgb(color: str) -> list[float]:
    h = _hex(color)
    return [((h >> 16) & 255) / 255.0, ((h >> 8) & 255) / 255.0, (h & 255) / 255.0]


def _translation(x) -> np.ndarray:
    M = np.eye(4)
    M[:3, 3] = np.asarray(x, dtype=float)
    return M


def _nice_step(x: float) -> float:
    if x <= 0:
        return 1.0
    e = 10 ** math.floor(math.log10(x))
    for m in (1, 2, 5, 10):
        if x <= m * e:
            return float(m * e)
    return float(10 * e)


def _times(ftimes: np.ndarray, flags: np.ndarray, most: int = 3) -> str:
    """Intervals of frame times where ``flags`` holds, e.g. ``3.97-4.03 s``."""
    keys = _switch_keys(flags)
    spans = []
    for a, b in zip(keys, keys[1:] + [len(flags)]):
        if flags[a]:
            spans.append((ftimes[a], ftimes[b - 1]))
    text = ", ".join(f"{x:.2f} s" if abs(y - x) < 1e-9 else f"{x:.2f}-{y:.2f} s" for x, y in spans[:most])
    return text + (f" (+{len(spans) - most} more)" if len(spans) > most else "")


# ---- the standalone page ------------------------------------------------------------------


def _viewer_js() -> str:
    meshcat = _import_meshcat()
    path = Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js"
    js = path.read_text(encoding="utf-8")
    return js.replace("</script", "<\\/script")


def _json_for_script(obj: Any) -> str:
    return json.dumps(obj).replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def playback_commands(traj: Trajectory, scenario: Scenario, fps: float = 30,
                      max_frames: int = MAX_FRAMES,
                      limits: Limits | None = None) -> tuple[list[bytes], list[dict], SceneInfo]:
    """Record the scene's meshcat commands without a server.

    Returns ``(packed, commands, info)``: the msgpack bytes of each command in the order the
    viewer must apply them, the same commands as dicts, and the :class:`SceneInfo`.
    ``limits``: the run's limit checks, if already computed (default ``limits_of``).
    """
    meshcat = _import_meshcat()
    window = _RecordingWindow()
    vis = meshcat.Visualizer(window=window)
    info = build_scene(vis, traj, scenario, fps=fps, max_frames=max_frames, limits=limits)
    return window.packed, window.commands, info


_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>
body {{ margin: 0; background: #202124; overflow: hidden; }}
#meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}
#safeform-info {{ position: absolute; left: 8px; top: 8px; max-width: 30em; max-height: calc(100vh - 80px);
  overflow-y: auto; padding: 6px 10px; border-radius: 4px; background: rgba(255, 255, 255, 0.85);
  font: 12px/1.35 -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; color: #202124; }}
#safeform-info h1 {{ font-size: 14px; margin: 0 0 4px 0; }}
#safeform-info .sw {{ display: inline-block; width: 10px; height: 10px; border-radius: 5px; margin: 0 3px 0 8px; }}
#safeform-info .bad {{ color: #c00000; font-weight: bold; }}
#safeform-info ul {{ margin: 2px 0 0 0; padding-left: 18px; }}
#safeform-info a.sf-jump {{ color: #c00000; }}
#sf-controls {{ position: absolute; left: 0; right: 0; bottom: 0; height: 44px; display: flex; align-items: center;
  gap: 12px; padding: 0 14px; background: rgba(32, 33, 36, 0.85); color: #fff;
  font: 14px -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; }}
#sf-play {{ width: 5.5em; font-size: 14px; padding: 4px 0; }}
#sf-slider {{ flex: 1; }}
#sf-clock {{ font-variant-numeric: tabular-nums; min-width: 12em; text-align: right; font-size: 16px; }}
</style>
</head>
<body>
<div id="meshcat-pane"></div>
<div id="safeform-info">
<h1>{title}</h1>
<div>{legend}</div>
<div>{facts}</div>
{violations}
<div id="safeform-status" data-loaded="0">loading the scene&hellip;</div>
</div>
<div id="sf-controls">
<button id="sf-play" type="button">Play</button>
<input id="sf-slider" type="range" min="0" max="{duration}" step="{step}" value="0" aria-label="time">
<span id="sf-clock">t = {t0_text} s</span>
</div>
<script type="application/json" id="safeform-scene">{scene_json}</script>
<script type="application/json" id="safeform-commands">{commands_json}</script>
{viewer_script}
<script>
(function () {{
  var status = document.getElementById("safeform-status");
  var scene = JSON.parse(document.getElementById("safeform-scene").textContent);
  var t0 = scene.t0, duration = scene.duration;
  var slider = document.getElementById("sf-slider"), clock = document.getElementById("sf-clock");
  var button = document.getElementById("sf-play");
  function bytes(b64) {{
    var s = atob(b64), a = new Uint8Array(s.length);
    for (var i = 0; i < s.length; i++) a[i] = s.charCodeAt(i);
    return a;
  }}
  function animator() {{ return window.viewer && window.viewer.animator; }}
  function show(tc) {{
    tc = Math.max(0, Math.min(duration, tc));
    slider.value = String(tc);
    clock.textContent = "t = " + (t0 + tc).toFixed(2) + " s / " + (t0 + duration).toFixed(2) + " s";
  }}
  // seek to clip time tc (s after the first sample), paused
  function seek(tc) {{
    var a = animator();
    if (!a) return;
    tc = Math.max(0, Math.min(duration, tc));
    a.pause();
    a.seek(tc);
    a.display_progress(tc);
    button.textContent = "Play";
    show(tc);
  }}
  function toggle() {{
    var a = animator();
    if (!a) return;
    if (a.playing) {{ a.pause(); button.textContent = "Play"; return; }}
    var tc = parseFloat(slider.value);
    if (tc >= duration - 1e-9) tc = 0;
    a.seek(tc);
    a.play();
    button.textContent = "Pause";
  }}
  // put the camera where it sees the scene's bounding sphere whole, for this window's aspect
  function frame() {{
    var v = window.viewer;
    if (!v || !v.camera || !v.camera.isPerspectiveCamera) return;
    var half = v.camera.fov * Math.PI / 360;
    half = Math.min(half, Math.atan(Math.tan(half) * v.camera.aspect));
    var d = scene.frame_margin * scene.radius / Math.sin(half), w = scene.view;
    // the camera's parent frame is y-up: world (X, Y, Z) is (X, Z, -Y) there
    v.camera.position.set(d * w[0], d * w[2], -d * w[1]);
    if (v.controls) {{ v.controls.target.set(0, 0, 0); v.controls.update(); }}
    v.set_dirty();
  }}
  window.safeform = {{ seek: seek, toggle: toggle, frame: frame, scene: scene }};
  slider.addEventListener("input", function () {{ seek(parseFloat(slider.value)); }});
  button.addEventListener("click", toggle);
  document.querySelectorAll("a.sf-jump").forEach(function (el) {{
    el.addEventListener("click", function (ev) {{ ev.preventDefault(); seek(parseFloat(el.dataset.t) - t0); }});
  }});
  window.addEventListener("resize", function () {{ setTimeout(frame, 0); }});
  function tick() {{
    var a = animator();
    if (a && a.playing) {{ show(a.time); button.textContent = "Pause"; }}
    else if (a && button.textContent === "Pause") {{ button.textContent = "Play"; show(duration); }}
    requestAnimationFrame(tick);
  }}
  try {{
    var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
    window.viewer = viewer;
    var cmds = JSON.parse(document.getElementById("safeform-commands").textContent);
    for (var i = 0; i < cmds.length; i++) viewer.handle_command_bytearray(bytes(cmds[i]));
    {connect}
    frame();
    status.setAttribute("data-loaded", String(cmds.length));
    status.setAttribute("data-load-ms", String(Math.round(performance.now())));
    status.textContent = scene.frames + " frames of " + duration.toFixed(2) + " s; drag the slider or press Play."
      + (scene.entries.length ? " Click a violation to see it." : "");
    // "#info=0" in the address hides this panel (for clean screenshots)
    if (/[#&]info=0/.test(window.location.hash)) document.getElementById("safeform-info").style.display = "none";
    // "#t=4.2" in the address shows the run paused at t = 4.2 s (simulated time)
    var m = /[#&]t=(-?[0-9.]+)/.exec(window.location.hash);
    if (m) seek(parseFloat(m[1]) - t0);
    else if (cmds.length) {{ button.textContent = "Pause"; }}
    requestAnimationFrame(tick);
  }} catch (e) {{
    status.setAttribute("data-error", String(e));
    status.textContent = "error loading the scene: " + e;
    throw e;
  }}
}})();
</script>
</body>
</html>
"""


def _panel(names: list[str], scenario: Scenario, info: SceneInfo, steps_text: str) -> dict:
    """The info panel's pieces (legend, facts, violation list) as HTML."""
    legend = "".join(
        f'<span class="sw" style="background:{agent_color(i)}"></span>{escape(nm)}' for i, nm in enumerate(names)
    ) if len(names) <= 24 else escape(f"{len(names)} QUAVs, one colour each")
    legend += '<span class="sw" style="background:#e00000"></span>violation'
    facts = escape(
        f"{steps_text}; translucent spheres: R_S = {scenario.limits.R_S:g} m around each QUAV, "
        f"R_O + R_S around each sphere obstacle; QUAV bodies and goal drawn at scene scale."
    )
    if info.entries:
        viol = ('<div class="bad">Violations (red); click one to jump to it:</div><ul id="sf-violations">' + "".join(
            f'<li class="bad"><a class="sf-jump" href="#t={e["t"]:.3f}" data-t="{e["t"]!r}" '
            f'data-limit="{escape(e["limit"])}">{escape(e["text"])}</a></li>' for e in info.entries[:MAX_ENTRIES])
            + (f"<li>\u2026 and {len(info.entries) - MAX_ENTRIES} more</li>" if len(info.entries) > MAX_ENTRIES else "")
            + "</ul>")
    else:
        viol = "<div>No sample breaks a hard limit.</div>"
    return {"legend": legend, "facts": facts, "violations": viol}


#: Most violation entries listed on the page (a swarm can have hundreds).
MAX_ENTRIES = 60


def _scene_index(scenario: Scenario, names: list[str], info: SceneInfo, t0: float, commands: list[dict]) -> dict:
    duration = float(info.frame_times[-1] - info.frame_times[0]) if len(info.frame_times) > 1 else 0.0
    return {
        "scenario": scenario.name,
        "agents": names,
        "obstacles": [o.name or f"O{k + 1}" for k, o in enumerate(scenario.obstacles)],
        "objects": info.objects,
        "frames": info.frames,
        "fps": info.fps,
        "t0": t0,
        "duration": duration,
        "center": [float(c) for c in info.center],
        "radius": float(info.radius),
        "view": [float(c) for c in info.view],
        "frame_margin": FRAME_MARGIN,
        "violations": info.violations,
        "entries": info.entries,
        "commands": [c["type"] + " " + c.get("path", "") for c in commands],
    }


def _fill_page(title: str, panel: dict, scene: dict, commands_b64: list[str], viewer_script: str, connect: str) -> str:
    return _PAGE.format(
        title=escape(title), **panel,
        duration=repr(scene["duration"]), step=repr(max(scene["duration"] / max(scene["frames"] - 1, 1), 1e-6)),
        t0_text=f"{scene['t0']:.2f}",
        scene_json=_json_for_script(scene), commands_json=_json_for_script(commands_b64),
        viewer_script=viewer_script, connect=connect,
    )


def render_playback_html(traj: Trajectory, scenario: Scenario, fps: float = 30, max_frames: int = MAX_FRAMES,
                         title: str | None = None, limits: Limits | None = None) -> str:
    """The standalone playback page as a string (see :func:`write_playback_html`)."""
    packed, commands, info = playback_commands(traj, scenario, fps=fps, max_frames=max_frames, limits=limits)
    names = [str(s) for s in traj.names]
    title = title or f"safeform playback: {scenario.name}"
    duration = float(traj.t[-1] - traj.t[0]) if traj.T > 1 else 0.0
    panel = _panel(names, scenario, info, f"{traj.T} steps of {traj.dt:g} s ({duration:.2f} s) shown as "
                                          f"{info.frames} frames")
    scene = _scene_index(scenario, names, info, float(traj.t[0]), commands)
    return _fill_page(title, panel, scene, [base64.b64encode(b).decode("ascii") for b in packed],
                      f"<script>\n{_viewer_js()}\n</script>", "")


def render_live_html(traj: Trajectory, scenario: Scenario, info: SceneInfo, title: str | None = None) -> str:
    """The page ``safeform play`` serves: the offline page's panel, controls and framing,
    with meshcat's viewer bundle from the server (``main.min.js``) and the scene from its
    websocket instead of inline commands."""
    names = [str(s) for s in traj.names]
    title = title or f"safeform play: {scenario.name}"
    panel = _panel(names, scenario, info, f"{traj.T} steps of {traj.dt:g} s shown as {info.frames} frames (live)")
    scene = _scene_index(scenario, names, info, float(traj.t[0]), [])
    # the scene arrives over the websocket; frame again once the camera object has come
    connect = "viewer.connect(); setTimeout(frame, 300); setTimeout(frame, 1500);"
    return _fill_page(title, panel, scene, [], '<script src="main.min.js"></script>', connect)


def write_playback_html(traj: Trajectory, scenario: Scenario, path: str | Path, fps: float = 30,
                        max_frames: int = MAX_FRAMES, limits: Limits | None = None) -> Path:
    """Write a standalone meshcat playback page of the run; return its path.

    The file opens offline in a browser: meshcat's viewer bundle and the scene commands
    (obstacles, QUAVs with their R_S spheres, growing trails, sub-goals, goal, and the
    animation with violations in red) are embedded; no server is started and no URL is
    fetched. The animation has at most ``max_frames`` frames and runs in real time
    (``fps`` frames per simulated second, fewer if the cap requires). Opening the page
    with ``#t=4.2`` appended shows the run paused at t = 4.2 s (``#t=4.2&info=0`` also
    hides the text panel). ``limits``: the run's limit checks, if already computed.
    """
    path = Path(path)
    atomic_write_text(path, render_playback_html(traj, scenario, fps=fps, max_frames=max_frames, limits=limits))
    return path


# ---- the live viewer ----------------------------------------------------------------------


class PlaybackServer:
    """A running meshcat viewer of a run, on 127.0.0.1.

    Attributes:
        url: the page to open (``http://127.0.0.1:<port>/static/``).
        zmq_url: the bridge's command socket (``ipc://...``); more commands can be sent
            through :attr:`visualizer`.
        visualizer: a ``meshcat.Visualizer`` connected to the bridge.
        info: the :class:`SceneInfo` of the loaded scene.
    """

    def __init__(self, bridge, ioloop, thread: threading.Thread, window: _ZmqWindow, tmpdir: str, url: str) -> None:
        meshcat = _import_meshcat()
        self._bridge = bridge
        self._ioloop = ioloop
        self._thread = thread
        self._window = window
        self._tmpdir = tmpdir
        self.url = url
        self.zmq_url = window.zmq_url
        self.visualizer = meshcat.Visualizer(window=window)
        self.info: SceneInfo | None = None
        self._closed = False

    @property
    def port(self) -> int:
        """The web server's TCP port (on 127.0.0.1)."""
        return int(self._bridge.fileserver_port)

    def close(self, timeout: float = 5.0) -> None:
        """Stop the viewer: close browser connections, the web server and the sockets."""
        if self._closed:
            return
        self._closed = True
        try:
            self._window.close()
        except Exception:  # noqa: BLE001 - best effort on shutdown
            pass
        bridge = self._bridge

        def shutdown():
            for ws in list(bridge.websocket_pool):
                try:
                    ws.close()
                except Exception:  # noqa: BLE001
                    pass
            for server in getattr(bridge.app, "safeform_servers", []):
                server.stop()
            try:
                bridge.zmq_stream.close(linger=0)
            except Exception:  # noqa: BLE001
                pass
            self._ioloop.stop()

        self._ioloop.add_callback(shutdown)
        self._thread.join(timeout)
        shutil.rmtree(self._tmpdir, ignore_errors=True)

    def __enter__(self) -> "PlaybackServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<PlaybackServer {self.url}{' (closed)' if self._closed else ''}>"


def _make_bridge_class():
    _import_meshcat()
    import tornado.httpserver
    import tornado.netutil
    import tornado.web
    from meshcat.servers.tree import walk
    from meshcat.servers.zmqserver import (VIEWER_HTML, VIEWER_ROOT, StaticFileHandlerNoCache, WebSocketHandler,
                                           ZMQWebSocketBridge)

    class LoopbackApplication(tornado.web.Application):
        """``listen`` binds 127.0.0.1 only, whatever address is asked for."""

        def listen(self, port, address=None, **kwargs):  # noqa: ARG002 - address is ignored on purpose
            sockets = tornado.netutil.bind_sockets(int(port), address=_LOOPBACK)
            server = tornado.httpserver.HTTPServer(self, **{k: v for k, v in kwargs.items() if k == "ssl_options"})
            server.add_sockets(sockets)
            self.safeform_servers = getattr(self, "safeform_servers", []) + [server]
            self.bound_port = sockets[0].getsockname()[1]
            return server

    class QuietWebSocketHandler(WebSocketHandler):
        """meshcat's handler without its "opened:"/"closed:" lines on stderr."""

        def open(self):
            self.bridge.websocket_pool.add(self)
            self.bridge.send_scene(self)

        def on_close(self):
            self.bridge.websocket_pool.discard(self)

    class PageHandler(tornado.web.RequestHandler):
        """The safeform page (panel, controls, framing) once a scene is loaded, else
        meshcat's own index page."""

        def initialize(self, bridge):
            self.bridge = bridge

        def get(self):
            self.set_header("Cache-Control", "no-store")
            page = self.bridge.safeform_page
            if page is None:
                page = (Path(VIEWER_ROOT) / VIEWER_HTML).read_text(encoding="utf-8")
            self.write(page)

        def log_exception(self, *args):  # noqa: D102 - nothing on the terminal
            pass

    class LoopbackBridge(ZMQWebSocketBridge):
        """meshcat's bridge, listening on loopback, replaying animations after objects."""

        safeform_page: str | None = None  # the page served at /static/ once the scene is loaded

        def make_app(self):
            return LoopbackApplication([
                (r"/static/?", PageHandler, {"bridge": self}),
                (r"/static/(.*)", StaticFileHandlerNoCache, {"path": VIEWER_ROOT, "default_filename": VIEWER_HTML}),
                (r"/", QuietWebSocketHandler, {"bridge": self}),
            ])

        def send_scene(self, websocket):
            # meshcat walks the tree root first, so an animation (kept at the root) would
            # arrive before the objects it animates; send the animations last instead
            animations = []
            for node in walk(self.tree):
                if node.object is not None:
                    websocket.write_message(node.object, binary=True)
                for prop in node.properties:
                    websocket.write_message(prop, binary=True)
                if node.transform is not None:
                    websocket.write_message(node.transform, binary=True)
                if node.animation is not None:
                    animations.append(node.animation)
            for a in animations:
                websocket.write_message(a, binary=True)

    return LoopbackBridge


def start_viewer(host: str = _LOOPBACK, port: int | None = None) -> PlaybackServer:
    """Start an empty meshcat viewer on 127.0.0.1 in a background thread.

    ``port`` None lets the system pick a free port. Any ``host`` other than 127.0.0.1
    (or ``localhost``) is refused.

    Raises:
        ValueError: ``host`` is not loopback.
        OSError: the port is taken.
    """
    if host not in (_LOOPBACK, "localhost"):
        raise ValueError(f"the playback viewer binds to 127.0.0.1 only (got host {host!r})")
    import logging

    # a browser's favicon request or a dropped websocket would print tornado warnings
    for name in ("tornado.access", "tornado.application", "tornado.general"):
        logging.getLogger(name).setLevel(logging.CRITICAL)
    Bridge = _make_bridge_class()
    tmpdir = tempfile.mkdtemp(prefix="safeform-meshcat-")
    zmq_url = f"ipc://{tmpdir}/zmq"
    ready = threading.Event()
    box: dict[str, Any] = {}

    def run():
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        try:
            bridge = Bridge(zmq_url=zmq_url, host=_LOOPBACK, port=0 if port is None else int(port))
            bridge.fileserver_port = bridge.app.bound_port
            if port is not None and bridge.fileserver_port != int(port):  # meshcat moves on to the next free port
                raise OSError(errno.EADDRINUSE, f"port {port} is taken (the viewer would have used "
                                                f"{bridge.fileserver_port}); choose another --port or leave it out",
                              f"127.0.0.1:{port}")
            bridge.web_url = f"http://{_LOOPBACK}:{bridge.fileserver_port}/static/"
            box["bridge"], box["ioloop"] = bridge, bridge.ioloop
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            box["error"] = exc
            ready.set()
            loop.close()
            return
        ready.set()
        try:
            bridge.ioloop.start()
        finally:
            try:
                loop.run_until_complete(loop.shutdown_asyncgens())
                bridge.ioloop.close(all_fds=False)
            except Exception:  # noqa: BLE001 - best effort on shutdown
                pass
            if not loop.is_closed():
                loop.close()

    thread = threading.Thread(target=run, name="safeform-meshcat", daemon=True)
    thread.start()
    if not ready.wait(15):
        shutil.rmtree(tmpdir, ignore_errors=True)
        raise RuntimeError("the meshcat viewer did not start within 15 s")
    if "error" in box:
        thread.join(5)
        shutil.rmtree(tmpdir, ignore_errors=True)
        raise box["error"]
    window = _ZmqWindow(zmq_url)
    bridge = box["bridge"]
    window.web_url = bridge.web_url
    return PlaybackServer(bridge, box["ioloop"], thread, window, tmpdir, bridge.web_url)


def serve_playback(run_dir: str | Path, host: str = _LOOPBACK, port: int | None = None, open_browser: bool = False,
                   fps: float = 30, max_frames: int = MAX_FRAMES, allow_outside_meshes: bool = False) -> PlaybackServer:
    """Replay a run folder in a live meshcat viewer on 127.0.0.1; return the server.

    Reads ``run_dir/trajectory.npz`` and ``run_dir/scenario.yaml``, starts the viewer
    (see :func:`start_viewer`), loads the scene and the animation, and optionally opens
    the page in a browser. The caller waits (e.g. for Ctrl-C) and then calls
    ``server.close()``; the server is also a context manager. ``allow_outside_meshes``:
    the run's meshes may lie outside ``run_dir`` (older run folders named them by
    absolute path).

    Raises:
        RunDirError: the run folder lacks its trajectory or scenario.
        ScenarioError: the scenario file is invalid.
        ValueError: ``host`` is not loopback.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir}: no such run folder (run 'safeform plan' first)")
    traj = Trajectory.load(run_dir / "trajectory.npz")
    sc_path = run_dir / "scenario.yaml"
    if not sc_path.is_file():
        raise RunDirError(f"{sc_path}: no such file (a run folder holds the scenario it flew)")
    scenario = load_scenario(sc_path, resources=False, allow_outside_meshes=allow_outside_meshes)
    server = start_viewer(host=host, port=port)
    try:
        server.info = build_scene(server.visualizer, traj, scenario, fps=fps, max_frames=max_frames)
        server._bridge.safeform_page = render_live_html(traj, scenario, server.info)
    except BaseException:
        server.close()
        raise
    if open_browser:
        webbrowser.open(server.url, new=2)
    return server
