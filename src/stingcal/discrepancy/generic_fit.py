"""The generic library fitted, not linearised: records' fits with generic terms beside the model's own.

A generic term (:func:`stingcal.unexplained.record_library`) is a per-record stiffness and damping change; the
records scope proposes one from its columns at zero, and these fits judge it at its size: the second look at a
catalogue finding beside a proposal, and the spring that the bench flexure-stiffness session can confirm.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from ..constants import Constants
from ..effects.bridges import KIND_RESPONSE
from ..effects.structural import fitted_amplitude
from ..errors import FitError, InputDataError, RankDeficientError
from ..formats import Campaign
from ..session_fits import fit_regression
from ..unexplained import RecordCovariates, record_library
from .records_fit import _fit_records, _Rec, _RecFit, _residuals

__all__: list[str] = []


def _record_s(it: _Rec) -> complex:
    """A record's own ``s`` [1/s]: ``lambda + i omega_d`` (free) or ``i omega`` (forced)."""
    return complex(it.xd[0], it.xd[1]) if it.technique == "free" else complex(0.0, it.xd[1])


def _flexure_lagged(it: _Rec, tau: float) -> _Rec:
    """The record with its flexure channel's phasor lagged by ``tau`` [s] (the generic "lag of the flexure
    channel": the catalogue lags only the beam and sting channels against it)."""
    xd = it.xd.copy()
    a = complex(xd[2], xd[3]) * np.exp(_record_s(it) * tau)
    xd[2], xd[3] = a.real, a.imag
    return replace(it, xd=xd)


def _library_step(K: np.ndarray, C: np.ndarray) -> float:
    """The finite-difference step of a library term's coefficient: a stiffness of ~1e-2 ft-lb/rad, a damping
    of ~1e-3 ft-lb-s/rad per record."""
    return 1e-3 / max(float(np.max(np.abs(K))) / 10.0, float(np.max(np.abs(C))), 1e-300)


def _covariates(items: list[_Rec], c: Constants, whiten: list[np.ndarray]) -> list[RecordCovariates]:
    out = []
    for it, W in zip(items, whiten):
        s = _record_s(it)
        amp = fitted_amplitude(it.dm, c.K_f)  # a free record's amplitude as its fit sees it, not at t_ref
        out.append(RecordCovariates(it.run_id, s, amp, it.t_rec, it.ctx.normal_load, W))
    return out


def _fit_beside(items: list[_Rec], c: Constants, effects: tuple[str, ...], sting_src: str,
                whiten: list[np.ndarray], rows: bool, start: dict[str, float], terms: list[str],
                t_ref: float | None, iterations: int = 3, g0: np.ndarray | None = None,
                ) -> tuple[float, int, np.ndarray, np.ndarray]:
    """The records' fit with ``effects`` and the generic library's ``terms`` beside them: (RSS, parameters,
    the stiffness/damping terms' coefficients and their standard errors, in the library's units).

    A generic term is a per-record stiffness and damping change (``record_library``) or the flexure
    channel's lag; its coefficients are found by Gauss-Newton steps around the records' fit (each step
    refits the model's own parameters with the generic change applied, then solves for the coefficients
    with every column differentiated through that fit), so a generic term as large as the signal it
    explains is fitted, not linearised at zero.  ``g0``: the coefficients to start from (default zero), in
    the order of ``terms`` as the library holds them (the third value this function returns)."""
    cov = _covariates(items, c, whiten)
    lib = {k: v for k, v in record_library(cov, t_ref).items() if k in terms}
    lag = "lag of the flexure channel" in terms
    g = np.zeros(len(lib)) if g0 is None else np.array(g0, float)
    tau = 0.0

    def applied(gv: np.ndarray, tv: float) -> list[_Rec]:
        out = []
        for k, it in enumerate(items):
            dK = sum(gj * K[k] for gj, (K, _, _) in zip(gv, lib.values()))
            dC = sum(gj * C[k] for gj, (_, C, _) in zip(gv, lib.values()))
            out.append(replace(_flexure_lagged(it, tv) if tv else it, dK=it.dK + dK, dC=it.dC + dC))
        return out

    rss, k, se = math.inf, 0, np.full(len(g), math.inf)
    for _ in range(iterations):
        f = _fit_records(applied(g, tau), c, effects, sting_src, whiten, rows, start)
        if f.jac is None or f.r is None:  # no residual to solve against: the fit as it stands
            return f.rss, f.k, g, se
        start = f.params
        cols = []
        for j, (K, C, _) in enumerate(lib.values()):
            h = _library_step(K, C)
            e = np.zeros(len(g))
            e[j] = h
            cols.append((_residuals(f.x, applied(g + e, tau), c, effects, sting_src, whiten, sting_rows=rows)
                         - _residuals(f.x, applied(g - e, tau), c, effects, sting_src, whiten, sting_rows=rows))
                        / (2 * h))
        if lag:
            cols.append((_residuals(f.x, applied(g, tau + 1e-6), c, effects, sting_src, whiten, sting_rows=rows)
                         - _residuals(f.x, applied(g, tau - 1e-6), c, effects, sting_src, whiten, sting_rows=rows))
                        / 2e-6)
        if not cols:
            return f.rss, f.k, g, se
        A = np.column_stack([f.jac] + cols)
        b = np.linalg.lstsq(A, f.r, rcond=None)[0]
        r = f.r - A @ b
        rss, k = float(r @ r), f.k + len(cols)
        # whitened rows (1 = the noise): the coefficients' covariance is the inverse of their columns' normal
        # matrix once the model's own directions are projected out (its parameters span 1e-7 to 1e3: a
        # pseudo-inverse of the whole normal matrix loses them)
        Jn = f.jac[:, np.linalg.norm(f.jac, axis=0) > 0]
        Q = np.linalg.qr(Jn / np.linalg.norm(Jn, axis=0))[0] if Jn.size else np.zeros((len(f.r), 0))
        G = np.column_stack(cols[:len(g)]) if len(g) else np.zeros((len(f.r), 0))
        Gp = G - Q @ (Q.T @ G)
        se = np.sqrt(np.maximum(np.diag(np.linalg.pinv(Gp.T @ Gp)), 0.0)) if len(g) else se
        step = -b[f.jac.shape[1]:]
        g = g + step[:len(g)]
        if lag:
            tau += float(step[-1])
    return rss, k, g, se


#: the generic spring term, and the records-only terms that mimic it in the first harmonic
SPRING = "stiffness k3 theta^3 (hardening spring)"
_SPRING_RIVALS = ("stiffness k theta thetadot^2", "stiffness k |theta| theta")


def _spring_by_bench_and_records(campaign: Campaign, c: Constants, stiffness_terms: tuple[str, ...],
                                 prop: dict[str, Any] | None,
                                 items: list[_Rec], fit: _RecFit, whiten: list[np.ndarray], sting_src: str,
                                 t_ref: float | None) -> str | None:
    """A moment ``-k3 theta_f^3`` bends the bench flexure-stiffness session too; a ``theta thetadot^2`` or
    ``|theta| theta`` rival acts in the records alone (no rate on the bench, and ``|theta| theta`` would show
    as a quadratic there).  When the records' proposal leads with such a rival, both are judged on all the
    evidence: ``S = RSS_records + bench``, the bench part the session's cubic coefficient against what each
    predicts (the records' own ``k3`` for the spring, ``(k3_rec - k3_bench)^2 / (se_rec^2 + se_bench^2)``;
    none for the rival, ``(k3_bench / se_bench)^2``).  Returns the evidence sentence when the spring wins,
    else None.  On a rigid sting the two differ in the records by ``omega^2 / 3`` per record only, and the
    records' noise can favour the rival by 5 in chi-square where the bench shows the curve at 2.3 se."""
    if prop is None:
        return None
    first = prop["term"].split(" + ")[0]
    stiff = next((s for s in campaign.bench if s.header.kind == "flexure_stiffness"), None)
    if first not in _SPRING_RIVALS or stiff is None:
        return None
    kind, df = stiff.header.kind, stiff.points
    response = KIND_RESPONSE[kind]
    terms = tuple(stiffness_terms) + ("flexure_V^3",)
    try:
        bench = fit_regression(kind, df, response, terms)
        rs, _, ks, ses = _fit_beside(items, c, fit.effects, sting_src, whiten, fit.sting_rows, fit.params, [SPRING],
                                     t_ref)
        rr, _, _, _ = _fit_beside(items, c, fit.effects, sting_src, whiten, fit.sting_rows, fit.params, [first], t_ref)
    except (FitError, RankDeficientError, InputDataError, np.linalg.LinAlgError):
        return None
    j = bench.terms.index("flexure_V^3")
    k3_b, se_b = bench.params[j] / c.K_f**3, bench.stderr[j] / abs(c.K_f) ** 3  # k3 = b3 / K_f^3 (generic.py)
    k3_r = -float(ks[0])  # the library's coefficient is the stiffness added to M_theta_f: -0.75 k3 A^2
    if not (se_b > 0 and np.isfinite(ses[0]) and math.isfinite(rs) and math.isfinite(rr)):
        return None
    S_spring = rs + (k3_r - k3_b) ** 2 / (ses[0] ** 2 + se_b**2)
    S_rival = rr + (k3_b / se_b) ** 2
    if S_spring >= S_rival:
        return None
    return (f"{SPRING}: the bench flexure-stiffness session's curve agrees (k3 = {k3_b:.4g} +- {se_b:.2g} "
            f"ft-lb/rad^3 there, {k3_r:.4g} +- {ses[0]:.2g} in the records); bench and records together favour it "
            f"over {first} (chi-square {S_spring:.1f} against {S_rival:.1f})")

