"""The bench scope: each session's regression extended by a hypothesis's terms, compared by an F test."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.optimize
import scipy.stats

from ..calibration import models_for_terms
from ..effects import EFFECTS
from ..effects.bridges import KIND_PRIMARY, KIND_RESPONSE
from ..errors import FitError, InputDataError, RankDeficientError
from ..formats import Campaign
from ..regression_terms import TERMS
from ..session_fits import check_design, fit_regression
from ..unexplained import bench_proposal
from .results import _BENCH_EFFECTS, CATALOGUE, Finding, _bench_refs, _covered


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
        if len(ext) == len(terms):  # the model already holds it (a generic spring's flexure_V^3, say)
            continue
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


# A bridge's own fault acts in every session that reads it with one set of parameters (physics.md 8.1).
# The flexure bridge is read by the angle session (angles applied, ``flexure_V`` the response) and the
# stiffness session (moments applied, ``flexure_V`` the regressor); only the second can be curved by the
# flexure itself, so a bridge fault found there must be the angle session's too.
#: bridge faults that are properties of the bridge and so carry one set of parameters across its sessions
#: (a zero drift's rate follows each session's thermal history: its size is not a bridge constant)
_BRIDGE_FAULTS = ("bridge_nonlinearity", "hysteresis")
#: standardised disagreement beyond which a bridge fault's prediction of the sibling session fails
_PREDICTION_Z = 3.0


def _angle_curve(campaign: Campaign, term: str, baseline: set[str]) -> tuple[str, Any, str] | None:
    """The flexure-angle session (its id) and its regression with the angle-session form of a
    stiffness-session bridge term (``flexure_V^n`` -> ``applied_angle_rad^n``; ``unload`` and loops keep
    their names)."""
    angle = next((x for x in campaign.bench if x.header.kind == "flexure_angle"), None)
    if angle is None:
        return None
    # the stiffness session's loads are moments and its regressor the reading; the angle session's load is the angle
    a_term = term.replace("flexure_V", "applied_angle_rad").replace("applied_moment_ftlb", "applied_angle_rad")
    terms = list(_baseline_terms("flexure_angle", "flexure_V", baseline, angle.points))
    try:
        fa = fit_regression("flexure_angle", angle.points, "flexure_V",
                            tuple(terms + ([a_term] if a_term not in terms else [])))
    except (RankDeficientError, FitError, InputDataError, KeyError, ValueError):
        return None
    return (angle.header.session_id, fa, a_term) if a_term in fa.terms else None


def _linear_reading(fa: Any, a_term: str, coef: float, df: Any, term: str) -> np.ndarray:
    """The stiffness session's ``flexure_V`` as a linear bridge would have read it, with the angle
    session's bridge term (coefficient ``coef``) taken out: the nonlinear curve inverted point by point
    (``V = a_1 theta + c_n theta^n + zero``), an unloading offset or loop subtracted."""
    V = df["flexure_V"].to_numpy(dtype=float)
    a1 = fa.param("applied_angle_rad")
    zero = fa.param("const") if "const" in fa.terms else 0.0
    if a_term.startswith("applied_angle_rad^"):
        n = int(a_term[-1])
        th = (V - zero) / a1
        for _ in range(20):  # Newton on a1 th + c th^n = V - zero (monotonic over a bridge's range)
            th = th - (a1 * th + coef * th**n - (V - zero)) / (a1 + n * coef * th ** (n - 1))
        return a1 * th + zero
    return V - coef * TERMS[term].build(df)  # an offset or loop of the bridge, on the session's own points


def _bridge_prediction(campaign: Campaign, kind: str, df: Any, eff: str, extra: list[str], e_fit: Any,
                       baseline: set[str]) -> dict[str, Any] | None:
    """Test a flexure-bridge fault found in the stiffness session against the angle session, the other
    session that reads the same bridge (angles applied directly, so only the bridge can curve it).

    The angle session's fit of the same fault is taken out of the stiffness session's readings; if the
    fault is the bridge's, what remains is linear in the readings.  The term's coefficient in the
    corrected session, over its standard error (the fit's and the angle session's coefficient's,
    propagated), beyond :data:`_PREDICTION_Z` is a failed prediction: the curve is the flexure's.
    Returns None when there is nothing to test or the prediction holds; ``{"untestable": True, "detail"}``
    when the angle session cannot carry the fault (then the finding stays unresolved); else the failed
    prediction ``{"session", "z", "remaining", "detail"}``.
    """
    if eff not in _BRIDGE_FAULTS or kind != "flexure_stiffness" or len(extra) != 1:
        return None
    term = extra[0]
    got = _angle_curve(campaign, term, baseline)
    if got is None:
        return {"untestable": True, "detail": (
            f"bridge or flexure? a {eff.replace('_', ' ')} of the flexure bridge would show in the flexure-angle "
            f"session too, and that session cannot carry {term} (no such session, or it was not loaded both ways): "
            "the data do not say whether the bridge or the flexure does this; an angle session loaded up and back "
            "down would")}
    sid, fa, a_term = got
    i_a = fa.terms.index(a_term)
    c_a, se_a = float(fa.params[i_a]), float(fa.stderr[i_a])

    def remaining(coef: float) -> tuple[float, float]:
        d2 = df.copy()
        d2["flexure_V"] = _linear_reading(fa, a_term, coef, df, term)
        f2 = fit_regression(kind, d2, e_fit.response, tuple(e_fit.terms))
        j = f2.terms.index(term)
        return float(f2.params[j]), float(f2.stderr[j])

    try:
        b, se_b = remaining(c_a)
        b_hi, _ = remaining(c_a + se_a)
    except (RankDeficientError, FitError, InputDataError, ValueError, ZeroDivisionError):
        return None
    se = math.hypot(se_b, b_hi - b)
    z = b / se if se > 0 else math.inf
    if abs(z) <= _PREDICTION_Z:
        return None
    detail = (f"a fault of the flexure bridge acts on every session that reads it, with one set of parameters: "
              f"with the flexure-angle session {sid}'s fit of it ({a_term} = {c_a:.4g} +- {se_a:.2g}) taken out of "
              f"this session's readings, {term} still has {b:.4g} +- {se:.2g} (z = {z:.1f}): the curve is not "
              "the bridge's but the flexure's (the moment that holds an angle is nonlinear in theta_f)")
    return {"session": sid, "z": float(z), "remaining": b, "detail": detail}


def _bench_scope(campaign: Campaign, baseline: set[str], alpha: float) -> tuple[list[Finding], list[Finding],
                                                                                 list[dict], list[dict]]:
    findings, unresolved, tested, unexplained = [], [], [], []
    rejected: list[dict[str, Any]] = []
    falsified: list[tuple[Any, str, str, list[str], Any, dict]] = []
    untestable: dict[str, str] = {}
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
                bound = alpha / m_total
                # falsify before naming: a bridge fault must show in the other session of its bridge
                while step and step[0][0] < bound:
                    p, F, eff, extra, detail, e_fit, shape = step[0]
                    failed = _bridge_prediction(campaign, kind, df, eff, extra, e_fit, baseline)
                    if failed is None:
                        break
                    if failed.get("untestable"):
                        untestable[eff] = failed["detail"]
                        break
                    rejected.append({"effect": eff, "term": _bench_term(eff, kind, shape),
                                     "where": {"sessions": [s.header.session_id], "channel": response},
                                     "reason": failed["detail"], "prediction": failed, "p_value": p,
                                     "parameters": {t: {"value": float(e_fit.params[e_fit.terms.index(t)]),
                                                        "stderr": float(e_fit.stderr[e_fit.terms.index(t)])}
                                                    for t in extra}})
                    falsified.append((s, response, eff, extra, e_fit, failed))
                    accepted.add(eff)
                    step.pop(0)
                if not step:
                    break
                p, F, eff, extra, detail, e_fit, shape = step[0]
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
                if eff in untestable:  # its prediction cannot be tested: never a finding
                    f.status = "unresolved: " + untestable.pop(eff)
                    unresolved.append(f)
                elif gain > 1.0:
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
    for sess, response, eff, extra, e_fit, failed in falsified:
        unexplained.append(_spring_entry(campaign, sess, response, extra, e_fit, failed))
    return findings, unresolved, tested, unexplained, rejected


#: a stiffness-session curve term -> the flexure-spring moment it is, with the power of theta_f
#: (the records' library uses the same names for the same moment, so that one term has one name in every scope)
_SPRING_TERMS = {"flexure_V^3": ("stiffness k3 theta^3 (hardening spring)", "k3", 3),
                 "flexure_V^2": ("stiffness k2 theta^2 (asymmetric spring)", "k2", 2)}


def _spring_entry(campaign: Campaign, sess: Any, response: str, extra: list[str], e_fit: Any,
                  failed: dict[str, Any]) -> dict[str, Any]:
    """An *unexplained* entry for a stiffness-session curve that is not the bridge's (its prediction of the
    angle session failed), with the flexure-spring moment it is as the proposal.

    The applied moment that holds the flexure at ``theta_f`` balances its spring moment
    ``M_theta_f theta_f - k_n theta_f^n`` (``k3 > 0``: a hardening spring), so the session's regression
    with ``flexure_V`` replaced by the angle the (linear) bridge reads, ``(V - zero) K_f``, has ``k_n`` as
    the coefficient of the power term.  Its standard error adds ``K_f``'s."""
    term = extra[0]
    prop = None
    if term in _SPRING_TERMS:
        label, name, n = _SPRING_TERMS[term]
        angle = next(x for x in campaign.bench if x.header.kind == "flexure_angle")
        try:
            fa = fit_regression("flexure_angle", angle.points, "flexure_V",
                                _baseline_terms("flexure_angle", "flexure_V", set(), angle.points))
            a1, zero = fa.param("applied_angle_rad"), fa.param("const") if "const" in fa.terms else 0.0
            rel_a1 = float(fa.stderr[fa.terms.index("applied_angle_rad")]) / abs(a1)
            d2 = sess.points.copy()
            d2["flexure_V"] = (d2["flexure_V"].to_numpy(dtype=float) - zero) / a1
            f2 = fit_regression(sess.header.kind, d2, response, tuple(e_fit.terms))
            f0 = fit_regression(sess.header.kind, d2, response, tuple(t for t in e_fit.terms if t != term))
            j = f2.terms.index(term)
            k, se_k = float(f2.params[j]), float(f2.stderr[j])
            se_k = math.hypot(se_k, n * rel_a1 * k)
            prop = {"term": label, "parameters": {label: {"value": k, "stderr": se_k, "unit": f"ft-lb/rad^{n}",
                                                          "symbol": name}},
                    "evidence": [f"curvature ({term}) in the flexure-stiffness session {sess.header.session_id}",
                                 f"the flexure-angle session {failed['session']} (the same bridge) does not "
                                 "show it"],
                    "rms_before": float(f0.resid_std), "rms_after": float(f2.resid_std),
                    "units": "ft-lb (the session's applied moment)", "scope": "bench"}
        except (StopIteration, RankDeficientError, FitError, InputDataError, KeyError, ValueError):
            prop = None
    return {"where": {"records": [], "sessions": [sess.header.session_id], "channel": response,
                      "detail": f"curvature ({term}) that the same bridge's other session does not show"},
            "detail": "a curve in a bench session that no catalogue term explains: " + failed["detail"]
                      + (f"; best generic term: {prop['term']}" if prop else ""),
            "signature": {"sessions": [sess.header.session_id], "channel": response,
                          "part": f"curvature in {term}", "prediction_failed": failed},
            "proposal": prop}


def _describe_bench(session: Any, fit: Any, outliers: list[int]) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Signature (which points, against which load, time and direction) and best generic regressors of
    what a bench session's final regression leaves (:mod:`stingcal.unexplained`)."""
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
