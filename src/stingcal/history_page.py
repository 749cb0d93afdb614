"""A rig's history as one self-contained HTML page: a control chart per constant (inline SVG, no external
resources) with its table under it.

Each chart puts the versions on one time axis shared by all charts: a dot per version with its 95 %
interval (filled: approved; hollow: draft or retired), a red ring where the change from the previous
version is significant, a red triangle at the version the drift detector flags, and each check-load
session as a vertical mark (green: pass, orange: inconsistent, red: fail).  The SVG elements carry
stable attributes for a test or a script: ``svg.history-chart[data-constant]``,
``circle.version[data-version][data-state][data-significant]``, ``g.check[data-check-verdict][data-session]``,
``path.flag[data-version]``.
"""

from __future__ import annotations

import html
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

__all__ = ["history_html", "write_history_html"]

_VERDICT_COLOUR = {"pass": "#2ca02c", "inconsistent": "#ff7f0e", "fail": "#d62728"}
_W, _H, _L, _R, _T, _B = 760, 220, 78, 10, 14, 40


def _t(v: Any) -> float:
    return (v if isinstance(v, datetime) else datetime.fromisoformat(str(v))).timestamp()


def _fmt(v: float | None, digits: int = 6) -> str:
    return "" if v is None else f"{v:.{digits}g}"


def _chart(name: str, unit: str, pts: list[dict], checks: list[dict], drift: dict, t0: float, t1: float) -> str:
    span = (t1 - t0) or 86400.0
    lo = min([p["interval95"][0] for p in pts] or [0.0])
    hi = max([p["interval95"][1] for p in pts] or [1.0])
    pad = 0.08 * ((hi - lo) or abs(hi) or 1.0)
    lo, hi = lo - pad, hi + pad

    def fx(t: float) -> float:
        return _L + (t - t0) / span * (_W - _L - _R)

    def fy(v: float) -> float:
        return _T + (hi - v) / (hi - lo) * (_H - _T - _B)

    e = html.escape
    parts = [f'<rect x="{_L}" y="{_T}" width="{_W - _L - _R}" height="{_H - _T - _B}" fill="none" stroke="#444"/>',
             f'<text x="{_L - 4}" y="{_T + 10}" font-size="10" text-anchor="end">{hi:.6g}</text>',
             f'<text x="{_L - 4}" y="{_H - _B}" font-size="10" text-anchor="end">{lo:.6g}</text>',
             f'<text x="12" y="{(_H - _B + _T) / 2}" font-size="11" text-anchor="middle" '
             f'transform="rotate(-90 12 {(_H - _B + _T) / 2})">{e(name)} [{e(unit)}]</text>',
             f'<text x="{_L}" y="{_H - _B + 14}" font-size="10">{datetime.fromtimestamp(t0, timezone.utc).date()}</text>',
             f'<text x="{_W - _R}" y="{_H - _B + 14}" font-size="10" text-anchor="end">'
             f'{datetime.fromtimestamp(t1, timezone.utc).date()}</text>',
             f'<text x="{(_L + _W) / 2}" y="{_H - 6}" font-size="10" text-anchor="middle">effective from (UTC); '
             f'bars: 95 % intervals; filled: approved, hollow: draft or retired; red ring: significant change; '
             f'vertical marks: check sessions</text>']
    for ch in checks:
        x = fx(_t(ch.get("checked_at") or ch.get("session_started_at")))
        col = _VERDICT_COLOUR.get(ch.get("verdict", ""), "#888")
        parts.append(f'<g class="check" data-check-verdict="{e(str(ch.get("verdict")))}" '
                     f'data-session="{e(str(ch.get("session")))}" data-version="{e(str(ch.get("version")))}">'
                     f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{_T}" y2="{_H - _B}" stroke="{col}" stroke-dasharray="3 2"/>'
                     f'<rect x="{x - 3:.1f}" y="{_T}" width="6" height="6" fill="{col}"/>'
                     f'<title>check {e(str(ch.get("session")))}: {e(str(ch.get("verdict")))} against '
                     f'{e(str(ch.get("version")))}</title></g>')
    xy = [(fx(_t(p["effective_from"])), fy(p["value"])) for p in pts]
    if len(xy) > 1:
        parts.append('<polyline fill="none" stroke="#bbb" points="' + " ".join(f"{x:.1f},{y:.1f}" for x, y in xy)
                     + '"/>')
    for p, (x, y) in zip(pts, xy):
        a, b = fy(p["interval95"][0]), fy(p["interval95"][1])
        filled = p["state"] == "approved"
        parts.append(f'<path stroke="#1f77b4" d="M{x:.1f} {a:.1f}V{b:.1f}"/>')
        parts.append(f'<circle class="version" data-version="{e(p["version"])}" data-state="{e(p["state"])}" '
                     f'data-significant="{str(bool(p["significant"])).lower()}" cx="{x:.1f}" cy="{y:.1f}" r="4" '
                     f'fill="{"#1f77b4" if filled else "white"}" stroke="#1f77b4"><title>{e(p["version"])} '
                     f'({e(p["state"])}): {p["value"]:.6g} +- {p["stderr"]:.2g} {e(unit)}</title></circle>')
        if p["significant"]:
            parts.append(f'<circle class="significant" data-version="{e(p["version"])}" cx="{x:.1f}" cy="{y:.1f}" '
                         f'r="8" fill="none" stroke="#d62728" stroke-width="1.5"/>')
        if drift.get("flagged_at") == p["version"]:
            parts.append(f'<path class="flag" data-version="{e(p["version"])}" fill="#d62728" '
                         f'd="M{x:.1f} {y - 10:.1f}l-6 -10h12z"><title>{e(str(drift.get("kind")))} flagged</title>'
                         f'</path>')
    return (f'<svg class="history-chart" data-constant="{e(name)}" xmlns="http://www.w3.org/2000/svg" '
            f'width="{_W}" height="{_H}" style="display:block;margin:4px 0">{"".join(parts)}</svg>')


def _table(name: str, unit: str, pts: list[dict]) -> str:
    e = html.escape
    head = ("version", "effective from (UTC)", "state", f"value [{unit}]", f"stderr [{unit}]",
            f"95 % interval [{unit}]", "change z [se]", "significant (1 %)")
    rows = "".join(
        f'<tr><td>{e(p["version"])}</td><td>{e(p["effective_from"][:16].replace("T", " "))}</td><td>{e(p["state"])}</td>'
        f'<td>{_fmt(p["value"])}</td><td>{_fmt(p["stderr"], 3)}</td>'
        f'<td>{_fmt(p["interval95"][0])} to {_fmt(p["interval95"][1])}</td><td>{_fmt(p["change_z"], 3)}</td>'
        f'<td>{"yes" if p["significant"] else ""}</td></tr>' for p in pts)
    return (f'<table class="history-table" data-constant="{e(name)}"><tr>'
            + "".join(f"<th>{e(h)}</th>" for h in head) + f"</tr>{rows}</table>")


def _drift_line(name: str, d: dict, unit: str) -> str:
    if not d.get("flagged_at"):
        return (f"<p>{html.escape(name)}: no drift or step flagged (largest statistic {d.get('statistic', 0):.2f} "
                f"times the threshold: {_fmt(d.get('threshold'), 3) or 'n/a'} se step scan, "
                f"{_fmt(d.get('threshold_trend'), 3) or 'n/a'} se trend)</p>")
    per = f" {html.escape(unit)}" + (" per day" if d["kind"] == "drift" else "")
    return (f'<p class="moved"><b>{html.escape(name)}: {d["kind"]} flagged at {html.escape(d["flagged_at"])}</b> '
            f'(alarm raised at {html.escape(d["alarm_at"])}; statistic {d["statistic"]:.2f} times the threshold: '
            f'{d["threshold"]:.2f} se step scan, {d["threshold_trend"]:.2f} se trend; estimate '
            f'{d["estimate"]:.4g}{per})</p>')


def history_html(report: dict[str, Any]) -> str:
    """The page for a history report (:func:`stingcal.store.history.history_report`; ``report["checks"]``: the
    check sessions, ``{"session", "version", "verdict", "checked_at", ...}``)."""
    checks = list(report.get("checks") or [])
    times = [_t(p["effective_from"]) for pts in report["constants"].values() for p in pts]
    times += [_t(c.get("checked_at") or c.get("session_started_at")) for c in checks]
    t0, t1 = (min(times), max(times)) if times else (0.0, 1.0)
    pad = 0.03 * ((t1 - t0) or 86400.0)
    t0, t1 = t0 - pad, t1 + pad
    det = report.get("detector", {})
    body = [f"<h1>History of rig {html.escape(str(report.get('rig', '')))}</h1>",
            f"<p>Drift detector: {html.escape(det.get('method', ''))}; false alarms at most "
            f"{100 * det.get('false_alarm_per_history', 0):.3g} % per history over its {det.get('constants', 0)} "
            f"constants ({100 * det.get('per_constant', 0):.3g} % each). Change test: "
            f"{html.escape(det.get('change_test', ''))}.</p>"]
    if checks:
        body.append("<p>Check sessions: " + "; ".join(
            f"{html.escape(str(c.get('session')))} {html.escape(str(c.get('verdict')))} against "
            f"{html.escape(str(c.get('version')))}" for c in checks) + "</p>")
    for name, pts in report["constants"].items():
        unit = report.get("units", {}).get(name, "")
        d = report.get("drift", {}).get(name, {})
        body.append(f'<section class="constant" data-constant="{html.escape(name)}"><h2>{html.escape(name)} '
                    f'[{html.escape(unit)}]</h2>{_chart(name, unit, pts, checks, d, t0, t1)}'
                    f'{_drift_line(name, d, unit)}{_table(name, unit, pts)}</section>')
    style = ("body{font-family:sans-serif;margin:16px}table{border-collapse:collapse;font-size:12px}"
             "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}.moved{color:#d62728}")
    return (f'<!DOCTYPE html><html><head><meta charset="utf-8"><title>history {html.escape(str(report.get("rig", "")))}'
            f'</title><style>{style}</style></head><body>{"".join(body)}</body></html>')


def write_history_html(report: dict[str, Any], path: str | Path) -> Path:
    """Write :func:`history_html` of ``report`` to ``path``; returns the path."""
    p = Path(path)
    p.write_text(history_html(report), encoding="utf-8")
    return p
