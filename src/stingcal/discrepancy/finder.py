"""The finder's entry points: :func:`diagnose_campaign` over every scope, and :func:`oracle_strength`."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import scipy.optimize
import scipy.stats

from ..constants import Constants
from ..effects import EFFECTS, check_terms, moves
from ..effects.bridges import KIND_RESPONSE
from ..errors import FitError, RankDeficientError, StingcalError
from ..formats import Campaign
from ..history import moved_constants
from ..session_fits import fit_regression
from ..steady import unsteady_records
from .bench import _baseline_terms, _bench_candidates, _bench_scope
from .harmonics import _harmonic_scope
from .records_fit import (_constants, _fit_records, _record_items, _sting_calibrated, _sting_source, _weighted_fit,
                          records_misfit)
from .records_scope import _records_scope
from .results import CATALOGUE, Diagnosis, Finding, _records_refs


# --------------------------------------------------------------------------- entry point
def diagnose_campaign(campaign: Campaign, baseline: tuple[str, ...] = (), alpha: float = 0.01,
                      constants: Constants | None = None, history: dict[str, Any] | None = None) -> Diagnosis:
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
    history : the rig's history across its versions (:func:`stingcal.history.analyse`, as the store's
        ``history_report`` gives it; the caller passes it in, the finder reads no store).  The constants
        its drift detector flagged are listed in the diagnosis (``history``); a flexure stiffness that
        drifts across calibrations is evidence for a stiffness trend in time: the records' generic
        proposal tries that term first and says what the history shows.
    """
    unknown = check_terms(list(baseline))
    if unknown:
        raise StingcalError(f"unknown baseline effect(s): {'; '.join(unknown)}")
    base = set(baseline)
    alpha = _route_level(campaign, alpha)
    moved = moved_constants(history or {})
    unresolved, unexplained, tested, rejected = [], [], [], []
    f_r: list[Finding] = []
    f_h: list[Finding] = []
    f_b: list[Finding] = []
    residuals: dict[str, Any] = {}
    try:
        f_b, u_b, t_b, x_b, rejected = _bench_scope(campaign, base, alpha)
        unresolved += u_b
        tested += t_b
        unexplained += x_b
    except Exception as exc:  # noqa: BLE001 - a step that cannot proceed is reported, never a traceback
        unexplained.append(_failed("bench sessions", exc, [s.header.session_id for s in campaign.bench]))
    signal_problems, campaign = _set_aside_unsteady(campaign)
    if campaign.runs and campaign.rig is not None:
        # the records are fitted with bench constants that already carry what the bench scope found
        bench_effects = base | {f.term for f in f_b}
        try:
            c = constants if constants is not None and not f_b else _constants(campaign, bench_effects)
            if c is not None:
                src = _sting_source(campaign, c)
                # a spring the bench stiffness session shows acts on the records too: their proposal tries it first
                prefer = tuple(u["proposal"]["term"] for u in unexplained
                               if (u.get("proposal") or {}).get("scope") == "bench") + _history_prefers(moved)
                stiff = next((s for s in campaign.bench if s.header.kind == "flexure_stiffness"), None)
                stiff_terms = () if stiff is None else _baseline_terms(
                    "flexure_stiffness", KIND_RESPONSE["flexure_stiffness"], bench_effects, stiff.points)
                f_r, u_r, t_r, x_r, residuals = _records_scope(campaign, c, base, alpha, src, prefer, stiff_terms)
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
            f_h, t_h, r_h, x_h = _harmonic_scope(campaign, base, alpha)
            tested += t_h
            rejected += r_h
            unexplained += x_h
        except Exception as exc:  # noqa: BLE001
            unexplained.append(_failed("record harmonics", exc, [r.header.run_id for r in campaign.runs]))
    # one list over the scopes: the most significant scope head first, each scope's acceptance order kept
    _join_spring_evidence(unexplained)
    _join_history_evidence(unexplained, moved)
    # candidates that fitted significantly but were not physical (out of bounds, undetermined)
    rejected += [{"effect": t["effect"], "term": t["effect"] + (f":{t['channel']}" if t.get("channel") else ""),
                  "where": {"records": residuals.get("records", []), "step": t.get("step")},
                  "reason": t["rejected"], "p_value": t["p_value"]}
                 for t in tested if t.get("rejected") and t.get("p_value", 1.0) < alpha]
    return Diagnosis(findings=_merge_by_p([f_b, f_r, f_h]),
                     unresolved=unresolved, unexplained=unexplained, baseline=tuple(baseline),
                     candidates_tested=tested, residuals=residuals, rejected=rejected,
                     signal_problems=signal_problems, history=_history_section(history, moved))


#: the generic records term a drifting flexure stiffness points to (:func:`stingcal.unexplained.record_library`)
_STIFFNESS_TREND = "stiffness trend with time of day"


def _history_prefers(moved: list[dict[str, Any]]) -> tuple[str, ...]:
    """The records' generic terms the history points to: a stiffness trend when ``M_theta_f`` moved."""
    return (_STIFFNESS_TREND,) if any(m["constant"] == "M_theta_f" for m in moved) else ()


def _moved_text(m: dict[str, Any]) -> str:
    return (f"{m['constant']} {'stepped' if m['kind'] == 'step' else 'drifts'} across the calibrations "
            f"(flagged at {m['flagged_at']}, alarm at {m['alarm_at']}: {m['statistic']:.2f} times the detector's "
            f"threshold; {'step' if m['kind'] == 'step' else 'rate'} {m['estimate']:.4g} {m['unit']})")


def _join_history_evidence(unexplained: list[dict[str, Any]], moved: list[dict[str, Any]]) -> None:
    """A proposal of a stiffness trend in time says so when the flexure stiffness also moved across the rig's
    calibrations (the same drift seen by the bench over months and by the records within the campaign)."""
    stiff = [m for m in moved if m["constant"] == "M_theta_f"]
    for u in unexplained:
        prop = u.get("proposal") or {}
        if stiff and _STIFFNESS_TREND in (prop.get("term") or ""):
            prop.setdefault("evidence", []).append("the calibration history agrees: " + _moved_text(stiff[0]))


def _history_section(history: dict[str, Any] | None, moved: list[dict[str, Any]]) -> dict[str, Any]:
    """What the diagnosis says of the rig's history: the constants that moved, and what was watched (nothing
    when no constant has the three independent versions the detector needs: a rig's first calibration)."""
    if not history or not any(d.get("versions_tested", 0) >= 3 for d in history.get("drift", {}).values()):
        return {}
    det = history.get("detector", {})
    return {"moved": moved, "explanations": [_moved_text(m) for m in moved],
            "constants_watched": sorted(history.get("drift", {})),
            "versions": len(history.get("versions", [])) or None,
            "false_alarm_per_history": det.get("false_alarm_per_history")}


def _join_spring_evidence(unexplained: list[dict[str, Any]]) -> None:
    """A flexure-spring moment acts on the bench stiffness session and on the records alike: when both scopes
    propose the same power of ``theta_f``, each proposal says what the other found, whether they agree
    (z of the difference) and their inverse-variance mean."""
    bench = [u["proposal"] for u in unexplained if (u.get("proposal") or {}).get("scope") == "bench"]
    recs = [u["proposal"] for u in unexplained if (u.get("proposal") or {}).get("scope") == "records"]
    for b in bench:
        (key, pb), = b["parameters"].items()
        name = pb.get("symbol", key)
        for r in recs:
            if key not in r["parameters"]:
                continue
            pr = r["parameters"][key]
            se = math.hypot(pb["stderr"], pr["stderr"])
            z = (pr["value"] - pb["value"]) / se if se > 0 else math.inf
            w = [1 / max(p["stderr"], 1e-300) ** 2 for p in (pb, pr)]
            mean = (w[0] * pb["value"] + w[1] * pr["value"]) / sum(w)
            both = {"value": mean, "stderr": math.sqrt(1 / sum(w)), "unit": pb["unit"], "z_bench_vs_records": z,
                    "consistent": abs(z) < 3}
            for p, other in ((b, "records"), (r, "bench flexure-stiffness session")):
                p.setdefault("evidence", []).append(
                    f"the {other} give{'s' if other == 'records' else ''} {name} = "
                    f"{(pr if other == 'records' else pb)['value']:.4g} +- "
                    f"{(pr if other == 'records' else pb)['stderr']:.2g} ({'agrees' if abs(z) < 3 else 'disagrees'}:"
                    f" z = {z:.1f})")
                p["joint"] = {name: both}


def _set_aside_unsteady(campaign: Campaign) -> tuple[list[dict[str, Any]], Campaign]:
    """The forced vacuum and bench records that are not steady over their fitted span
    (:mod:`stingcal.steady`), and the campaign without them when enough records remain to fit the tare
    equations (three); a record whose transient lasts it whole is one too.  A signal problem is named,
    never explained by a physics term."""
    problems = [p for _, p in unsteady_records(r for r in campaign.runs
                                                if r.header.condition in ("vacuum", "bench"))]
    bad = {p["record"] for p in problems}
    kept = [r for r in campaign.runs if r.header.run_id not in bad]
    usable = [r for r in kept if r.header.condition in ("vacuum", "bench")]
    if bad and len(usable) >= 3:
        for p in problems:
            p["set_aside"] = True
        return problems, dataclasses.replace(campaign, runs=kept)
    for p in problems:
        p["set_aside"] = False
        p["detail"] += "; kept in the fit: too few steady records remain"
    return problems, campaign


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


def misfit_strength(campaign: Campaign, noise_free: Campaign, baseline: tuple[str, ...], alpha: float = 0.01,
                    reference: Campaign | None = None) -> dict[str, float]:
    """How strong an effect of *unknown* form is: what the baseline cannot absorb of the noise-free twin.

    For physics the catalogue does not hold there is no true term to add (:func:`oracle_strength`);
    an oracle that knew its form exactly would test the one direction of its signal left after the
    baseline's parameters are fitted, with noncentrality ``lambda`` = the whitened residual of the
    baseline on the noise-free twin (``noise_free``: the same rig and physics without noise).  The
    records' part is :func:`records_misfit`'s ``rss_misfit`` (1 = the records' noise); each bench
    session's part is its baseline regression's residual sum of squares on the twin over the noisy
    session's noise variance, estimated model-free as ``(RSS_noisy - RSS_twin) / dof`` (its mean is the
    noise variance whatever the misfit).  ``reference``: the noise-free twin *without* the effect; what
    the baseline leaves of it (the rig's own physics the baseline does not hold, e.g. a sting mode above
    the records' Nyquist frequency) is subtracted, part by part.  The strength is ``sqrt(lambda) / z``
    with ``z`` the two-sided normal quantile at the level :func:`oracle_strength` tests a records
    candidate at: 1 is where such an oracle detects the effect half the time, the scale of the
    catalogue's strengths.  Used to score blind cases, never by :func:`diagnose_campaign`.
    """
    parts = _misfit_parts(campaign, noise_free, baseline)
    if reference is not None:
        ref = _misfit_parts(campaign, reference, baseline)
        parts = {k: max(v - ref[k], 0.0) for k, v in parts.items()}
        parts.update({f"{k}_reference": v for k, v in ref.items()})
    z = float(scipy.stats.norm.isf(_route_level(campaign, alpha) / 8 / 2))
    lam = parts["lambda_bench"] + parts["lambda_records"]
    return {"strength": math.sqrt(lam) / z, "lambda": lam, "z": z, **parts}


def _misfit_parts(campaign: Campaign, noise_free: Campaign, baseline: tuple[str, ...]) -> dict[str, float]:
    """The baseline's whitened misfit of a noise-free twin: bench sessions and records (:func:`misfit_strength`)."""
    base = set(baseline)
    lam_bench = 0.0
    twins = {s.header.session_id: s for s in noise_free.bench}
    for s in campaign.bench:
        t = twins.get(s.header.session_id)
        if t is None:
            continue
        kind, response = s.header.kind, KIND_RESPONSE[s.header.kind]
        terms = _baseline_terms(kind, response, base, s.points)
        try:
            noisy = fit_regression(kind, s.points, response, terms)
            clean = fit_regression(kind, t.points, response, terms)
        except (RankDeficientError, FitError):
            continue
        rss_n, rss_c = float(noisy.result.ssr), float(clean.result.ssr)
        var = (rss_n - rss_c) / max(noisy.dof, 1)
        if var > 0:
            lam_bench += rss_c / var
    lam_records = 0.0
    if campaign.runs and campaign.rig is not None:
        lam_records = float(records_misfit(campaign, noise_free, _records_refs(base), tuple(baseline))["rss_misfit"])
    return {"lambda_bench": lam_bench, "lambda_records": lam_records}
