"""Vacuum tare: ``I_y`` (equivalently ``omega_nf``), ``M_thetadot_f`` and the records' terms from runs
without aerodynamic load.

Each record gives, per unit ``theta_f`` at its ``s`` (physics.md section 4 with
``M_alpha = D = 0``)::

    s^2 I_y (1 + eps) + s^2 m x_cg W_r - M_theta_f_eff - s M_thetadot_f - B + K_m (1 + eps)
        - s (1 + eps) C_k = 0

a complex equation, two real ones, in the unknowns ``I_y``, ``M_thetadot_f``, the
parameters of the model terms the tare includes (:mod:`stingcal.effects`: the sting
damping ``beta``, the tip inertia ``J_t``, a channel lag, a friction moment...) and, for
a bench run with a magnetic damper, that run's damping ``C_k``.  The record's phasors,
``eps``, ``W_r`` and ``B`` come through :func:`stingcal.effects.records.evaluate`, the
same function the reduction and the finder use.  All records of one assembly are fitted
together by weighted least squares (weights from each record's demodulation covariance);
a chi-square test on per-record ``I_y`` says whether they give one ``I_y``.  The same
fit with ``sting="none"`` is what a rigid-sting reduction would have given.

Uncertainty: demodulation noise through the weighted fit, and the calibration
covariance through the Jacobian of the whole fit with respect to the bench
constants; the result's covariance is joint with the calibration constants, so
the reduction sees every correlation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import numpy as np
import scipy.optimize
import scipy.stats

from .calibration import CalibrationSet
from .constants import Constants
from .quantities import CONSTANT_FIELDS, RunContext
from .demod import ForcedDemod, FreeDemod, demod_record
from .effects import canonical_terms, effect, moves, record_parameters_of, version_for
from .effects.records import evaluate, needs_gains, record_info, tare_residual
from .errors import FitError, InputDataError, Problem
from .formats import ModelInfo, RunRecord
from .hashing import record_hash
from .numerics import jacobian
from .reduction import channel_means, default_sting_source, demod_vector  # noqa: F401  (re-exported)

__all__ = ["TareRecord", "TareFit", "fit_tare", "tare_from_records", "tare_campaign", "combine_constants",
           "calibration_constants", "default_sting_source", "default_tare_terms"]


@dataclass(frozen=True)
class TareRecord:
    """One record's part in a tare fit.

    ``I_y`` [slug-ft^2] and ``I_y_se`` are this record's own estimate with ``M_thetadot_f`` and the terms
    held at the joint values; ``damper_fit`` [ft-lb-s/rad] is the fitted damping of a bench damper run
    and ``damper_known`` the header's value.
    """

    run_id: str
    technique: str
    condition: str
    s: complex
    eps: complex
    I_y: float
    I_y_se: float
    damper_known: float | None
    damper_fit: float | None
    damper_se: float | None


@dataclass(frozen=True)
class TareFit:
    """Result of a tare fit.

    Attributes
    ----------
    sting_source : ``"measured"``, ``"calculated"`` or ``"none"``
    I_y, I_y_se : [slug-ft^2];  M_thetadot_f, M_thetadot_f_se : [ft-lb-s/rad];  omega_nf, omega_nf_se : [rad/s]
    J_t, J_t_se : [slug-ft^2] sting-tip rotary inertia when it was fitted (the ``sting_mode`` term), else None
    terms : the model terms of the tare (``sting_motion`` when the sting moves, then the fitted ones)
    params, params_se : the fitted terms' parameters by name (base units, see :mod:`stingcal.effects`)
    names, cov : joint covariance over the calibration constants, ``I_y``, ``M_thetadot_f`` and the
        terms' parameters
    chi2, dof, p_one_I_y : homogeneity of the per-record ``I_y`` (small p: the records do not give one ``I_y``)
    records : per-record results;  sources : ``(run_id, sha256)``
    rigid : the same fit with the sting taken as rigid (``None`` when this fit is the rigid one)
    """

    sting_source: str
    I_y: float
    I_y_se: float
    M_thetadot_f: float
    M_thetadot_f_se: float
    omega_nf: float
    omega_nf_se: float
    names: tuple[str, ...]
    values: np.ndarray
    cov: np.ndarray
    chi2: float
    dof: int
    p_one_I_y: float
    records: tuple[TareRecord, ...]
    sources: tuple[tuple[str, str], ...]
    J_t: float | None = None
    J_t_se: float | None = None
    rigid: "TareFit | None" = None
    terms: tuple[str, ...] = ()
    params: dict[str, float] = field(default_factory=dict)
    params_se: dict[str, float] = field(default_factory=dict)
    #: what the fit knows is wrong with its own model (a parameter fitted with the sign physics rules out)
    warnings: tuple[str, ...] = ()
    #: what it decided on its own (a default term left out, and why)
    notes: tuple[str, ...] = ()
    #: effective degrees of freedom of every quantity in ``names`` (infinite: demodulation noise only)
    param_dof: dict[str, float] = field(default_factory=dict)
    #: term parameters held at values estimated elsewhere (a diagnosis's), not fitted here
    given: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        """JSON-ready form with units in the keys."""
        def rec(r: TareRecord) -> dict:
            return {"run_id": r.run_id, "technique": r.technique, "condition": r.condition,
                    "frequency_rad_per_s": abs(r.s.imag), "decay_rate_per_s": r.s.real,
                    "I_y_slugft2": {"value": r.I_y, "stderr": r.I_y_se},
                    "eps_abs": abs(r.eps), "Gamma_deg": math.degrees(np.angle(r.eps)) if r.eps else 0.0,
                    "damper_known_ftlbs_per_rad": r.damper_known,
                    "damper_fit_ftlbs_per_rad": None if r.damper_fit is None else
                    {"value": r.damper_fit, "stderr": r.damper_se}}

        out = {"sting_source": self.sting_source,
               "omega_nf_rad_per_s": {"value": self.omega_nf, "stderr": self.omega_nf_se},
               "I_y_slugft2": {"value": self.I_y, "stderr": self.I_y_se},
               "M_thetadot_f_ftlbs_per_rad": {"value": self.M_thetadot_f, "stderr": self.M_thetadot_f_se},
               "J_t_slugft2": None if self.J_t is None else {"value": self.J_t, "stderr": self.J_t_se},
               "terms": list(self.terms),
               "parameters": self.parameters(),
               "one_I_y": {"consistent": self.one_I_y, "chi2": self.chi2, "dof": self.dof, "p_value": self.p_one_I_y},
               "warnings": list(self.warnings), "notes": list(self.notes),
               "records": [rec(r) for r in self.records],
               "sources": [{"run_id": a, "sha256": b} for a, b in self.sources]}
        if self.rigid is not None:
            out["rigid_sting"] = self.rigid.to_dict()
        return out

    def parameters(self) -> dict[str, dict[str, Any]]:
        """The fitted terms' parameters: ``{name: {"value", "stderr", "unit", "term"}}``."""
        out = {}
        for ref in self.terms:
            for p in record_parameters_of(ref):
                if p.name in self.params:
                    out[p.name] = {"value": self.params[p.name], "stderr": self.params_se[p.name], "unit": p.unit,
                                   "term": ref, **({"given": True} if p.name in self.given else {})}
        return out

    @property
    def one_I_y(self) -> bool:
        """True when the records are consistent with a single ``I_y`` at the 1 % level."""
        return self.dof == 0 or self.p_one_I_y > 0.01


# --------------------------------------------------------------------------- the equations
@dataclass(frozen=True)
class _Item:
    run_id: str
    technique: str
    condition: str
    dm: ForcedDemod | FreeDemod
    ctx: RunContext
    channels: tuple[str, ...]
    damper_known: float | None
    means_V: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class _Layout:
    """The fit's parameter vector: ``I_y``, ``M_thetadot_f``, the terms' parameters, one damping per damper."""

    params: tuple[str, ...]
    n_damp: int

    @property
    def head(self) -> int:
        return 2 + len(self.params)

    def constants(self, x: np.ndarray, c: Constants) -> tuple[Constants, dict[str, float]]:
        """The constants at ``x`` and the terms' parameter values."""
        p = {n: float(v) for n, v in zip(self.params, x[2:self.head])}
        return replace(c, I_y=float(x[0]), M_thetadot_f=float(x[1])).with_values(p), p

    def dampers(self, x: np.ndarray, items: list[_Item]) -> list[float]:
        C, j = [], self.head
        for it in items:
            if it.damper_known is not None:
                C.append(float(x[j]))
                j += 1
            else:
                C.append(0.0)
        return C


def _layout(terms: tuple[str, ...], items: list[_Item], exclude: tuple[str, ...] = ()) -> _Layout:
    names = tuple(p.name for t in terms for p in record_parameters_of(t) if p.name not in exclude)
    return _Layout(names, sum(it.damper_known is not None for it in items))


class _Problem:
    """The weighted tare problem over prepared records (phasor vectors fixed; constants may be nudged)."""

    def __init__(self, items: list[_Item], c: Constants, sting: str, terms: tuple[str, ...],
                 exclude: tuple[str, ...] = ()):
        self.items, self.c, self.sting = items, c, sting
        self.fit_terms = terms
        self.all_terms = canonical_terms(tuple(c.terms) + terms)
        self.lay = _layout(terms, items, exclude)
        self.xds, self.covs, self.infos = [], [], []
        gains = needs_gains(self.all_terms)
        for it in items:
            xd, cv = demod_vector(it.dm, list(it.channels))
            self.xds.append(xd)
            self.covs.append(cv)
            self.infos.append(record_info(it.dm, c.K_f, it.means_V, gains))
        self.L_inv: list[np.ndarray] | None = None

    def residual(self, k: int, xd: np.ndarray, cx: Constants, p: dict[str, float], C_k: float) -> tuple[complex, complex]:
        it = self.items[k]
        s = complex(xd[0], xd[1]) if it.technique == "free" else complex(0.0, xd[1])
        ph = {ch: complex(xd[2 + 2 * i], xd[3 + 2 * i]) for i, ch in enumerate(it.channels)}
        ev = evaluate(s, ph, cx, it.ctx, self.all_terms, {**cx.params, **p}, self.infos[k], self.sting)
        return tare_residual(ev, cx, C_k), ev.eps

    def whitened(self, x: np.ndarray, c: Constants | None = None) -> np.ndarray:
        cx, p = self.lay.constants(x, c or self.c)
        C = self.lay.dampers(x, self.items)
        out = []
        for k in range(len(self.items)):
            e, _ = self.residual(k, self.xds[k], cx, p, C[k])
            r = np.array([e.real, e.imag])
            out.append(self.L_inv[k] @ r if self.L_inv is not None else r)
        return np.concatenate(out)

    def solve(self, x0: np.ndarray, c: Constants | None = None) -> Any:
        return scipy.optimize.least_squares(lambda z: self.whitened(z, c), x0, x_scale="jac", method="lm",
                                            xtol=1e-14, ftol=1e-14)

    def whiten_at(self, x: np.ndarray) -> None:
        """Each record's two equations whitened by their covariance from the demodulation, at ``x``."""
        cx, p = self.lay.constants(x, self.c)
        C = self.lay.dampers(x, self.items)
        L = []
        for k, cv in enumerate(self.covs):
            def e_of(v: np.ndarray, k=k) -> np.ndarray:
                e, _ = self.residual(k, v, cx, p, C[k])
                return np.array([e.real, e.imag])
            Jd = jacobian(e_of, self.xds[k], floor=1e-9)
            S = Jd @ cv @ Jd.T + np.eye(2) * 1e-30
            L.append(np.linalg.inv(np.linalg.cholesky(S)))
        self.L_inv = L


def _needs_sting(ref: str) -> bool:
    return effect(ref).requires_sting(ref.partition(":")[2])


def _nudged(c: Constants, name: str, v: float) -> Constants:
    return c.with_values({name: v})


def default_tare_terms(items: list[Any], c: Constants, sting: str) -> tuple[str, ...]:
    """The terms a tare fits unless told: ``sting_mode`` (``J_t``, which no bench session measures) when the
    sting moves and the records span more than 10 % in frequency (``J_t`` scales ``eps`` by
    ``1/(1 + k J_t s^2)``, an ``s^4`` signature that records at two or more frequencies separate from
    ``I_y``'s ``s^2``)."""
    freqs = [abs(it.dm.omega if isinstance(it.dm, ForcedDemod) else it.dm.omega_d) for it in items]
    n_d = sum(getattr(it, "damper_known", None) is not None for it in items)
    if (sting != "none" and c.dtheta_s_dM != 0.0 and freqs and max(freqs) > 1.1 * min(freqs)
            and 2 * len(items) >= 4 + n_d):
        return ("sting_mode",)
    return ()


def _fit_default_tip_inertia(items: list[_Item], c: Constants, sting: str, sources: tuple, with_rigid: bool,
                             terms: tuple[str, ...]) -> TareFit:
    """The default tare with the tip inertia ``J_t``, unless the records cannot carry it.

    Left out (``J_t`` taken as 0, and said so in the fit's notes) when the records do not determine it,
    or when they put it below zero by more than its standard error: an inertia cannot be negative, and
    a poorly determined one that strays there moves the linearised uncertainty of everything else.  The
    finder can still add ``sting_mode`` when the records (and the free records' sting poles) ask for it.
    """
    try:
        tf = fit_tare(items, c, sting=sting, sources=sources, with_rigid=with_rigid, terms=terms)
    except FitError as exc:
        note = f"sting_mode left out: {exc}; J_t taken as 0"
    else:
        J, se = tf.params["J_t"], tf.params_se["J_t"]
        if J >= -se:
            return tf
        note = (f"sting_mode left out: the records put J_t at {J:.3g} +- {se:.2g} slug-ft^2, below zero; "
                "J_t taken as 0")
    tf = fit_tare(items, c, sting=sting, sources=sources, with_rigid=with_rigid,
                  terms=tuple(t for t in terms if t != "sting_mode"))
    return replace(tf, notes=tf.notes + (note,))


def fit_tare(items: list[_Item], constants: Constants, *, sting: str = "measured",
             sources: tuple[tuple[str, str], ...] = (), with_rigid: bool = True,
             fit_J_t: bool | None = None, terms: tuple[str, ...] | None = None,
             given: Mapping[str, float] | None = None, given_cov: np.ndarray | None = None) -> TareFit:
    """Fit ``I_y``, ``M_thetadot_f``, the terms' parameters and damper dampings to prepared records.

    Parameters
    ----------
    terms : records terms (tare-hosted :mod:`stingcal.effects` references) whose parameters are fitted;
        default :func:`default_tare_terms`.  ``sting_motion`` is the sting source and need not be listed.
    fit_J_t : force the ``sting_mode`` term on or off (kept for callers of the former interface)
    given, given_cov : term parameters estimated elsewhere, with their covariance (the sting of a rig
        without a sting bench, which a diagnosis fits from the records and the free records' sting
        poles): held at these values like the bench constants, their covariance carried the same way
    """
    if not items:
        raise FitError("no vacuum or bench records to fit a tare to")
    c = constants
    if given:
        g = tuple(given)
        G_cov = np.asarray(given_cov if given_cov is not None else np.zeros((len(g), len(g))), dtype=float)
        old = np.asarray(c.cov) if c.cov is not None else np.zeros((0, 0))
        cov = np.zeros((len(c.cov_names) + len(g),) * 2)
        cov[:old.shape[0], :old.shape[0]] = old
        cov[old.shape[0]:, old.shape[0]:] = G_cov
        c = replace(c.with_values(dict(given)), cov=cov, cov_names=tuple(c.cov_names) + g)
    if terms is None and fit_J_t is None:
        terms = default_tare_terms(items, c, sting)
        if "sting_mode" in terms:
            return _fit_default_tip_inertia(items, c, sting, sources, with_rigid, terms)
    elif terms is None:
        terms = default_tare_terms(items, c, sting)
    terms = tuple(t for t in terms if t != "sting_motion")
    if fit_J_t is not None:
        terms = tuple(t for t in terms if t != "sting_mode") + (("sting_mode",) if fit_J_t else ())
    bad = [t for t in terms if version_for(t) != "tare"]
    if bad:
        raise InputDataError(Problem("tare terms", ", ".join(bad), "bench-regression terms belong to the calibration "
                                     "(stingcal bench fit --with ...), not to the tare"))
    if sting == "none":  # a rigid sting: what acts through the sting's motion has nothing to act on
        terms = tuple(t for t in terms if not _needs_sting(t) and not moves((t,)))
    elif sting == "calculated":  # no sting bridge in the fit: its crosstalk and lag cannot show
        terms = tuple(t for t in terms if not t.endswith(":sting_V"))
    terms = canonical_terms(terms)
    pb = _Problem(items, c, sting, terms, exclude=tuple(given or ()))
    lay = pb.lay
    n_d = lay.n_damp
    if 2 * len(items) < lay.head + n_d:
        raise FitError(f"too few records for the tare: {len(items)} records give {2 * len(items)} equations for "
                       f"{lay.head + n_d} unknowns (I_y, M_thetadot_f, {len(lay.params)} term parameters, "
                       f"{n_d} damper dampings); add vacuum records at other frequencies")
    I0 = c.I_y if c.I_y > 0 else 0.3
    p0 = []
    for prm in (p for t in terms for p in record_parameters_of(t) if p.name in lay.params):
        known = prm.name in c.params or (prm.name in CONSTANT_FIELDS and not prm.fields and c.value(prm.name) != 0)
        p0.append(c.value(prm.name) if known else prm.start)
    x0 = np.concatenate([[I0, c.M_thetadot_f], p0, [it.damper_known for it in items if it.damper_known is not None]])
    x = pb.solve(x0).x
    pb.whiten_at(x)
    fit = pb.solve(x)
    x = fit.x
    A = fit.jac.T @ fit.jac
    if np.linalg.matrix_rank(A) < A.shape[0]:
        names_x = ["I_y", "M_thetadot_f", *lay.params] + [f"C_{it.run_id}" for it in items if it.damper_known is not None]
        norms = np.linalg.norm(fit.jac, axis=0)
        _, _, vt = np.linalg.svd(fit.jac / np.where(norms > 0, norms, 1.0), full_matrices=False)
        weak = names_x[int(np.argmax(np.abs(vt[-1])))]
        raise FitError(f"the tare records do not determine {weak} (terms {', '.join(terms) or 'none'}): "
                       "record at more frequencies, or drop the term")
    cov_d = np.linalg.inv(A)
    # calibration covariance: re-solve with each uncertain constant nudged
    cal_names = list(c.cov_names) if c.cov is not None else []
    full_names = c.names()
    full_c = c.full_cov()
    idx = [full_names.index(n) for n in cal_names]
    Jc = np.zeros((len(x), len(cal_names)))
    for j, name in enumerate(cal_names):
        v = c.value(name)
        h = 1e-6 * max(abs(v), 1e-12)
        xs = [pb.solve(x, _nudged(c, name, v + sgn * h)).x for sgn in (1, -1)]
        Jc[:, j] = (xs[0] - xs[1]) / (2 * h)
    C_cc = full_c[np.ix_(idx, idx)] if idx else np.zeros((0, 0))
    cov_x = cov_d + (Jc @ C_cc @ Jc.T if idx else 0.0)
    # effective degrees of freedom of each fitted quantity (Welch-Satterthwaite): the records' noise part
    # is known as well as the demodulation makes it, each bench constant's part as well as its regression
    nu_c = np.array([c.dof.get(n, math.inf) for n in cal_names])
    parts = (Jc**2) * np.diag(C_cc)[None, :] if idx else np.zeros((len(x), 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = (parts**2 / nu_c[None, :]).sum(axis=1) if idx else np.zeros(len(x))
        nu_x = np.where(denom > 0, np.diag(cov_x) ** 2 / np.where(denom > 0, denom, 1.0), math.inf)
    I_y, Mtd = float(x[0]), float(x[1])
    C = lay.dampers(x, items)
    cx, pfit = lay.constants(x, c)
    # joint covariance [calibration constants..., I_y, M_thetadot_f, term parameters...]
    k = len(cal_names)
    m = lay.head
    names = tuple(cal_names) + ("I_y", "M_thetadot_f") + lay.params
    values = np.array([c.value(n) for n in cal_names] + list(x[:m]))
    cov = np.zeros((k + m, k + m))
    if k:
        cov[:k, :k] = C_cc
        cov[:k, k:] = (Jc[:m] @ C_cc).T
        cov[k:, :k] = Jc[:m] @ C_cc
    cov[k:, k:] = cov_x[:m, :m]

    # per-record I_y with M_thetadot_f and the terms held at the joint values: homogeneity, with the
    # calibration covariance (a constant's error moves every record's I_y, differently at each frequency)
    def per_record(cc: Constants, pp: dict[str, float]) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        Is, Ise, zs = [], [], []
        for r_i, it in enumerate(items):
            has_d = it.damper_known is not None
            z0 = np.array([I_y] + ([C[r_i]] if has_d else []))

            def fun(z: np.ndarray, r_i=r_i, has_d=has_d) -> np.ndarray:
                e, _ = pb.residual(r_i, pb.xds[r_i], replace(cc, I_y=float(z[0])), pp, z[1] if has_d else 0.0)
                return pb.L_inv[r_i] @ np.array([e.real, e.imag])

            f = scipy.optimize.least_squares(fun, z0, method="lm", xtol=1e-14, ftol=1e-14)
            cz = np.linalg.inv(f.jac.T @ f.jac)
            Is.append(f.x[0])
            Ise.append(math.sqrt(cz[0, 0]))
            zs.append(f.x)
        return np.array(Is), np.array(Ise), zs

    Is, Ise, zs = per_record(cx, pfit)
    recs = []
    n_damp = 0
    for r_i, it in enumerate(items):
        has_d = it.damper_known is not None
        z = zs[r_i]
        _, eps = pb.residual(r_i, pb.xds[r_i], replace(cx, I_y=float(z[0])), pfit, z[1] if has_d else 0.0)
        xd = pb.xds[r_i]
        s = complex(xd[0], xd[1]) if it.technique == "free" else complex(0.0, xd[1])
        d_se = None
        if has_d:
            d_se = float(math.sqrt(cov_x[m + n_damp, m + n_damp]))
            n_damp += 1
        recs.append(TareRecord(run_id=it.run_id, technique=it.technique, condition=it.condition, s=s, eps=eps,
                               I_y=float(z[0]), I_y_se=float(Ise[r_i]), damper_known=it.damper_known,
                               damper_fit=float(C[r_i]) if has_d else None, damper_se=d_se))
    # covariance of the per-record I_y: demodulation (independent) + what they share (the constants,
    # M_thetadot_f and the terms' parameters), from the joint covariance
    shared = [n for n in names if n != "I_y"]
    sidx = [names.index(n) for n in shared]
    shared_cov = cov[np.ix_(sidx, sidx)]
    Jr = np.zeros((len(Is), len(shared)))
    for j, name in enumerate(shared):
        base = cx.value(name) if name != "M_thetadot_f" else Mtd
        if name in pfit:
            base = pfit[name]
        h = 1e-6 * max(abs(base), 1e-12)
        outs = []
        for sgn in (1, -1):
            if name in pfit:
                pp = {**pfit, name: base + sgn * h}
                outs.append(per_record(cx.with_values({name: base + sgn * h}), pp)[0])
            else:
                outs.append(per_record(_nudged(cx, name, base + sgn * h), pfit)[0])
        Jr[:, j] = (outs[0] - outs[1]) / (2 * h)
    S = np.diag(Ise**2) + Jr @ shared_cov @ Jr.T
    Si = np.linalg.inv(S)
    one = np.ones(len(Is))
    mean = float(one @ Si @ Is / (one @ Si @ one))
    dev = Is - mean
    chi2 = float(dev @ Si @ dev)
    dof = len(Is) - 1
    p = float(scipy.stats.chi2.sf(chi2, dof)) if dof > 0 else 1.0
    i_I = names.index("I_y")
    I_se = math.sqrt(cov[i_I, i_I])
    # omega_nf = sqrt(-M_theta_f / I_y), with M_theta_f's covariance when it is among the constants
    g = np.zeros(len(names))
    om = math.sqrt(-c.M_theta_f / I_y)
    g[i_I] = -0.5 * om / I_y
    if "M_theta_f" in names:
        g[names.index("M_theta_f")] = -0.5 * om / c.M_theta_f
    om_se = math.sqrt(float(g @ cov @ g))
    rigid = None
    if with_rigid and sting != "none":
        rigid = fit_tare(items, constants, sting="none", sources=sources, with_rigid=False,
                         terms=tuple(t for t in terms if not _needs_sting(t) and not moves((t,))))
    i_M = names.index("M_thetadot_f")
    se = {n: math.sqrt(max(cov[names.index(n), names.index(n)], 0.0)) for n in lay.params}
    J_fit = pfit.get("J_t") if "sting_mode" in terms else None
    # the sting moves when it is calibrated (the bench's compliance) or fitted from the records
    moving = sting != "none" and (c.dtheta_s_dM != 0.0 and not moves(terms))
    all_terms = (("sting_motion",) if moving else ()) + terms
    pfit = {**pfit, **dict(given or {})}
    for n in given or ():
        se[n] = c.stderr(n)
    warns = []
    for t in terms:
        for prm in record_parameters_of(t):
            if prm.sign and prm.sign * pfit[prm.name] < -2 * se[prm.name]:
                warns.append(f"{prm.name} ({t}) fitted at {pfit[prm.name]:.3g} +- {se[prm.name]:.2g} {prm.unit}, "
                             "a sign physics rules out: the records carry physics this tare leaves out "
                             "(run 'stingcal diagnose')")
    param_dof = {**{n: float(c.dof.get(n, math.inf)) for n in cal_names},
                 **{n: float(v) for n, v in zip(("I_y", "M_thetadot_f") + lay.params, nu_x[:m])}}
    return TareFit(sting_source=sting, I_y=I_y, I_y_se=I_se, M_thetadot_f=Mtd,
                   M_thetadot_f_se=math.sqrt(cov[i_M, i_M]), J_t=J_fit,
                   J_t_se=se.get("J_t") if J_fit is not None else None, omega_nf=om, omega_nf_se=om_se,
                   names=names, values=values, cov=cov, chi2=chi2, dof=dof, p_one_I_y=p, records=tuple(recs),
                   sources=sources, rigid=rigid, terms=all_terms, params=pfit, params_se=se, warnings=tuple(warns),
                   param_dof=param_dof, given=tuple(given or ()))


def calibration_constants(calset: CalibrationSet | Constants) -> Constants:
    """The bench constants as a :class:`Constants` (``I_y`` unknown yet: set to 0) with their covariance,
    including the calibration's terms and the parameters the records' model reads of them."""
    if isinstance(calset, Constants):
        return calset
    terms = tuple(getattr(calset, "terms", ()))
    rec_params = [p.name for t in terms for p in record_parameters_of(t) if p.name in calset.names]
    keep = [n for n in calset.names if n in CONSTANT_FIELDS] + rec_params
    idx = [calset.names.index(n) for n in keep]
    kw = {n: calset.value(n) for n in keep if n in CONSTANT_FIELDS}
    for need in ("K_b", "K_f", "M_theta_f"):
        if need not in kw:
            raise FitError(f"the calibration has no {need}: a tare needs beam, flexure_angle and "
                           "flexure_stiffness sessions")
    dof = {n: float(calset.dof[calset.names.index(n)]) for n in keep} if calset.dof else {}
    return Constants(I_y=0.0, **kw, terms=terms, params={n: calset.value(n) for n in rec_params},
                     cov=calset.cov[np.ix_(idx, idx)], cov_names=tuple(keep), dof=dof)


def tare_from_records(records: list[RunRecord], models: list[ModelInfo], calset: CalibrationSet | Constants, *,
                      plane: str = "pitch", sting: str = "measured", terms: tuple[str, ...] | None = None,
                      given: Mapping[str, float] | None = None, given_cov: np.ndarray | None = None) -> TareFit:
    """Demodulate vacuum and bench records and fit the tare with the bench constants.

    Parameters
    ----------
    records : the assembly's vacuum and bench (magnetic-damper) records; wind runs are refused
    models : the model (mass properties) of each record, as :meth:`Campaign.model_for` gives them
    calset : the bench calibration (or constants with their covariance)
    sting : how the sting motion is taken (``measured`` needs ``sting_V``)
    terms : records terms to fit (default :func:`default_tare_terms`)
    """
    c = calibration_constants(calset)
    items = []
    for rec, model in zip(records, models):
        h = rec.header
        if h.condition == "wind":
            raise FitError(f"run {h.run_id} is a wind run: a tare uses vacuum and bench runs only")
        dm = demod_record(rec.t_s, rec.channels, h.technique)
        chans = ("flexure_V",) + (("beam_V",) if h.technique == "forced" else ()) + (
            ("sting_V",) if sting == "measured" else ())
        if sting == "measured" and "sting_V" not in rec.channels:
            raise FitError(f"run {h.run_id} has no sting_V: use sting='calculated' or 'none'")
        ctx = RunContext.from_record(rec, model, plane)
        damper = h.damper_ftlbs_per_rad if h.condition == "bench" else None
        if h.condition == "bench" and damper is None:
            damper = 0.0
        items.append(_Item(h.run_id, h.technique, h.condition, dm, ctx, chans, damper, channel_means(rec)))
    sources = tuple((r.header.run_id, record_hash(r)) for r in records)
    return fit_tare(items, c, sting=sting, sources=sources, terms=terms, given=given, given_cov=given_cov)


def combine_constants(calset: CalibrationSet | Constants, tare: TareFit) -> Constants:
    """Calibration and tare constants in one :class:`Constants` with their joint covariance and terms."""
    c = calibration_constants(calset)
    terms = canonical_terms(tuple(c.terms) + tuple(tare.terms))
    return replace(c, I_y=tare.I_y, M_thetadot_f=tare.M_thetadot_f, terms=terms, cov=tare.cov,
                   cov_names=tare.names, dof={**c.dof, **tare.param_dof}).with_values(tare.params)


def tare_campaign(campaign, calset: CalibrationSet | Constants, sting: str | None = None,
                  terms: tuple[str, ...] | None = None) -> TareFit:
    """Tare from every vacuum and bench record of a campaign (one assembly)."""
    recs = [r for r in campaign.runs if r.header.condition in ("vacuum", "bench")]
    if not recs:
        raise FitError(f"{campaign.root}: no vacuum or bench runs to fit a tare to")
    if campaign.rig is None:
        raise FitError(f"{campaign.root}: no rig.json")
    if sting is None:
        srcs = {default_sting_source(campaign.rig.sting_gage_instrumented, r) for r in recs}
        sting = "measured" if srcs == {"measured"} else "calculated"
    return tare_from_records(recs, [campaign.model_for(r) for r in recs], calset, plane=campaign.rig.plane,
                             sting=sting, terms=terms)
