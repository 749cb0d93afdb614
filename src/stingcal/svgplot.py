"""Hand-written SVG plots for the HTML reports: a few kB each, no plotting library, drawn in microseconds.

A campaign's report and its audits are read in a browser; vector graphics keep them small and
cheap enough to write for every run (matplotlib costs about 0.5 s to import and 0.1 s a figure).
"""

from __future__ import annotations

import html
import math
from typing import Any

import numpy as np

__all__ = ["svg_record", "svg_campaign"]

_BLUE, _RED, _GREEN, _GREY = "#1f77b4", "#d62728", "#2ca02c", "#888888"


def svg_record(record, demod, cycles: float = 4.0, width: int = 760, height: int = 130) -> str:
    """The record's channels over a few cycles (mean removed, dots) with the demodulated model (line), as SVG.

    Hand-written vector graphics: a few kB per run and no plotting library, so that a
    campaign's audits cost about what its reductions do.
    """
    dm = demod
    s = complex(dm.lam, dm.omega_d) if hasattr(dm, "lam") else complex(0.0, dm.omega)
    t = record.t_s
    period = 2 * math.pi / abs(s.imag)
    t0 = max(t[0], min(dm.t_ref - cycles * period / 2, t[-1] - cycles * period))
    sel = np.flatnonzero((t >= t0) & (t <= t0 + cycles * period))
    step = max(1, len(sel) // 240)
    sel = sel[::step]
    out = []
    for ch, y_all in record.channels.items():
        y = y_all[sel] - y_all[sel].mean()
        a = dm.phasors.get(ch)
        model = np.real(a * np.exp(s * (t[sel] - dm.t_ref))) if a is not None else None
        span = max(float(np.max(np.abs(y))), float(np.max(np.abs(model))) if model is not None else 0.0, 1e-12)
        x = 40 + (t[sel] - t[sel][0]) / max(t[sel][-1] - t[sel][0], 1e-12) * (width - 50)

        def yy(v: np.ndarray) -> np.ndarray:
            return height / 2 - v / span * (height / 2 - 12)

        dots = ('<path fill="none" stroke="#1f77b4" stroke-width="2.6" stroke-linecap="round" d="'
                + "".join(f"M{xi:.1f} {yi:.1f}h0" for xi, yi in zip(x, yy(y))) + '"/>')
        line = ("" if model is None else '<polyline fill="none" stroke="#d62728" stroke-width="1" points="'
                + " ".join(f"{xi:.1f},{yi:.1f}" for xi, yi in zip(x, yy(model))) + '"/>')
        out.append(f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
                   f'style="display:block;border:1px solid #ddd;margin:2px 0">'
                   f'<text x="4" y="14" font-size="11">{html.escape(ch)} [V], mean removed: dots measured, '
                   f'line demodulated model; full scale ±{span:.3g} V; t = {t[sel][0]:.3f} to {t[sel][-1]:.3f} s'
                   f'</text>{dots}{line}</svg>')
    return "".join(out)


def _scale(lo: float, hi: float, a: float, b: float):
    span = (hi - lo) or (abs(hi) or 1.0)
    lo, hi = lo - 0.06 * span, hi + 0.06 * span
    return lambda v: a + (np.asarray(v, dtype=float) - lo) / (hi - lo) * (b - a), lo, hi


def _panel(series: list[dict[str, Any]], xlab: str, ylab: str, w: int = 420, h: int = 260) -> str:
    """One scatter panel: each series ``{x, y, err (2 sigma) or None, color, label, hollow}``."""
    xs = np.concatenate([np.asarray(s["x"], float) for s in series]) if series else np.zeros(1)
    ys = np.concatenate([np.asarray(s["y"], float) + (np.asarray(s["err"], float) if s["err"] is not None else 0)
                         for s in series] + [np.asarray(s["y"], float) - (np.asarray(s["err"], float)
                                                                          if s["err"] is not None else 0)
                                             for s in series]) if series else np.zeros(1)
    left, right, top, bottom = 62, w - 8, 8, h - 58
    fx, x0, x1 = _scale(float(np.nanmin(xs)), float(np.nanmax(xs)), left, right)
    fy, y0, y1 = _scale(float(np.nanmin(ys)), float(np.nanmax(ys)), bottom, top)
    parts = [f'<rect x="{left}" y="{top}" width="{right - left}" height="{bottom - top}" fill="none" stroke="#444"/>']
    for v, anchor in ((x0, "start"), (x1, "end")):
        parts.append(f'<text x="{fx(v):.1f}" y="{bottom + 14}" font-size="10" text-anchor="{anchor}">{v:.4g}</text>')
    for v in (y0, y1):
        parts.append(f'<text x="{left - 4}" y="{fy(v) + 4:.1f}" font-size="10" text-anchor="end">{v:.4g}</text>')
    parts.append(f'<text x="{(left + right) / 2}" y="{bottom + 28}" font-size="11" text-anchor="middle">'
                 f'{html.escape(xlab)}</text>')
    parts.append(f'<text x="12" y="{(top + bottom) / 2}" font-size="11" text-anchor="middle" '
                 f'transform="rotate(-90 12 {(top + bottom) / 2})">{html.escape(ylab)}</text>')
    for k, s in enumerate(series):
        px, py = fx(s["x"]), fy(s["y"])
        if s["err"] is not None:
            e = np.asarray(s["err"], float)
            lo, hi = fy(np.asarray(s["y"], float) - e), fy(np.asarray(s["y"], float) + e)
            parts.append(f'<path stroke="{s["color"]}" stroke-width="1" d="' +
                         "".join(f"M{a:.1f} {b:.1f}V{c:.1f}" for a, b, c in zip(px, lo, hi)) + '"/>')
        fill = "none" if s.get("hollow") else s["color"]
        parts.append(f'<g fill="{fill}" stroke="{s["color"]}">' +
                     "".join(f'<circle cx="{a:.1f}" cy="{b:.1f}" r="3"/>' for a, b in zip(px, py)) + "</g>")
        parts.append(f'<text x="{left + 10 + 130 * k}" y="{h - 6}" font-size="10" fill="{s["color"]}">'
                     f'{"○" if s.get("hollow") else "●"} {html.escape(s["label"])}</text>')
    return f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" style="margin:4px">{"".join(parts)}</svg>'


def svg_campaign(rows: list[dict], dk: str, sk: str, dlab: str, slab: str) -> str:
    """The wind runs' damping and stiffness coefficients against alpha_m and Mach: the reported numbers
    with 2-sigma bars, the first pass when there was an amendment, and without the sting correction."""
    wind = [r for r in rows if r.get(sk) is not None and r.get("alpha_m_deg") is not None]
    if not wind:
        return "<p>no wind runs: no coefficients to plot</p>"
    amended = any(r.get("unamended") for r in wind)
    panels = []
    for key, lab in ((dk, dlab), (sk, slab)):
        for xkey, xlab in (("alpha_m_deg", "alpha_m [deg]"), ("mach", "Mach")):
            x = [r[xkey] for r in wind]
            series = [{"x": x, "y": [r[key]["value"] for r in wind], "err": [2 * r[key]["stderr"] for r in wind],
                       "color": _BLUE, "label": "amended (reported)" if amended else "sting-corrected"}]
            if amended:
                un = [r["unamended"].get(key) or {"value": math.nan, "stderr": 0.0} for r in wind]
                series.append({"x": x, "y": [u["value"] for u in un], "err": [2 * u["stderr"] for u in un],
                               "color": _GREEN, "label": "first pass (unamended)", "hollow": True})
            series.append({"x": x, "y": [r["uncorrected"][key] for r in wind], "err": None, "color": _GREY,
                           "label": "no sting correction", "hollow": True})
            panels.append(_panel(series, xlab, lab))
    return f'<div>{"".join(panels)}</div><p>bars: ±2 standard errors</p>'
