"""The records scope's model: the tare equation of one assembly's vacuum and bench records, whitened by
each record's demodulation covariance, with the parameters a hypothesis adds, and its fit."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from types import SimpleNamespace
from typing import Any

import numpy as np
import scipy.optimize
import scipy.stats

from ..calibration import calibrate
from ..constants import CONSTANT_FIELDS, Constants
from ..demod import FreeDemod, demod_forced, demod_free
from ..effects import EFFECTS, effect, field_values, moves, record_parameters_of, split_ref
from ..effects.base import RecordInfo
from ..effects.records import acting_terms, evaluate, record_info, takes_arrays, tare_residual
from ..errors import FitError, RankDeficientError, StingcalError
from ..formats import Campaign
from ..numerics import jacobian
from ..reduction import RunContext, channel_means, demod_vector
from ..tare import calibration_constants
from .results import _bench_refs
from .records_stack import _batch_jacobian, _phasors, _tare_rows_stacked
from .sting_pole import _sting_pole_residual, _sting_pole_residual_many, _sting_poles_many  # noqa: F401 - the tests


# --------------------------------------------------------------------------- records scope
@dataclass(frozen=True)
class _Rec:
    run_id: str
    technique: str
    dm: Any
    ctx: RunContext
    channels: tuple[str, ...]
    xd: np.ndarray
    cov: np.ndarray
    damper: float | None
    #: the describing-function gains and channel means the terms read
    info: RecordInfo
    sting_pole: complex | None = None
    sting_L: np.ndarray | None = None
    t_rec: float = 0.0  # recorded time [POSIX s]
    record: Any = None  # the record itself (for the signature of an unexplained residual)
    #: a generic stiffness [ft-lb/rad] and damping [ft-lb-s/rad] added to this record's model (the
    #: unexplained residual's proposals are differentiated through them)
    dK: float = 0.0
    dC: float = 0.0


def _own(e: str) -> list[tuple[str, str]]:
    """(name, unit) of the parameters a records term adds to the fit."""
    return [(p.name, p.unit) for p in record_parameters_of(e)]


def _own_columns(fit: Any, e: str, items: list[Any], cal_names: tuple[str, ...]) -> list[tuple[int, str, str]]:
    """(column in ``fit``'s parameter vector, name, unit) of each parameter of the term ``e`` that ``fit`` holds."""
    names = [n for n, _, _ in _layout(fit.effects, items, cal_names, fit.sting_rows)]
    return [(names.index(n), n, u) for n, u in _own(e) if n in names]


def _own_values(fit: Any, e: str, items: list[Any], cal_names: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """The term ``e``'s parameters in ``fit``: value and standard error in the parameter's unit, and the unit."""
    return {n: {"value": float(fit.x[i]), "stderr": float(math.sqrt(max(fit.cov[i, i], 0.0))), "unit": u}
            for i, n, u in _own_columns(fit, e, items, cal_names)}


def _record_items(campaign: Campaign, c: Constants, like: list[_Rec] | None = None) -> list[_Rec]:
    """The vacuum and bench records as tare-equation items; ``like`` (items of a twin campaign) fixes
    each record's fitted span to the twin's."""
    items = []
    spans = {it.run_id: it.dm for it in like} if like else {}
    for r in campaign.runs:
        h = r.header
        if h.condition not in ("vacuum", "bench"):
            continue
        ref = spans.get(h.run_id)
        if h.technique == "forced":
            dm = demod_forced(r.t_s, r.channels, t_start=ref.t_start if ref is not None else None)
        else:
            dm = demod_free(r.t_s, r.channels, span=ref.t_span if ref is not None else None)
        chans = tuple(ch for ch in ("flexure_V", "beam_V", "sting_V") if ch in dm.phasors
                      and (ch != "beam_V" or h.technique == "forced"))
        xd, cov = demod_vector(dm, list(chans))
        damper = (h.damper_ftlbs_per_rad or 0.0) if h.condition == "bench" else None
        pole, L = None, None
        if isinstance(dm, FreeDemod) and dm.sting_mode is not None and dm.sting_cov is not None:
            pole = complex(*dm.sting_mode)
            L = np.linalg.inv(np.linalg.cholesky(dm.sting_cov + np.eye(2) * 1e-30))
        t_rec = h.recorded_at.timestamp()
        info = record_info(dm, c.K_f, channel_means(r), t_record_s=t_rec, t_stiffness_s=c.t_stiffness_s)
        items.append(_Rec(h.run_id, h.technique, dm, RunContext.from_record(r, campaign.model_for(r),
                                                                            campaign.rig.plane),
                          chans, xd, cov, damper, info, pole, L, t_rec, r))
    return items


def _layout(effects: tuple[str, ...], items: list[_Rec], cal: tuple[str, ...] = (), sting_rows: bool = False
            ) -> list[tuple[str, str, float]]:
    """Parameter vector layout: I_y, M_thetadot_f, one damping per damper run, the calibration constants
    (free within their bench covariance), the sting-tip mass when sting-mode poles are fitted, then the
    effects'."""
    lay = [("I_y", "slug-ft^2", 0.3), ("M_thetadot_f", "ft-lb-s/rad", 0.0)]
    if sting_rows and not any(n == "m_t" for e in effects for n, _ in _own(e)):
        lay.append(("m_t", "slug", 0.3))
    lay += [(f"C_{it.run_id}", "ft-lb-s/rad", it.damper) for it in items if it.damper is not None]
    lay += [(f"cal:{n}", "", None) for n in cal]
    for e in effects:
        lay += [(p.name, p.unit, p.start) for p in record_parameters_of(e)]
    return lay


#: each constants set's fields as a dict, by identity (the set is kept, so its id is not reused)
_FIELDS: dict[int, tuple[Constants, dict[str, Any]]] = {}


def _fields_of(c: Any) -> dict[str, Any]:
    """``{field: getattr(c, field)}`` over the constants' fields, cached for a :class:`Constants`."""
    if not isinstance(c, Constants):
        return {n: getattr(c, n) for n in CONSTANT_FIELDS}
    hit = _FIELDS.get(id(c))
    if hit is None or hit[0] is not c:
        if len(_FIELDS) > 64:
            _FIELDS.clear()
        hit = _FIELDS[id(c)] = (c, {n: getattr(c, n) for n in CONSTANT_FIELDS})
    return hit[1]


def _light(c: Any, cal: dict[str, float], **kw: float) -> Any:
    """A cheap stand-in for ``dataclasses.replace(constants, ...)`` in the fit's inner loop."""
    v = dict(_fields_of(c))
    v.update({n: x for n, x in cal.items() if n in CONSTANT_FIELDS})
    v.update(kw)
    ns = SimpleNamespace(**v)
    g = (-v["dz_dF"], -v["dz_dM"], v["dtheta_s_dF"], v["dtheta_s_dM"])
    # Constants.G, for the sting pole of one parameter vector (a matrix of them: _sting_pole_residual_many)
    ns.G = (np.array([[g[0], g[1]], [g[2], g[3]]])
            if all(not isinstance(a, np.ndarray) or a.ndim == 0 for a in g) else None)
    return ns


def _state(x: np.ndarray, lay: list[tuple[str, str, Any]], c: Constants, effects: tuple[str, ...]
           ) -> tuple[dict[str, float], Any, tuple[str, ...], dict[str, float]]:
    """The fit's parameters by name, the constants they make, every term applied (the calibration's and
    the fit's) and the parameter values the terms read."""
    # one vector: its entries as Python floats; a matrix: its rows, one array per parameter
    vals = np.asarray(x, dtype=float).tolist() if np.ndim(x) == 1 else list(x)
    p = dict(zip([name for name, _, _ in lay], vals))
    cal = {n[4:]: v for n, v in p.items() if n.startswith("cal:")}
    own = {n: v for n, v in p.items() if not n.startswith(("cal:", "C_")) and n not in ("I_y", "M_thetadot_f")}
    fields, _ = field_values(own)
    cc = _light(c, cal, I_y=p["I_y"], M_thetadot_f=p["M_thetadot_f"],
                **{"sting_beta": 0.0, "J_t": 0.0, **fields})
    terms = tuple(c.terms) + tuple(e for e in effects if e not in c.terms)
    pp = {**c.params, **{n: v for n, v in cal.items() if n not in CONSTANT_FIELDS}, **p}
    return p, cc, terms, pp


@dataclass(frozen=True)
class _Prior:
    """The bench constants as a prior: names, values and the inverse Cholesky factor of their covariance."""

    names: tuple[str, ...]
    c0: np.ndarray
    L_inv: np.ndarray
    sd: np.ndarray = field(default_factory=lambda: np.zeros(0))


def _prior(c: Constants) -> _Prior:
    if c.cov is None or not c.cov_names:
        return _Prior((), np.zeros(0), np.zeros((0, 0)))
    names = tuple(c.cov_names)
    cov = np.asarray(c.cov)
    d = np.sqrt(np.diag(cov))
    keep = [i for i, v in enumerate(d) if v > 0]
    names = tuple(names[i] for i in keep)
    cov = cov[np.ix_(keep, keep)]
    L = np.linalg.cholesky(cov + np.eye(len(keep)) * 1e-30 * np.max(np.diag(cov)))
    return _Prior(names, np.array([c.value(n) for n in names]), np.linalg.inv(L), np.sqrt(np.diag(cov)))


_PRIORS: dict[tuple, _Prior] = {}


def _prior_of(c: Constants) -> _Prior:
    """The prior of a constants set, cached by content (an id() key goes stale when objects are freed)."""
    key = (tuple(c.cov_names), tuple(c.value(n) for n in c.cov_names),
           None if c.cov is None else np.asarray(c.cov).tobytes())
    if key not in _PRIORS:
        if len(_PRIORS) > 64:
            _PRIORS.clear()
        _PRIORS[key] = _prior(c)
    return _PRIORS[key]


def _residuals(x: np.ndarray, items: list[_Rec], c: Constants, effects: tuple[str, ...], sting_src: str,
               whiten: list[np.ndarray] | None, with_prior: bool = True, sting_rows: bool = False,
               emit_sting: bool | None = None) -> np.ndarray:
    """Whitened tare-equation residuals of ``items`` (then sting-pole rows, then the calibration prior).

    ``x`` is one parameter vector, or a matrix whose columns are parameter vectors (the finite-difference
    Jacobian's, :func:`_batch_jacobian`: only for terms whose hooks take arrays,
    :func:`stingcal.effects.records.takes_arrays`); a matrix gives a residual column per column.
    ``sting_rows`` sets the parameter layout (the tip-mass nuisance); ``emit_sting`` whether the sting-pole
    rows are returned (default: as ``sting_rows``).
    """
    emit = sting_rows if emit_sting is None else emit_sting
    pr = _prior_of(c)
    lay = _layout(effects, items, pr.names, sting_rows)
    p, cc, terms, pp = _state(x, lay, c, effects)
    cal = {n: p[f"cal:{n}"] for n in pr.names}
    src = _source(sting_src, effects)
    # the terms whose hooks act (the others' hooks add nothing: leaving them out changes no digit)
    terms = _acting(terms)
    out: list[np.ndarray] = []
    if np.ndim(x) == 2 and not any(it.dK or it.dC for it in items):
        # a matrix reaches here only with terms whose hooks take arrays (takes_arrays): stack the records
        out += _tare_rows_stacked(items, cc, terms, pp, p, src, whiten, np.shape(x)[1])
    for k, it in enumerate(items if not out else ()):
        s, ph = _phasors(it)
        ck = cc if not (it.dK or it.dC) else _light(cc, {}, M_theta_f=cc.M_theta_f + it.dK,
                                                   M_thetadot_f=cc.M_thetadot_f + it.dC)
        ev = evaluate(s, ph, ck, it.ctx, terms, pp, it.info, src)
        e = tare_residual(ev, ck, p[f"C_{it.run_id}"] if it.damper is not None else 0.0)
        r = np.array([e.real, e.imag])
        out.append(whiten[k] @ r if whiten is not None else r)
    if emit:
        pairs = [(it, cc if not (it.dK or it.dC) else _light(cc, {}, M_theta_f=cc.M_theta_f + it.dK,
                                                              M_thetadot_f=cc.M_thetadot_f + it.dC))
                 for it in items if it.sting_pole is not None]
        if np.ndim(x) == 1:
            out += [it.sting_L @ _sting_pole_residual(it, ck, p, terms, pp) for it, ck in pairs]
        elif pairs:  # every free record's Newton root at once
            out += [it.sting_L @ r for (it, _), r in zip(pairs, _sting_poles_many(pairs, p, terms, pp))]
    if with_prior and pr.names:
        d = np.array([cal[n] for n in pr.names]) - (pr.c0 if np.ndim(x) == 1 else pr.c0[:, None])
        out.append(pr.L_inv @ d)
    return np.concatenate(out)


@functools.lru_cache(maxsize=256)
def _acting(terms: tuple[str, ...]) -> tuple[str, ...]:
    return acting_terms(terms)


@dataclass
class _RecFit:
    effects: tuple[str, ...]
    x: np.ndarray
    cov: np.ndarray
    rss: float
    n: int
    k: int
    per_record: np.ndarray
    sting_rows: bool = False
    r: np.ndarray | None = None  # the whitened residual: records' rows, sting-pole rows, prior rows
    jac: np.ndarray | None = None  # its Jacobian in the parameters' own units
    params: dict[str, float] = field(default_factory=dict)


def _whitening(items: list[_Rec], c: Constants, effects: tuple[str, ...], sting_src: str, x: np.ndarray,
               sting_rows: bool = False) -> list[np.ndarray]:
    """Per record, the inverse Cholesky factor of its two equations' covariance from the demodulation."""
    W = []
    for k, it in enumerate(items):
        J = jacobian(lambda v, k=k: _one(x, items, k, v, c, effects, sting_src, sting_rows), it.xd, floor=1e-9)
        S = J @ it.cov @ J.T + np.eye(2) * 1e-30
        W.append(np.linalg.inv(np.linalg.cholesky(S)))
    return W


def _one(x: np.ndarray, items: list[_Rec], k: int, xd: np.ndarray, c: Constants, effects: tuple[str, ...],
         sting_src: str, sting_rows: bool = False) -> np.ndarray:
    """Residual of record k alone with its demodulation vector replaced (for the whitening Jacobian)."""
    lay = _layout(effects, items, _prior_of(c).names, sting_rows)
    sub = [replace(items[k], xd=xd)]
    # keep the parameter layout of the full problem: damper parameters of other runs are carried along
    names = [n for n, _, _ in lay]
    keep_damp = {f"C_{items[k].run_id}"} if items[k].damper is not None else set()
    xs = np.array([v for n, v in zip(names, x) if not n.startswith("C_") or n in keep_damp])
    return _residuals(xs, sub, c, effects, sting_src, None, with_prior=False, sting_rows=sting_rows,
                      emit_sting=False)


def _initial_tip_mass(items: list[_Rec], c: Constants, x0: np.ndarray, names: list[str],
                      effects: tuple[str, ...] = ()) -> float:
    """Sting-tip mass [slug] that puts the modelled sting mode at the measured one (a grid search): a start
    from which Newton's method on the sting pole follows the right root."""
    lay = [(n, "", None) for n in names]
    p, cc, terms, pp = _state(x0, lay, c, effects)
    free = [it for it in items if it.sting_pole is not None]
    if not free:
        return 0.3
    best, best_m = math.inf, 0.3
    for m_t in np.geomspace(0.005, 5.0, 40):
        q = {**p, "m_t": float(m_t)}
        err = sum(abs(_sting_pole_residual(it, cc, q, terms, pp)[1]) for it in free)
        if err < best:
            best, best_m = err, float(m_t)
    return best_m


def _physical_sting(p: dict[str, float]) -> bool:
    """A sting the records' fit may stop at: a positive definite compliance, a tip mass and inertia that are
    not negative (the tip inertia within rounding of zero)."""
    g11, g12, g22 = p.get("sting_G11", 1.0), p.get("sting_G12", 0.0), p.get("sting_G22", 1.0)
    return g11 > 0 and g22 > 0 and g11 * g22 > g12 * g12 and p.get("m_t", 0.0) >= 0 and p.get("J_t", 0.0) > -1e-6


#: typical sizes of the fit's own parameters: the records' fit runs in these units (and in each term
#: parameter's ``Parameter.typical``), so that scipy's finite-difference step (absolute below 1)
#: resolves each parameter
_TYPICAL = {"I_y": 0.3, "M_thetadot_f": 0.05, "m_t": 0.3}


def _param_info() -> dict[str, Any]:
    out = {}
    for e in EFFECTS.values():
        for w in (e.wheres or ("",)):
            for prm in e.record_parameters(w):
                out[prm.name] = prm
    return out


_PARAMS = _param_info()


def _typical(name: str) -> float:
    if name.startswith("C_"):
        return 0.3
    if name in _PARAMS:
        return _PARAMS[name].typical
    return _TYPICAL.get(name, 1.0)
def _start_vector(lay: list[tuple[str, str, float]], c: Constants, start: dict[str, float] | None) -> np.ndarray:
    """Initial parameters: the tare's I_y and M_thetadot_f, the bench constants, the layout's values,
    then ``start``'s named values."""
    x0 = np.array([v if v is not None else 0.0 for _, _, v in lay], dtype=float)
    x0[0] = c.I_y if c.I_y > 0 else 0.3
    x0[1] = c.M_thetadot_f
    for i, (n, _, _) in enumerate(lay):
        if n.startswith("cal:"):
            x0[i] = c.value(n[4:])
        if start and n in start:
            x0[i] = start[n]
    return x0


def _fit_records(items: list[_Rec], c: Constants, effects: tuple[str, ...], sting_src: str,
                 whiten: list[np.ndarray], sting_rows: bool = False, start: dict[str, float] | None = None,
                 max_nfev: int = 1500, explore: bool = True, restarts: bool = True) -> _RecFit:
    """Least-squares fit of the records' tare equations with ``effects``; ``start`` warm-starts named parameters.

    A sting fitted from the records alone restarts at other compliances when the fit stays above the noise
    (residual over 4 per degree of freedom) and, with ``explore``, when it ends where no sting is; callers
    pass ``explore=False`` for fits warm-started from a model on the same rows whose own restarts found no
    physical sting (an extension of it, or it on fewer records, searches the same valley from the same
    starts: in the slowest case 52 of 52 such restarts ended unphysical, each up to its evaluation limit).
    ``restarts=False`` keeps the fit from ``start`` alone: the leave-one-out folds, warm-started from the fit
    to every record whose own restarts chose the valley's basin (a fold's restarts from the same cold starts
    search that valley again, each to its evaluation limit, when the model lacks an effect and its residual
    stays above 4 per degree of freedom for that reason).

    The fit runs in units of each parameter's typical size (a calibration constant's: its bench
    standard deviation).  In raw units scipy's finite-difference step, absolute below 1, is 2 % of a
    sting compliance ``dz/dF`` of 7e-7 ft/lb: the Jacobian was wrong and the fit stalled at its
    evaluation limit.
    """
    pr = _prior_of(c)
    lay = _layout(effects, items, pr.names, sting_rows)
    names = [n for n, _, _ in lay]
    x0 = _start_vector(lay, c, start)
    if sting_rows and not (start and "m_t" in start):
        x0[names.index("m_t")] = _initial_tip_mass(items, c, x0, names, effects)
    sd = dict(zip(pr.names, pr.sd))
    scale = np.array([sd[n[4:]] if n.startswith("cal:") and sd.get(n[4:], 0) > 0
                      else max(abs(v), _typical(n)) for n, v in zip(names, x0)])

    def fun(z: np.ndarray) -> np.ndarray:
        return _residuals(scale * z, items, c, effects, sting_src, whiten, sting_rows=sting_rows)

    # terms whose hooks take arrays take a matrix of parameter vectors: the Jacobian's columns in one
    # evaluation (a fit with a term whose hooks take numbers differences one column at a time)
    batch = takes_arrays(tuple(c.terms) + tuple(effects))
    jac = (lambda z: _batch_jacobian(lambda Z: _residuals(scale[:, None] * Z, items, c, effects, sting_src,
                                                          whiten, sting_rows=sting_rows), z)) if batch else "2-point"

    def solve(z0: np.ndarray):
        return scipy.optimize.least_squares(fun, z0, jac=jac, x_scale="jac", method="lm", xtol=1e-12,
                                            ftol=1e-12, max_nfev=max_nfev)

    fit = solve(x0 / scale)
    dof = max(len(fit.fun) - len(x0), 1)
    if restarts and start and float(fit.fun @ fit.fun) / dof > 4.0:
        # a warm start can sit in a local minimum: try the cold start too and keep the better fit
        cold = _start_vector(lay, c, None)
        if sting_rows:
            cold[names.index("m_t")] = _initial_tip_mass(items, c, cold, names, effects)
        fit2 = solve(cold / scale)
        if float(fit2.fun @ fit2.fun) < float(fit.fun @ fit.fun):
            fit = fit2
    if restarts and "sting_motion:records" in effects and (float(fit.fun @ fit.fun) / dof > 4.0
                                              or explore and not _physical_sting(dict(zip(names, scale * fit.x)))):
        # a sting fitted from the records alone: the tare equations leave a valley of (compliance, tip
        # mass, tip inertia) that the sting poles cut; from a point in the wrong part of it the fit stays
        # there (residual 400 times the noise), or ends where no sting is (a negative tip mass).  Start
        # again at compliances of other sizes and keep the best fit of a physical sting.
        best = fit if _physical_sting(dict(zip(names, scale * fit.x))) else None
        for factor in (0.3, 0.6, 1.5, 3.0):
            z = _start_vector(lay, c, None)
            for i, n in enumerate(names):
                if n.startswith("sting_G"):
                    z[i] *= factor
                elif n == "J_t":
                    z[i] = 0.01
            if "m_t" in names:
                z[names.index("m_t")] = _initial_tip_mass(items, c, z, names, effects) if sting_rows else 0.3
            fit2 = solve(z / scale)
            if _physical_sting(dict(zip(names, scale * fit2.x))) and (
                    best is None or float(fit2.fun @ fit2.fun) < float(best.fun @ best.fun)):
                best = fit2
        fit = best if best is not None else fit
    r = fit.fun
    x = scale * fit.x
    n, k = len(r), len(x0)
    J = fit.jac / scale  # d r / d x
    try:
        cov = np.linalg.inv(J.T @ J) * max(float(r @ r) / max(n - k, 1), 1.0)
    except np.linalg.LinAlgError:
        cov = np.full((k, k), np.inf)
    n_cal = len(pr.names)
    per = (r[: 2 * len(items)].reshape(-1, 2) ** 2).sum(axis=1)
    # the prior rows and the calibration parameters cancel in the degrees of freedom
    return _RecFit(effects, x, cov, float(r @ r), n - n_cal, k - n_cal, per, sting_rows, r=r, jac=J, params=
                   {name: float(v) for name, v in zip(names, x)})


def _weighted_fit(items: list[_Rec], c: Constants, effects: tuple[str, ...], sting_src: str, rows: bool
                  ) -> tuple[_RecFit, list[np.ndarray]]:
    """Fit with unit weights, whiten the equations at that solution and refit (the finder's first step).

    With the sting-pole rows the fit starts from the one without them: from the tare's ``I_y`` (or a
    guess) the tip mass that puts the modelled sting mode on the measured one can be far off, and the
    fit then stalls in a local minimum (residual 1e8 times the noise on clean cases).
    """
    unit = [np.eye(2)] * len(items)
    start = _fit_records(items, c, effects, sting_src, unit, False).params if rows else None
    b0 = _fit_records(items, c, effects, sting_src, unit, rows, start)
    W = _whitening(items, c, effects, sting_src, b0.x, rows)
    return _fit_records(items, c, effects, sting_src, W, rows, b0.params), W


def records_misfit(campaign: Campaign, noise_free: Campaign, effects: tuple[str, ...],
                   bench_effects: tuple[str, ...] = (), sting_rows: bool | None = None) -> dict[str, float]:
    """What the records' fit with ``effects`` leaves of the *signal*: the same fit on the noise-free twin.

    ``noise_free`` is the same campaign simulated without noise.  It is fitted with the weights, the
    calibration covariance and the fitted spans of ``campaign``, so its residual is the part of the
    physics the model does not reproduce, in the same whitened units (1 = the records' noise).  Over
    noise realisations the residual RMS of ``campaign``'s fit then averages
    ``expected_ratio = sqrt(1 + rss_misfit / dof)`` times its noise floor.
    """
    c = _constants(campaign, set(bench_effects))
    c0 = _constants(noise_free, set(bench_effects))
    if c is None or c0 is None or campaign.rig is None:
        raise StingcalError("records_misfit needs bench sessions and a rig file")
    src = _sting_source(campaign, c)
    rows = moves(effects) if sting_rows is None else sting_rows
    items = _record_items(campaign, c)
    f, _ = _weighted_fit(items, c, tuple(effects), src, rows)
    W = _whitening(items, c, f.effects, src, f.x, rows)
    f = _fit_records(items, c, f.effects, src, W, rows, f.params)
    # the true constants with the campaign's calibration uncertainty; each record's span and pole weights
    c0 = replace(c0, cov=c.cov, cov_names=c.cov_names)
    clean = [replace(b, sting_pole=b.sting_pole if a.sting_pole is not None else None, sting_L=a.sting_L)
             for a, b in zip(items, _record_items(noise_free, c0, like=items))]
    f0 = _fit_records(clean, c0, f.effects, src, W, rows, f.params)
    dof = max(f.n - f.k, 1)
    return {"rss_misfit": f0.rss, "rss": f.rss, "dof": float(dof),
            "expected_ratio": math.sqrt(1 + f0.rss / dof), "rms_per_dof": math.sqrt(f.rss / dof)}


def _needs_sting(e: str) -> bool:
    return effect(e).requires_sting(split_ref(e)[1])


def _redundant(e: str, effects: tuple[str, ...]) -> bool:
    """A candidate whose parameters a term in the model already fits (the tip inertia of
    ``sting_motion:records``)."""
    have = {n for f in effects for n, _ in _own(f)}
    return bool(_own(e)) and all(n in have for n, _ in _own(e))


def _sting_calibrated(c: Constants) -> bool:
    """Whether a bench session measured the sting (its deflection constants are in the calibration)."""
    return c.dtheta_s_dM != 0.0 and "dtheta_s_dM" in c.cov_names


def _sting_source(campaign: Campaign, c: Constants) -> str:
    """``measured`` with a sting gage whose bridge the bench calibrated, else ``calculated``."""
    gage = campaign.rig is not None and campaign.rig.sting_gage_instrumented
    return "measured" if gage and c.d != 0 and _sting_calibrated(c) else "calculated"


def _source(sting_src: str, effects: tuple[str, ...]) -> str:
    """The sting ratios a fit with ``effects`` uses: none unless the sting moves; the calculated form when
    its compliance comes from the records."""
    if not moves(effects):
        return "none"
    return "calculated" if "sting_motion:records" in effects else sting_src


def _constants(campaign: Campaign, baseline: set[str]) -> Constants | None:
    """Bench constants with the baseline's physics (for the records scope)."""
    if not campaign.bench:
        return None
    try:
        cs = calibrate(campaign.bench, terms=_bench_refs(baseline))
    except (FitError, RankDeficientError):
        return None
    return calibration_constants(cs)
