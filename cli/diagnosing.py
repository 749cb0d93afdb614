"""Missing physics: diagnose (and amend) a campaign against its versions."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from .common import _store, app, domain_errors, emit_json, err, out


# ---------------------------------------------------------------------------- missing physics
@app.command()
@domain_errors
def diagnose(campaign: Path = typer.Argument(None, help="campaign folder (not needed with --catalogue)"),
             baseline: str = typer.Option("", help="comma-separated catalogue effects assumed present "
                                                   "(default: none), e.g. sting_motion,load_dependent_stiffness"),
             alpha: float = typer.Option(0.01, help="campaign-wide false-alarm level: chance that clean data gives any finding or mismatch"),
             plots: Path = typer.Option(None, help="folder for PNG plots of the residuals before and after"),
             as_json: bool = typer.Option(False, "--json"),
             catalogue: bool = typer.Option(False, "--catalogue", help="list the catalogue and exit"),
             db: str = typer.Option(None, "--db", help="diagnose against the versions in effect for the campaign's "
                                    "runs in this store (their terms are the baseline) and store the diagnosis"),
             amend: bool = typer.Option(False, "--amend", help="with --db: make draft versions that include each "
                                        "accepted finding, superseding the ones diagnosed against"),
             accept_proposals: bool = typer.Option(False, "--accept-proposals", help="with --amend: also apply "
                                                   "the generic terms proposed for what is left unexplained "
                                                   "(generic term, not a named effect)"),
             calibration: str = typer.Option(None, help="with --db: the calibration version to diagnose against"),
             tare: str = typer.Option(None, help="with --db: the tare version to diagnose against"),
             rig: str = typer.Option(None, "--rig", help="with --db: diagnose the rig's campaign as the store holds "
                                     "it (no campaign folder needed)"),
             test: str = typer.Option(None, "--test", help="with --rig: the test entry whose runs to diagnose "
                                      "(rig.json's test_id; '' for the runs of none; needed when the rig's runs "
                                      "belong to several)")) -> None:
    """Find the physics a campaign's model leaves out: locate, name, model, refit, show the improvement."""
    # deferred for start-up time: statsmodels
    from stingcal.discrepancy import CATALOGUE, diagnose_campaign
    from stingcal.formats import load_campaign

    if catalogue:
        rows = [{"effect": h.id, "scope": h.scope, "family": h.family, "qualifier": h.where,
                 "qualifiers": list(h.wheres), "explanation": h.explanation, "terms": h.terms,
                 "signature": h.signature, "correction": h.correction} for h in CATALOGUE.values()]
        if as_json:
            emit_json(rows)
        else:
            for r in rows:
                q = f" ({r['effect']}:{'|'.join(r['qualifiers'])})" if r["qualifiers"] else ""
                out.print(f"{r['effect']}{q} [{r['family']}, {r['scope']}]: {r['explanation']}\n  adds: {r['terms']}\n  "
                          f"signature: {r['signature']}\n  the reduction: {r['correction']}")
        return
    if rig and not db:
        raise typer.BadParameter("--rig needs --db: the campaign is read from that store", param_hint="--rig")
    if campaign is None and not rig:
        raise typer.BadParameter("give a campaign folder, or --rig with --db (or --catalogue to list the effects)",
                                 param_hint="CAMPAIGN")
    if amend and not db:
        raise typer.BadParameter("--amend needs --db: the versions to amend live in a store", param_hint="--amend")
    if accept_proposals and not amend:
        raise typer.BadParameter("--accept-proposals needs --amend", param_hint="--accept-proposals")
    if db and baseline:
        raise typer.BadParameter("with --db the baseline is the terms of the versions in effect; drop --baseline",
                                 param_hint="--baseline")
    if test is not None and not rig:
        raise typer.BadParameter("--test needs --rig: it picks the test entry of the rig's stored runs",
                                 param_hint="--test")
    camp = _store(db).stored_campaign(rig, test) if rig else load_campaign(campaign)
    base = tuple(b.strip() for b in baseline.split(",") if b.strip())
    res = None
    with err.status("diagnosing"):
        if db:
            # deferred for start-up time: statsmodels (the finder)
            from stingcal.amend import amend as amend_versions
            from stingcal.store.history import history_report

            # the rig's history across its versions: the finder reads no store, it is handed the history
            hist = history_report(_store(db), camp.rig.rig_id) if camp.rig is not None else None
            res = (amend_versions(_store(db), camp, alpha, calibration, tare, approve=False,
                                  accept_proposals=accept_proposals, history=hist) if amend else None)
            if res is None:
                res = _diagnose_only(_store(db), camp, alpha, calibration, tare, hist)
            d = res.diagnosis
            base = tuple(d.baseline)
        else:
            d = diagnose_campaign(camp, base, alpha)
    if plots:
        # deferred for start-up time: matplotlib
        from stingcal.reports import plot_diagnosis

        for p in plot_diagnosis(d, camp, plots):
            err.print(f"plot: {p}")
    if as_json:
        emit_json({**d.to_dict(), **({"store": res.to_dict()} if res is not None else {})})
        return
    if res is not None:
        err.print(f"{res.record['label']} ({'stored' if res.record['new'] else 'already stored'}, sha256 "
                  f"{res.record['sha256'][:12]}...) against {res.against[0]} + {res.against[1]}")
        for a in res.amendments:
            pars = "; ".join(f"{k} = {v['value']:.4g} +- {v['stderr']:.2g} {v.get('unit', '')}"
                             for k, v in a.parameters.items())
            err.print(f"amended: {a.term} ({pars}) -> {a.calibration} + {a.tare} (draft: approve both to use them)")
        for n in res.not_applied:
            err.print(f"not applied: {n.get('term') or n['effect']}: {n['why']}")
        if amend and not res.amendments:
            err.print("nothing to amend: the versions already include every accepted finding")
    if d.history:
        h = d.history
        out.print(f"history ({h['versions']} versions, {len(h['constants_watched'])} constants watched, false alarms "
                  f"<= {100 * (h['false_alarm_per_history'] or 0):.3g} % per history): "
                  + ("constants that moved across the calibrations:" if h["moved"] else "no constant moved"))
        for line in h["explanations"]:
            out.print(f"  MOVED: {line}")
    if not d.mismatch_found:
        out.print(f"no mismatch beyond the noise: the model (baseline: {', '.join(base) or 'none'}) explains "
                  "the campaign")
    t = Table(title="findings, in the order accepted")
    for col in ("effect", "where", "channel", "parameters", "F", "p", "RMS before", "RMS after", "status"):
        t.add_column(col)
    for f in d.findings + d.unresolved:
        where = ", ".join(f.where["sessions"] + f.where["records"])
        pars = "; ".join(f"{k} = {v['value']:.4g} +- {v['stderr']:.2g} {v['unit']}" for k, v in f.parameters.items())
        chan = f.where["channel"] + "".join(f" (or {a['channel']}?)" for a in f.where.get("alternatives", []))
        t.add_row(f.effect, where, chan, pars, f"{f.statistic:.3g}", f"{f.p_value:.2g}",
                  f"{f.rms_before:.3g}", f"{f.rms_after:.3g}", f.status)
    if d.findings or d.unresolved:
        out.print(t)
    for f in d.findings:
        out.print(f"{f.effect}: {f.where['detail']}. {f.explanation}")
        for k, v in f.bias.items():
            out.print(f"    omitting it: {k} = {v:.4g}")
    for r in d.signal_problems:
        out.print(f"SIGNAL PROBLEM: {r['record']}: {r['detail']}"
                  + (" (set aside: a signal problem, not a physics term to explain)" if r.get("set_aside") else ""))
    for r in d.rejected:
        out.print(f"rejected: {r['term'] or r['effect']}: {r['reason']}")
    for u in d.unexplained:
        out.print(f"UNEXPLAINED: {u['where']['detail']} ({u['detail']})")
        sig = u.get("signature")
        if sig:
            dep = [f"{x['on']} (rho {x['spearman_rho']:+.2f}, p {x['p_value']:.2g})" for x in sig.get("depends_on", [])
                   if x["p_value"] < 0.05]
            harm = "; ".join(f"{ch} {', '.join(h)}" for ch, h in (sig.get("harmonics") or {}).items() if h)
            out.print(f"    signature: {sig.get('part', '')}" + (f"; depends on {', '.join(dep)}" if dep else "")
                      + (f"; harmonics: {harm}" if harm else ""))
        prop = u.get("proposal")
        if prop:
            pars = "; ".join(f"{k} = {v['value']:.4g} +- {v['stderr']:.2g} {v['unit']}"
                             for k, v in list(prop["parameters"].items())[:4])
            more = len(prop["parameters"]) - 4
            out.print(f"    best generic term (not a catalogue effect): {prop['term']}: {pars}"
                      + (f" (+{more} more)" if more > 0 else "")
                      + f"; residual RMS {prop['rms_before']:.3g} -> {prop['rms_after']:.3g}")
            for ev in prop.get("evidence", []):
                out.print(f"    evidence: {ev}")
    if d.residuals:
        r = d.residuals
        out.print(f"records: residual RMS {r['rms_start']:.4g} -> {r['rms_end']:.4g} ({r['units']})")


def _diagnose_only(st: Any, camp: Any, alpha: float, calibration: str | None, tare: str | None,
                   history: dict | None = None) -> Any:
    """Diagnose against the versions in effect and store the diagnosis, amending nothing."""
    # deferred for start-up time: statsmodels
    from stingcal.amend import AmendResult, versions_in_effect
    from stingcal.discrepancy import diagnose_campaign
    from stingcal.effects import canonical_terms

    cal, tv = versions_in_effect(st, camp, calibration, tare)
    baseline = canonical_terms(tuple(st.version_info(cal)["terms"]) + tuple(st.version_info(tv)["terms"]))
    d = diagnose_campaign(camp, baseline, alpha, constants=st.constants(cal), history=history)
    rec = st.record_diagnosis(camp.rig.rig_id, cal, tv, list(baseline), d.to_dict())
    return AmendResult(diagnosis=d, record=rec, against=(cal, tv), calibration=cal, tare=tv)
