"""Bench calibration: known-load sessions fitted by least squares (statsmodels) to the rig's constants.

One regression per session kind (physics.md section 7), with an explicit design
matrix built from a list of named terms, so that extra terms (quadratic,
load/unload, drift with time, interaction) can be added and compared:

=====================  ===================================================  =============================
kind                   regression (response ~ terms)                        constants
=====================  ===================================================  =============================
``beam``               ``beam_V ~ 1 + M``                                   ``K_b = 1/slope``, zero
``flexure_angle``      ``flexure_V ~ 1 + theta``                            ``K_f = 1/slope``, zero
``flexure_stiffness``  ``M ~ V + N V + A V + 1 + N + A``                    ``M_theta_f = -b_V / K_f``,
                                                                            ``dM_theta_f_dN = -b_NV / K_f``,
                                                                            ``dM_theta_f_dA = -b_AV / K_f``
``sting`` (bridge)     ``sting_V ~ 1 + M_p + F_p``                          ``K_s = 1/b_M``, ``d = b_F/b_M``
``sting`` (deflection) ``z ~ 1 + F_p + M_p`` and ``theta_s ~ 1 + F_p + M_p``  the four deflection constants
=====================  ===================================================  =============================

The bridge output is the response where it is the noisy quantity (beam, flexure
angle, sting bridge); the flexure-stiffness fit follows the physics sheet's form
``M_applied = -(M_theta_f + dM_theta_f(N, A)) theta_f`` with ``theta_f = K_f (V - zero)``
expanded into terms linear in the coefficients.  Constants derived from several
regressions (``M_theta_f`` needs ``K_f``) get their full covariance by the delta
method over the stacked, independent regression coefficients.

Before any fit the design is checked: a constant the design cannot identify is a
:class:`~stingcal.errors.RankDeficientError` naming the constant and the load to
add; a weak design is a warning.  statsmodels is called with ``missing='raise'``.

The named terms are :mod:`stingcal.regression_terms`, one regression with its design checks and
diagnostics :mod:`stingcal.session_fits`; this module combines a rig's regressions into the calibration
set (its constants, their joint covariance by the delta method, the bench terms it includes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.stats

from .effects import (DEFAULT_CALIBRATION_TERMS, canonical_terms, effect, parameter, parameters_of, split_ref,
                      version_for)
from .effects.bridges import KIND_CHANNEL, KIND_PRIMARY, KIND_RESPONSE, bench_parameter
from .errors import FitError, InputDataError, Problem
from .formats import BenchSession
from .hashing import session_hash
from .numerics import jacobian
from .regression_terms import BASE_MODELS, DEFAULT_MODELS, TERMS, Term  # noqa: F401  (re-exported)
from .session_fits import (Diagnostics, RegressionFit, check_design, compare_extensions,  # noqa: F401  (re-exported)
                           compare_models, extend_models, fit_kind, fit_regression)

__all__ = [
    "Term",
    "TERMS",
    "DEFAULT_MODELS",
    "Diagnostics",
    "RegressionFit",
    "Estimate",
    "CalibrationSet",
    "check_design",
    "fit_regression",
    "fit_kind",
    "calibrate",
    "compare_models",
    "extend_models",
    "compare_extensions",
    "stiffness_time",
]


@dataclass(frozen=True)
class Estimate:
    """A constant with its uncertainty: ``value``, ``stderr``, 95 % interval, ``unit``."""

    name: str
    value: float
    stderr: float
    ci95: tuple[float, float]
    unit: str
    #: residual degrees of freedom of the regression(s) behind it (the fewest): how well its stderr is known
    dof: float = math.inf
    #: the regressions behind it (``KIND:RESPONSE``): constants of one regression share its residual variance
    regressions: tuple[str, ...] = ()


# --------------------------------------------------------------------------- the calibration set
_UNITS = {"K_b": "ft-lb/V", "zero_b": "V", "K_f": "rad/V", "zero_f": "V", "M_theta_f": "ft-lb/rad",
          "dM_theta_f_dN": "ft-lb/rad/lb", "dM_theta_f_dA": "ft-lb/rad/lb", "K_s": "ft-lb/V", "d": "ft",
          "zero_s": "V", "dz_dF": "ft/lb", "dz_dM": "ft/ft-lb", "dtheta_s_dF": "rad/lb", "dtheta_s_dM": "rad/ft-lb"}


def _unit(name: str) -> str:
    if name in _UNITS:
        return _UNITS[name]
    p = parameter(name)
    return p.unit if p is not None else ""


@dataclass(frozen=True)
class CalibrationSet:
    """Bench constants with their full covariance, the fits behind them and their sources.

    Attributes
    ----------
    names : tuple          constant names in ``cov`` order (see ``estimates`` for units)
    values : ndarray
    cov : ndarray          full covariance (constants from several regressions are correlated)
    fits : dict            kind -> list of RegressionFit
    sources : list         ``(session_id, kind, sha256)`` of every session used
    reciprocity : Estimate or None   ``dtheta_s/dF + dz/dM`` (0 by reciprocity), with its interval
    warnings : tuple
    """

    names: tuple[str, ...]
    values: np.ndarray
    cov: np.ndarray
    fits: dict[str, list[RegressionFit]]
    sources: list[tuple[str, str, str]]
    reciprocity: Estimate | None
    warnings: tuple[str, ...]
    dof: tuple[int, ...] = ()
    #: the regressions behind each constant (``KIND:RESPONSE``), in ``names`` order
    regressions: tuple[tuple[str, ...], ...] = ()
    #: the bench terms the calibration includes, and the regressions it fitted
    terms: tuple[str, ...] = ()
    models: dict[str, list[tuple[str, tuple[str, ...]]]] = field(default_factory=dict)
    #: when the flexure stiffness was measured [POSIX s]: the flexure-stiffness session's mean read time
    #: (None without one); a stiffness that changes with time is counted from it
    t_stiffness_s: float | None = None

    def estimate(self, name: str) -> Estimate:
        """The constant with its 95 % interval from the t distribution of its regression's residual dof."""
        i = self.names.index(name)
        v, se = float(self.values[i]), float(np.sqrt(self.cov[i, i]))
        q = float(scipy.stats.t.ppf(0.975, self.dof[i])) if self.dof else 1.96
        return Estimate(name, v, se, (v - q * se, v + q * se), _unit(name),
                        float(self.dof[i]) if self.dof else math.inf,
                        self.regressions[i] if self.regressions else ())

    @property
    def estimates(self) -> dict[str, Estimate]:
        return {n: self.estimate(n) for n in self.names}

    def value(self, name: str, default: float = 0.0) -> float:
        return float(self.values[self.names.index(name)]) if name in self.names else default

    def term_parameters(self) -> list[dict]:
        """Each term the calibration includes with its parameters: ``[{"term", "parameters": {name:
        {"value", "stderr", "unit"}}}]`` (the load-dependent stiffness's are ``dM_theta_f_dN/dA``)."""
        out = []
        for ref in self.terms:
            names = (["dM_theta_f_dN", "dM_theta_f_dA"] if ref == "load_dependent_stiffness"
                     else [p.name for p in parameters_of(ref)])
            pars = {n: {"value": self.value(n), "stderr": self.estimate(n).stderr, "unit": _unit(n)}
                    for n in names if n in self.names}
            out.append({"term": ref, "parameters": pars})
        return out

    def to_dict(self) -> dict:
        """JSON-ready form: constants with stderr, 95 % interval and unit; each fit's statistics."""
        def est(e: Estimate) -> dict:
            return {"value": e.value, "stderr": e.stderr, "ci95": list(e.ci95), "unit": e.unit,
                    "dof": e.dof if math.isfinite(e.dof) else None, "regressions": list(e.regressions)}

        fits = []
        for kind, fl in self.fits.items():
            for f in fl:
                d = f.diagnostics
                fits.append({
                    "kind": kind, "response": f.response, "n": f.n, "dof": f.dof, "r2": f.r2,
                    "resid_std": f.resid_std, "press": f.press,
                    "terms": {t: {"value": float(v), "stderr": float(se)} for t, v, se in zip(f.terms, f.params, f.stderr)},
                    "diagnostics": {"condition_number": d.condition_number, "outliers": d.outliers,
                                    "influential": d.influential, "reset_p": d.reset_p,
                                    "breusch_pagan_p": d.bp_p, "vif": d.vif,
                                    "max_abs_studentized": float(np.max(np.abs(d.studentized)))},
                    "warnings": list(f.warnings)})
        return {"constants": {n: est(e) for n, e in self.estimates.items()},
                "terms": self.term_parameters(),
                "covariance": {"names": list(self.names), "matrix": self.cov.tolist()},
                "reciprocity": None if self.reciprocity is None else {"name": self.reciprocity.name,
                                                                      **est(self.reciprocity)},
                "fits": fits, "sources": [{"session_id": s, "kind": k, "sha256": h} for s, k, h in self.sources],
                "warnings": list(self.warnings)}


def _stack(fits: dict[str, list[RegressionFit]]) -> tuple[dict[tuple[str, str, str], int], np.ndarray, np.ndarray]:
    """Index of every (kind, response, term) in one stacked parameter vector, and its block covariance.

    The deflection regressions of one sting session share their design, so their coefficients are
    correlated through the residual cross-covariance (a multivariate regression): that block is filled.
    """
    index: dict[tuple[str, str, str], int] = {}
    vals: list[float] = []
    blocks: list[tuple[int, RegressionFit]] = []
    for kind, fl in fits.items():
        for f in fl:
            start = len(vals)
            for t, v in zip(f.terms, f.params):
                index[(kind, f.response, t)] = len(vals)
                vals.append(float(v))
            blocks.append((start, f))
    n = len(vals)
    cov = np.zeros((n, n))
    for start, f in blocks:
        k = len(f.terms)
        cov[start:start + k, start:start + k] = f.cov
    sting = {f.response: (s, f) for s, f in blocks if f.kind == "sting"}
    if "z_ft" in sting and "theta_s_rad" in sting and sting["z_ft"][1].terms == sting["theta_s_rad"][1].terms:
        (sz, fz), (st, ft) = sting["z_ft"], sting["theta_s_rad"]
        k = len(fz.terms)
        s_zt = float(fz.resid @ ft.resid) / fz.dof
        XtX_inv = fz.cov / fz.resid_std**2
        cov[sz:sz + k, st:st + k] = s_zt * XtX_inv
        cov[st:st + k, sz:sz + k] = s_zt * XtX_inv
    return index, np.array(vals), cov


def _derive(fits: dict[str, list[RegressionFit]], refs: tuple[str, ...] = ()
            ) -> tuple[tuple[str, ...], Callable[[np.ndarray], np.ndarray], dict[tuple[str, str, str], int],
                       np.ndarray, np.ndarray]:
    index, p, cov = _stack(fits)
    coefs = term_coefficients(refs, fits)
    # a nonlinear bridge's curve V - zero = b1 x (1 + q x): q and the zero of its record channel
    curves = [(kind, resp, t) for _, kind, resp, t in coefs
              if kind in KIND_CHANNEL and t in (f"{KIND_PRIMARY[kind]}^2", f"{KIND_PRIMARY[kind]}^3")]

    def qname(kind: str, t: str) -> str:
        return f"{'q3' if t.endswith('^3') else 'q'}_{KIND_CHANNEL[kind]}"

    def g(key: tuple[str, str, str], v: np.ndarray) -> float:
        # a term the model leaves out contributes nothing (e.g. no load-dependent stiffness terms)
        return float(v[index[key]]) if key in index else 0.0

    names: list[str] = []
    if "beam" in fits:
        names += ["K_b", "zero_b"]
    if "flexure_angle" in fits:
        names += ["K_f", "zero_f"]
    if "flexure_stiffness" in fits:
        names += ["M_theta_f", "dM_theta_f_dN", "dM_theta_f_dA"]
    if "sting" in fits:
        resp = {f.response for f in fits["sting"]}
        if "sting_V" in resp:
            names += ["K_s", "d", "zero_s"]
        if {"z_ft", "theta_s_rad"} <= resp:
            names += ["dz_dF", "dz_dM", "dtheta_s_dF", "dtheta_s_dM"]
    names += [c[0] for c in coefs]
    for kind, _, t in curves:
        names += [qname(kind, t), f"zero_{KIND_CHANNEL[kind]}"]
    # a generic spring the stiffness session carries: k3 = b3 / K_f^3 (physics in stingcal.effects.generic)
    spring = ("generic:cubic_spring" in refs and "K_f" in names
              and ("flexure_stiffness", "applied_moment_ftlb", "flexure_V^3") in index)
    if spring:
        names += ["generic_k3"]

    def fn(v: np.ndarray) -> np.ndarray:
        out: dict[str, float] = {}
        if "beam" in fits:
            out["K_b"] = 1.0 / g(("beam", "beam_V", "applied_moment_ftlb"), v)
            out["zero_b"] = g(("beam", "beam_V", "const"), v)
        if "flexure_angle" in fits:
            out["K_f"] = 1.0 / g(("flexure_angle", "flexure_V", "applied_angle_rad"), v)
            out["zero_f"] = g(("flexure_angle", "flexure_V", "const"), v)
        if "flexure_stiffness" in fits:
            K_f = out["K_f"]
            key = ("flexure_stiffness", "applied_moment_ftlb")
            out["M_theta_f"] = -g(key + ("flexure_V",), v) / K_f
            out["dM_theta_f_dN"] = -g(key + ("normal_load_lb*flexure_V",), v) / K_f
            out["dM_theta_f_dA"] = -g(key + ("axial_load_lb*flexure_V",), v) / K_f
        if "K_s" in names:
            bM = g(("sting", "sting_V", "pivot_moment_ftlb"), v)
            out["K_s"] = 1.0 / bM
            out["d"] = g(("sting", "sting_V", "pivot_force_lb"), v) / bM
            out["zero_s"] = g(("sting", "sting_V", "const"), v)
        if "dz_dF" in names:
            out["dz_dF"] = g(("sting", "z_ft", "pivot_force_lb"), v)
            out["dz_dM"] = g(("sting", "z_ft", "pivot_moment_ftlb"), v)
            out["dtheta_s_dF"] = g(("sting", "theta_s_rad", "pivot_force_lb"), v)
            out["dtheta_s_dM"] = g(("sting", "theta_s_rad", "pivot_moment_ftlb"), v)
        for name, kind, resp, t in coefs:
            out[name] = g((kind, resp, t), v)
        for kind, resp, t in curves:
            ch = KIND_CHANNEL[kind]
            out[qname(kind, t)] = g((kind, resp, t), v) / g((kind, resp, KIND_PRIMARY[kind]), v)
            out[f"zero_{ch}"] = g((kind, resp, "const"), v)
        if spring:
            out["generic_k3"] = g(("flexure_stiffness", "applied_moment_ftlb", "flexure_V^3"), v) / out["K_f"] ** 3
        return np.array([out[n] for n in names])

    return tuple(names), fn, index, p, cov


def calibrate(sessions: list[BenchSession],
              models: dict[str, list[tuple[str, tuple[str, ...]]]] | None = None,
              terms: tuple[str, ...] | None = None) -> CalibrationSet:
    """Fit every bench session kind present and combine them into one calibration set.

    ``flexure_stiffness`` needs a ``flexure_angle`` session (its constants are per ``K_f``).
    Several sessions of one kind are pooled into one regression.

    Parameters
    ----------
    models : the regressions per kind (default: those of ``terms``)
    terms : the bench terms (:mod:`stingcal.effects` references: ``hysteresis:beam``,
        ``bridge_nonlinearity:flexure_angle``...) the calibration includes; default
        :data:`stingcal.effects.DEFAULT_CALIBRATION_TERMS`.  Their coefficients join the constants and
        the covariance (named ``RESPONSE:REGRESSOR``, e.g. ``beam_V:unload`` [V]).
    """
    if not sessions:
        raise FitError("no bench sessions to calibrate from")
    refs = canonical_terms(DEFAULT_CALIBRATION_TERMS if terms is None else tuple(terms))
    bad = [t for t in refs if version_for(t) != "calibration"]
    if bad:
        raise InputDataError(Problem("calibration terms", ", ".join(bad), "records terms belong to the tare "
                                     "(stingcal tare fit --with ...), not to the calibration"))
    by_kind: dict[str, list[BenchSession]] = {}
    for s in sessions:
        by_kind.setdefault(s.header.kind, []).append(s)
    if "flexure_stiffness" in by_kind and "flexure_angle" not in by_kind:
        raise FitError("flexure_stiffness sessions give M_theta_f in volts: a flexure_angle session (K_f) is needed too")
    if models is None:
        columns = {k: set().union(*(set(x.points.columns) for x in ss)) for k, ss in by_kind.items()}
        models = models_for_terms(refs, columns)
    fits = {kind: fit_kind(kind, ss, models) for kind, ss in by_kind.items()}
    names, fn, _, p, cov_p = _derive(fits, refs)
    values = fn(p)
    J = jacobian(fn, p, rel=1e-7)
    cov = J @ cov_p @ J.T
    dof_of = {f"{k}:{f.response}": f.dof for k, fl in fits.items() for f in fl}
    source_of = {"K_b": ["beam:beam_V"], "zero_b": ["beam:beam_V"], "K_f": ["flexure_angle:flexure_V"],
                 "zero_f": ["flexure_angle:flexure_V"], "K_s": ["sting:sting_V"], "d": ["sting:sting_V"],
                 "zero_s": ["sting:sting_V"], "dz_dF": ["sting:z_ft"], "dz_dM": ["sting:z_ft"],
                 "dtheta_s_dF": ["sting:theta_s_rad"], "dtheta_s_dM": ["sting:theta_s_rad"]}
    for n in ("M_theta_f", "dM_theta_f_dN", "dM_theta_f_dA"):
        source_of[n] = ["flexure_stiffness:applied_moment_ftlb", "flexure_angle:flexure_V"]
    for name, kind, resp, _ in term_coefficients(refs, fits):
        source_of[name] = [f"{kind}:{resp}"]
    for kind, ch in (("beam", "beam_V"), ("flexure_angle", "flexure_V"), ("sting", "sting_V")):
        source_of[f"q_{ch}"] = source_of[f"q3_{ch}"] = source_of[f"zero_{ch}"] = [f"{kind}:{ch}"]
    source_of["generic_k3"] = source_of["M_theta_f"]
    dof = tuple(min(dof_of[k] for k in source_of[n]) for n in names)
    reciprocity = None
    if "dz_dF" in names:
        i, j = names.index("dtheta_s_dF"), names.index("dz_dM")
        v = float(values[i] + values[j])
        se = float(math.sqrt(max(cov[i, i] + cov[j, j] + 2 * cov[i, j], 0.0)))
        q = float(scipy.stats.t.ppf(0.975, min(dof[i], dof[j])))
        reciprocity = Estimate("dtheta_s_dF + dz_dM", v, se, (v - q * se, v + q * se), "rad/lb")
    warns = [f"{f.kind} ({f.response}): {w}" for fl in fits.values() for f in fl for w in f.warnings]
    if reciprocity is not None and not (reciprocity.ci95[0] <= 0.0 <= reciprocity.ci95[1]):
        warns.append(f"reciprocity check fails: dtheta_s/dF + dz/dM = {reciprocity.value:.3g} +- {reciprocity.stderr:.2g}"
                     " rad/lb (should be 0): check the dial gage and inclinometer signs and zeros")
    sources = [(s.header.session_id, s.header.kind, session_hash(s)) for s in sessions]
    return CalibrationSet(names=names, values=values, cov=cov, fits=fits, sources=sources,
                          reciprocity=reciprocity, warnings=tuple(warns), dof=dof, terms=refs,
                          regressions=tuple(tuple(source_of[n]) for n in names),
                          models={k: [(r, tuple(t)) for r, t in regs] for k, regs in models.items() if k in fits},
                          t_stiffness_s=stiffness_time(sessions))


def stiffness_time(sessions: list[BenchSession]) -> float | None:
    """The mean read time [POSIX s] of the flexure-stiffness points: when the bench measured ``M_theta_f``, the
    time a stiffness trend is counted from (the stiffness regression pools every flexure-stiffness session, so
    its ``M_theta_f`` belongs to their points' mean time); None without such a session with a start time."""
    times: list[float] = []
    for s in sessions:
        if s.header.kind == "flexure_stiffness" and s.header.started_at is not None:
            t0 = s.header.started_at.timestamp()
            rel = s.points["time_s"].to_numpy(dtype=float) if "time_s" in s.points else np.zeros(len(s.points))
            times += list(t0 + rel)
    return float(np.mean(times)) if times else None


def models_for_terms(refs: tuple[str, ...], columns: dict[str, set[str]] | None = None
                     ) -> dict[str, list[tuple[str, tuple[str, ...]]]]:
    """The regressions for a calibration that includes the bench terms ``refs`` (:mod:`stingcal.effects`).

    Each term's extra regressors join its session kind's bridge regression (the bridge output, or
    the applied moment of a stiffness session); ``columns`` (kind -> the columns its sessions have)
    keeps a term off a kind whose sessions cannot carry it (no ``direction``, no ``time_s``).
    """
    out = {k: [(r, tuple(t)) for r, t in regs] for k, regs in BASE_MODELS.items()}
    for ref in refs:
        e, (_, where) = effect(ref), split_ref(ref)
        for kind in out:
            cols = None if columns is None else columns.get(kind, set())
            add = e.bench_terms(kind, cols, where)
            out[kind] = [(r, t + tuple(a for a in add if a not in t)) if r == KIND_RESPONSE[kind] else (r, t)
                         for r, t in out[kind]]
    return out


def term_coefficients(refs: tuple[str, ...], fits: dict[str, list["RegressionFit"]]) -> list[tuple[str, str, str, str]]:
    """``(name, kind, response, regressor)`` of every bench term's coefficient present in ``fits``."""
    out = []
    for ref in refs:
        e, (_, where) = effect(ref), split_ref(ref)
        if e.version_for(where) != "calibration" or e.id == "load_dependent_stiffness":
            continue  # (its coefficients are dM_theta_f_dN and dM_theta_f_dA)
        for kind, fl in fits.items():
            for f in fl:
                if f.response != KIND_RESPONSE.get(kind):
                    continue
                for t in e.bench_terms(kind, None, where):
                    if t in f.terms:
                        name = bench_parameter(kind, t).name
                        if name not in [o[0] for o in out]:
                            out.append((name, kind, f.response, t))
    return out



def constants_map(cs: CalibrationSet) -> tuple[dict[tuple[str, str, str], int], np.ndarray,
                                               Callable[[np.ndarray], np.ndarray]]:
    """How the calibration's constants follow from its regressions' coefficients.

    Returns ``(index, p, fn)``: ``index`` maps every ``(kind, response, term)`` to its place in the
    stacked coefficient vector ``p`` [each in its regression's units]; ``fn(p)`` gives the constants in
    ``cs.names`` order, as :func:`calibrate` derives them.  Experiment design (:mod:`stingcal.plan`)
    uses it to predict a constant's variance for points not yet taken, and to refit simulated points
    without the fits' diagnostics.
    """
    names, fn, index, p, _ = _derive(cs.fits, cs.terms)
    if tuple(names) != tuple(cs.names):
        raise FitError(f"the calibration's constants {', '.join(cs.names)} are not those its fits give "
                       f"({', '.join(names)}): refit it with stingcal.calibration.calibrate")
    return index, p, fn


def constants_jacobian(cs: CalibrationSet) -> tuple[dict[tuple[str, str, str], int], np.ndarray, np.ndarray]:
    """``(index, p, J)``: :func:`constants_map` with ``J = d constants / d p`` (rows in ``cs.names`` order),
    the Jacobian :func:`calibrate` propagates the covariance with (``cs.cov = J cov_p J^T``)."""
    index, p, fn = constants_map(cs)
    return index, p, jacobian(fn, p, rel=1e-7)
