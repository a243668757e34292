"""The playback page and the report in a real browser (headless Chromium), offline.

Each page is opened from a file:// URL with every host name unresolvable, so any fetch of
an outside resource would fail and show in the console log. Skipped without Chromium
(``.ci/run`` installs Debian's ``chromium``).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from safeform.present.figures import write_figures
from safeform.present.playback import write_playback_html
from safeform.present.report import write_report_html
from safeform.world.scenario import load_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cdp import CHROMIUM, FLAGS, Browser  # noqa: E402
from test_playback import make_traj  # noqa: E402  (the same short test run)

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not CHROMIUM.exists(), reason=f"{CHROMIUM} not installed (apt-get install chromium)")]


@pytest.fixture(scope="module")
def profile(tmp_path_factory):
    return tmp_path_factory.mktemp("chromium-profile")


def chromium(profile: Path, url: str, *extra: str, budget_ms: int = 2000) -> tuple[str, str]:
    """Run headless Chromium on ``url``; return (stdout, console lines from stderr)."""
    cmd = [str(CHROMIUM), *FLAGS, f"--user-data-dir={profile}", f"--virtual-time-budget={budget_ms}", *extra, url]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    console = "\n".join(line for line in r.stderr.splitlines() if "CONSOLE" in line)
    return r.stdout, console


def assert_clean_console(console: str) -> None:
    for bad in ("Uncaught", "Failed to load resource", "ERR_NAME_NOT_RESOLVED", "PropertyBinding"):
        assert bad not in console, console[:2000]


def distinct_colors(png: Path) -> int:
    img = Image.open(png).convert("RGB")
    return len(img.getcolors(maxcolors=1 << 24) or [])


def red_pixels(png: Path) -> int:
    a = np.asarray(Image.open(png).convert("RGB")).astype(int)
    r, g, b = a[..., 0], a[..., 1], a[..., 2]
    return int(np.sum((r > 120) & (g < 0.35 * r) & (b < 0.35 * r)))


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(ROOT / "scenarios" / "eleven_spheres.yaml")


def test_playback_page_runs(scenario, profile, tmp_path):
    page = write_playback_html(make_traj(scenario, violate=True), scenario, tmp_path / "playback.html", max_frames=60)
    dom, console = chromium(profile, page.as_uri(), "--dump-dom")
    assert_clean_console(console)
    tag = re.search(r'<div id="safeform-status"[^>]*>', dom).group(0)
    assert "data-error" not in tag, tag
    m = re.search(r'data-loaded="(\d+)"', tag)
    assert m and int(m.group(1)) > 50, tag
    # meshcat built its scene tree (its control panel lists the nodes)
    for node in ("safeform", "obstacles", "O11", "quavs", "F1", "Animations"):
        assert re.search(rf'class="title">\s*{node}\s*<', dom), node


def test_playback_page_draws_violations_red(scenario, profile, tmp_path):
    bad = write_playback_html(make_traj(scenario, violate=True), scenario, tmp_path / "bad.html", max_frames=60)
    clean = write_playback_html(make_traj(scenario), scenario, tmp_path / "clean.html", max_frames=60)
    # paused at the violation (t = 1.5 s), with the text panel hidden
    shots = {}
    for name, page in (("bad", bad), ("clean", clean)):
        shot = tmp_path / f"{name}.png"
        _, console = chromium(profile, page.as_uri() + "#t=1.5&info=0", f"--screenshot={shot}", "--window-size=1400,1000")
        assert_clean_console(console)
        assert shot.exists()
        shots[name] = shot
    assert distinct_colors(shots["clean"]) > 50  # the 3-D scene, not a blank page
    assert red_pixels(shots["clean"]) < 30
    assert red_pixels(shots["bad"]) > 100


def test_report_renders(scenario, profile, tmp_path):
    figs = write_figures(make_traj(scenario, violate=True), scenario, tmp_path)
    audit = {"passed": False, "constraints": [{"name": "pair_separation", "hard": True, "limit": 0.5,
                                                "worst_margin": -0.3, "ok": False}], "filter_record": {}}
    report = write_report_html(tmp_path, {"assembly time (s)": 1.6}, audit, figs)
    shot = tmp_path / "report.png"
    _, console = chromium(profile, report.as_uri(), f"--screenshot={shot}", "--window-size=1000,1400", budget_ms=500)
    assert_clean_console(console)
    assert distinct_colors(shot) > 20
    assert red_pixels(shot) > 0  # the FAIL verdict and the figures' red samples


# ---- driving the playback page (DevTools protocol) ----------------------------------------

LOADED = ("(function () { var s = document.getElementById('safeform-status');"
          " return s && (s.dataset.error ? 'error: ' + s.dataset.error : (s.dataset.loaded !== '0' && s.dataset.loaded)); })()")


def open_page(profile: Path, page: Path, width: int = 1400, height: int = 1000) -> Browser:
    b = Browser(profile, page.as_uri(), width, height)
    loaded = b.wait_for(LOADED)
    assert not str(loaded).startswith("error"), loaded
    return b


#: JS: the scene node at a meshcat path (a list of names), without creating one (meshcat's
#: own ``find`` creates missing nodes).
NODE = ("(function (path) { var n = viewer.scene_tree; for (var i = 0; i < path.length; i++) {"
        " n = n.children[path[i]]; if (!n) throw new Error('no scene node ' + path.join('/')); } return n; })")


def quav_position(b: Browser, name: str) -> np.ndarray:
    """The QUAV group's position in the scene root's frame (= world coordinates, m)."""
    return np.array(b.js(f"(function () {{ var o = {NODE}(['meshcat', 'safeform', 'quavs', {json.dumps(name)}]).object;"
                         " return [o.position.x, o.position.y, o.position.z]; })()"))


def expected_position(traj, t: float, name: str) -> np.ndarray:
    i = [str(s) for s in traj.names].index(name)
    return np.array([np.interp(t, traj.t, traj.p[:, i, c]) for c in range(3)])


def ndc(b: Browser, path: list[str]) -> tuple[np.ndarray, float]:
    """Normalised device coordinates (x, y in [-1, 1] on screen) of a scene node's origin,
    by the camera's own matrices, and its clip-space w (> 0: in front of the camera)."""
    m = b.js(f"(function () {{ var o = {NODE}({json.dumps(['meshcat'] + path)}).object;"
             " o.updateMatrixWorld(true);"
             " var c = viewer.camera; c.updateMatrixWorld(true);"
             " return [Array.from(o.matrixWorld.elements), Array.from(c.matrixWorldInverse.elements),"
             " Array.from(c.projectionMatrix.elements)]; })()")
    world, view, proj = (np.array(e).reshape(4, 4).T for e in m)  # three.js stores column-major
    clip = proj @ view @ world @ np.array([0.0, 0.0, 0.0, 1.0])
    return clip[:3] / clip[3], float(clip[3])


@pytest.fixture(scope="module")
def bad_run(scenario):
    return make_traj(scenario, violate=True)


@pytest.fixture(scope="module")
def bad_page(scenario, bad_run, tmp_path_factory):
    return write_playback_html(bad_run, scenario, tmp_path_factory.mktemp("page") / "playback.html", max_frames=60)


def test_slider_moves_the_scene(profile, bad_page, bad_run):
    with open_page(profile, bad_page) as b:
        assert b.js("document.getElementById('sf-slider').type") == "range"
        assert b.js("document.getElementById('sf-play').textContent") in ("Play", "Pause")
        scene = b.js("window.safeform.scene")
        t0 = scene["t0"]
        positions = {}
        for frac in (0.25, 0.75):
            tc = frac * scene["duration"]
            b.js(f"(function () {{ var s = document.getElementById('sf-slider'); s.value = '{tc!r}';"
                 " s.dispatchEvent(new Event('input')); })()")
            assert b.js("viewer.animator.playing") is False  # scrubbing pauses
            # the QUAVs sit where the run had them at that time
            for name in ("L", "F1"):
                tc_shown = float(b.js("document.getElementById('sf-slider').value"))
                want = expected_position(bad_run, t0 + tc_shown, name)
                assert np.allclose(quav_position(b, name), want, atol=0.02), (name, frac)
            positions[frac] = quav_position(b, "L")
            clock = b.js("document.getElementById('sf-clock').textContent")
            assert f"t = {t0 + tc_shown:.2f} s" in clock, clock
        assert np.linalg.norm(positions[0.75] - positions[0.25]) > 0.5
        # play resumes from the slider's time and the clock runs
        b.js("document.getElementById('sf-play').click()")
        assert b.js("viewer.animator.playing") is True
        b.wait_for("document.getElementById('sf-clock').textContent.indexOf('t = ' + "
                   f"({t0} + 0.75 * {scene['duration']}).toFixed(2)) < 0")
        assert_clean_console(b.log())


def test_violation_entry_names_the_limit_and_jumps_to_its_time(profile, bad_page, bad_run):
    with open_page(profile, bad_page) as b:
        entries = b.js("Array.from(document.querySelectorAll('a.sf-jump')).map(function (a) {"
                       " return [a.textContent, a.dataset.limit, parseFloat(a.dataset.t)]; })")
        assert entries
        for text, limit, _ in entries:
            assert limit and limit in text, text  # e.g. "F1: pair separation (closer than 2 R_S = 0.5 m) at ..."
        k = next(q for q, e in enumerate(entries) if e[1] == "pair separation" and e[0].startswith("F1:"))
        t_entry = entries[k][2]
        assert 1.4 < t_entry < 1.55  # the crafted overlap, rows 150-152 (t = 1.50-1.52 s)
        b.js(f"document.querySelectorAll('a.sf-jump')[{k}].click()")
        t0 = b.js("window.safeform.scene.t0")
        assert b.js("viewer.animator.playing") is False
        assert abs(b.js("viewer.animator.time") + t0 - t_entry) < 1e-6
        assert f"t = {t_entry:.2f} s" in b.js("document.getElementById('sf-clock').textContent")
        assert np.allclose(quav_position(b, "F1"), expected_position(bad_run, t_entry, "F1"), atol=0.02)


def test_goal_inside_the_first_frame(profile, scenario, bad_page):
    with open_page(profile, bad_page, 1400, 1000) as b:
        targets = {"goal": ["safeform", "goal"]}
        targets |= {f"start {nm}": ["safeform", "quavs", nm] for nm in scenario.names}
        targets |= {f"obstacle O{k + 1}": ["safeform", "obstacles", f"O{k + 1}", "core"]
                    for k in range(len(scenario.obstacles))}
        b.js("viewer.animator.pause(); viewer.animator.seek(0);")
        for W, H in ((1400, 1000), (700, 1000)):  # a wide and a tall window: the page reframes on resize
            if W != 1400:
                b.call("Emulation.setDeviceMetricsOverride", {"width": W, "height": H, "deviceScaleFactor": 1,
                                                              "mobile": False})
                b.wait_for(f"window.innerWidth === {W} && Math.abs(viewer.camera.aspect - {W / H}) < 1e-6")
                b.js("window.safeform.frame()")
            panel = b.js("(function () { var r = document.getElementById('safeform-info').getBoundingClientRect();"
                         " var c = document.getElementById('sf-controls').getBoundingClientRect();"
                         " return [r.right, r.bottom, c.top]; })()")
            for what, path in targets.items():
                p, w = ndc(b, path)
                assert w > 0, what  # in front of the camera
                assert np.all(np.abs(p[:2]) < 0.97), (W, what, p)  # on screen, off its very edge
            # the goal is not hidden under the info panel or the control bar
            p, _ = ndc(b, targets["goal"])
            x, y = (p[0] + 1) / 2 * W, (1 - p[1]) / 2 * H
            assert not (x < panel[0] and y < panel[1]), (W, x, y, panel)
            assert y < panel[2], (W, y, panel)


def test_playback_usable_at_a_hundred_agents(profile, tmp_path):
    from safeform.world.generate import GenerateParams, generate_scenario
    from safeform.world.scenario import scenario_from_dict

    sc = scenario_from_dict(generate_scenario(GenerateParams(kind="spheres", seed=3, agents=100, formation="grid",
                                                             density=5)))
    traj = make_traj(sc, T=600, dt=0.02)  # 12 s at 30 fps: 361 frames of 100 QUAVs
    page = write_playback_html(traj, sc, tmp_path / "playback.html")
    size = page.stat().st_size
    with open_page(profile, page) as b:
        load_ms = float(b.js("document.getElementById('safeform-status').dataset.loadMs"))
        b_frames = b.js("window.safeform.scene.frames")
        n_quavs = b.js("Object.keys(" + NODE + "(['meshcat', 'safeform', 'quavs']).children).length")
        b.js("(function () { var s = document.getElementById('sf-slider'); s.value = String(window.safeform.scene.duration / 2);"
             " s.dispatchEvent(new Event('input')); })()")
        mid = quav_position(b, str(traj.names[50]))
        assert np.allclose(mid, expected_position(traj, float(b.js("document.getElementById('sf-slider').value")),
                                                  str(traj.names[50])), atol=0.05)
    print(f"\nplayback at n = 100, 600 rows, {b_frames} frames: page {size / 1e6:.2f} MB, scene loaded {load_ms:.0f} ms after navigation")
    assert n_quavs == 100
    assert size < 9_000_000  # measured 6.3 MB (meshcat bundle 0.85 MB, animation 1.7 MB, trails 1.4 MB)
