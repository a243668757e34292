"""Figures (safeform.present.figures) and the HTML report (safeform.present.report)."""

from __future__ import annotations

import base64
import io
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from safeform.analysis.limits import check_limits
from safeform.present.figures import FIGURE_FILES, decimate_indices, write_figures
from safeform.present.report import audit_as_dict, write_report_html
from safeform.world.scenario import load_scenario
from safeform.sim.trajectory import Trajectory

from crafted import make_traj

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(ROOT / "scenarios" / "eleven_spheres.yaml")


def red_pixels(png: Path) -> int:
    """Pixels of the figures' violation red (and its anti-aliased shades), below the top
    8 % of the image (where the red banner naming the violation sits): the plotted samples."""
    a = np.asarray(Image.open(png).convert("RGB")).astype(int)
    a = a[int(0.08 * a.shape[0]) :]
    r, g, b = a[..., 0], a[..., 1], a[..., 2]
    return int(np.sum((r > 170) & (g < 70) & (b < 70)))


@pytest.fixture(scope="module")
def figures_clean(scenario, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean")
    return write_figures(make_traj(scenario), scenario, out)


@pytest.fixture(scope="module")
def figures_bad(scenario, tmp_path_factory):
    out = tmp_path_factory.mktemp("bad")
    return write_figures(make_traj(scenario, violate=True), scenario, out)


def test_clean_trajectory_has_no_violation(scenario):
    chk = check_limits(make_traj(scenario), scenario)
    assert not chk.agent_bad.any()
    chk = check_limits(make_traj(scenario, violate=True), scenario)
    assert chk.close_bad.any() and chk.v_bad.any()


def test_figures_written(figures_clean):
    assert [p.name for p in figures_clean] == list(FIGURE_FILES)
    for p in figures_clean:
        data = p.read_bytes()
        assert data.startswith(b"\x89PNG\r\n\x1a\n"), p
        assert len(data) > 10_000, p
        w, h = Image.open(io.BytesIO(data)).size
        assert 600 <= w <= 3000 and 400 <= h <= 3000, (p, w, h)
    # no temporary files left behind by the atomic writes
    assert sorted(x.name for x in figures_clean[0].parent.iterdir()) == sorted(FIGURE_FILES)


@pytest.mark.parametrize("name", ["pair_distance.png", "velocity.png"])
def test_violation_drawn_red(figures_clean, figures_bad, name):
    clean = next(p for p in figures_clean if p.name == name)
    bad = next(p for p in figures_bad if p.name == name)
    assert red_pixels(clean) < 20
    assert red_pixels(bad) > 200


def test_decimation_keeps_a_one_sample_spike():
    y = np.zeros((12000, 2))
    y[7777, 1] = 5.0
    y[123, 0] = -3.0
    idx = decimate_indices(y, 2000)
    assert len(idx) <= 2100
    assert 7777 in idx and 123 in idx and idx[0] == 0 and idx[-1] == 11999
    assert np.all(np.diff(idx) > 0)
    assert len(decimate_indices(np.zeros(50), 2000)) == 50


@pytest.mark.slow
def test_figures_on_a_long_run(scenario, tmp_path):
    # A run as long as the reference one (12000 rows): every figure is written. How long
    # it takes is a benchmark question, not a test's.
    traj = make_traj(scenario, T=12000, dt=0.001, violate=True)
    paths = write_figures(traj, scenario, tmp_path)
    assert [p.name for p in paths] == list(FIGURE_FILES)
    assert all(p.stat().st_size > 10_000 for p in paths)


# ---- the report -----------------------------------------------------------------------------

AUDIT = {
    "passed": False,
    "constraints": [
        {"name": "pair_separation", "hard": True, "limit": 0.5, "worst_margin": -0.3, "worst_time": 1.5,
         "worst_agents": ["F1", "F2"], "worst_obstacle": None, "violating_samples": 3,
         "first_violation_time": 1.5, "ok": False},
        {"name": "velocity <x> & co", "hard": True, "limit": [3.0, 3.0, 3.0], "worst_margin": 0.25,
         "worst_time": 0.2, "worst_agents": ["L"], "worst_obstacle": None, "violating_samples": 0,
         "first_violation_time": None, "ok": True},
        {"name": "formation_error", "hard": False, "limit": 0.05, "worst_margin": -1.2, "worst_time": 0.0,
         "worst_agents": ["F1"], "worst_obstacle": None, "violating_samples": 40, "first_violation_time": 0.0,
         "ok": False, "note": "<script>alert('x')</script>"},
    ],
    "filter_record": {"slack_steps": 0, "fallback_steps": 0, "max_intervention": 0.125, "solve_time_p99": 2.1e-4},
}


def _report(tmp_path, figures, audit=AUDIT, summary=None):
    summary = summary or {"assembly time (s)": 1.62, "arrival time (s)": None, "scenario": "eleven_spheres <&>"}
    return write_report_html(tmp_path, summary, audit, figures)


def test_report_self_contained(tmp_path, figures_bad):
    path = _report(tmp_path, figures_bad)
    assert path == tmp_path / "report.html"
    html = path.read_text(encoding="utf-8")
    # every resource is inline: no URL in src/href other than data URIs, no scripts
    refs = re.findall(r"""(?:src|href)\s*=\s*["']?([^"'\s>]+)""", html, flags=re.I)
    local = {"playback.html", "audit.md", "audit.json"}  # files of the same run folder
    assert refs and all(r.startswith("data:") or r in local for r in refs), [r[:40] for r in refs if not r.startswith("data:")]
    assert {r for r in refs if not r.startswith("data:")} == local
    assert "http://" not in html and "https://" not in html
    assert "<script" not in html.lower() and "<link" not in html.lower()
    # each figure embedded as a PNG data URI, decoding to the file's bytes
    uris = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)
    assert len(uris) == len(figures_bad)
    assert sorted(base64.b64decode(u) for u in uris) == sorted(p.read_bytes() for p in figures_bad)


def test_report_escapes_and_shows_the_audit(tmp_path, figures_clean):
    html = _report(tmp_path, figures_clean[:1]).read_text(encoding="utf-8")
    assert "<script>alert" not in html
    assert "&lt;script&gt;alert(&#x27;x&#x27;)&lt;/script&gt;" in html
    assert "velocity &lt;x&gt; &amp; co" in html
    assert "eleven_spheres &lt;&amp;&gt;" in html
    assert "AUDIT FAILED" in html and ">FAIL<" in html and ">PASS<" in html and ">WARN<" in html
    for text in ("pair_separation", "F1, F2", "-0.3", "first violation", "slack_steps", "0.125", "1.62"):
        assert text in html, text


def test_report_accepts_the_report_object(tmp_path, figures_clean):
    @dataclass
    class CR:
        name: str
        hard: bool
        limit: float
        worst_margin: float
        worst_time: float
        worst_agents: list
        worst_obstacle: str | None
        violating_samples: int
        first_violation_time: float | None
        ok: bool

    class Report:
        constraints = [CR("obstacle_clearance", True, 0.5, 0.02, 3.1, ["L"], "O3", 0, None, True)]
        filter_record = {"slack_steps": 0}
        passed = True

    html = _report(tmp_path, [], audit=Report()).read_text(encoding="utf-8")
    assert "AUDIT PASSED" in html and "obstacle_clearance" in html and "O3" in html

    class WithJson(Report):
        def to_json(self):
            return {"passed": True, "constraints": [], "filter_record": {"fallback_steps": 2}}

    assert audit_as_dict(WithJson())["filter_record"] == {"fallback_steps": 2}
    assert audit_as_dict('{"passed": false}') == {"passed": False}
    html = _report(tmp_path, [], audit=WithJson()).read_text(encoding="utf-8")
    assert "fallback_steps" in html


CLAMP_AUDIT = {
    "passed": False,
    "constraints": [
        {"name": "velocity", "hard": True, "ok": True, "limit": 3.0, "unit": "m/s", "worst_margin": 0.0,
         "worst_time": 5.567, "worst_agents": ["F2"], "worst_obstacle": None},
        {"name": "obstacle_clearance", "hard": True, "ok": False, "limit": 0.25, "unit": "m", "worst_margin": -0.3672,
         "worst_time": 6.555, "worst_agents": ["F3"], "worst_obstacle": "O6", "first_violation_time": 6.424},
        {"name": "communication_range", "hard": True, "ok": False, "limit": 3.5, "unit": "m", "worst_margin": -1.774,
         "worst_time": 2.403, "worst_agents": ["F1", "F3"], "worst_obstacle": None, "first_violation_time": 1.281},
        {"name": "formation_error", "hard": False, "ok": False, "limit": 0.05, "unit": "m", "worst_margin": -1.5,
         "metrics": {"max_error_overall": 1.6, "final_max_error": 0.2, "assembly_tolerance": 0.05, "assembly_hold": 0.5}},
    ],
    "filter_record": {"slack_steps": 0, "intervention_max": 5564.0},
    "run_dir": "runs/clamp",
}


def test_report_reads_top_down(tmp_path, figures_bad):
    summary = {"formation assembled (s)": None, "leader arrival (s)": 10.2,
               "assembly lower bound, leader steady (s)": 1.949, "arrival lower bound, passing / stopping (s)": "7.47 / 8.97"}
    html = _report(tmp_path, figures_bad, audit=CLAMP_AUDIT, summary=summary).read_text(encoding="utf-8")
    # badge and one-line result first, then the key numbers, the figures, the constraint table, the detail
    order = [html.index(x) for x in ('class="verdict fail"', "<h2>Key numbers", "<h2>Figures", "data:image/png",
                                     "<h2>Audit: constraints", "<h2>Detail")]
    assert order == sorted(order)
    line = re.search(r'id="verdict-line">([^<]*)<', html).group(1)
    assert line == "FAILED: obstacle_clearance (F3 in O6 at 6.424 s), communication_range (F1, F3 at 1.281 s)"
    # every bound has its number; the worst value is measured = limit +/- margin
    key = html[html.index("<h2>Key numbers"):html.index("<h2>Figures")]
    assert "\u2265 R_S = 0.25 m" in key and "\u2264 R_C = 3.5 m" in key and "\u2264 v_max = 3 m/s" in key
    assert "-0.1172 m (F3 / O6 at 6.555 s)" in key and "5.274 m (F1, F3" in key
    assert "never: max error 1.6 m" in key and "lower bound leader steady: 1.949 s" in key
    assert key.count(">FAIL<") == 2 and key.count(">PASS<") == 1
    # the detail is collapsed: no section open, the filter record is inside one
    assert "<details open" not in html
    detail = html[html.index("<h2>Detail"):]
    assert "intervention_max" in detail and "intervention_max" not in html[:html.index("<h2>Detail")]


# ---- the figures' object tree ---------------------------------------------------------------

from matplotlib.lines import Line2D  # noqa: E402

from safeform.present.figures import AGENT_COLORS, LIMIT_STYLE, RED, build_figures  # noqa: E402


def _texts(fig):
    """Every text ``fig`` draws (titles, axis and tick labels, annotations, legend
    entries), once each, with its box in pixels."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    texts = [fig._suptitle] + list(fig.texts)
    for ax in fig.axes:
        axes = [ax.xaxis, ax.yaxis] + ([ax.zaxis] if hasattr(ax, "zaxis") else [])
        texts += [ax.title, ax._left_title, ax._right_title] + list(ax.texts)
        for axis in axes:
            texts.append(axis.label)
            lo, hi = sorted(axis.get_view_interval())
            for tick in axis.get_major_ticks():  # only the ticks drawn, inside the view
                if lo - 1e-9 <= tick.get_loc() <= hi + 1e-9 and tick.label1.get_visible():
                    texts.append(tick.label1)
        if ax.get_legend() is not None:
            texts += list(ax.get_legend().get_texts())
    out, seen = [], set()
    for t in texts:
        if t is None or id(t) in seen or not t.get_visible() or not str(t.get_text()).strip():
            continue
        seen.add(id(t))
        bb = t.get_window_extent(r)
        if bb.width > 0 and bb.height > 0:
            out.append((t, bb))
    return out


def overlapping_labels(fig) -> list[tuple[str, str]]:
    """Pairs of text boxes that overlap by more than a pixel each way."""
    boxes = _texts(fig)
    bad = []
    for k in range(len(boxes)):
        for q in range(k + 1, len(boxes)):
            (ta, a), (tb, b) = boxes[k], boxes[q]
            w = min(a.x1, b.x1) - max(a.x0, b.x0)
            h = min(a.y1, b.y1) - max(a.y0, b.y0)
            if w > 1 and h > 1:
                bad.append((ta.get_text(), tb.get_text()))
    return bad


@pytest.fixture(scope="module")
def long_world():
    sc = load_scenario(ROOT / "scenarios" / "cylinder_forest.yaml")
    return sc, make_traj(sc, violate=True)


@pytest.mark.slow
def test_no_two_labels_overlap(scenario, long_world):
    worlds = {"eleven_spheres": (scenario, make_traj(scenario, violate=True)), "cylinder_forest": long_world}
    for world, (sc, traj) in worlds.items():
        for name, fig in build_figures(traj, sc).items():
            assert overlapping_labels(fig) == [], (world, name)


def test_the_long_world_title_names_its_shapes(long_world):
    sc, traj = long_world
    fig = build_figures(make_traj(sc), sc)["flight_3d.png"]
    title = fig._suptitle.get_text()
    assert "spheres" not in title and "exact" in title


def test_limit_lines_in_one_style_with_their_values(scenario):
    figs = build_figures(make_traj(scenario), scenario)
    R_S, R_C = scenario.limits.R_S, scenario.limits.R_C
    expected = {"pair_distance.png": {2 * R_S: "2 R_S = 0.5 m", R_C: "R_C = 3.5 m"},
                "obstacle_distance.png": {R_S + scenario.obstacles[0].radius: "R = R_O + R_S = 0.5 m"},
                "velocity.png": {3.0: "+v_max = 3 m/s", -3.0: "-v_max = -3 m/s"},
                "formation_error.png": {0.05: "0.05 m (assembled)"}}
    for name, fig in figs.items():
        for ax in fig.axes:
            labels = {round(float(t.xy[1]), 9): t.get_text() for t in ax.texts if t.get_gid() == "limit-label"}
            limits = []
            for line in ax.get_lines():
                black_dashed = line.get_linestyle() == "--" and line.get_color() in ("black", "k", "#000000")
                y = np.asarray(line.get_ydata(), dtype=float)
                if black_dashed:
                    # a limit line is horizontal and labelled with its value; no data curve looks like one
                    assert np.ptp(y) == 0, (name, line.get_label())
                    assert round(float(y[0]), 9) in labels, (name, y[0])
                    limits.append(float(y[0]))
                elif line.get_linestyle() == "--":
                    assert line.get_color() != RED
            for y, text in expected.get(name, {}).items():
                if any(abs(y - v) < 1e-9 for v in limits):
                    assert text in labels[round(y, 9)], (name, labels)
        found = {round(float(t.xy[1]), 9) for ax in fig.axes for t in ax.texts if t.get_gid() == "limit-label"}
        for y in expected.get(name, {}):
            assert round(y, 9) in found, (name, y)
    assert LIMIT_STYLE["color"] == "black" and LIMIT_STYLE["linestyle"] == "--"


def test_decimated_plot_still_shows_a_one_sample_violation(scenario):
    # 20000 rows, plotted with at most 200 points per curve: the one violating row survives
    traj = make_traj(scenario, T=20000, dt=0.001)
    k = 13_337
    traj.p[k, 0] = traj.p[k, 1] + np.array([0.1, 0.0, 0.0])
    traj.v[:-1] = np.diff(traj.p, axis=0) / traj.dt
    fig = build_figures(traj, scenario, max_points=200)["pair_distance.png"]
    d = float(np.linalg.norm(traj.p[k, 0] - traj.p[k, 1]))
    red = [ln for ln in fig.axes[0].get_lines() if ln.get_color() == RED]
    pts = [(x, y) for ln in red for x, y in zip(np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float))
           if np.isfinite(y)]
    assert any(abs(x - traj.t[k]) < 1e-12 and abs(y - d) < 1e-9 for x, y in pts)
    data = [ln for ln in fig.axes[0].get_lines() if ln.get_color() != RED and ln.get_linestyle() == "-"]
    assert all(len(ln.get_xdata()) < 1000 for ln in data)  # it was decimated


def _cvd(hex_colors: list[str]) -> float:
    """Smallest distance (sRGB, 0-1) between any two colours under simulated protanopia,
    deuteranopia and tritanopia (Machado et al. 2009, severity 1)."""
    import itertools

    M = [np.array([[0.152286, 1.052583, -0.204868], [0.114503, 0.786281, 0.099216], [-0.003882, -0.048116, 1.051998]]),
         np.array([[0.367322, 0.860646, -0.227968], [0.280085, 0.672501, 0.047413], [-0.011820, 0.042940, 0.968881]]),
         np.array([[1.255528, -0.076749, -0.178779], [-0.078411, 0.930809, 0.147602], [0.004733, 0.691367, 0.303900]])]

    def lin(c):
        return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)

    def srgb(c):
        c = np.clip(c, 0, 1)
        return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)

    rgb = [np.array([int(h.lstrip("#")[i:i + 2], 16) / 255 for i in (0, 2, 4)]) for h in hex_colors]
    return min(float(np.linalg.norm(srgb(m @ lin(a)) - srgb(m @ lin(b))))
               for m in M for a, b in itertools.combinations(rgb, 2))


def test_palette_is_colour_blind_safe():
    assert _cvd(AGENT_COLORS + [RED]) > 0.1
    # the matplotlib default cycle it replaced does not pass
    assert _cvd(["#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22"]) < 0.1


# ---- comparison, sensitivity and sweep plots ------------------------------------------------

from types import SimpleNamespace  # noqa: E402

import matplotlib.pyplot as plt  # noqa: E402

from safeform.present import overlay  # noqa: E402
from safeform.present.sweep_plots import times_axes  # noqa: E402


def _comparison(scenario, names=("paper", "protocol4", "traditional", "paper-qp")):
    outcomes = []
    for k, nm in enumerate(names):
        tr = make_traj(scenario, violate=(k == 0))
        outcomes.append(SimpleNamespace(variant=SimpleNamespace(name=nm), result=SimpleNamespace(trajectory=tr)))
    return SimpleNamespace(scenario=scenario, outcomes=outcomes)


def _limit_lines(ax):
    return [ln for ln in ax.get_lines() if ln.get_linestyle() == "--" and ln.get_color() in ("black", "k")]


def test_compare_distances_limits_labels_and_one_legend(scenario):
    fig = overlay.distances_figure(_comparison(scenario))
    R_S, R_C = scenario.limits.R_S, scenario.limits.R_C
    for ax, (y, text) in zip(fig.axes, [(0.0, "0 m"), (2 * R_S, "2 R_S = 0.5 m"), (R_C, "R_C = 3.5 m")]):
        lines = _limit_lines(ax)
        assert len(lines) == 1 and np.allclose(lines[0].get_ydata(), y)
        assert any(text in t.get_text() and t.get_gid() == "limit-label" for t in ax.texts), ax.get_title()
        assert ax.get_ylabel()
        # no red line: red is not a limit colour here
        assert not [ln for ln in ax.get_lines() if ln.get_color() in ("r", "red", "#e00000")]
        assert ax.get_legend() is None
    assert len(fig.legends) == 1 and len(fig.legends[0].get_texts()) == 4
    assert overlapping_labels(fig) == []
    plt.close(fig)


def test_compare_z_error_is_the_papers_two_curves(scenario):
    fig = overlay.z_error_figure(_comparison(scenario))
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["with segmentation (paper)", "without segmentation (protocol (4))"]
    assert len([ln for ln in ax.get_lines() if not ln.get_label().startswith("_")]) == 2
    assert "protocol4" not in " ".join(labels).replace("protocol (4)", "")
    plt.close(fig)


def _study(variant, values, times):
    pts = [SimpleNamespace(value=v, assembly_time=a, arrival_time=b, late_formation_error_max=e)
           for v, (a, b, e) in zip(values, times)]
    return SimpleNamespace(variant=variant, points=pts)


def test_sensitivity_never_is_a_marker_and_ticks_read(scenario):
    gamma = [0.01, 0.1, 1.0, 10.0, 100.0]
    studies = [_study("paper", gamma, [(None, 20.0, 0.5), (3.0, 18.0, 0.1), (2.0, 15.0, 0.01), (1.8, 14.6, 0.003),
                                       (None, None, 1.2)])]
    fig = overlay.sensitivity_figure(studies, None, "gamma")
    ax_asm = fig.axes[0]
    data = [ln for ln in ax_asm.get_lines() if ln.get_gid() != "never"]
    never = [ln for ln in ax_asm.get_lines() if ln.get_gid() == "never"]
    # the measured times only; "never" is not a value on the time axis
    assert np.nanmax(np.asarray(data[0].get_ydata(), float)) == 3.0
    assert len(never) == 1 and list(never[0].get_xdata()) == [0.01, 100.0]
    assert ax_asm.get_ylim()[1] < 4.0
    fig.canvas.draw()
    for ax in fig.axes:
        assert ax.get_xscale() == "log"
        ticks = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
        assert ticks and all("$" not in t and "^" not in t for t in ticks), ticks
        assert ax.get_title()
    assert fig._suptitle is not None and "gamma" in fig._suptitle.get_text()
    # every run "never" (sensitivity_braking): a note, not a fake time axis
    fig2 = overlay.sensitivity_figure([_study("paper-qp", [0.5, 0.8, 1.0], [(None, None, 0.2)] * 3)], None,
                                      "filter.braking_fraction")
    assert any("never, in every run" in t.get_text() for t in fig2.axes[0].texts)
    assert list(fig2.axes[0].get_yticks()) == []
    plt.close(fig)
    plt.close(fig2)


def test_sweep_times_integer_counts_and_zero_arrival_groups():
    rows = [{"status": "ok", "filter": "qp", "assembly_time": 1.0 + 0.1 * k, "arrival_time": None} for k in range(3)]
    rows += [{"status": "ok", "filter": "clamp", "assembly_time": 2.0, "arrival_time": 9.0 + k} for k in range(2)]
    fig, axes = plt.subplots(1, 2)
    times_axes(axes, ["qp", "clamp"], rows)
    fig.canvas.draw()
    arrival = axes[1]
    labels = [t.get_text() for t in arrival.get_legend().get_texts()]
    assert "qp (0 of 3)" in labels and "clamp (2 of 2)" in labels
    assert any(t.get_gid() == "zero-group" and "qp: never in 3 runs" in t.get_text() for t in arrival.texts)
    for ax in axes:
        locs = [v for v in ax.get_yticks() if ax.get_ylim()[0] <= v <= ax.get_ylim()[1]]
        assert locs and all(float(v).is_integer() for v in locs), locs
    plt.close(fig)


def test_a_swarm_is_drawn_as_bands_that_hold_every_curve_and_its_red_samples():
    """Beyond BAND_CURVES agents the time-series panels draw the min-max and 10-90 % bands
    and the median over the agents (band_series), not one line each; the bands are the
    true quantiles, hold every curve, and a violating sample is still drawn red."""
    import warnings

    from matplotlib.collections import PolyCollection

    from safeform.present.common import RED
    from safeform.present.figures import BAND_CURVES, band_series, build_figures
    from safeform.world.generate import GenerateParams, generate_scenario
    from safeform.world.scenario import scenario_from_dict

    n = BAND_CURVES + 20
    sc = scenario_from_dict(generate_scenario(GenerateParams(kind="spheres", seed=3, agents=n, t_max=1.0)))
    traj = make_traj(sc, T=300)
    k = 211
    traj.v[k, 7, 0] = 1.5 * sc.limits.v_max[0]  # one sample beyond the box
    rng = np.random.default_rng(2)
    Y = rng.normal(size=(300, n))
    Y[5, :3] = np.nan
    idx, Q = band_series(Y, max_points=100)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        np.testing.assert_allclose(Q, np.nanpercentile(Y[idx], [0, 10, 50, 90, 100], axis=1), atol=1e-12)
    assert Q[0].min() == np.nanmin(Y) and Q[4].max() == np.nanmax(Y)  # the extremes survive decimation
    ax = build_figures(traj, sc, names=["velocity.png"])["velocity.png"].axes[0]
    bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert len(bands) == 2  # min-max and 10-90 %
    assert len([ln for ln in ax.get_lines() if ln.get_color() != RED and ln.get_linestyle() == "-"]) == 1  # median
    lo, hi = bands[0].get_paths()[0].vertices[:, 1].min(), bands[0].get_paths()[0].vertices[:, 1].max()
    assert lo <= traj.v[:, :, 0].min() + 1e-12 and hi >= traj.v[:, :, 0].max() - 1e-12
    red = [ln for ln in ax.get_lines() if ln.get_color() == RED]
    assert any(np.any(np.isclose(np.asarray(ln.get_ydata(), float), traj.v[k, 7, 0])) for ln in red)
