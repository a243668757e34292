"""Meshcat playback (safeform.present.playback): the offline page and the live viewer."""

from __future__ import annotations

import asyncio
import base64
import json
import re
import shutil
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import umsgpack

from safeform.present.playback import serve_playback, write_playback_html
from safeform.world.scenario import load_scenario
from safeform.sim.trajectory import Trajectory

from crafted import make_traj

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "eleven_spheres.yaml"
#: The only URL strings meshcat's viewer bundle contains: the XHTML namespace name
#: (an identifier, never fetched).
ALLOWED_URLS = {"http://www.w3.org/1999/xhtml"}


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(SCENARIO)


def page_parts(html: str) -> tuple[dict, list[dict]]:
    """The page's scene index and its decoded meshcat commands."""
    scene = json.loads(re.search(r'<script type="application/json" id="safeform-scene">(.*?)</script>', html, re.S).group(1))
    blobs = json.loads(re.search(r'<script type="application/json" id="safeform-commands">(.*?)</script>', html, re.S).group(1))
    return scene, [umsgpack.unpackb(base64.b64decode(b)) for b in blobs]


@pytest.fixture(scope="module")
def page_bad(scenario, tmp_path_factory):
    path = tmp_path_factory.mktemp("pb") / "playback.html"
    write_playback_html(make_traj(scenario, violate=True), scenario, path, fps=30, max_frames=50)
    return path.read_text(encoding="utf-8")


def test_page_holds_the_scene(page_bad, scenario):
    scene, cmds = page_parts(page_bad)
    objects = {c["path"] for c in cmds if c["type"] == "set_object"}
    assert set(scene["objects"]) <= objects
    for k in range(len(scenario.obstacles)):
        for part in ("core", "inflated"):
            assert f"/meshcat/safeform/obstacles/O{k + 1}/{part}" in objects
    for nm in scenario.names:
        assert f"/meshcat/safeform/quavs/{nm}/body" in objects
        assert f"/meshcat/safeform/quavs/{nm}/safety" in objects
        assert f"/meshcat/safeform/paths/{nm}" in objects
    assert "/meshcat/safeform/goal" in objects and "/meshcat/safeform/subgoals/S1" in objects
    # the sphere radii: R_O for the obstacle, R_O + R_S inflated, R_S around a QUAV
    geo = {c["path"]: c["object"]["geometries"][0] for c in cmds if c["type"] == "set_object" and "geometries" in c["object"]}
    R_S = scenario.limits.R_S
    assert geo["/meshcat/safeform/obstacles/O1/core"]["radius"] == pytest.approx(scenario.obstacles[0].radius)
    assert geo["/meshcat/safeform/obstacles/O1/inflated"]["radius"] == pytest.approx(scenario.obstacles[0].radius + R_S)
    assert geo["/meshcat/safeform/quavs/L/safety"]["radius"] == pytest.approx(R_S)
    # the bodies are drawn at scene scale: at least 1/160 of the scene's diameter
    assert geo["/meshcat/safeform/quavs/L/body"]["radius"] >= 2 * scene["radius"] / 160 - 1e-9
    # the animation comes last (after every object it animates), capped at max_frames
    assert cmds[-1]["type"] == "set_animation"
    assert sum(c["type"] == "set_animation" for c in cmds) == 1
    assert 2 <= scene["frames"] <= 50
    clips = {a["path"]: a["clip"] for a in cmds[-1]["animations"]}
    for nm in scenario.names:
        pos = next(tr for tr in clips[f"/meshcat/safeform/quavs/{nm}"]["tracks"] if tr["name"] == ".position")
        assert len(pos["keys"]) == scene["frames"]


def test_violations_are_red_in_the_animation(page_bad, scenario):
    scene, cmds = page_parts(page_bad)
    clips = {a["path"]: a["clip"] for a in cmds[-1]["animations"]}
    # F1 and F2 come within 0.2 m: their safety spheres turn red, and a red link shows
    for nm in ("F1", "F2"):
        tracks = clips[f"/meshcat/safeform/quavs/{nm}/safety/<object>"]["tracks"]
        color = next(tr for tr in tracks if tr["name"] == ".material.color")
        values = [k["value"] for k in color["keys"]]
        assert values[0] != values[1] and any(v[0] > 0.8 and v[1] < 0.1 and v[2] < 0.1 for v in values)
    link = clips["/meshcat/safeform/links/F1-F2"]["tracks"]
    visible = next(tr for tr in link if tr["name"] == ".visible")
    assert [k["value"] for k in visible["keys"]][:2] == [False, True]
    assert any("F1-F2" in v for v in scene["violations"])
    # L and F3 break nothing: no colour track
    assert "/meshcat/safeform/quavs/L/safety/<object>" not in clips


def test_page_is_offline(page_bad):
    html = page_bad
    assert len(html) > 800_000  # meshcat's viewer bundle is inline
    assert "MeshCat.Viewer" in html
    refs = re.findall(r"""<(?:script|link|img|iframe)\b[^>]*\b(?:src|href)\s*=""", html, flags=re.I)
    assert refs == []
    urls = set(re.findall(r"""https?://[^\s"'`)<>]*""", html))
    assert urls <= ALLOWED_URLS, urls - ALLOWED_URLS
    assert "viewer.connect(" not in html  # no websocket


def test_clean_page_has_no_red(scenario, tmp_path):
    path = write_playback_html(make_traj(scenario), scenario, tmp_path / "playback.html", max_frames=20)
    scene, cmds = page_parts(path.read_text(encoding="utf-8"))
    assert scene["violations"] == []
    tracks = [tr["name"] for a in cmds[-1]["animations"] for tr in a["clip"]["tracks"]]
    assert ".material.color" not in tracks
    assert not any(c["path"].startswith("/meshcat/safeform/links") for c in cmds if c["type"] == "set_object")


def _listening_addresses(port: int) -> list[str]:
    """Local addresses of the sockets listening on ``port`` (Linux /proc/net/tcp, tcp6)."""
    out = []
    for name in ("tcp", "tcp6"):
        f = Path("/proc/net") / name
        if not f.exists():
            continue
        for line in f.read_text().splitlines()[1:]:
            fields = line.split()
            addr, state = fields[1], fields[3]
            host, p = addr.rsplit(":", 1)
            if int(p, 16) == port and state == "0A":  # LISTEN
                out.append(host)
    return out


def test_serve_playback_on_loopback(scenario, tmp_path, capfd):
    run = tmp_path / "run"
    run.mkdir()
    make_traj(scenario, violate=True).save(run / "trajectory.npz")
    shutil.copy(SCENARIO, run / "scenario.yaml")
    with pytest.raises(ValueError):
        serve_playback(run, host="0.0.0.0")
    server = serve_playback(run, max_frames=30)
    try:
        assert server.url.startswith("http://127.0.0.1:")
        assert server.zmq_url.startswith("ipc://")
        body = urllib.request.urlopen(server.url, timeout=5).read().decode("utf-8")
        assert "MeshCat" in body and "main.min.js" in body
        # the same panel, controls and framing as the saved page, the scene from the websocket
        for part in ('id="safeform-info"', 'id="sf-slider"', 'id="sf-play"', 'id="sf-clock"', "viewer.connect()",
                     'class="sf-jump"', "pair separation"):
            assert part in body, part
        live_scene = json.loads(re.search(r'id="safeform-scene">(.*?)</script>', body, re.S).group(1))
        assert live_scene["radius"] > 0 and live_scene["violations"] == server.info.violations
        assert urllib.request.urlopen(server.url.rstrip("/"), timeout=5).read().decode("utf-8") == body
        if Path("/proc/net/tcp").exists():
            assert _listening_addresses(server.port) == ["0100007F"]  # 127.0.0.1 only
        # a browser connecting gets the objects first and the animation last
        messages = asyncio.run(_websocket_messages(f"ws://127.0.0.1:{server.port}/"))
        types = [umsgpack.unpackb(m)["type"] for m in messages]
        assert "set_object" in types and types[-1] == "set_animation"
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(server.url + "favicon.ico", timeout=5)  # a 404, which tornado would log
    finally:
        server.close()
    out, err = capfd.readouterr()
    assert "opened:" not in err and "closed:" not in err and "404" not in err and "tornado" not in err, err
    assert not server._thread.is_alive()
    with pytest.raises((urllib.error.URLError, ConnectionError, OSError)):
        urllib.request.urlopen(server.url, timeout=2)
    server.close()  # idempotent


async def _websocket_messages(url: str) -> list[bytes]:
    from tornado.websocket import websocket_connect

    conn = await websocket_connect(url)
    out = []
    try:
        while True:
            try:
                msg = await asyncio.wait_for(conn.read_message(), timeout=1.0)
            except asyncio.TimeoutError:
                break
            if msg is None:
                break
            out.append(msg)
    finally:
        conn.close()
    return out


def test_serve_playback_refuses_a_bad_run_dir(tmp_path):
    from safeform.errors import RunDirError

    with pytest.raises(RunDirError):
        serve_playback(tmp_path / "missing")
    with pytest.raises(RunDirError):
        serve_playback(tmp_path)
