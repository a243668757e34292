"""The run report: one self-contained ``report.html``.

The page reads top down as a user needs it: the verdict badge and a one-line result, links
to the run folder's playback.html and audit.md, the key numbers with their bounds, the
figures (embedded as base64 PNG ``data:`` URIs), the audit's per-constraint table, and
then the detail (every summary number, each constraint's definition and structured
fields, the filter's own record, the rest of the audit) collapsed. Styling is inline CSS;
there are no scripts and no external URLs (the only links are relative ones to files of
the same run folder), so the page opens offline. Every piece of text is escaped with
:func:`html.escape`.

The audit comes from ``safeform.analysis.audit`` (an ``AuditReport``); this module reads it loosely,
from the object or from its ``to_json()`` form, so it renders whatever fields are present.
"""

from __future__ import annotations

import base64
import datetime as _dt
import json
from dataclasses import asdict, is_dataclass
from html import escape
from pathlib import Path
from typing import Any, Iterable

from safeform.formatting import fmt_number
from safeform.sim.trajectory import atomic_write_text

#: Constraint columns shown first, in this order (any other field follows).
CONSTRAINT_COLUMNS = [
    ("name", "constraint"),
    ("hard", "hard"),
    ("limit", "limit"),
    ("worst_margin", "worst margin"),
    ("worst_time", "when (s)"),
    ("worst_agents", "agents"),
    ("worst_obstacle", "obstacle"),
    ("violating_samples", "violating samples"),
    ("first_violation_time", "first violation (s)"),
    ("ok", "verdict"),
]

#: Captions of the figures ``safeform.present.figures`` writes (by file name).
FIGURE_CAPTIONS = {
    "flight_3d.png": "Flight in 3-D: spheres drawn with radius R_O + R_S, boxes, cylinders and meshes exact, "
                     "trails, sub-goals and goal (paper Fig. 8)",
    "obstacle_distance.png": "Distance of each QUAV centre to each sphere's centre (limit R = R_O + R_S) or to the "
                             "surface of any other shape (limit R_S) (paper Fig. 9)",
    "pair_distance.png": "Distance between every pair of QUAVs, with 2 R_S and R_C (paper Fig. 11)",
    "positions.png": "Positions x, y, z of every QUAV (paper Fig. 12)",
    "formation_error.png": "Formation error of every follower as the norm ||e_i|| (the paper's Fig. 13 plots the "
                           "signed per-axis errors; the lower panels here do too), with the 0.05 m assembly threshold",
    "velocity.png": "Velocity components and speed, with their limits (paper Fig. 15)",
}

_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto;
       max-width: 1200px; padding: 0 1em; color: #222; background: #fff; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { font-size: 1.25em; border-bottom: 1px solid #ccc; padding-bottom: 0.2em; margin-top: 1.6em; }
.meta { color: #666; font-size: 0.9em; }
.verdict { display: inline-block; padding: 0.3em 0.8em; border-radius: 4px; font-weight: bold; color: #fff; }
.verdict.pass { background: #2e7d32; } .verdict.fail { background: #c62828; } .verdict.unknown { background: #757575; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.6em; text-align: left; vertical-align: top; }
th { background: #f0f0f0; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.fail td { background: #ffebee; }
tr.warn td { background: #fff8e1; }
td.ok { color: #2e7d32; font-weight: bold; } td.bad { color: #c62828; font-weight: bold; }
td.soft { color: #e65100; font-weight: bold; }
td table { margin: 0; font-size: 0.95em; }
details { margin: 0.4em 0; } summary { cursor: pointer; font-weight: bold; }
figure { margin: 1.2em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { color: #444; font-size: 0.9em; margin-top: 0.3em; }
.line { margin-left: 0.6em; font-weight: bold; } .links a { margin-right: 0.3em; }
table.key td:nth-child(2) { font-variant-numeric: tabular-nums; }
pre { background: #f6f6f6; padding: 0.6em; overflow-x: auto; font-size: 0.85em; }
"""


def audit_as_dict(audit: Any) -> dict:
    """The audit as a plain dict, from an ``AuditReport``, its ``to_json()`` (dict or JSON
    text), a dataclass, or a dict. ``None`` gives ``{}``."""
    if audit is None:
        return {}
    if isinstance(audit, dict):
        return audit
    if isinstance(audit, (str, bytes)):
        parsed = json.loads(audit)
        return parsed if isinstance(parsed, dict) else {"value": parsed}
    to_json = getattr(audit, "to_json", None)
    if callable(to_json):
        return audit_as_dict(to_json())
    if is_dataclass(audit) and not isinstance(audit, type):
        return asdict(audit)
    out: dict[str, Any] = {}
    for key in ("passed", "constraints", "filter_record"):
        if hasattr(audit, key):
            val = getattr(audit, key)
            if key == "constraints":
                val = [_constraint_as_dict(c) for c in val]
            out[key] = val
    return out


def _constraint_as_dict(c: Any) -> dict:
    if isinstance(c, dict):
        return c
    to_json = getattr(c, "to_json", None)
    if callable(to_json):
        out = to_json()
        if isinstance(out, dict):
            return out
    out = asdict(c) if is_dataclass(c) and not isinstance(c, type) else {}
    for k, _ in CONSTRAINT_COLUMNS + [("unit", "")]:  # properties (ok, unit) are not dataclass fields
        if k not in out and hasattr(c, k):
            out[k] = getattr(c, k)
    return out


def format_value(v: Any) -> str:
    """A value as short display text (not yet escaped): floats to 4 significant digits,
    None as an em dash, lists joined by commas (long ones cut), booleans as yes/no."""
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        v = v.tolist()  # numpy scalars and arrays
    if v is None or isinstance(v, (bool, int, float)):
        return fmt_number(v, 4, none="\u2014", nan="NaN", inf=("\u221e", "-\u221e"))
    if isinstance(v, (list, tuple)):
        if not v:
            return "\u2014"
        if all(_is_num(x) for x in v) and len(v) <= 4:
            return "(" + ", ".join(format_value(x) for x in v) + ")"
        text = ", ".join(format_value(x) for x in v[:MAX_LIST])
        return text + (f", \u2026 ({len(v)} in all)" if len(v) > MAX_LIST else "")
    if isinstance(v, dict):
        return json.dumps(v, default=str, sort_keys=True)
    return str(v)


#: Longest list shown in full.
MAX_LIST = 20


def _is_num(v: Any) -> bool:
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        v = v.tolist()
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_scalar(v: Any) -> bool:
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        v = v.tolist()
    return not isinstance(v, (dict, list, tuple)) or (isinstance(v, (list, tuple)) and all(_is_scalar(x) and not isinstance(x, (list, tuple)) for x in v))


def _cell(v: Any, depth: int = 0) -> str:
    """A table cell (``<td>...</td>``) holding ``v``, nested tables for dicts."""
    cls = ' class="num"' if _is_num(v) else ""
    return f"<td{cls}>{_value_html(v, depth)}</td>"


def _value_html(v: Any, depth: int = 0) -> str:
    """``v`` as escaped HTML: text for scalars and short lists, a table for a dict (a
    matrix for a dict of dicts or a list of dicts), JSON text past three levels."""
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        v = v.tolist()
    if _is_scalar(v):
        return escape(format_value(v))
    if depth >= 3:
        return escape(json.dumps(v, default=str, sort_keys=True))
    if isinstance(v, dict):
        if not v:
            return "\u2014"
        if all(isinstance(x, dict) for x in v.values()):
            return _matrix_table(list(v.items()), depth)
        return _kv_table(v.items(), depth)
    if all(isinstance(x, dict) for x in v):
        return _matrix_table([(str(i), x) for i, x in enumerate(v)], depth)
    return escape(", ".join(format_value(x) if _is_scalar(x) else json.dumps(x, default=str) for x in v[:MAX_LIST]))


def _kv_table(items: Iterable[tuple[Any, Any]], depth: int = 0) -> str:
    rows = [f"<tr><th>{escape(str(k))}</th>{_cell(v, depth + 1)}</tr>" for k, v in items]
    if not rows:
        return '<p class="meta">(none)</p>'
    return "<table>" + "".join(rows) + "</table>"


def _matrix_table(rows: list[tuple[str, dict]], depth: int = 0) -> str:
    cols: list[str] = []
    for _, r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    head = "<tr><th></th>" + "".join(f"<th>{escape(str(c).replace('_', ' '))}</th>" for c in cols) + "</tr>"
    body = "".join(
        f"<tr><th>{escape(str(name))}</th>" + "".join(_cell(r.get(c), depth + 1) for c in cols) + "</tr>" for name, r in rows
    )
    return f"<table>{head}{body}</table>"


def _verdict_cell(ok: Any, hard: Any) -> str:
    if ok is None:
        return "<td>\u2014</td>"
    if ok:
        return '<td class="ok">PASS</td>'
    return '<td class="bad">FAIL</td>' if hard or hard is None else '<td class="soft">WARN</td>'


def _with_unit(v: Any, unit: str) -> str:
    text = format_value(v)
    if unit and (_is_num(v) or (isinstance(v, (list, tuple)) and v)):
        return f"{text} {unit}"
    return text


def _constraints_table(constraints: list) -> str:
    cons = [_constraint_as_dict(c) for c in constraints]
    if not cons:
        return '<p class="meta">The audit lists no constraints.</p>'
    known = {k for k, _ in CONSTRAINT_COLUMNS} | {"unit"}
    cols = [(k, h) for k, h in CONSTRAINT_COLUMNS if any(k in c for c in cons)]
    if any(isinstance(c.get("between_samples"), dict) for c in cons):
        cols.insert(len(cols) - 2 if len(cols) >= 2 else len(cols), ("between_samples", "steps violating between samples"))
        known.add("between_samples")
    # further scalar fields get a column; structured ones go to the details below
    structured = {k for c in cons for k, v in c.items() if not _is_scalar(v)}
    for c in cons:
        for k in c:
            if k not in known | structured and k != "detail" and k not in [x for x, _ in cols]:
                cols.append((k, k.replace("_", " ")))
    head = "".join(f"<th>{escape(h)}</th>" for _, h in cols)
    body = []
    for c in cons:
        ok, hard, unit = c.get("ok"), c.get("hard", True), str(c.get("unit") or "")
        row_cls = "" if ok or ok is None else (' class="fail"' if hard else ' class="warn"')
        cells = []
        for k, _ in cols:
            v = c.get(k)
            if k == "ok":
                cells.append(_verdict_cell(ok, hard))
            elif k in ("limit", "worst_margin"):
                cls = ' class="num"' if _is_num(v) else ""
                cells.append(f"<td{cls}>{escape(_with_unit(v, unit))}</td>")
            elif k == "between_samples":
                steps = v.get("steps_violating") if isinstance(v, dict) else None
                cells.append(_cell(steps))
            else:
                cells.append(_cell(v))
        body.append(f"<tr{row_cls}>" + "".join(cells) + "</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _constraint_details(constraints: list) -> str:
    """One collapsed section per constraint with its definition and structured fields.
    ``<details>`` needs no script."""
    out = []
    for c in (_constraint_as_dict(x) for x in constraints):
        extra = [(k, v) for k, v in c.items() if not _is_scalar(v) and k not in ("worst_agents", "limit")]
        detail = c.get("detail")
        if not extra and not detail:
            continue
        ok, hard = c.get("ok"), c.get("hard", True)
        verdict = "\u2014" if ok is None else "PASS" if ok else "FAIL" if hard else "WARN"
        parts = [f"<details><summary>{escape(str(c.get('name', '?')))}: {verdict}</summary>"]
        if detail:
            parts.append(f'<p class="meta">{escape(str(detail))}</p>')
        if extra:
            parts.append(_kv_table(extra))
        parts.append("</details>")
        out.append("".join(parts))
    return "\n".join(out)


def _figure_html(path: Path, run_dir: Path) -> str:
    p = Path(path)
    if not p.is_absolute() and not p.exists():
        p = run_dir / p
    try:
        data = p.read_bytes()
    except OSError as exc:
        return f'<p class="meta">Figure {escape(p.name)} could not be read ({escape(exc.__class__.__name__)}).</p>'
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        return f'<p class="meta">Figure {escape(p.name)} is not a PNG file; not embedded.</p>'
    uri = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
    caption = FIGURE_CAPTIONS.get(p.name, p.stem.replace("_", " "))
    return (f'<figure id="fig-{escape(p.stem)}"><img src="{uri}" alt="{escape(caption)}">'
            f"<figcaption>{escape(p.name)}: {escape(caption)}</figcaption></figure>")


#: How the key-numbers table reads a hard constraint of the audit: the quantity measured,
#: which side of the limit is safe, and the limit's symbol. ``value = limit + margin`` for
#: a lower limit, ``limit - margin`` for an upper one (margin > 0 is inside the limit).
KEY_CONSTRAINTS = {
    "obstacle_clearance": ("least distance to an obstacle's surface", "\u2265", "R_S"),
    "pair_separation": ("least distance between two QUAVs", "\u2265", "2 R_S"),
    "communication_range": ("largest distance of a range pair", "\u2264", "R_C"),
    "velocity": ("peak speed on one axis", "\u2264", "v_max"),
    "acceleration": ("peak acceleration on one axis", "\u2264", "a_max"),
    "finite_state": ("every state finite", "", ""),
}


def _constraint_value(c: dict) -> float | None:
    """The measured worst value of a constraint (see :data:`KEY_CONSTRAINTS`)."""
    how = KEY_CONSTRAINTS.get(str(c.get("name")))
    lim, margin = c.get("limit"), c.get("worst_margin")
    if how is None or not how[1] or not _is_num(lim) or not _is_num(margin):
        return None
    lim_f, margin_f = float(lim), float(margin)  # type: ignore[arg-type]  # _is_num checked both
    return lim_f + margin_f if how[1] == "\u2265" else lim_f - margin_f


def verdict_line(audit: dict) -> str:
    """One line: ``PASSED`` or ``FAILED: obstacle_clearance (F3 in O6 at 6.42 s), ...``
    (plain text, not escaped), from the audit's hard constraints."""
    if audit.get("passed") is None:
        return "NO AUDIT VERDICT"
    bad = []
    for c in (_constraint_as_dict(x) for x in audit.get("constraints") or []):
        if c.get("ok") is False and c.get("hard", True):
            who = ", ".join(str(a) for a in (c.get("worst_agents") or []))
            where = f" in {c['worst_obstacle']}" if c.get("worst_obstacle") else ""
            when = c.get("first_violation_time", c.get("worst_time"))
            at = f" at {format_value(when)} s" if _is_num(when) else ""
            bad.append(f"{c.get('name')} ({who}{where}{at})" if who or at else str(c.get("name")))
    if audit.get("passed"):
        return "PASSED: the audit found no hard limit broken"
    return "FAILED: " + (", ".join(bad) if bad else "see the constraint table")


def _assembly_note(audit: dict) -> str | None:
    """Why 'formation assembled' is empty, from the audit's formation_error metrics."""
    for c in (_constraint_as_dict(x) for x in audit.get("constraints") or []):
        if c.get("name") == "formation_error":
            m = c.get("metrics") or {}
            mx, final, tol = m.get("max_error_overall"), m.get("final_max_error"), m.get("assembly_tolerance", 0.05)
            hold = m.get("assembly_hold", 0.5)
            if _is_num(mx):
                tail = f", {format_value(final)} m at the end" if _is_num(final) else ""
                return (f"never: max error {format_value(mx)} m{tail} (assembled means every e_i <= "
                        f"{format_value(tol)} m held for {format_value(hold)} s)")
    return None


def _key_numbers(summary: dict, audit: dict) -> str:
    """The key numbers with their bounds: timings against their lower bounds, then every
    hard limit's worst measured value against the limit, with a verdict."""
    rows = []
    summary = dict(summary or {})

    def pick(word: str):
        for k in list(summary):
            if word in k:
                return k, summary[k]
        return None, None

    k_asm, asm = pick("formation assembled")
    bounds = [f"{k.split('bound, ')[-1].replace(' (s)', '')}: {format_value(v)} s" for k, v in summary.items()
              if "assembly lower bound" in k]
    if k_asm is not None:
        shown = f"{format_value(asm)} s" if _is_num(asm) else (_assembly_note(audit) or "never")
        rows.append(("formation assembled", shown, "lower bound " + "; ".join(bounds) if bounds else "", None))
    k_arr, arr = pick("leader arrival")
    _, arr_b = pick("arrival lower bound")
    if k_arr is not None:
        rows.append(("leader arrival", f"{format_value(arr)} s" if _is_num(arr) else "never (not within t_max)",
                     f"lower bound (passing / stopping) {arr_b} s" if arr_b is not None else "", None))
    k_set, settled = pick("leader settled")
    if k_set is not None:
        stop = str(arr_b).split("/")[-1].strip() if arr_b is not None else None
        rows.append(("leader settled (within the tolerance, <= 0.1 m/s per axis, to the end)",
                     f"{format_value(settled)} s" if _is_num(settled) else "never (not within t_max)",
                     f"lower bound (stopping) {stop} s" if stop else "", None))
    for c in (_constraint_as_dict(x) for x in audit.get("constraints") or []):
        name = str(c.get("name"))
        if name not in KEY_CONSTRAINTS or not c.get("hard", True):
            continue
        what, side, sym = KEY_CONSTRAINTS[name]
        unit = str(c.get("unit") or "")
        val = _constraint_value(c)
        value = f"{format_value(val)} {unit}".strip() if val is not None else format_value(c.get("worst_margin"))
        who = ", ".join(str(a) for a in (c.get("worst_agents") or []))
        if who and val is not None:
            value += f" ({who}{' / ' + str(c['worst_obstacle']) if c.get('worst_obstacle') else ''}" \
                     f" at {format_value(c.get('worst_time'))} s)"
        bound = f"{side} {sym} = {format_value(c.get('limit'))} {unit}".strip() if side else ""
        rows.append((f"{name.replace('_', ' ')}: {what}", value, bound, c.get("ok")))
    if not rows:
        return '<p class="meta">No key numbers.</p>'
    body = "".join(
        f"<tr><th>{escape(a)}</th><td>{escape(v)}</td><td>{escape(b)}</td>"
        + (_verdict_cell(ok, True) if ok is not None else "<td></td>") + "</tr>"
        for a, v, b, ok in rows)
    return ('<table class="key"><thead><tr><th>measured</th><th>value</th><th>bound</th><th>verdict</th></tr></thead>'
            f"<tbody>{body}</tbody></table>")


#: Files of the run folder the report links to (relative links, in the same folder).
LINKS = (("playback.html", "3-D playback"), ("audit.md", "audit (text)"), ("audit.json", "audit (JSON)"))


def render_report_html(summary: dict, audit: Any, figures: list[Path], run_dir: str | Path = ".",
                       title: str | None = None) -> str:
    """The report page as a string (see :func:`write_report_html`)."""
    run_dir = Path(run_dir)
    a = audit_as_dict(audit)
    passed = a.get("passed")
    constraints = a.get("constraints") or []
    constraints = list(constraints) if isinstance(constraints, (list, tuple)) else []
    verdict = ("pass", "AUDIT PASSED") if passed is True else ("fail", "AUDIT FAILED") if passed is False else ("unknown", "NO AUDIT VERDICT")
    shown = Path(a.get("run_dir") or run_dir)  # the audit names the final run folder
    title = title or f"safeform run report: {shown.name or shown.resolve().name}"
    links = " \u00b7 ".join(f'<a href="{escape(f)}">{escape(label)}</a>' for f, label in LINKS)
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{escape(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{escape(title)}</h1>",
        f'<p class="meta">Run folder: {escape(str(shown))} \u00b7 written '
        f"{escape(_dt.datetime.now().astimezone().strftime('%Y-%m-%d %H:%M:%S %Z'))}</p>",
        f'<p><span class="verdict {verdict[0]}">{escape(verdict[1])}</span> '
        f'<span class="line" id="verdict-line">{escape(verdict_line(a))}</span></p>',
        f'<p class="links">{links}</p>',
        "<h2>Key numbers</h2>",
        _key_numbers(summary, a),
        "<h2>Figures</h2>",
    ]
    if figures:
        parts += [_figure_html(Path(f), run_dir) for f in figures]
    else:
        parts.append('<p class="meta">No figures.</p>')
    parts += [
        "<h2>Audit: constraints</h2>",
        '<p class="meta">Margin is the distance to the limit (negative = violated); '
        "a hard constraint with a violating sample fails the run.</p>",
        _constraints_table(constraints),
        "<h2>Detail</h2>",
        "<details><summary>Every summary number</summary>",
        _kv_table((summary or {}).items()),
        "</details>",
        _constraint_details(constraints),
        "<details><summary>Filter record</summary>",
        '<p class="meta">What the safety filter reported about itself (the audit above judges the trajectory alone).</p>',
        _kv_table((a.get("filter_record") or {}).items()) if isinstance(a.get("filter_record"), dict)
        else f"<p>{_value_html(a.get('filter_record'))}</p>",
        "</details>",
    ]
    other = {k: v for k, v in a.items() if k not in ("passed", "constraints", "filter_record")}
    if other:
        parts += ["<details><summary>Audit: other fields</summary>", _kv_table(other.items()), "</details>"]
    parts.append("</body></html>\n")
    return "\n".join(parts)


def write_report_html(run_dir: str | Path, summary: dict, audit: Any, figures: list[Path],
                      title: str | None = None) -> Path:
    """Write ``run_dir/report.html`` atomically and return its path.

    Args:
        run_dir: the run folder (created if missing); relative figure paths resolve in it.
        summary: label -> value pairs shown first (assembly time, arrival time, bounds, ...);
            values may be numbers, strings, lists, None.
        audit: the ``AuditReport`` or its ``to_json()`` dict: ``passed``, ``constraints``
            (each with name, hard, limit, worst_margin, worst_time, worst_agents,
            worst_obstacle, violating_samples, first_violation_time, ok) and
            ``filter_record``; missing fields are shown as a dash, extra ones are listed.
        figures: PNG files to embed, in order (as base64 ``data:`` URIs).
        title: the page title (default: from the folder's name).

    The page is self-contained: inline CSS, no scripts, no external URL.
    """
    run_dir = Path(run_dir)
    path = run_dir / "report.html"
    atomic_write_text(path, render_report_html(summary, audit, figures, run_dir, title=title))
    return path
