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
