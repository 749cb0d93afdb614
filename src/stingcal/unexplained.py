"""What the catalogue does not explain: where a residual is, what it looks like, and the best generic term.

When the finder's catalogue leaves the records (or a bench session) above their noise, the mismatch is
*located* (which records or sessions, which channel), given a *signature* (the harmonic orders in the
records, whether it is in phase with ``theta_f`` (stiffness-like) or in quadrature (damping-like), and
how it depends on amplitude, frequency, time of day and static load), and a generic term is *proposed*
by sparse regression over a library of candidate terms: the describing functions of moments polynomial
in ``theta_f`` and its rate up to third order, sign and absolute-value terms, power laws in frequency, a
trend with the time of day, per-record parameter changes and a lag of the flexure channel.  The proposal
is reported as "unexplained, best generic term" with its parameters and the residual before and after:
never as a catalogue effect.

Pure functions over arrays: the finder (:mod:`stingcal.discrepancy`) hands over the whitened residual,
the fit's Jacobian and per-record covariates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.stats

__all__ = ["RecordCovariates", "record_library", "group_of", "propose", "records_signature", "bench_library",
           "bench_proposal", "harmonic_orders", "CATALOGUE_EQUIVALENT", "SATURATED", "is_saturated"]

#: library terms that *are* a catalogue effect under another name (the same describing function in the
#: records' model): such a term can never demote that effect, and is reported under the effect's name
CATALOGUE_EQUIVALENT = {"damping c sign(thetadot)": "dry_friction",
                        "damping c |thetadot| thetadot": "amplitude_damping",
                        "stiffness with static normal load": "load_dependent_stiffness"}
#: library groups with one parameter per record: a saturated model that fits any per-record pattern
SATURATED = ("per-record stiffness change", "per-record damping change")
#: how much lower (BIC units) a saturated group must come than the best low-order term to be proposed
#: instead of it ("very strong" evidence on Kass and Raftery's scale)
_SATURATED_MARGIN = 10.0


def is_saturated(name: str) -> bool:
    """Whether a library term (or group) has one parameter per record."""
    return group_of(name) in SATURATED


@dataclass(frozen=True)
class RecordCovariates:
    """What a record's residual may depend on.

    s [1/s] (the record's ``i omega`` or ``lambda + i omega_d``), amplitude [rad] (of ``theta_f``),
    t [s] (recorded time, POSIX), normal_load [lb], W (2x2 whitening of its two tare equations).
    """

    run_id: str
    s: complex
    amplitude: float
    t: float
    normal_load: float
    W: np.ndarray


def record_library(recs: list[RecordCovariates], t_ref: float | None = None
                   ) -> dict[str, tuple[np.ndarray, np.ndarray, str]]:
    """Generic terms as the stiffness ``K`` [ft-lb/rad] and damping ``C`` [ft-lb-s/rad] they add to each
    record's model moment per unit coefficient (the describing function of the moment at the record's
    amplitude ``A`` and frequency ``omega``), with the coefficient's unit.  Per-record parameter changes
    are groups: one coefficient per record but the first (``"... [k]"`` names).

    ``t_ref`` [POSIX s]: when the bench measured the flexure stiffness the records' fit starts from; a
    stiffness trend is counted from it (a drift acts on the bench session as well as the records, so it
    also explains the records' offset from the bench), else from the records' mean time."""
    n = len(recs)
    A = np.array([r.amplitude for r in recs])
    w = np.array([abs(r.s.imag) for r in recs])
    t = np.array([r.t for r in recs])
    N = np.array([r.normal_load for r in recs])
    z = np.zeros(n)
    hours = (t - t.mean()) / 3600.0 if n else t
    since_bench = (t - t_ref) / 3600.0 if t_ref is not None and n else hours
    lib: dict[str, tuple[np.ndarray, np.ndarray, str]] = {
        "stiffness k3 theta^3 (hardening spring)": (0.75 * A**2, z, "ft-lb/rad^3"),
        "stiffness k |theta| theta": (8 * A / (3 * math.pi), z, "ft-lb/rad^2"),
        "stiffness k theta thetadot^2": (0.25 * (w * A) ** 2, z, "ft-lb-s^2/rad^3"),
        "stiffness k sign(theta) (preload)": (4 / (math.pi * np.maximum(A, 1e-12)), z, "ft-lb"),
        "damping c theta^2 thetadot": (z, 0.25 * A**2, "ft-lb-s/rad^3"),
        "damping c thetadot^3": (z, 0.75 * (w * A) ** 2, "ft-lb-s^3/rad^3"),
        "damping c |thetadot| thetadot": (z, 8 * w * A / (3 * math.pi), "ft-lb-s^2/rad^2"),
        "damping c sign(thetadot)": (z, 4 / (math.pi * np.maximum(w * A, 1e-12)), "ft-lb"),
        "stiffness k omega^2 (frequency-dependent)": (w**2, z, "ft-lb-s^2/rad"),
        "damping c / omega (frequency-independent loss)": (z, 1.0 / np.maximum(w, 1e-12), "ft-lb/rad"),
        "damping c omega (frequency-dependent)": (z, w, "ft-lb-s^2/rad"),
        "stiffness trend with time of day": (since_bench, z, "ft-lb/rad per hour"),
        "damping trend with time of day": (z, hours, "ft-lb-s/rad per hour"),
        "stiffness with static normal load": (N, z, "ft-lb/rad per lb"),
    }
    for k in range(1, n):
        e = np.zeros(n)
        e[k] = 1.0
        lib[f"per-record stiffness change [{k}]"] = (e, z, "ft-lb/rad")
        lib[f"per-record damping change [{k}]"] = (z, e, "ft-lb-s/rad")
    return lib


def group_of(name: str) -> str:
    """The group a library term belongs to (per-record changes form one group each)."""
    return name.split(" [")[0]


def propose(r: np.ndarray, J: np.ndarray, columns: dict[str, tuple[np.ndarray, str]], max_terms: int = 2,
            prefer: tuple[str, ...] = ()) -> dict[str, Any] | None:
    """Sparse regression: the generic terms (at most ``max_terms``) that best explain what the fit left.

    ``prefer``: terms other evidence already points to (a spring the bench session shows): the first term
    is the best of them whenever it lowers the criterion at all.

    ``r`` is the fit's whitened residual, ``J`` its Jacobian (the directions the fitted parameters already
    cover are projected out of every candidate), ``columns`` the candidates, each a column over ``r``'s rows
    (shorter ones padded with zeros); names ``"group [k]"`` are one group, chosen whole.  Terms are added
    greedily while the Bayesian information criterion falls; None when no term lowers it.
    """
    grouped: dict[str, list[tuple[np.ndarray, str]]] = {}
    for name, (col, unit) in columns.items():
        grouped.setdefault(group_of(name), []).append((np.asarray(col, dtype=float).reshape(len(col), -1), unit))
    columns = {g: (np.column_stack([c for c, _ in cs]), cs[0][1]) for g, cs in grouped.items()}
    n = len(r)
    if n == 0:
        return None
    norms = np.linalg.norm(J, axis=0)
    Js = J[:, norms > 0] / norms[norms > 0]
    Q, R = np.linalg.qr(Js) if Js.size else (np.zeros((n, 0)), np.zeros((0, 0)))
    Q = Q[:, np.abs(np.diag(R)) > 1e-10 * max(np.max(np.abs(np.diag(R))), 1e-300)] if Js.size else Q

    def perp(X: np.ndarray) -> np.ndarray:
        X = X.reshape(n, -1)
        return X - Q @ (Q.T @ X)

    r0 = perp(r).ravel()
    rss0 = float(r0 @ r0)
    dof0 = max(n - Q.shape[1], 1)
    cand = {}
    for name, (X, unit) in columns.items():
        X = np.asarray(X, dtype=float).reshape(len(X), -1)
        if X.shape[0] < n:
            X = np.vstack([X, np.zeros((n - X.shape[0], X.shape[1]))])
        Xp = perp(X)
        keep = np.linalg.norm(Xp, axis=0) > 1e-12 * max(np.linalg.norm(X), 1e-300)
        if keep.any():
            cand[name] = (Xp[:, keep], unit, keep)
    chosen: list[str] = []
    best_bic = dof0 * math.log(max(rss0, 1e-300) / dof0)
    best = None
    for _ in range(max_terms):
        step = None
        low_order: list[tuple] = []
        for name, (Xp, _, _) in cand.items():
            if name in chosen:
                continue
            X = np.column_stack([cand[c][0] for c in chosen] + [Xp])
            coef, *_ = np.linalg.lstsq(X, r0, rcond=None)
            res = r0 - X @ coef
            rss = float(res @ res)
            p = X.shape[1]
            if p >= dof0 - 1:
                continue
            bic = (dof0 - p) * math.log(max(rss, 1e-300) / (dof0 - p)) + p * math.log(dof0)
            if not is_saturated(name):
                low_order.append((bic, name, coef, rss, X))
            if step is None or bic < step[0]:
                step = (bic, name, coef, rss, X)
        low_order.sort(key=lambda b: b[0])
        preferred = [b for b in low_order if b[1] in prefer and b[0] < best_bic]
        if not chosen and preferred:
            step = preferred[0]
        if step is not None and is_saturated(step[1]):
            # a saturated group only when every low-order term is far behind it
            low = [b for b in low_order if b[1] not in chosen]
            if low and low[0][0] - step[0] < _SATURATED_MARGIN:
                step = low[0]
        if step is None or step[0] >= best_bic:
            break
        best_bic = step[0]
        chosen.append(step[1])
        best = step
    if best is None:
        return None
    _, _, coef, rss, X = best
    p = X.shape[1]
    cov = np.linalg.pinv(X.T @ X) * rss / max(dof0 - p, 1)
    params, i = {}, 0
    for name in chosen:
        Xp, unit, _ = cand[name]
        k = Xp.shape[1]
        for j in range(k):
            key = name if k == 1 else f"{name} [{j + 1}]"
            params[key] = {"value": float(coef[i]), "stderr": float(math.sqrt(max(cov[i, i], 0.0))), "unit": unit}
            i += 1
    return {"term": " + ".join(chosen), "parameters": params, "rms_before": math.sqrt(rss0 / n),
            "rms_after": math.sqrt(rss / n), "units": "whitened residual (1 = the records' own noise)"}


def _dependence(y: np.ndarray, covariates: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    out = []
    for name, x in covariates.items():
        if len(y) < 4 or np.ptp(x) == 0:
            continue
        rho, p = scipy.stats.spearmanr(x, y)
        if np.isfinite(rho):
            out.append({"on": name, "spearman_rho": float(rho), "p_value": float(p)})
    return sorted(out, key=lambda d: d["p_value"])


def records_signature(recs: list[RecordCovariates], r_records: np.ndarray,
                      harmonics: dict[str, dict[int, int]] | None = None) -> dict[str, Any]:
    """Where the records' residual is and what it looks like.

    ``r_records`` is the whitened residual of the records' rows (two a record).  The unwhitened complex
    residual says whether it is stiffness-like (in phase with ``theta_f``) or damping-like (in quadrature,
    per unit ``omega``); its dependence on amplitude, frequency, time and static load is a Spearman rank
    correlation over the records.
    """
    n = len(recs)
    per = (r_records[:2 * n].reshape(n, 2) ** 2).sum(axis=1)
    e = []
    for k, rec in enumerate(recs):
        try:
            ek = np.linalg.solve(rec.W, r_records[2 * k:2 * k + 2])
        except np.linalg.LinAlgError:
            ek = np.zeros(2)
        e.append(complex(ek[0], ek[1]))
    e = np.array(e)
    se = np.array([math.sqrt(max(np.linalg.inv(rec.W.T @ rec.W)[0, 0], 1e-300)) for rec in recs])
    stiff = np.sum((e.real / se) ** 2)
    damp = np.sum((e.imag / se) ** 2)
    part = "stiffness-like (in phase with theta_f)" if stiff >= damp else "damping-like (in quadrature)"
    y = e.real if stiff >= damp else e.imag / np.maximum(np.abs([r.s.imag for r in recs]), 1e-12)
    cov = {"amplitude": np.array([r.amplitude for r in recs]), "frequency": np.abs([r.s.imag for r in recs]),
           "time of day": np.array([r.t for r in recs]), "static normal load": np.array([r.normal_load for r in recs])}
    order = np.argsort(per)[::-1]
    out: dict[str, Any] = {"records": [recs[i].run_id for i in order[:3]],
                           "share_of_largest": float(per[order[0]] / max(per.sum(), 1e-300)) if n else 0.0,
                           "part": part, "depends_on": _dependence(y, cov)}
    if harmonics:
        out["harmonics"] = harmonics
    return out


def harmonic_orders(t: np.ndarray, channels: dict[str, np.ndarray], omega: float, orders: tuple[int, ...] = (2, 3),
                    level: float = 1e-3) -> dict[str, list[int]]:
    """The harmonics of ``omega`` (F test each, at ``level``) a forced record's channels carry."""
    tc = t - 0.5 * (t[0] + t[-1])
    X0 = np.column_stack([np.cos(omega * tc), np.sin(omega * tc), np.ones_like(t), tc])
    out = {}
    for ch, y in channels.items():
        base = y - X0 @ np.linalg.lstsq(X0, y, rcond=None)[0]
        rss0 = float(base @ base)
        found = []
        for h in orders:
            X1 = np.column_stack([X0, np.cos(h * omega * tc), np.sin(h * omega * tc)])
            r1 = y - X1 @ np.linalg.lstsq(X1, y, rcond=None)[0]
            dof = len(y) - X1.shape[1]
            F = ((rss0 - float(r1 @ r1)) / 2) / (float(r1 @ r1) / dof)
            if scipy.stats.f.sf(F, 2, dof) < level:
                found.append(h)
        out[ch] = found
    return out


def bench_library(df: Any, load: str) -> dict[str, tuple[np.ndarray, str]]:
    """Generic regressors for a bench session: powers of its load, sign and absolute value, time,
    load direction and the other loads."""
    x = df[load].to_numpy(dtype=float)
    span = max(float(np.max(np.abs(x))), 1e-300)
    u = x / span
    lib = {f"{load}^2": (u**2, f"per ({load}/{span:g})^2"), f"{load}^3": (u**3, f"per ({load}/{span:g})^3"),
           f"|{load}|": (np.abs(u), f"per |{load}|/{span:g}"), f"sign({load})": (np.sign(u), "1")}
    if "time_s" in df:
        tt = df["time_s"].to_numpy(dtype=float)
        T = max(float(np.ptp(tt)), 1e-300)
        lib["time"] = ((tt - tt.mean()) / T, "per session length")
        lib["time^2"] = (((tt - tt.mean()) / T) ** 2, "per session length^2")
    if "direction" in df:
        un = (df["direction"] == "unload").to_numpy(dtype=float)
        lib["unload"] = (un, "1")
        lib["unload * (1 - load^2)"] = (un * (1 - u**2), "1")
    for other in ("normal_load_lb", "axial_load_lb", "pivot_force_lb", "pivot_moment_ftlb"):
        if other in df and other != load:
            v = df[other].to_numpy(dtype=float)
            if np.ptp(v) > 0:
                lib[other] = (v / max(float(np.max(np.abs(v))), 1e-300), "per unit range")
                lib[f"{other} * {load}"] = (lib[other][0] * u, "per unit range^2")
    return lib


def bench_proposal(resid: np.ndarray, X_model: np.ndarray, df: Any, load: str, unit: str) -> dict[str, Any] | None:
    """The best generic regressors (at most two, by BIC) for what a bench regression left."""
    out = propose(resid, X_model, bench_library(df, load), max_terms=2)
    if out is not None:
        out["units"] = f"{unit} (the session's response)"
    return out
