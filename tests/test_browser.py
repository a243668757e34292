"""The playback page and the report in a real browser (headless Chromium), offline.

Each page is opened from a file:// URL with every host name unresolvable, so any fetch of
an outside resource would fail and show in the console log. Skipped without Chromium
(``.ci/run`` installs Debian's ``chromium``).
"""

from __future__ import annotations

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
from test_playback import make_traj  # noqa: E402  (the same short test run)

CHROMIUM = Path("/usr/bin/chromium")
ROOT = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not CHROMIUM.exists(), reason=f"{CHROMIUM} not installed (apt-get install chromium)")]

FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    # WebGL on the CPU (SwiftShader): newer Chromium wants this opt-in without a GPU
    "--enable-unsafe-swiftshader",
    # offline: no host name resolves, so any outside fetch fails and is logged
    "--host-resolver-rules=MAP * ~NOTFOUND",
    "--enable-logging=stderr", "--v=0",
]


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
        _, console = chromium(profile, page.as_uri() + "#t=1.5&info=0", f"--screenshot={shot}", "--window-size=900,650")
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
