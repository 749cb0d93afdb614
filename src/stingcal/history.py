"""A rig's constants across its calibration and tare versions: the change test and the drift detector.

Pure functions over plain data (the store gathers the versions, :mod:`stingcal.history_page` draws them).
A *version* here is ``{"version", "kind" ("CAL" | "TARE"), "effective_from" (aware datetime or ISO
text), "state", "sources" (the session or run ids it was fitted from), "values": {NAME: {"value",
"stderr", "unit", "dof"?}}}``, values in base units (physics.md section 2 signs: ``M_theta_f`` and
``M_thetadot_f`` negative).

Two tests, with their levels stated:

* **Change between consecutive versions** of one constant:
  ``z = (x_k - x_{k-1}) / sqrt(var_k + var_{k-1} - 2 cov)``; ``cov = rho s_k s_{k-1}`` with ``rho`` the
  fraction of shared sources (``|A & B| / sqrt(|A| |B|)``, exact for means of equally sized independent
  sessions; independent fits: 0).  Significant at :data:`CHANGE_LEVEL` (1 %, two-sided) *per comparison*:
  a marker for the eye, not the history-wide alarm.
* **Drift detector** over the whole history of one constant (:func:`detect`): after each version, the
  history so far is tested for a step (the standardised CUSUM of the deviations from the weighted
  mean: the largest two-sample ``z`` of the versions before and from a split) and for a linear trend
  in time (the weighted slope's ``z``).  It alarms at the first version where either exceeds its
  threshold; the two thresholds are set by simulation of stable histories of the same length and the
  same degrees of freedom of the standard errors (:func:`threshold`, half the level each) so that a
  stable history raises an alarm on *any* of the constants analysed together with probability at most
  ``alpha`` (default 1 %; Bonferroni over the constants).  The alarm
  is attributed to a step (at the split that fits best: ``flagged_at`` is the first version after
  it) or to a drift (``flagged_at`` is the version whose arrival raised the alarm), whichever of the
  two shapes fits the whole history better (weighted chi-square; the step's split counts as one
  parameter more, the Bayesian information criterion's ``log n``).
"""

from __future__ import annotations

import math
from datetime import datetime
from functools import lru_cache
from typing import Any, Iterable, Sequence

import numpy as np
import scipy.stats

from .errors import RecordNotFound

__all__ = ["WATCHED", "NOT_WATCHED", "CHANGE_LEVEL", "change_z", "source_correlation", "series", "threshold",
           "detect", "analyse", "moved_constants"]

#: the per-comparison level of the change test between consecutive versions (two-sided)
CHANGE_LEVEL = 0.01
#: the history-wide false-alarm probability of the drift detector over all constants of one report
DRIFT_ALPHA = 0.01
#: stable histories simulated to set the detector's threshold (per history length)
_SIMULATED = 40_000

#: the constants a history watches, in display order, with their units (term parameters are added after)
WATCHED: dict[str, str] = {
    "K_b": "ft-lb/V", "K_f": "rad/V", "K_s": "ft-lb/V", "d": "ft", "M_theta_f": "ft-lb/rad",
    "dM_theta_f_dN": "ft-lb/rad/lb", "dM_theta_f_dA": "ft-lb/rad/lb", "dz_dF": "ft/lb", "dz_dM": "ft/ft-lb",
    "dtheta_s_dF": "rad/lb", "dtheta_s_dM": "rad/ft-lb",
    "I_y": "slug-ft^2", "omega_nf": "rad/s", "M_thetadot_f": "ft-lb-s/rad", "J_t": "slug-ft^2",
}
#: bridge zero offsets: set again at every session (a new zero is no change of the calibration)
NOT_WATCHED = ("zero_b", "zero_f", "zero_s")


def source_correlation(a: Iterable[str], b: Iterable[str]) -> float:
    """The correlation of two fits from the sources ``a`` and ``b`` (session or run ids): the shared
    fraction ``|a & b| / sqrt(|a| |b|)`` (0 for independent fits, 1 for a refit of the same data)."""
    sa, sb = set(a), set(b)
    if not sa or not sb:
        return 0.0
    return len(sa & sb) / math.sqrt(len(sa) * len(sb))


def change_z(x1: float, s1: float, x0: float, s0: float, rho: float = 0.0) -> float | None:
    """``(x1 - x0) / sqrt(s1^2 + s0^2 - 2 rho s1 s0)`` [standard errors of the change]; None when the change
    has no variance (a refit of the same sources with the same standard error)."""
    var = s1 * s1 + s0 * s0 - 2.0 * rho * s1 * s0
    if not var > 1e-12 * (s1 * s1 + s0 * s0):
        return None
    return (x1 - x0) / math.sqrt(var)


def _time(v: Any) -> datetime:
    return v if isinstance(v, datetime) else datetime.fromisoformat(str(v))


def _interval(value: float, stderr: float, dof: float | None) -> list[float]:
    q = float(scipy.stats.t.ppf(0.975, dof)) if dof else 1.959963984540054
    return [value - q * stderr, value + q * stderr]


def series(versions: Sequence[dict[str, Any]], names: Sequence[str] | None = None) -> dict[str, list[dict]]:
    """Each constant's points over the versions in time order (``effective_from``, then the label), with its
    95 % interval (t with the fit's dof when known) and the change test against the previous point.

    Returns ``{NAME: [{"version", "kind", "effective_from" (ISO), "state", "value", "stderr", "unit",
    "interval95", "dof", "sources", "change_z", "rho", "significant"}]}`` (``change_z`` None for the first
    version and for a refit of the very same sources); ``names``: only these (default: every watched
    constant and term parameter found)."""
    order = sorted(versions, key=lambda v: (_time(v["effective_from"]), v["version"]))
    found: list[str] = []
    for v in order:
        for n in v["values"]:
            if n not in found and n not in NOT_WATCHED:
                found.append(n)
    rank = {n: i for i, n in enumerate(WATCHED)}
    first = {n: i for i, n in enumerate(found)}
    found.sort(key=lambda n: (rank.get(n, len(rank)), first[n]))
    if names:
        missing = [n for n in names if n not in found]
        if missing:
            raise RecordNotFound(f"no version of this rig holds {', '.join(missing)}; it holds: {', '.join(found)}")
        found = list(names)
    z_crit = float(scipy.stats.norm.isf(CHANGE_LEVEL / 2))
    out: dict[str, list[dict]] = {}
    for n in found:
        pts: list[dict] = []
        for v in order:
            e = v["values"].get(n)
            if not isinstance(e, dict) or e.get("value") is None:
                continue
            x, s = float(e["value"]), float(e.get("stderr") or 0.0)
            p = {"version": v["version"], "kind": v["kind"], "effective_from": _time(v["effective_from"]).isoformat(),
                 "state": v.get("state", "draft"), "value": x, "stderr": s, "unit": e.get("unit") or WATCHED.get(n, ""),
                 "interval95": _interval(x, s, e.get("dof")), "dof": e.get("dof"), "sources": sorted(v.get("sources", ())),
                 "change_z": None, "rho": None, "significant": False}
            if pts:
                q = pts[-1]
                rho = source_correlation(q["sources"], p["sources"])
                # a refit of the very same sources (an amendment) changes the model, not the data: no test
                z = None if rho > 1 - 1e-9 else change_z(x, s, q["value"], q["stderr"], rho)
                p.update(change_z=z, rho=rho, significant=z is not None and abs(z) > z_crit)
            pts.append(p)
        out[n] = pts
    return out


def _scan_trend(x: np.ndarray, w: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For histories ``x`` (rows: histories; columns: versions) with weights ``w`` (the same shape, or one
    row) and times ``t``: the |two-sample z| of every split and the |slope z| of each row (standard normal
    per split/row for a stable history with known standard errors)."""
    w = np.broadcast_to(w, x.shape)
    W = np.cumsum(w, axis=-1)
    S = np.cumsum(x * w, axis=-1)
    wl, sl = W[..., :-1], S[..., :-1]
    wr, sr = W[..., -1:] - wl, S[..., -1:] - sl
    scan = np.abs(sr / wr - sl / wl) / np.sqrt(1.0 / wl + 1.0 / wr)
    tc = t - np.sum(w * t, axis=-1, keepdims=True) / W[..., -1:]
    trend = np.abs(np.sum(x * w * tc, axis=-1)) / np.sqrt(np.sum(w * tc * tc, axis=-1))
    return scan, trend


@lru_cache(maxsize=256)
def threshold(n: int, alpha: float, dof: int | None = None) -> tuple[float, float]:
    """The detector's thresholds ``(h_step, h_trend)`` [standard errors] for a history of ``n`` independent
    versions: a stable history exceeds ``h_step`` with its step scan, or ``h_trend`` with its trend test,
    anywhere, each with probability ``alpha / 2`` (so either with at most ``alpha``).

    Set from :data:`_SIMULATED` simulated stable histories (fixed seed: the same ``h`` every time) with
    equally spaced versions whose standard errors are estimated with ``dof`` degrees of freedom each
    (the fits' own: a chi-square scatter about the true one, so the t tails are in ``h``; None: known)."""
    if n < 3:
        return math.inf, math.inf
    rng = np.random.default_rng(20261217 + 1000 * n + (dof or 0))
    x = rng.standard_normal((_SIMULATED, n))
    w = dof / rng.chisquare(dof, (_SIMULATED, n)) if dof else np.ones((1, n))
    t = np.arange(n, dtype=float)
    worst_scan, worst_trend = np.zeros(_SIMULATED), np.zeros(_SIMULATED)
    for k in range(3, n + 1):
        scan, trend = _scan_trend(x[:, :k], w[:, :k], t[:k])
        worst_scan = np.maximum(worst_scan, scan.max(axis=1))
        worst_trend = np.maximum(worst_trend, trend)
    return float(np.quantile(worst_scan, 1.0 - alpha / 2)), float(np.quantile(worst_trend, 1.0 - alpha / 2))


def _independent(points: list[dict]) -> list[dict]:
    """The points of distinct sources: of versions refitted from the same sources (an amendment) the
    newest counts once."""
    keep: list[dict] = []
    for p in points:
        if keep and p["sources"] and set(p["sources"]) == set(keep[-1]["sources"]):
            keep[-1] = p
        else:
            keep.append(p)
    return keep


def detect(points: list[dict], alpha: float = DRIFT_ALPHA) -> dict[str, Any]:
    """The drift detector (module docstring) over one constant's points (from :func:`series`) at the
    per-constant false-alarm probability ``alpha``.

    Returns ``{"flagged_at": VERSION or None, "kind": "step" | "drift" | None, "alarm_at", "statistic",
    "threshold", "threshold_trend", "versions_tested", "estimate"}``: ``threshold`` and
    ``threshold_trend`` [standard errors] of the step scan and the trend test, ``statistic`` the larger
    of the two statistics in units of its own threshold (an alarm: above 1); ``estimate``: the step's
    size or the drift's rate per day [the constant's unit (per day)]."""
    pts = [p for p in _independent(points) if p["stderr"] > 0]
    n = len(pts)
    dofs = [p.get("dof") for p in pts]
    dof = int(min(dofs)) if dofs and all(dofs) and min(dofs) < 1000 else None
    h_step, h_trend = threshold(n, alpha, dof)
    res: dict[str, Any] = {"flagged_at": None, "kind": None, "alarm_at": None, "statistic": 0.0,
                           "threshold": h_step if math.isfinite(h_step) else None,
                           "threshold_trend": h_trend if math.isfinite(h_trend) else None,
                           "versions_tested": n, "estimate": None}
    if n < 3:
        return res
    x = np.array([p["value"] for p in pts])
    w = 1.0 / np.array([p["stderr"] for p in pts]) ** 2
    t0 = _time(pts[0]["effective_from"])
    t = np.array([(_time(p["effective_from"]) - t0).total_seconds() / 86400.0 for p in pts])
    if np.ptp(t) <= 0:
        t = np.arange(n, dtype=float)
    best = 0.0
    for k in range(3, n + 1):
        scan, trend = _scan_trend(x[:k], w[:k], t[:k])
        stat = max(float(scan.max()) / h_step, float(trend) / h_trend)  # in units of its threshold
        best = max(best, stat)
        if stat > 1.0:
            # the shape, from the whole history (what came after the alarm tells a step from a drift)
            whole, _ = _scan_trend(x, w, t)
            j = int(np.argmax(whole)) + 1  # the first version after the split
            step_chi, step = _step_fit(x, w, j)
            trend_chi, slope = _trend_fit(x, w, t)
            # a step's split is chosen as well: one parameter more than the line (the BIC's log n)
            is_step = step_chi + math.log(n) <= trend_chi
            res.update(flagged_at=pts[j]["version"] if is_step else pts[k - 1]["version"],
                       kind="step" if is_step else "drift", alarm_at=pts[k - 1]["version"], statistic=stat,
                       estimate=step if is_step else slope)
            return res
    res["statistic"] = best
    return res


def _step_fit(x: np.ndarray, w: np.ndarray, j: int) -> tuple[float, float]:
    """Weighted chi-square of two means split before index ``j``, and the step (right minus left)."""
    ml, mr = np.average(x[:j], weights=w[:j]), np.average(x[j:], weights=w[j:])
    return float(np.sum(w[:j] * (x[:j] - ml) ** 2) + np.sum(w[j:] * (x[j:] - mr) ** 2)), float(mr - ml)


def _trend_fit(x: np.ndarray, w: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """Weighted chi-square of a straight line in time, and its slope [unit per day]."""
    slope, icpt = np.polyfit(t, x, 1, w=np.sqrt(w))
    return float(np.sum(w * (x - (icpt + slope * t)) ** 2)), float(slope)


def analyse(versions: Sequence[dict[str, Any]], names: Sequence[str] | None = None,
            alpha: float = DRIFT_ALPHA) -> dict[str, Any]:
    """A rig's history: ``{"constants": {NAME: points}, "drift": {NAME: detect(...)}, "units": {NAME: unit},
    "detector": {...}}`` (see :func:`series`, :func:`detect`); ``alpha`` is the false-alarm probability of
    the whole report, split equally over its constants."""
    s = series(versions, names)
    per = alpha / max(len(s), 1)
    return {"constants": s, "drift": {n: detect(p, per) for n, p in s.items()},
            "units": {n: (p[0]["unit"] if p else WATCHED.get(n, "")) for n, p in s.items()},
            "detector": {"method": "after each version: the largest two-sample z of a split (standardised CUSUM "
                                   "of the deviations from the weighted mean) and the weighted slope's z; "
                                   "alarm when either exceeds the threshold",
                         "false_alarm_per_history": alpha, "per_constant": per, "constants": len(s),
                         "threshold_from": f"{_SIMULATED} simulated stable histories of each length",
                         "change_level": CHANGE_LEVEL,
                         "change_test": "z = (x_k - x_{k-1}) / sqrt(var_k + var_{k-1} - 2 rho s_k s_{k-1}), "
                                        "rho = shared fraction of the sources; significant at 1 % per comparison",
                         "not_watched": list(NOT_WATCHED)}}


def moved_constants(report: dict[str, Any]) -> list[dict[str, Any]]:
    """The constants the drift detector flagged in a history report (:func:`analyse`): ``[{"constant",
    "kind", "flagged_at", "alarm_at", "estimate", "unit", "statistic"}]`` (``unit``: of the step, or per
    day for a drift; ``statistic``: in units of the detector's threshold)."""
    out = []
    for n, d in report.get("drift", {}).items():
        if d.get("flagged_at"):
            u = report.get("units", {}).get(n, "")
            out.append({"constant": n, "kind": d["kind"], "flagged_at": d["flagged_at"], "alarm_at": d["alarm_at"],
                        "estimate": d["estimate"], "unit": u if d["kind"] == "step" else f"{u} per day",
                        "statistic": d["statistic"]})
    return out
