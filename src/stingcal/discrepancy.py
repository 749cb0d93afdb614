"""Missing-physics finder: locate where a campaign's model and its recordings disagree, name the physics
left out, add it, refit, and show the improvement.

Two scopes, each a nested-model test against the physics assumed present (the *baseline*):

* **Bench sessions.** The session kind's regression (statsmodels OLS, :mod:`stingcal.calibration`) is
  extended by the terms a hypothesis adds (a quadratic term for bridge nonlinearity, an unload offset
  for hysteresis, time for zero drift, the load couplings for load-dependent stiffness and crosstalk)
  and compared by an F test.
* **Oscillation records.** The vacuum and bench records of one assembly obey the tare equation
  (physics.md section 4 with no aerodynamic load), two real equations per record, whitened by each
  record's demodulation covariance.  A hypothesis adds parameters to that equation (sting motion,
  an undeclared unbalance, a pendulum stiffness, a channel delay, sting-bridge crosstalk, sting
  damping, sting-tip inertia, dry friction); the fit's residual sum of squares before and after gives
  an F test that does not depend on the noise level being right.  A 2nd-harmonic test on each
  record channel catches a bridge nonlinearity in the records.

Deciding: forward selection, one effect at a time, the best candidate accepted only when its p value
beats a Bonferroni bound over all candidates of the step (false alarms controlled across candidates),
when it still improves the records or points held out of its fit (leave-one-out), and when its size is
stable across them; a significant but unstable term is reported as *unresolved*.  When the residual
stays above the noise and no candidate explains it, an *unexplained mismatch* is reported with where
it is largest: never a forced guess.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import scipy.optimize
import scipy.stats

from .calibration import check_design, fit_regression, models_for_terms
from .constants import CONSTANT_FIELDS, Constants
from .demod import FreeDemod, demod_forced, demod_free
from .effects import EFFECTS, effect, field_values, moves, record_parameters_of, split_ref, version_for
from .effects.base import RecordInfo
from .effects.bridges import CHANNEL_KIND, KIND_PRIMARY, KIND_RESPONSE
from .effects.channel import DELAY_CHANNELS
from .effects.records import evaluate, mechanics, record_info, tare_residual
from .errors import FitError, InputDataError, RankDeficientError, StingcalError
from .formats import Campaign
from .numerics import jacobian
from .reduction import RunContext, channel_means, demod_vector
from .unexplained import (RecordCovariates, bench_proposal, group_of, harmonic_orders, propose, record_library,
                          records_signature)

__all__ = ["CATALOGUE", "Finding", "Diagnosis", "diagnose_campaign", "records_misfit", "oracle_strength"]

#: the effects the finder can name (one definition each, in :mod:`stingcal.effects`)
CATALOGUE = EFFECTS
#: bench-regression effects, in the order a session's candidates are tried
_BENCH_EFFECTS = ("bridge_nonlinearity", "hysteresis", "zero_drift", "bridge_crosstalk", "load_dependent_stiffness")
#: records effects that take no qualifier, in the order a step's candidates are tried
_RECORD_EFFECTS = ("sting_motion", "unbalance", "gravity_pendulum", "dry_friction", "amplitude_damping",
                   "sting_damping", "sting_mode")


def _covered(baseline: set[str], eff: str, where: str = "") -> bool:
    """Whether the baseline already holds ``eff`` (unqualified: on every channel or kind, in any shape) or
    ``eff:where`` (in any shape)."""
    for b in baseline:
        e, q = split_ref(b)
        if e != eff:
            continue
        kind = q.partition("/")[0]
        if not kind or (where and kind == where):
            return True
    return False


def _bench_refs(baseline: set[str]) -> tuple[str, ...]:
    """The baseline's terms that the calibration carries (its bench regressions)."""
    return tuple(sorted(b for b in baseline if version_for(b) == "calibration"))


def _records_refs(baseline: set[str]) -> tuple[str, ...]:
    """The baseline's terms the records' fit models (unqualified channel effects only exclude candidates)."""
    out = []
    for b in sorted(baseline):
        e, (_, where) = effect(b), split_ref(b)
        if e.version_for(where) == "tare" and (not e.where or where):
            out.append(b)
    return tuple(out)


# --------------------------------------------------------------------------- results
@dataclass
class Finding:
    """One accepted (or unresolved) effect with its evidence."""

    effect: str
    where: dict[str, Any]
    explanation: str
    parameters: dict[str, dict[str, Any]]
    statistic: float
    p_value: float
    rms_before: float
    rms_after: float
    held_out: dict[str, float] = field(default_factory=dict)
    bias: dict[str, float] = field(default_factory=dict)
    status: str = "accepted"
    #: the model after this step: the bench regression's terms, or the records fit's effects
    model: tuple[str, ...] = ()
    #: residual degrees of freedom of that fit (what ``rms_after`` is estimated on)
    dof_after: int = 0
    #: the term reference that models it (``channel_delay:beam_V``, ``hysteresis:beam``): what ``--amend`` adds
    term: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"effect": self.effect, "term": self.term, "where": self.where, "explanation": self.explanation,
                "parameters": self.parameters, "statistic": self.statistic, "p_value": self.p_value,
                "rms_before": self.rms_before, "rms_after": self.rms_after, "held_out": self.held_out,
                "bias": self.bias, "status": self.status, "model": list(self.model), "dof_after": self.dof_after}


@dataclass
class Diagnosis:
    """What :func:`diagnose_campaign` found."""

    findings: list[Finding]
    unresolved: list[Finding]
    unexplained: list[dict[str, Any]]
    baseline: tuple[str, ...]
    candidates_tested: list[dict[str, Any]]
    residuals: dict[str, Any] = field(default_factory=dict)

    @property
    def mismatch_found(self) -> bool:
        return bool(self.findings or self.unresolved or self.unexplained)

    def to_dict(self) -> dict[str, Any]:
        return {"mismatch_found": self.mismatch_found, "baseline": list(self.baseline),
                "findings": [f.to_dict() for f in self.findings],
                "unresolved": [f.to_dict() for f in self.unresolved],
                "unexplained": self.unexplained, "candidates_tested": self.candidates_tested}


# --------------------------------------------------------------------------- bench scope
def _bench_candidates(kind: str, df, baseline: set[str]) -> list[tuple[str, list[tuple[str, list[str]]], str]]:
    """(effect, [(shape, extra terms)], detail) candidates for one session kind, from the effects' bench
    terms: one candidate a family, with every shape physics allows it that the session can carry."""
    cands = []
    for eid in _BENCH_EFFECTS:
        e = EFFECTS[eid]
        if _covered(baseline, eid, kind):
            continue
        shapes = getattr(e, "shapes", lambda: ())() or ("",)
        opts = []
        for sh in shapes:
            where = (kind if e.where else "") + (f"/{sh}" if sh and sh != shapes[0] else "")
            extra = e.bench_terms(kind, df, where)
            if extra:
                opts.append((sh if sh != shapes[0] else "", list(extra)))
        if opts:
            cands.append((eid, opts, e.bench_detail.format(primary=KIND_PRIMARY[kind])))
    return cands


def _best_shape(kind: str, df, response: str, terms: list[str], base_fit: Any, opts: list[tuple[str, list[str]]]
                ) -> tuple[float, float, str, list[str], Any] | None:
    """The family's best-fitting shape and its p value corrected for choosing among the shapes
    (Bonferroni within the family: the family spends one test's false-alarm level)."""
    best = None
    for shape, extra in opts:
        ext = tuple(terms + [t for t in extra if t not in terms])
        try:
            check_design(kind, df, ext)
            e_fit = fit_regression(kind, df, response, ext)
        except (RankDeficientError, FitError, InputDataError):
            continue
        F, p, _ = e_fit.result.compare_f_test(base_fit.result)
        if best is None or p < best[0]:
            best = (float(p), float(F), shape, extra, e_fit)
    if best is None:
        return None
    p, F, shape, extra, e_fit = best
    return min(1.0, p * len(opts)), F, shape, extra, e_fit


def _baseline_terms(kind: str, response: str, baseline: set[str], df=None) -> tuple[str, ...]:
    """The regression of ``response`` with the baseline's bench terms."""
    cols = {kind: set(df.columns)} if df is not None else None
    return dict(models_for_terms(_bench_refs(baseline), cols)[kind])[response]


def _bench_term(eff: str, kind: str, shape: str = "") -> str:
    """The term reference of a bench finding (its shape when not the family's default)."""
    ref = eff if not EFFECTS[eff].where else f"{eff}:{kind}"
    return f"{ref}/{shape}" if shape else ref


def _holdout_gain(kind: str, df, response: str, base: tuple[str, ...], ext: tuple[str, ...]) -> float:
    """Leave-one-out prediction: PRESS of the base model over PRESS of the extended one (> 1: it predicts better)."""
    b = fit_regression(kind, df, response, base)
    e = fit_regression(kind, df, response, ext)
    return b.press / e.press if e.press > 0 else math.inf


def _bench_scope(campaign: Campaign, baseline: set[str], alpha: float) -> tuple[list[Finding], list[Finding],
                                                                                 list[dict], list[dict]]:
    findings, unresolved, tested, unexplained = [], [], [], []
    finals: list[tuple[str, str, Any]] = []
    # false alarms controlled over the whole campaign: Bonferroni over every bench candidate
    m_total = max(sum(len(_bench_candidates(s.header.kind, s.points, baseline)) for s in campaign.bench), 1)
    for s in campaign.bench:
        kind = s.header.kind
        df = s.points
        for response in (KIND_RESPONSE[kind],):
            terms = list(_baseline_terms(kind, response, baseline, df))
            cands = _bench_candidates(kind, df, baseline)
            accepted: set[str] = set()
            while True:
                try:
                    base_fit = fit_regression(kind, df, response, tuple(terms))
                except (RankDeficientError, FitError):
                    break
                step = []
                for eff, opts, detail in cands:
                    if eff in accepted:
                        continue
                    best = _best_shape(kind, df, response, terms, base_fit, opts)
                    if best is None:
                        tested.append({"effect": eff, "session": s.header.session_id, "testable": False,
                                       "detail": "the design cannot separate it (e.g. loads taken in time order)"})
                        continue
                    p, F, shape, extra, e_fit = best
                    step.append((p, F, eff, extra, detail, e_fit, shape))
                    tested.append({"effect": eff, "session": s.header.session_id, "F": F, "p_value": p,
                                   **({"shape": shape} if shape else {}),
                                   **({"shapes_tried": [o[0] or "default" for o in opts]} if len(opts) > 1 else {})})
                if not step:
                    break
                step.sort(key=lambda r: r[0])
                p, F, eff, extra, detail, e_fit, shape = step[0]
                bound = alpha / m_total
                if p >= bound:
                    break
                gain = _holdout_gain(kind, df, response, tuple(terms), e_fit.terms)
                params = {t: {"value": float(e_fit.params[e_fit.terms.index(t)]),
                              "stderr": float(e_fit.stderr[e_fit.terms.index(t)]), "unit": f"{response} per {t}"}
                          for t in extra}
                f = Finding(effect=eff, where={"records": [], "sessions": [s.header.session_id], "channel": response,
                                               "detail": f"{kind} session: {detail}"
                                                         + (f" (shape: {shape})" if shape else ""),
                                               **({"shape": shape} if shape else {})},
                            explanation=CATALOGUE[eff].explanation, parameters=params, statistic=F, p_value=p,
                            rms_before=base_fit.resid_std, rms_after=e_fit.resid_std,
                            held_out={"press_ratio": gain},
                            bias=_bench_bias(kind, base_fit, e_fit), model=tuple(e_fit.terms), dof_after=e_fit.dof,
                            term=_bench_term(eff, kind, shape))
                accepted.add(eff)
                terms = list(e_fit.terms)
                if gain > 1.0:
                    findings.append(f)
                else:
                    f.status = "unresolved: does not predict held-out points better"
                    unresolved.append(f)
            finals.append((s, response, fit_regression(kind, df, response, tuple(terms))))
    # outlying points no term explains: Bonferroni over every bench point of the campaign
    n_all = sum(f.n for _, _, f in finals)
    for sess, response, f in finals:
        sid = sess.header.session_id
        crit = scipy.stats.t.isf(alpha / (2 * max(n_all, 1)), max(f.dof - 1, 1))
        out = [int(pt) for pt, t in zip(f.points, f.diagnostics.studentized) if abs(t) > crit]
        if out:
            sig, prop = _describe_bench(sess, f, out)
            unexplained.append({"where": {"records": [], "sessions": [sid], "channel": response,
                                          "detail": f"points {out} lie off every model (studentized residual "
                                                    f"beyond {crit:.2f})"},
                                "detail": "outlying bench points that no catalogue term explains"
                                          + (f"; best generic term: {prop['term']}" if prop else ""),
                                "signature": sig, "proposal": prop})
    return findings, unresolved, tested, unexplained


def _describe_bench(session: Any, fit: Any, outliers: list[int]) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Signature (which points, against which load, time and direction) and best generic regressors of
    what a bench session's final regression leaves (:mod:`stingcal.unexplained`)."""
    from .calibration import TERMS

    df = session.points
    kind = session.header.kind
    load = KIND_PRIMARY[kind] if kind != "flexure_stiffness" else "applied_moment_ftlb"
    y = np.asarray(fit.diagnostics.studentized)
    cov = {"load": df[load].to_numpy(dtype=float)}
    if "time_s" in df:
        cov["time"] = df["time_s"].to_numpy(dtype=float)
    if "direction" in df:
        cov["direction (unload)"] = (df["direction"] == "unload").to_numpy(dtype=float)
    dep = []
    for name, x in cov.items():
        if np.ptp(x) > 0 and len(y) > 3:
            rho, pv = scipy.stats.spearmanr(x, np.abs(y))
            if np.isfinite(rho):
                dep.append({"on": name, "spearman_rho": float(rho), "p_value": float(pv)})
    sig = {"sessions": [session.header.session_id], "points": outliers, "channel": fit.response,
           "part": "isolated points" if len(outliers) <= max(1, len(y) // 10) else "a pattern over the session",
           "depends_on": sorted(dep, key=lambda d: d["p_value"])}
    X = np.column_stack([TERMS[t].build(df) for t in fit.terms])
    unit = "V" if fit.response.endswith("_V") else fit.response.rsplit("_", 1)[-1]
    return sig, bench_proposal(np.asarray(fit.resid), X, df, load, unit)


def _bench_bias(kind: str, base, ext) -> dict[str, float]:
    """Relative change of the kind's main constant when the effect is modelled."""
    key = {"beam": "applied_moment_ftlb", "flexure_angle": "applied_angle_rad", "flexure_stiffness": "flexure_V",
           "sting": "pivot_moment_ftlb"}[kind]
    name = {"beam": "K_b", "flexure_angle": "K_f", "flexure_stiffness": "M_theta_f", "sting": "K_s"}[kind]
    if key not in base.terms or key not in ext.terms:
        return {}
    b, e = base.param(key), ext.param(key)
    return {f"{name}_relative_bias_if_omitted": (b - e) / e if e else math.nan}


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
        items.append(_Rec(h.run_id, h.technique, dm, RunContext.from_record(r, campaign.model_for(r),
                                                                            campaign.rig.plane),
                          chans, xd, cov, damper, record_info(dm, c.K_f, channel_means(r)), pole, L,
                          h.recorded_at.timestamp(), r))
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


def _light(c: Any, cal: dict[str, float], **kw: float) -> Any:
    """A cheap stand-in for ``dataclasses.replace(constants, ...)`` in the fit's inner loop."""
    from types import SimpleNamespace

    v = {n: getattr(c, n) for n in CONSTANT_FIELDS}
    v.update({n: x for n, x in cal.items() if n in CONSTANT_FIELDS})
    v.update(kw)
    ns = SimpleNamespace(**v)
    ns.G = np.array([[-v["dz_dF"], -v["dz_dM"]], [v["dtheta_s_dF"], v["dtheta_s_dM"]]])  # Constants.G (the sting pole)
    return ns


def _state(x: np.ndarray, lay: list[tuple[str, str, Any]], c: Constants, effects: tuple[str, ...]
           ) -> tuple[dict[str, float], Any, tuple[str, ...], dict[str, float]]:
    """The fit's parameters by name, the constants they make, every term applied (the calibration's and
    the fit's) and the parameter values the terms read."""
    p = {name: float(v) for (name, _, _), v in zip(lay, x)}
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

    ``sting_rows`` sets the parameter layout (the tip-mass nuisance); ``emit_sting`` whether the sting-pole
    rows are returned (default: as ``sting_rows``).
    """
    emit = sting_rows if emit_sting is None else emit_sting
    pr = _prior_of(c)
    lay = _layout(effects, items, pr.names, sting_rows)
    p, cc, terms, pp = _state(x, lay, c, effects)
    cal = {n: p[f"cal:{n}"] for n in pr.names}
    src = _source(sting_src, effects)
    out = []
    for k, it in enumerate(items):
        s = complex(it.xd[0], it.xd[1]) if it.technique == "free" else complex(0.0, it.xd[1])
        ph = {ch: complex(it.xd[2 + 2 * i], it.xd[3 + 2 * i]) for i, ch in enumerate(it.channels)}
        ck = cc if not (it.dK or it.dC) else _light(cc, {}, M_theta_f=cc.M_theta_f + it.dK,
                                                   M_thetadot_f=cc.M_thetadot_f + it.dC)
        ev = evaluate(s, ph, ck, it.ctx, terms, pp, it.info, src)
        e = tare_residual(ev, ck, p[f"C_{it.run_id}"] if it.damper is not None else 0.0)
        r = np.array([e.real, e.imag])
        out.append(whiten[k] @ r if whiten is not None else r)
    if emit:
        for it in items:
            if it.sting_pole is not None:
                ck = cc if not (it.dK or it.dC) else _light(cc, {}, M_theta_f=cc.M_theta_f + it.dK,
                                                           M_thetadot_f=cc.M_thetadot_f + it.dC)
                out.append(it.sting_L @ _sting_pole_residual(it, ck, p, terms, pp))
    if with_prior and pr.names:
        out.append(pr.L_inv @ (np.array([cal[n] for n in pr.names]) - pr.c0))
    return np.concatenate(out)


def _det3(Z: list[list[complex]]) -> complex:
    return (Z[0][0] * (Z[1][1] * Z[2][2] - Z[1][2] * Z[2][1]) - Z[0][1] * (Z[1][0] * Z[2][2] - Z[1][2] * Z[2][0])
            + Z[0][2] * (Z[1][0] * Z[2][1] - Z[1][1] * Z[2][0]))


def _sting_pole_residual(it: _Rec, cc: Any, p: dict[str, float], terms: tuple[str, ...] = (),
                         pp: dict[str, float] | None = None) -> np.ndarray:
    """Measured minus modelled sting-mode pole of a free record [1/s, rad/s].

    The modelled pole is the root of det(s^2 M + s C + K) of the 3-DOF model (physics.md section 3) nearest
    the measured one, found by Newton's method from it (the matrices are written out as in
    :meth:`stingcal.model.RigDynamics.matrices`, without aerodynamics).
    """
    G = cc.G
    g12 = 0.5 * (G[0][1] + G[1][0])
    det = G[0][0] * G[1][1] - g12 * g12
    if det <= 0:
        return np.array([1e3, 1e3])
    kww, ktt, kwt = G[1][1] / det, G[0][0] / det, -g12 / det  # K = G^-1, [w, theta_s] order
    beta = cc.sting_beta
    # the terms' mechanics as the sting mode sees them (dry friction: for a small sting mode riding on the
    # model mode's motion, the relay's mean incremental gain)
    _, dM_s, Kg, ctx = mechanics(terms, pp if pp is not None else p, it.info, it.ctx)
    m = ctx.m
    mx = m * ctx.x_cg
    I, Jt, mt = cc.I_y, max(cc.J_t, 1e-6), max(p.get("m_t", 0.3), 1e-6)
    k_eff = cc.M_theta_f + cc.dM_theta_f_dN * ctx.normal_load + cc.dM_theta_f_dA * ctx.axial_load
    Md = cc.M_thetadot_f + dM_s
    Cm = p.get(f"C_{it.run_id}", 0.0) if it.damper is not None else 0.0

    def f(s: complex) -> complex:
        s2 = s * s
        return _det3([[s2 * I + s * (-Md - Cm) - k_eff + Kg, s2 * I - s * Cm + Kg, s2 * mx],
                      [s * Md + k_eff, s2 * Jt + (1 + beta * s) * ktt, (1 + beta * s) * kwt],
                      [s2 * mx, s2 * mx + (1 + beta * s) * kwt, s2 * (m + mt) + (1 + beta * s) * kww]])

    z = complex(it.sting_pole)
    for _ in range(8):
        h = 1e-7 * abs(z)
        d = (f(z + h) - f(z - h)) / (2 * h)
        if d == 0:
            break
        step = f(z) / d
        z -= step
        if abs(step) < 1e-12 * abs(z):
            break
    return np.array([it.sting_pole.real - z.real, it.sting_pole.imag - z.imag])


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
    from .effects import EFFECTS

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
                 max_nfev: int = 1500) -> _RecFit:
    """Least-squares fit of the records' tare equations with ``effects``; ``start`` warm-starts named parameters.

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

    def solve(z0: np.ndarray):
        return scipy.optimize.least_squares(fun, z0, x_scale="jac", method="lm", xtol=1e-12, ftol=1e-12,
                                            max_nfev=max_nfev)

    fit = solve(x0 / scale)
    dof = max(len(fit.fun) - len(x0), 1)
    if start and float(fit.fun @ fit.fun) / dof > 4.0:
        # a warm start can sit in a local minimum: try the cold start too and keep the better fit
        cold = _start_vector(lay, c, None)
        if sting_rows:
            cold[names.index("m_t")] = _initial_tip_mass(items, c, cold, names, effects)
        fit2 = solve(cold / scale)
        if float(fit2.fun @ fit2.fun) < float(fit.fun @ fit.fun):
            fit = fit2
    if "sting_motion:records" in effects and (float(fit.fun @ fit.fun) / dof > 4.0
                                              or not _physical_sting(dict(zip(names, scale * fit.x)))):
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


def _records_scope(campaign: Campaign, c: Constants, baseline: set[str], alpha: float, sting_src: str
                   ) -> tuple[list[Finding], list[Finding], list[dict], list[dict], dict]:
    items = _record_items(campaign, c)
    if len(items) < 3:
        return [], [], [], [], {}
    effects: tuple[str, ...] = _records_refs(baseline)
    cand_names = [e for e in _RECORD_EFFECTS if not _covered(baseline, e)]
    if not _sting_calibrated(c) and "sting_motion" in cand_names:
        # no bench session measured the sting: its compliance, tip mass and inertia come from the records
        cand_names[cand_names.index("sting_motion")] = "sting_motion:records"
    chans = {ch for it in items for ch in it.channels}
    cand_names += [f"channel_delay:{ch}" for ch in DELAY_CHANNELS
                   if ch in chans and not _covered(baseline, "channel_delay", ch)]
    if "sting_V" in chans and "beam_V" in chans and not _covered(baseline, "bridge_crosstalk", "sting_V"):
        cand_names.append("bridge_crosstalk:sting_V")
    # whiten with the baseline fit (a fixed weighting for every candidate: comparable RSS)
    cur, whiten = _weighted_fit(items, c, effects, sting_src, moves(effects))
    start = cur
    poles_unusable = False
    findings, unresolved, tested = [], [], []
    while True:
        step = []
        rows = cur.sting_rows  # every candidate of a step is fitted to the same rows
        for e in cand_names:
            if e in cur.effects or _needs_sting(e) and not moves(cur.effects) or _redundant(e, cur.effects):
                continue
            try:
                f = _fit_records(items, c, cur.effects + (e,), sting_src, whiten, rows, cur.params,
                                 max_nfev=_STEP_NFEV)
            except (np.linalg.LinAlgError, ArithmeticError, ValueError, StingcalError):
                continue
            p_add = f.k - cur.k
            dof = f.n - f.k
            if dof <= 0 or p_add <= 0 and not moves((e,)):
                continue
            p_add = max(p_add, 1)
            F = ((cur.rss - f.rss) / p_add) / (f.rss / dof) if f.rss > 0 else math.inf
            p = float(scipy.stats.f.sf(F, p_add, dof)) if math.isfinite(F) else 0.0
            wrong = _unphysical(f, e, items, _prior_of(c).names)
            tested.append({"effect": e.split(":")[0], "channel": e.split(":")[1] if ":" in e else None,
                           "step": len(findings) + len(unresolved) + 1, "F": F, "p_value": p,
                           **({"rejected": f"{', '.join(wrong)} fitted with the non-physical sign"} if wrong else {})})
            if not wrong:
                step.append((p, F, e, f))
        if not step:
            break
        step.sort(key=lambda r: (r[0], -r[1]))
        p, F, e, f = step[0]
        if p >= alpha / len(step):
            break
        loo = _leave_one_out(items, c, cur.effects, e, sting_src, whiten, rows, cur.params, f.params)
        if moves((e,)):
            # the sting's motion is judged by what it predicts of held-out records, not by the stability of
            # five correlated parameters the tare equations leave in a valley until the sting poles join
            loo["stable"] = True
        finding = _record_finding(e, cur, f, items, F, p, loo, _prior_of(c).names)
        _note_rival_channels(finding, e, f, step[1:])
        # re-weight at the new model (the equations' sensitivity to the demodulation depends on it);
        # within a step the weighting stays fixed so that the candidates' RSS are comparable.  Once the
        # sting moves, the free records' sting-mode poles join the evidence.
        new_rows = moves(f.effects) and not poles_unusable
        if new_rows != rows:
            with_rows = _fit_records(items, c, f.effects, sting_src, whiten, new_rows, f.params)
            if with_rows.rss / max(with_rows.n - with_rows.k, 1) > 10 and f.rss / max(f.n - f.k, 1) < 4:
                # the free records' second pole is not a sting mode the model can reproduce (e.g. a
                # nearly rigid sting whose mode lies far above the band): leave the pole rows out
                poles_unusable, new_rows = True, False
            else:
                f = with_rows
        whiten = _whitening(items, c, f.effects, sting_src, f.x, new_rows)
        cur = _fit_records(items, c, f.effects, sting_src, whiten, new_rows, f.params)
        # rms_before/rms_after stay those of this step's fits (same rows, same weights): comparable
        if loo["held_out_improved"] and loo["stable"]:
            findings.append(finding)
            _second_look(unresolved, findings, items, c, cur, whiten, sting_src, finding.term)
        else:
            finding.status = "unresolved: " + ("not stable across records" if not loo["stable"]
                                               else "does not improve the held-out records")
            unresolved.append(finding)
    unexplained = []
    dof = cur.n - cur.k
    if dof > 0:
        chi2_p = float(scipy.stats.chi2.sf(cur.rss, dof))
        if chi2_p < alpha:
            worst = items[int(np.argmax(cur.per_record))].run_id
            sig, prop = _describe_records(items, c, cur, whiten, sting_src)
            unexplained.append({"where": {"records": sig.get("records", [worst]), "sessions": [],
                                          "channel": sig.get("channel", ""),
                                          "detail": f"tare-equation residual chi2 = {cur.rss:.3g} on {dof} dof "
                                                    f"(p = {chi2_p:.2g}); largest in {worst}"},
                                "detail": "the oscillation records disagree with the model beyond their noise and "
                                          "no catalogue effect explains it"
                                          + (f"; best generic term: {prop['term']}" if prop else ""),
                                "signature": sig, "proposal": prop})
            if prop is not None:
                _second_look_against(prop, findings, unresolved, items, c, cur, whiten, sting_src, alpha)
    joint = _joint_parameters(cur, items, _prior_of(c).names, findings + unresolved)
    summary = {"rms_start": math.sqrt(start.rss / start.n), "rms_end": math.sqrt(cur.rss / cur.n),
               "rms_end_per_dof": math.sqrt(cur.rss / max(cur.n - cur.k, 1)), "dof_end": cur.n - cur.k,
               "noise_floor": 1.0, "records": [it.run_id for it in items], "effects": list(cur.effects),
               "per_record_start": [float(v) for v in start.per_record],
               "per_record_end": [float(v) for v in cur.per_record],
               "sting_poles_used": cur.sting_rows, "joint": joint,
               "units": "whitened tare-equation residual (1 = the records' own noise)"}
    return findings, unresolved, tested, unexplained, summary


def _second_look(unresolved: list[Finding], findings: list[Finding], items: list[_Rec], c: Constants,
                 cur: _RecFit, whiten: list[np.ndarray], sting_src: str, after: str) -> None:
    """Once another effect is accepted, test again every effect left unresolved by its held-out records:
    with the new effect in the model (a lag beside dry friction, say) the held-out prediction it failed may
    now improve.  Promoted effects keep their place in the model (they were never taken out of it)."""
    for f in [u for u in unresolved if u.term in cur.effects and not u.where.get("sessions")]:
        base = tuple(e for e in cur.effects if e != f.term)
        loo = _leave_one_out(items, c, base, f.term, sting_src, whiten, cur.sting_rows, cur.params, cur.params)
        if loo["held_out_improved"] and loo["stable"]:
            f.status = f"accepted on a second look, after {after}"
            f.held_out = {k: v for k, v in loo.items() if isinstance(v, float)}
            unresolved.remove(f)
            findings.append(f)


def _covariates(items: list[_Rec], c: Constants, whiten: list[np.ndarray]) -> list[RecordCovariates]:
    out = []
    for it, W in zip(items, whiten):
        s = complex(it.xd[0], it.xd[1]) if it.technique == "free" else complex(0.0, it.xd[1])
        amp = abs(c.K_f * it.dm.phasors["flexure_V"])
        out.append(RecordCovariates(it.run_id, s, amp, it.t_rec, it.ctx.normal_load, W))
    return out


def _generic_columns(items: list[_Rec], c: Constants, fit: _RecFit, whiten: list[np.ndarray], sting_src: str
                     ) -> dict[str, tuple[np.ndarray, str]]:
    """The generic library as columns of the final fit's residual: each term's per-record stiffness and
    damping differentiated through the whole records' model (tare equations and sting-pole rows), and a
    lag of the flexure channel (the catalogue lags only the beam and sting channels against it)."""
    cov = _covariates(items, c, whiten)

    def resid(rs: list[_Rec]) -> np.ndarray:
        return _residuals(fit.x, rs, c, fit.effects, sting_src, whiten, sting_rows=fit.sting_rows)

    cols: dict[str, tuple[np.ndarray, str]] = {}
    for name, (K, C, unit) in record_library(cov).items():
        scale = max(float(np.max(np.abs(K))) / 10.0, float(np.max(np.abs(C))), 1e-300)
        h = 1e-3 / scale  # a stiffness of ~1e-2 ft-lb/rad, a damping of ~1e-3 ft-lb-s/rad
        plus = [replace(it, dK=h * K[k], dC=h * C[k]) for k, it in enumerate(items)]
        minus = [replace(it, dK=-h * K[k], dC=-h * C[k]) for k, it in enumerate(items)]
        cols[name] = ((resid(plus) - resid(minus)) / (2 * h), unit)

    def shifted(tau: float) -> list[_Rec]:
        out = []
        for it in items:
            s = complex(it.xd[0], it.xd[1]) if it.technique == "free" else complex(0.0, it.xd[1])
            xd = it.xd.copy()
            a = complex(xd[2], xd[3]) * np.exp(s * tau)
            xd[2], xd[3] = a.real, a.imag
            out.append(replace(it, xd=xd))
        return out

    cols["lag of the flexure channel"] = ((resid(shifted(1e-6)) - resid(shifted(-1e-6))) / 2e-6, "s")
    return cols


def _describe_records(items: list[_Rec], c: Constants, fit: _RecFit, whiten: list[np.ndarray], sting_src: str
                      ) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Signature and best generic term of what the records' final fit leaves (:mod:`stingcal.unexplained`)."""
    cov = _covariates(items, c, whiten)
    n_rec = 2 * len(items)
    harm: dict[str, dict[int, int]] = {}
    for it in items:
        if it.technique != "forced" or it.record is None:
            continue
        rec = it.record
        keep = rec.t_s >= it.dm.t_start
        found = harmonic_orders(rec.t_s[keep], {ch: v[keep] for ch, v in rec.channels.items()}, it.dm.omega)
        for ch, orders in found.items():
            for h in orders:
                harm.setdefault(ch, {}).setdefault(h, 0)
                harm[ch][h] += 1
    sig = records_signature(cov, fit.r[:n_rec], {ch: {f"order {h}": n for h, n in d.items()} for ch, d in harm.items()})
    if harm:
        sig["channel"] = max(harm, key=lambda ch: sum(harm[ch].values()))
    prop = propose(fit.r, fit.jac, _generic_columns(items, c, fit, whiten, sting_src))
    return sig, prop


def _second_look_against(prop: dict[str, Any], findings: list[Finding], unresolved: list[Finding],
                         items: list[_Rec], c: Constants, fit: _RecFit, whiten: list[np.ndarray], sting_src: str,
                         alpha: float) -> None:
    """Demote an accepted records finding that the best generic term explains as well: with the generic
    term in the (linearised) model, dropping the finding's parameters must still worsen the fit
    significantly, or the catalogue effect was only the nearest look-alike of physics it does not hold."""
    lib = _generic_columns(items, c, fit, whiten, sting_src)
    chosen = prop["term"].split(" + ")
    G = np.column_stack([np.asarray(col, dtype=float) for name, (col, _) in lib.items() if group_of(name) in chosen])
    names = [nm for nm, _, _ in _layout(fit.effects, items, _prior_of(c).names, fit.sting_rows)]
    n = len(fit.r)
    for f in [f for f in findings if f.term in fit.effects and not f.where.get("sessions")]:
        own = [names.index(nm) for nm, _ in _own(f.term) if nm in names]
        if not own:
            continue
        keep = [j for j in range(fit.jac.shape[1]) if j not in own]
        A = np.column_stack([fit.jac, G])
        B = np.column_stack([fit.jac[:, keep], G])
        rA = fit.r - A @ np.linalg.lstsq(A, fit.r, rcond=None)[0]
        rB = fit.r - B @ np.linalg.lstsq(B, fit.r, rcond=None)[0]
        dof = max(n - A.shape[1], 1)
        F = ((float(rB @ rB) - float(rA @ rA)) / len(own)) / max(float(rA @ rA) / dof, 1e-300)
        p = float(scipy.stats.f.sf(F, len(own), dof))
        if p >= alpha:
            f.status = (f"unresolved: the best generic term ({prop['term']}) explains its signal as well "
                        f"(F = {F:.3g}, p = {p:.2g} for keeping it beside that term)")
            findings.remove(f)
            unresolved.append(f)


def _joint_parameters(fit: _RecFit, items: list[_Rec], cal_names: tuple[str, ...], found: list[Finding]
                      ) -> dict[str, Any]:
    """The final model's parameters (every accepted effect refitted together, with the free records'
    sting poles once the sting moves): each finding's parameters become its values in this fit, and
    its ``determination`` says how well the records fix them (standard errors, correlations, the
    condition number of their correlation matrix).  Returns the joint values and covariance."""
    names = [n for n, _, _ in _layout(fit.effects, items, cal_names, fit.sting_rows)]
    own = [(f, n) for f in found for n, _ in _own(f.term) if n in names]
    idx = [names.index(n) for _, n in own]
    cov = fit.cov[np.ix_(idx, idx)] if idx else np.zeros((0, 0))
    for f in found:
        ii = [k for k, (g, _) in enumerate(own) if g is f]
        if not ii:
            continue
        for k in ii:
            n = own[k][1]
            f.parameters[n] = {**f.parameters.get(n, {}), "value": float(fit.x[idx[k]]),
                               "stderr": float(math.sqrt(max(cov[k, k], 0.0)))}
        if len(ii) > 1:
            sub = cov[np.ix_(ii, ii)]
            sd = np.sqrt(np.maximum(np.diag(sub), 1e-300))
            corr = sub / np.outer(sd, sd)
            f.where["determination"] = {
                "names": [own[k][1] for k in ii], "correlation": np.round(corr, 4).tolist(),
                "condition_number": float(np.linalg.cond(corr)) if np.all(np.isfinite(corr)) else math.inf,
                "covariance": sub.tolist(), "from": "the final joint fit" + (" with the free records' sting poles"
                                                                             if fit.sting_rows else "")}
    return {"names": [n for _, n in own], "values": [float(fit.x[i]) for i in idx], "covariance": cov.tolist()}


def _note_rival_channels(finding: Finding, e: str, f: _RecFit, rivals: list[tuple]) -> None:
    """Say so in ``finding.where`` when the same effect on another channel fits nearly as well.

    The same term on two channels (a lag on ``beam_V`` or on ``sting_V``) is two non-nested models
    with the same parameter count; their RSS difference is a likelihood ratio in whitened units.  Under
    4 (two standard deviations' worth) the data do not say which channel it is.
    """
    eff, _, ch = e.partition(":")
    if not ch:
        return
    close = [{"channel": r[2].partition(":")[2], "rss_excess": float(r[3].rss - f.rss)} for r in rivals
             if r[2].partition(":")[0] == eff and r[2] != e and r[3].rss - f.rss < 4.0]
    if close:
        finding.where["alternatives"] = close
        finding.where["detail"] += ("; the same effect on " + ", ".join(c["channel"] for c in close)
                                    + " fits nearly as well (RSS within 4): the channel is not certain")


def _unphysical(f: _RecFit, e: str, items: list[_Rec], cal_names: tuple[str, ...]) -> list[str]:
    """The effect's parameters fitted with the sign physics rules out, by more than 2 standard errors
    (negative friction or damping would feed energy in: that fit is some other physics)."""
    names = [n for n, _, _ in _layout(f.effects, items, cal_names, f.sting_rows)]
    out = []
    for prm in record_parameters_of(e):
        if prm.sign:
            i = names.index(prm.name)
            if prm.sign * f.x[i] < -2 * math.sqrt(max(f.cov[i, i], 0.0)):
                out.append(prm.name)
    return out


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


#: evaluations a leave-one-out fold's warm-started fit may take
_LOO_NFEV = 300
#: evaluations a step's candidate fit, warm-started from the current model, may take (a candidate beside a
#: sting fitted from the records crawled 13 s along the tip inertia's flat valley)
_STEP_NFEV = 500


def _leave_one_out(items: list[_Rec], c: Constants, effects: tuple[str, ...], e: str, sting_src: str,
                   whiten: list[np.ndarray], rows: bool = False, start: dict[str, float] | None = None,
                   start_e: dict[str, float] | None = None) -> dict[str, Any]:
    """Fit without each record in turn; predict it with and without the effect; sizes of the effect."""
    gain_base, gain_ext, sizes, ses = 0.0, 0.0, [], []
    folds = np.unique(np.linspace(0, len(items) - 1, min(len(items), 6)).round().astype(int))
    start = start or {}
    for k in folds:
        rest = [it for j, it in enumerate(items) if j != k]
        wrest = [w for j, w in enumerate(whiten) if j != k]
        if len(rest) < 2 or (e.startswith("C_")):
            continue
        try:
            # warm-started from the fit to every record, a fold's optimum is near: a capped fit reaches it (an
            # ill-conditioned sting-from-records fold crawled for 10 s toward digits the prediction never uses)
            fb = _fit_records(rest, c, effects, sting_src, wrest, rows, start, max_nfev=_LOO_NFEV)
            fe = _fit_records(rest, c, effects + (e,), sting_src, wrest, rows, {**start, **(start_e or {})},
                              max_nfev=_LOO_NFEV)
        except (np.linalg.LinAlgError, ArithmeticError, ValueError, StingcalError):
            continue
        held = [items[k]]
        # predict the held-out record: its own damper damping is refitted (a nuisance), everything else fixed
        gain_base += _predict(held, c, effects, sting_src, [whiten[k]], fb, rest)
        gain_ext += _predict(held, c, effects + (e,), sting_src, [whiten[k]], fe, rest)
        lay = _layout(effects + (e,), rest, _prior_of(c).names, rows)
        names = [n for n, _, _ in lay]
        for n, _ in _own(e):
            i = names.index(n)
            sizes.append(fe.x[i])
            ses.append(math.sqrt(max(fe.cov[i, i], 1e-300)))
    stable = True
    if len(sizes) >= 2:
        sz, se = np.array(sizes), np.array(ses)
        ok = np.isfinite(sz) & np.isfinite(se) & (se > 0)
        if ok.sum() < 2:  # the folds cannot say how big it is (a singular fit in every fold)
            stable = False
        else:
            w = 1 / se[ok] ** 2
            mean = float(np.sum(w * sz[ok]) / np.sum(w))
            stable = bool(np.all(np.abs(sz[ok] - mean) < 5 * se[ok] + 0.2 * abs(mean)))
    return {"held_out_rss_without": gain_base, "held_out_rss_with": gain_ext,
            "held_out_improved": gain_ext < gain_base, "stable": stable}


def _predict(held: list[_Rec], c: Constants, effects: tuple[str, ...], sting_src: str, whiten: list[np.ndarray],
             fit: _RecFit, rest: list[_Rec]) -> float:
    names_cal = _prior_of(c).names
    rows = fit.sting_rows
    lay_rest = [n for n, _, _ in _layout(effects, rest, names_cal, rows)]
    vals = dict(zip(lay_rest, fit.x))
    lay = _layout(effects, held, names_cal, rows)
    x = np.array([vals.get(n, v if v is not None else 0.0) for n, _, v in lay])
    free = [i for i, (n, _, _) in enumerate(lay) if n.startswith("C_")]
    if free:
        def f(z: np.ndarray) -> np.ndarray:
            xx = x.copy()
            xx[free] = z
            return _residuals(xx, held, c, effects, sting_src, whiten, with_prior=False, sting_rows=rows)
        z = scipy.optimize.least_squares(f, x[free], method="lm").x
        x[free] = z
    r = _residuals(x, held, c, effects, sting_src, whiten, with_prior=False, sting_rows=rows)
    return float(r @ r)


def _record_finding(e: str, before: _RecFit, after: _RecFit, items: list[_Rec], F: float, p: float,
                    loo: dict[str, Any], cal_names: tuple[str, ...]) -> Finding:
    eff, _, ch = e.partition(":")
    lay = _layout(after.effects, items, cal_names, after.sting_rows)
    names = [n for n, _, _ in lay]
    params = {}
    for n, u in _own(e):
        i = names.index(n)
        params[n] = {"value": float(after.x[i]), "stderr": float(math.sqrt(max(after.cov[i, i], 0.0))), "unit": u}
    drop = before.per_record - after.per_record
    worst = [items[i].run_id for i in np.argsort(drop)[::-1][:3] if drop[i] > 0]
    bias = {"I_y_relative_bias_if_omitted": float((before.x[0] - after.x[0]) / after.x[0]),
            "M_thetadot_f_bias_if_omitted_ftlbs_per_rad": float(before.x[1] - after.x[1])}
    detail = f"tare equations of {len(items)} vacuum/bench records; largest improvement in {', '.join(worst)}"
    return Finding(effect=eff, where={"records": worst, "sessions": [], "channel": ch or "flexure_V",
                                      "detail": detail},
                   explanation=CATALOGUE[eff].explanation, parameters=params, statistic=float(F), p_value=float(p),
                   rms_before=math.sqrt(before.rss / before.n), rms_after=math.sqrt(after.rss / after.n),
                   held_out={k: v for k, v in loo.items() if isinstance(v, float)}, bias=bias,
                   model=tuple(after.effects), dof_after=int(after.n - after.k), term=e)


# --------------------------------------------------------------------------- record harmonics
def _harmonic_scope(campaign: Campaign, baseline: set[str], alpha: float) -> tuple[list[Finding], list[dict]]:
    """A 2nd harmonic of the oscillation in one channel: a bridge nonlinearity seen in the records."""
    if "bridge_nonlinearity" in baseline:
        return [], []
    covered = {ch for ch, kind in CHANNEL_KIND.items() if _covered(baseline, "bridge_nonlinearity", kind)}
    tests, hits = [], {}
    for r in campaign.runs:
        if r.header.technique != "forced":
            continue
        dm = demod_forced(r.t_s, r.channels)
        t = r.t_s[r.t_s >= dm.t_start]
        w = dm.omega
        tc = t - 0.5 * (t[0] + t[-1])
        X0 = np.column_stack([np.cos(w * tc), np.sin(w * tc), np.ones_like(t), tc])
        X1 = np.column_stack([X0, np.cos(2 * w * tc), np.sin(2 * w * tc)])
        for ch, y_all in r.channels.items():
            if ch in covered:
                continue
            y = y_all[r.t_s >= dm.t_start]
            r0 = y - X0 @ np.linalg.lstsq(X0, y, rcond=None)[0]
            c1 = np.linalg.lstsq(X1, y, rcond=None)[0]
            r1 = y - X1 @ c1
            dof = len(y) - X1.shape[1]
            F = ((r0 @ r0 - r1 @ r1) / 2) / (r1 @ r1 / dof)
            p = float(scipy.stats.f.sf(F, 2, dof))
            tests.append((p, float(F), r.header.run_id, ch, math.hypot(c1[4], c1[5]) / math.hypot(c1[0], c1[1]),
                          float(math.sqrt(r0 @ r0 / len(y))), float(math.sqrt(r1 @ r1 / len(y)))))
    if not tests:
        return [], []
    bound = alpha / len(tests)
    for p, F, run, ch, ratio, rb, ra in tests:
        if p < bound:
            hits.setdefault(ch, []).append((p, F, run, ratio, rb, ra))
    findings = []
    for ch, hs in hits.items():
        n_runs = len({t[2] for t in tests if t[3] == ch})
        if len(hs) < max(2, n_runs // 2):  # must be common to the channel's records, not one odd record
            continue
        p = min(h[0] for h in hs)
        ratios = np.array([h[3] for h in hs])
        findings.append(Finding(
            effect="bridge_nonlinearity",
            where={"records": [h[2] for h in hs], "sessions": [], "channel": ch,
                   "detail": f"2nd harmonic (2 omega) in {ch} of {len(hs)} of {n_runs} forced records"},
            explanation=CATALOGUE["bridge_nonlinearity"].explanation,
            parameters={"second_harmonic_ratio": {"value": float(ratios.mean()),
                                                  "stderr": float(ratios.std(ddof=1) / math.sqrt(len(ratios)))
                                                  if len(ratios) > 1 else 0.0, "unit": "1"}},
            statistic=max(h[1] for h in hs), p_value=p, rms_before=float(np.mean([h[4] for h in hs])),
            rms_after=float(np.mean([h[5] for h in hs])), held_out={"records_with_it": float(len(hs))},
            term=f"bridge_nonlinearity:{CHANNEL_KIND[ch]}" if ch in CHANNEL_KIND else ""))
    tested = [{"effect": "bridge_nonlinearity", "record": t[2], "channel": t[3], "F": t[1], "p_value": t[0]}
              for t in tests]
    return findings, tested


# --------------------------------------------------------------------------- entry point
def diagnose_campaign(campaign: Campaign, baseline: tuple[str, ...] = (), alpha: float = 0.01,
                      constants: Constants | None = None) -> Diagnosis:
    """Find the physics a campaign's model leaves out.

    Parameters
    ----------
    campaign : a loaded campaign (bench sessions and/or oscillation records)
    baseline : term references assumed present (default: none of the catalogue): an effect id, or
        ``id:where`` for one channel or session kind (``channel_delay:beam_V``, ``hysteresis:beam``)
    alpha : the campaign's false-alarm level: at most this chance that data with nothing left out
        gives any finding or unexplained mismatch.  It is split equally (Bonferroni) over the ways
        one can arise (:func:`_route_level`) and, within each, over the candidates of every step.
    constants : the calibration constants to fit the records with (a stored version's, with its
        terms); default: calibrate the campaign's bench sessions with the baseline's bench terms.
        Either way, bench terms this diagnosis finds are added before the records are fitted.
    """
    from .effects import check_terms

    unknown = check_terms(list(baseline))
    if unknown:
        raise StingcalError(f"unknown baseline effect(s): {'; '.join(unknown)}")
    base = set(baseline)
    alpha = _route_level(campaign, alpha)
    unresolved, unexplained, tested = [], [], []
    f_r: list[Finding] = []
    f_h: list[Finding] = []
    f_b: list[Finding] = []
    residuals: dict[str, Any] = {}
    try:
        f_b, u_b, t_b, x_b = _bench_scope(campaign, base, alpha)
        unresolved += u_b
        tested += t_b
        unexplained += x_b
    except Exception as exc:  # noqa: BLE001 - a step that cannot proceed is reported, never a traceback
        unexplained.append(_failed("bench sessions", exc, [s.header.session_id for s in campaign.bench]))
    if campaign.runs and campaign.rig is not None:
        # the records are fitted with bench constants that already carry what the bench scope found
        bench_effects = base | {f.term for f in f_b}
        try:
            c = constants if constants is not None and not f_b else _constants(campaign, bench_effects)
            if c is not None:
                src = _sting_source(campaign, c)
                f_r, u_r, t_r, x_r, residuals = _records_scope(campaign, c, base, alpha, src)
                if residuals:
                    residuals["bench_effects"] = sorted(bench_effects)
                unresolved += u_r
                tested += t_r
                unexplained += x_r
        except Exception as exc:  # noqa: BLE001
            f_r = []
            unexplained.append(_failed("oscillation records (tare equations)", exc,
                                       [r.header.run_id for r in campaign.runs if r.header.condition != "wind"]))
        try:
            f_h, t_h = _harmonic_scope(campaign, base, alpha)
            tested += t_h
        except Exception as exc:  # noqa: BLE001
            unexplained.append(_failed("record harmonics", exc, [r.header.run_id for r in campaign.runs]))
    # one list over the scopes: the most significant scope head first, each scope's acceptance order kept
    return Diagnosis(findings=_merge_by_p([f_b, f_r, f_h]),
                     unresolved=unresolved, unexplained=unexplained, baseline=tuple(baseline),
                     candidates_tested=tested, residuals=residuals)


def _failed(step: str, exc: BaseException, where: list[str]) -> dict[str, Any]:
    """An *unexplained* entry for a step that could not proceed: which step, and why."""
    return {"where": {"records": [w for w in where if w.startswith("R")], "sessions": [w for w in where
                                                                                     if not w.startswith("R")],
                      "channel": "", "detail": f"the {step} step could not be completed: {type(exc).__name__}: {exc}"},
            "detail": f"the finder could not fit the {step}; nothing is claimed about them", "failed_step": step,
            "signature": None, "proposal": None}


def _route_level(campaign: Campaign, alpha: float) -> float:
    """The level of each way a false alarm can arise, for a campaign-wide level ``alpha``.

    Bench sessions give two (a term accepted; points off every model), oscillation records three (an
    effect accepted in the tare equations; their residual chi-square; a second harmonic).  Each at
    ``alpha / 5`` keeps the campaign's false-alarm rate below ``alpha``: at ``alpha`` each, clean
    blind cases raised 3-5 % false alarms.
    """
    routes = 2 * bool(campaign.bench) + 3 * bool(campaign.runs and campaign.rig is not None)
    return alpha / max(routes, 1)


def _merge_by_p(scopes: list[list[Finding]]) -> list[Finding]:
    """Merge per-scope finding lists: repeatedly take the scope head with the smallest p value."""
    queues = [list(q) for q in scopes if q]
    out = []
    while queues:
        i = min(range(len(queues)), key=lambda k: queues[k][0].p_value)
        out.append(queues[i].pop(0))
        queues = [q for q in queues if q]
    return out


def _constants(campaign: Campaign, baseline: set[str]) -> Constants | None:
    """Bench constants with the baseline's physics (for the records scope)."""
    from .calibration import calibrate
    from .tare import calibration_constants

    if not campaign.bench:
        return None
    try:
        cs = calibrate(campaign.bench, terms=_bench_refs(baseline))
    except (FitError, RankDeficientError):
        return None
    return calibration_constants(cs)


def _default_shape(effect: str) -> str:
    shapes = getattr(EFFECTS[effect], "shapes", lambda: ())()
    return shapes[0] if shapes else ""


def oracle_strength(campaign: Campaign, baseline: tuple[str, ...], effect: str, alpha: float = 0.01,
                    shape: str = "") -> float:
    """How strong a *known* effect is in a campaign: sqrt(F / F_critical) of adding it to the baseline alone.

    1 is the detection threshold of the finder's first step at the same campaign-wide ``alpha``
    (:func:`_route_level`, then Bonferroni over the step's candidates); used to score blind cases,
    never by :func:`diagnose_campaign` itself.  ``shape``: the true shape of a bench effect (the
    oracle knows it; the finder spends its family's level choosing among the shapes).
    """
    base = set(baseline)
    alpha = _route_level(campaign, alpha)
    if CATALOGUE[effect].scope in ("bench", "both") and effect != "bridge_crosstalk" or effect == "load_dependent_stiffness":
        best = 0.0
        for s in campaign.bench:
            kind, df = s.header.kind, s.points
            for eff, opts, _ in _bench_candidates(kind, df, base):
                if eff != effect:
                    continue
                extra = dict(opts).get(shape if shape != _default_shape(effect) else "", None)
                if extra is None:
                    continue
                response = KIND_RESPONSE[kind]
                terms = _baseline_terms(kind, response, base, df)
                try:
                    b = fit_regression(kind, df, response, terms)
                    e = fit_regression(kind, df, response, tuple(list(terms) + extra))
                except (RankDeficientError, FitError):
                    continue
                F, _, _ = e.result.compare_f_test(b.result)
                crit = scipy.stats.f.isf(alpha / max(len(_bench_candidates(kind, df, base)), 1), len(extra),
                                         e.dof)
                best = max(best, math.sqrt(max(F, 0.0) / crit))
        return best
    c = _constants(campaign, base | ({"load_dependent_stiffness"} if effect != "load_dependent_stiffness" else set()))
    items = _record_items(campaign, c)
    src = _sting_source(campaign, c)
    effects = _records_refs(base)
    name = {"channel_delay": "channel_delay:beam_V", "bridge_crosstalk": "bridge_crosstalk:sting_V"}.get(effect, effect)
    if effect == "sting_motion" and not _sting_calibrated(c):
        name = "sting_motion:records"
    b, W = _weighted_fit(items, c, effects, src, moves(effects))
    e = _fit_records(items, c, effects + (name,), src, W, b.sting_rows, b.params)
    p_add, dof = max(e.k - b.k, 1), e.n - e.k
    F = ((b.rss - e.rss) / p_add) / (e.rss / dof)
    crit = scipy.stats.f.isf(alpha / 8, p_add, dof)
    return math.sqrt(max(F, 0.0) / crit)
