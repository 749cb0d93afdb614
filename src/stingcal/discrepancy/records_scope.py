"""The records scope's decisions: forward selection among the record hypotheses, leave-one-out stability,
unresolved and unexplained mismatches."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import scipy.optimize
import scipy.stats

from ..calibration import stiffness_time
from ..constants import Constants
from ..effects import RigLimits, inadmissible, moves, record_parameters_of
from ..effects.channel import DELAY_CHANNELS
from ..errors import FitError, RankDeficientError, StingcalError
from ..formats import Campaign
from ..model import G_ACCEL_FPS2
from ..unexplained import (CATALOGUE_EQUIVALENT, harmonic_orders, is_saturated, propose,
                           record_library, records_signature)
from .generic_fit import (SPRING, _covariates, _fit_beside, _flexure_lagged, _library_step,
                          _spring_by_bench_and_records)
from .records_fit import (_fit_records, _layout, _needs_sting, _own, _own_columns, _own_values, _physical_sting,
                          _prior_of, _Rec, _RecFit, _record_items, _redundant, _residuals, _sting_calibrated,
                          _weighted_fit, _whitening)
from .results import _RECORD_EFFECTS, CATALOGUE, Finding, _covered, _records_refs


def _records_scope(campaign: Campaign, c: Constants, baseline: set[str], alpha: float, sting_src: str,
                   prefer: tuple[str, ...] = (), stiffness_terms: tuple[str, ...] = ()
                   ) -> tuple[list[Finding], list[Finding], list[dict], list[dict], dict]:
    """The records' scope; ``stiffness_terms``: the flexure-stiffness session's baseline regression terms (a
    generic spring is judged on that session's curve as well as the records)."""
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
    rigid = _rigid_sting(c)
    poles_unusable = False
    if cur.sting_rows and rigid:
        # the bench shows the sting rigid: its modes lie above the band, and a second pole the model cannot
        # reach is left out from the first fit (for a sting the bench sees bend, the poles carry evidence of
        # the missing physics too: a friction's on the sting mode)
        without, w_without = _weighted_fit(items, c, effects, sting_src, False)
        if _poles_unusable(cur, without):
            cur, whiten, poles_unusable = without, w_without, True
    start = cur
    # the trend's zero as the records' model counts it (the calibration's), else the campaign's own bench
    t_ref = c.t_stiffness_s if c.t_stiffness_s is not None else stiffness_time(campaign.bench)
    limits = _rig_limits(items, c)
    findings, unresolved, tested = [], [], []
    while True:
        step = []
        rows = cur.sting_rows  # every candidate of a step is fitted to the same rows
        for e in cand_names:
            if e in cur.effects or _needs_sting(e) and not moves(cur.effects) or _redundant(e, cur.effects):
                continue
            try:
                f = _fit_records(items, c, cur.effects + (e,), sting_src, whiten, rows, cur.params,
                                 max_nfev=_STEP_NFEV, explore=_physical_sting(cur.params))
            except (np.linalg.LinAlgError, ArithmeticError, ValueError, StingcalError):
                continue
            p_add = f.k - cur.k
            dof = f.n - f.k
            if dof <= 0 or p_add <= 0 and not moves((e,)):
                continue
            p_add = max(p_add, 1)
            F = ((cur.rss - f.rss) / p_add) / (f.rss / dof) if f.rss > 0 else math.inf
            p = float(scipy.stats.f.sf(F, p_add, dof)) if math.isfinite(F) else 0.0
            wrong = _unphysical(f, e, items, _prior_of(c).names, limits)
            if e == "sting_motion" and rigid:
                wrong = wrong + [rigid]
            tested.append({"effect": e.split(":")[0], "channel": e.split(":")[1] if ":" in e else None,
                           "step": len(findings) + len(unresolved) + 1, "F": F, "p_value": p,
                           **({"rejected": "; ".join(wrong)} if wrong else {})})
            if not wrong:
                step.append((p, F, e, f))
        if not step:
            break
        step.sort(key=lambda r: (r[0], -r[1]))
        p, F, e, f = step[0]
        if p >= alpha / len(step):
            break
        size_note = _size_unresolved(f, e, items, _prior_of(c).names)
        # a size zero within its errors is not named whatever the held-out records say: their check is not run
        loo = ({"held_out_improved": False, "stable": True} if size_note else
               _leave_one_out(items, c, cur.effects, e, sting_src, whiten, rows, cur.params, f.params))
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
            if _poles_unusable(with_rows, f):
                poles_unusable, new_rows = True, False
            else:
                f = with_rows
        whiten = _whitening(items, c, f.effects, sting_src, f.x, new_rows)
        cur = _fit_records(items, c, f.effects, sting_src, whiten, new_rows, f.params)
        # rms_before/rms_after stay those of this step's fits (same rows, same weights): comparable
        if loo["held_out_improved"] and loo["stable"] and not size_note:
            findings.append(finding)
            _second_look(unresolved, findings, items, c, cur, whiten, sting_src, finding.term)
        else:
            finding.status = "unresolved: " + (size_note or ("not stable across records" if not loo["stable"]
                                                             else "does not improve the held-out records"))
            unresolved.append(finding)
    unexplained = []
    dof = cur.n - cur.k
    if dof > 0:
        chi2_p = float(scipy.stats.chi2.sf(cur.rss, dof))
        if chi2_p < alpha:
            worst = items[int(np.argmax(cur.per_record))].run_id
            # the generic library differentiated through the final fit, once: the proposal and the second look
            lib = _generic_columns(items, c, cur, whiten, sting_src, t_ref)
            sig, prop = _describe_records(items, c, cur, whiten, lib, prefer)
            spring = None if prefer else _spring_by_bench_and_records(campaign, c, stiffness_terms, prop, items, cur,
                                                                      whiten, sting_src, t_ref)
            if spring is not None:
                sig, prop = _describe_records(items, c, cur, whiten, lib, (SPRING,))
                if prop is not None and prop["term"].startswith(SPRING):
                    prop["evidence"] = [e for e in prop["evidence"] if not e.startswith(SPRING)] + [spring]
            unexplained.append({"where": {"records": sig.get("records", [worst]), "sessions": [],
                                          "channel": sig.get("channel", ""),
                                          "detail": f"tare-equation residual chi2 = {cur.rss:.3g} on {dof} dof "
                                                    f"(p = {chi2_p:.2g}); largest in {worst}"},
                                "detail": "the oscillation records disagree with the model beyond their noise and "
                                          "no catalogue effect explains it"
                                          + (f"; best generic term: {prop['term']}" if prop else ""),
                                "signature": sig, "proposal": prop, "chi2": float(cur.rss), "dof": int(dof),
                                "birge_ratio": math.sqrt(max(cur.rss / dof, 1.0))})
            if prop is not None:
                _second_look_against(prop, findings, unresolved, items, c, cur, alpha, whiten, sting_src, t_ref)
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
        if _size_unresolved(cur, f.term, items, _prior_of(c).names):
            continue
        loo = _leave_one_out(items, c, base, f.term, sting_src, whiten, cur.sting_rows, cur.params, cur.params)
        if loo["held_out_improved"] and loo["stable"]:
            f.status = f"accepted on a second look, after {after}"
            f.held_out = {k: v for k, v in loo.items() if isinstance(v, float)}
            unresolved.remove(f)
            findings.append(f)



def _generic_columns(items: list[_Rec], c: Constants, fit: _RecFit, whiten: list[np.ndarray], sting_src: str,
                     t_ref: float | None = None) -> dict[str, tuple[np.ndarray, str]]:
    """The generic library as columns of the final fit's residual: each term's per-record stiffness and
    damping differentiated through the whole records' model (tare equations and sting-pole rows), and a
    lag of the flexure channel (the catalogue lags only the beam and sting channels against it)."""
    cov = _covariates(items, c, whiten)

    def resid(rs: list[_Rec]) -> np.ndarray:
        return _residuals(fit.x, rs, c, fit.effects, sting_src, whiten, sting_rows=fit.sting_rows)

    cols: dict[str, tuple[np.ndarray, str]] = {}
    for name, (K, C, unit) in record_library(cov, t_ref).items():
        h = _library_step(K, C)
        plus = [replace(it, dK=h * K[k], dC=h * C[k]) for k, it in enumerate(items)]
        minus = [replace(it, dK=-h * K[k], dC=-h * C[k]) for k, it in enumerate(items)]
        cols[name] = ((resid(plus) - resid(minus)) / (2 * h), unit)

    def shifted(tau: float) -> list[_Rec]:
        return [_flexure_lagged(it, tau) for it in items]

    cols["lag of the flexure channel"] = ((resid(shifted(1e-6)) - resid(shifted(-1e-6))) / 2e-6, "s")
    return cols



def _describe_records(items: list[_Rec], c: Constants, fit: _RecFit, whiten: list[np.ndarray],
                      lib: dict[str, tuple[np.ndarray, str]], prefer: tuple[str, ...] = ()
                      ) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Signature and best generic term (of ``lib``, :func:`_generic_columns`) of what the records' final fit
    leaves (:mod:`stingcal.unexplained`)."""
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
    prop = propose(fit.r, fit.jac, lib, prefer=prefer)
    if prop is not None:
        prop["scope"] = "records"
        prop["evidence"] = _evidence(sig) + [f"{t}: the bench points to it" for t in prop["term"].split(" + ")
                                             if t in prefer]
        same = {CATALOGUE_EQUIVALENT.get(t) for t in prop["term"].split(" + ")}
        if len(same) == 1 and None not in same:
            # the catalogue term under another name: report it as that effect's signal, not new physics
            prop["catalogue_equivalent"] = same.pop()
    return sig, prop


def _evidence(sig: dict[str, Any]) -> list[str]:
    """What a records proposal rests on, in words: harmonic orders per channel, the covariates the residual
    follows, in phase or in quadrature."""
    out = [f"the residual is {sig.get('part', '')}"]
    for ch, orders in (sig.get("harmonics") or {}).items():
        if orders:
            out.append(f"{ch}: " + ", ".join(f"{o} in {n} records" for o, n in orders.items()))
    out += [f"follows {d['on']} (Spearman rho {d['spearman_rho']:+.2f}, p = {d['p_value']:.2g})"
            for d in sig.get("depends_on", []) if d["p_value"] < 0.05]
    return out


def _second_look_against(prop: dict[str, Any], findings: list[Finding], unresolved: list[Finding],
                         items: list[_Rec], c: Constants, fit: _RecFit, alpha: float, whiten: list[np.ndarray],
                         sting_src: str, t_ref: float | None) -> None:
    """Demote an accepted records finding that the best generic term explains as well: with the generic
    term in the model, taking the finding out must still worsen the fit significantly, or the catalogue
    effect was only the nearest look-alike of physics it does not hold.

    Both models are fitted with the generic terms (:func:`_fit_beside`), the one without the finding from
    its null: not the final fit with the finding's columns left out, which holds the finding's parameters
    at their fitted values, its signal still in the model (a lag of -1.1e-5 s standing in for a loss
    ``c / omega`` stayed "significant" beside the loss that explains the records to their noise)."""
    chosen = prop["term"].split(" + ")
    n = len(fit.r)
    for f in [f for f in findings if f.term in fit.effects and not f.where.get("sessions")]:
        own = _own_columns(fit, f.term, items, _prior_of(c).names)
        # fair rivals only: a generic term that is this effect under another name is the effect itself, and a
        # saturated one (a parameter per record) fits any per-record pattern: neither can demote it
        rivals = [g for g in chosen if CATALOGUE_EQUIVALENT.get(g) != f.effect and not is_saturated(g)]
        if not own or not rivals:
            continue
        try:
            rssA, kA, _, _ = _fit_beside(items, c, fit.effects, sting_src, whiten, fit.sting_rows, fit.params,
                                         rivals, t_ref)
            rssB, _, gB, _ = _fit_beside(items, c, tuple(e for e in fit.effects if e != f.term), sting_src, whiten,
                                         fit.sting_rows, fit.params, rivals, t_ref)
            if rssA > rssB:
                # the model with the finding nests the one without it: fitting worse, its Gauss-Newton steps left
                # the valley (seen: 1.5e6 against 1291), so it starts again from the generic terms' fit without
                # it (in that case still 1.3e5: the rule below decides)
                rssA, kA, _, _ = _fit_beside(items, c, fit.effects, sting_src, whiten, fit.sting_rows, fit.params,
                                             rivals, t_ref, g0=gB)
        except (FitError, RankDeficientError, np.linalg.LinAlgError):
            continue
        if rssA > rssB * (1.0 + 1e-6):
            continue  # a failed fit of the nesting model is no evidence either way: the finding stands
        dof = max(n - kA, 1)
        F = ((rssB - rssA) / len(own)) / max(rssA / dof, 1e-300)
        p = float(scipy.stats.f.sf(F, len(own), dof))
        if p >= alpha:
            f.status = (f"unresolved: the generic term {' + '.join(rivals)} explains its signal as well "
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


#: whitened RSS margin by which the same effect on two channels must differ for the finder to name one
CHANNEL_MARGIN = 4.0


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
             if r[2].partition(":")[0] == eff and r[2] != e and r[3].rss - f.rss < CHANNEL_MARGIN]
    if close:
        finding.where["alternatives"] = close
        finding.where["detail"] += ("; the same effect on " + ", ".join(c["channel"] for c in close)
                                    + " fits nearly as well (RSS within 4): the channel is not certain")


#: standard errors within which a bench compliance counts as zero (the bench cannot tell it from rigid)
_RIGID_SIGMAS = 3.0


def _rigid_sting(c: Constants) -> str:
    """Why sting motion cannot explain the records when the sting bench session showed the sting rigid
    (both direct compliances, ``dz/dF`` and ``dtheta_s/dM``, within :data:`_RIGID_SIGMAS` standard errors
    of zero), else ``""``.  Sting motion is fixed by the compliance the bench measured (physics.md 8.1)."""
    if not _sting_calibrated(c):
        return ""
    names = list(c.cov_names)
    out = []
    for n in ("dz_dF", "dtheta_s_dM"):
        if n not in names:
            return ""
        se = math.sqrt(max(float(np.asarray(c.cov)[names.index(n), names.index(n)]), 0.0))
        v = c.value(n)
        if se <= 0 or abs(v) > _RIGID_SIGMAS * se:
            return ""
        out.append(f"{n} = {v:.3g} +- {se:.2g}")
    return ("the sting bench session shows the sting rigid (" + ", ".join(out) + "): sting motion fixed by that "
            "compliance cannot explain the records")


def _rig_limits(items: list[_Rec], c: Constants) -> RigLimits:
    """The rig's limits on a term's parameters, from the records (:class:`~stingcal.effects.RigLimits`)."""
    length = max((it.ctx.length for it in items), default=math.inf)
    drives = []
    for it in items:
        if it.technique == "forced" and "beam_V" in it.dm.phasors:
            drives.append(abs(c.K_b * it.dm.phasors["beam_V"]))
        elif "flexure_V" in it.dm.phasors:  # a free record: the spring's moment at its amplitude
            drives.append(abs(c.M_theta_f * c.K_f * it.dm.phasors["flexure_V"]))
    periods = [float(np.median(np.diff(it.record.t_s))) for it in items
               if it.record is not None and len(it.record.t_s) > 1]
    weight = max((it.ctx.m * G_ACCEL_FPS2 for it in items), default=math.inf)
    return RigLimits(model_length_ft=3.0 * length, drive_moment_ftlb=min(drives, default=math.inf),
                     sample_period_s=max(periods, default=math.inf),
                     pendulum_stiffness_ftlb_per_rad=weight * length)


def _unphysical(f: _RecFit, e: str, items: list[_Rec], cal_names: tuple[str, ...], limits: RigLimits
                ) -> list[str]:
    """Why the effect's fitted parameters are not physical (:func:`stingcal.effects.inadmissible`): the sign
    physics rules out by more than 2 standard errors (negative friction or damping would feed energy in),
    an infinite or undefined standard error, or a size beyond the rig's limits."""
    names = [n for n, _, _ in _layout(f.effects, items, cal_names, f.sting_rows)]
    prms = record_parameters_of(e)
    values = {p.name: float(f.x[names.index(p.name)]) for p in prms if p.name in names}
    ses = {p.name: (math.sqrt(f.cov[i, i]) if np.isfinite(f.cov[i, i]) and f.cov[i, i] >= 0 else math.inf)
           for p in prms if p.name in names for i in [names.index(p.name)]}
    return inadmissible(prms, values, ses, limits)


#: evaluations a leave-one-out fold's warm-started fit may take
_LOO_NFEV = 300
#: evaluations a step's candidate fit, warm-started from the current model, may take (a candidate beside a
#: sting fitted from the records crawled 13 s along the tip inertia's flat valley)
_STEP_NFEV = 500


def _poles_unusable(with_rows: _RecFit, without: _RecFit) -> bool:
    """Whether the free records' second pole is not a sting mode the model can reproduce: with its rows the
    fit is far above the noise (10 per degree of freedom), without them near it (4).  A nearly rigid sting's
    modes lie far above the band (a 3.6e7 lb-ft^2 sting's plunge mode at 516 Hz in 1 kHz records): the pole
    the demodulation finds there is not one the model can reach, and from the first fit on it would have
    asked for a tip inertia of 8 slug-ft^2 (a clean rig reported unexplained at chi2 1.45e6)."""
    return (with_rows.rss / max(with_rows.n - with_rows.k, 1) > 10
            and without.rss / max(without.n - without.k, 1) < 4)


#: the level of the Wald test of a step winner's own parameters (its size told apart from zero)
SIZE_LEVEL = 0.05


def _size_unresolved(f: _RecFit, e: str, items: list[_Rec], cal_names: tuple[str, ...]) -> str | None:
    """Why the size of ``e`` in the fit ``f`` is not told apart from zero, or None.

    The step's F test compares residuals; the Wald test of the term's own parameters, ``v' C^-1 v`` on
    their covariance, compares their values with their standard errors.  For a model linear in them the two
    agree (``F = t^2`` for one parameter).  Where the F test passes and the Wald test does not, the
    residual fell because the model's other parameters moved to another point (a sting fitted from the
    records has a valley of them), and the effect's size is zero within its errors: no effect is named on
    that.  A sting fitted from the records is judged by its held-out records instead (its five parameters
    are correlated by that valley until the sting poles join).
    """
    if moves((e,)):
        return None
    cols = _own_columns(f, e, items, cal_names)
    if not cols:
        return None
    idx = [i for i, _, _ in cols]
    v = f.x[idx]
    C = f.cov[np.ix_(idx, idx)]
    if not np.all(np.isfinite(C)):
        return None  # an undetermined size is the bounds' to reject (effects.inadmissible), not this rule's
    try:
        L = np.linalg.cholesky(C)  # not positive definite (a covariance inverted past its precision): no verdict
    except np.linalg.LinAlgError:
        return None
    u = np.linalg.solve(L, v)
    W = float(u @ u)
    if not math.isfinite(W) or W >= scipy.stats.chi2.isf(SIZE_LEVEL, len(idx)):
        return None
    z = ", ".join(f"{n} = {f.x[i]:.3g} +- {math.sqrt(max(f.cov[i, i], 0.0)):.2g}" for i, n, _ in cols)
    return (f"its size is zero within its errors ({z}; Wald chi2 {W:.2f} on {len(idx)} dof): the residual's "
            "fall is the model's other parameters moving, not this effect")


#: how many records the leave-one-out check holds out in turn (spread over the records)
LOO_FOLDS = 6


def loo_folds(n: int) -> np.ndarray:
    """The records (indices of ``n``) the leave-one-out check holds out in turn: up to :data:`LOO_FOLDS`,
    spread evenly from the first to the last."""
    return np.unique(np.linspace(0, n - 1, min(n, LOO_FOLDS)).round().astype(int))


def _records_sting(p: dict[str, float]) -> bool:
    """Whether ``p`` holds a physical sting fitted from the records (the folds' start that needs no restarts)."""
    return "sting_G11" in p and _physical_sting(p)


def _leave_one_out(items: list[_Rec], c: Constants, effects: tuple[str, ...], e: str, sting_src: str,
                   whiten: list[np.ndarray], rows: bool = False, start: dict[str, float] | None = None,
                   start_e: dict[str, float] | None = None) -> dict[str, Any]:
    """Fit without each record in turn; predict it with and without the effect; sizes of the effect.

    A fold's fits start from the fits to every record and, where that start holds a physical sting fitted
    from the records (:func:`_records_sting`), do not restart (each restart searches the sting's valley again
    to its evaluation limit).  A base model that lacks
    a real effect stays above the noise, and a fold fit that crawls is then under-converged, which favours the
    extension.  So before the held-out records count as improved, the base's folds are refitted with the
    restarts (the extension's stay as they are: an under-converged extension can only count against it).
    """
    gain_base, gain_ext, sizes, ses = 0.0, 0.0, [], []
    used: list[tuple[int, list[_Rec], list[np.ndarray], float]] = []
    folds = loo_folds(len(items))
    start = start or {}
    for k in folds:
        rest = [it for j, it in enumerate(items) if j != k]
        wrest = [w for j, w in enumerate(whiten) if j != k]
        if len(rest) < 2 or (e.startswith("C_")):
            continue
        try:
            # warm-started from the fit to every record, a fold's optimum is near: a capped fit reaches it (an
            # ill-conditioned sting-from-records fold crawled for 10 s toward digits the prediction never uses)
            fb = _fit_records(rest, c, effects, sting_src, wrest, rows, start, max_nfev=_LOO_NFEV,
                              explore=_physical_sting(start), restarts=not _records_sting(start))
            se = {**start, **(start_e or {})}
            fe = _fit_records(rest, c, effects + (e,), sting_src, wrest, rows, se, max_nfev=_LOO_NFEV,
                              explore=_physical_sting(se), restarts=not _records_sting(se))
        except (np.linalg.LinAlgError, ArithmeticError, ValueError, StingcalError):
            continue
        held = [items[k]]
        # predict the held-out record: its own damper damping is refitted (a nuisance), everything else fixed
        pb = _predict(held, c, effects, sting_src, [whiten[k]], fb, rest)
        used.append((k, rest, wrest, pb))
        gain_base += pb
        gain_ext += _predict(held, c, effects + (e,), sting_src, [whiten[k]], fe, rest)
        lay = _layout(effects + (e,), rest, _prior_of(c).names, rows)
        names = [n for n, _, _ in lay]
        for n, _ in _own(e):
            i = names.index(n)
            sizes.append(fe.x[i])
            ses.append(math.sqrt(max(fe.cov[i, i], 1e-300)))
    if gain_ext < gain_base and _records_sting(start):
        gain_base = 0.0
        for k, rest, wrest, pb in used:
            try:
                fb = _fit_records(rest, c, effects, sting_src, wrest, rows, start, max_nfev=_LOO_NFEV,
                                  explore=True)
                pb = _predict([items[k]], c, effects, sting_src, [whiten[k]], fb, rest)
            except (np.linalg.LinAlgError, ArithmeticError, ValueError, StingcalError):
                pass
            gain_base += pb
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
    params = _own_values(after, e, items, cal_names)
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
