"""Amendments: what a diagnosis finds becomes part of the versioned rig model.

:func:`amend` diagnoses a campaign against the calibration and tare versions in effect for its
runs (their terms are the finder's baseline, their bench constants its prior), stores the
diagnosis, and for each accepted finding whose term the versions do not include makes new draft
versions that do: a bench term (``hysteresis:beam``...) a new calibration and a tare fitted with it,
a records term (``sting_damping``, ``channel_delay:beam_V``...) a new tare.  They supersede the
versions the diagnosis ran against, take effect from the same time, and their provenance names the
diagnosis (its label, content hash, time, and each finding's statistic and residual before and
after).  Versions are never changed; amending twice adds nothing the second time (the same content
is found stored and reused).  Orchestration only: the physics is in the finder and the fits.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .discrepancy import Diagnosis, diagnose_campaign
from .effects import canonical_terms, version_for
from .effects.generic import NO_STIFFNESS_TIME, PROPOSAL_TERMS, STIFFNESS_TREND, not_followed
from .errors import StingcalError
from .formats import Campaign

__all__ = ["Amendment", "AmendResult", "versions_in_effect", "amend"]


@dataclass(frozen=True)
class Amendment:
    """One term added to the rig model: the finding, its fitted parameters in the new versions, and those."""

    effect: str
    term: str
    where: dict[str, Any]
    parameters: dict[str, dict[str, float]]
    calibration: str
    tare: str
    diagnosis: str

    def to_dict(self) -> dict[str, Any]:
        return {"effect": self.effect, "term": self.term, "where": self.where, "parameters": self.parameters,
                "calibration": self.calibration, "tare": self.tare, "diagnosis": self.diagnosis}


@dataclass
class AmendResult:
    """A diagnosis against a version pair and what it added."""

    diagnosis: Diagnosis
    record: dict[str, Any]  # the stored diagnosis: label, sha256, created_at, new
    against: tuple[str, str]
    calibration: str  # the versions in effect after the amendment (the same when nothing was added)
    tare: str
    amendments: list[Amendment] = field(default_factory=list)
    created: list[str] = field(default_factory=list)  # version labels stored by this call
    not_applied: list[dict[str, Any]] = field(default_factory=list)
    calset: Any = None  # the calibration fit behind ``calibration`` when it was (re)made here
    tarefit: Any = None  # the tare fit behind ``tare`` when it was (re)made here

    def to_dict(self) -> dict[str, Any]:
        d = self.diagnosis
        return {"diagnosis": self.record["label"], "sha256": self.record["sha256"],
                "created_at": self.record["created_at"], "against": {"calibration": self.against[0],
                                                                    "tare": self.against[1]},
                "calibration": self.calibration, "tare": self.tare,
                "amendments": [a.to_dict() for a in self.amendments], "versions_created": self.created,
                "not_applied": self.not_applied, "unexplained": d.unexplained,
                "unresolved": [{"effect": f.effect, "term": f.term, "status": f.status} for f in d.unresolved],
                "residuals": {k: d.residuals.get(k) for k in ("rms_start", "rms_end", "rms_end_per_dof")}}


def versions_in_effect(store: Any, campaign: Campaign, calibration: str | None = None,
                       tare: str | None = None) -> tuple[str, str]:
    """The one calibration and tare pair in effect for the campaign's runs (or the pinned pair)."""
    if calibration and tare:
        return calibration, tare
    if calibration or tare:
        raise StingcalError("pin both --calibration and --tare, or neither")
    ids = [r.header.run_id for r in campaign.runs]
    if not ids:
        raise StingcalError(f"{campaign.root}: no runs to diagnose against versions")
    groups = store.versions_for_runs(ids, rig_id=campaign.rig.rig_id, test_id=campaign.rig.test_id)
    if len(groups) > 1:
        listing = "; ".join(f"{c} + {t} for {', '.join(r[:4])}{'...' if len(r) > 4 else ''}"
                            for (c, t), r in groups.items())
        raise StingcalError(f"the campaign's runs are reduced with different versions ({listing}): pin the pair "
                            "to diagnose against with --calibration and --tare")
    return next(iter(groups))


def _provenance(record: dict[str, Any], d: Diagnosis, against: str, terms: list[str],
                proposed: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """What made an amended version: the diagnosis, the findings it added, and the generic terms it added
    because the diagnosis proposed them for an unexplained residual (``--accept-proposals``)."""
    return {"kind": "amendment", "supersedes": against,
            "diagnosis": {"label": record["label"], "sha256": record["sha256"], "created_at": record["created_at"]},
            "findings": [{"term": f.term, "effect": f.effect, "statistic": f.statistic, "p_value": f.p_value,
                          "rms_before": f.rms_before, "rms_after": f.rms_after, "where": f.where}
                         for f in d.findings if f.term in terms],
            "proposals": [_applied_proposal(ref, u, proposed or {}) for ref, u in (proposed or {}).items()
                          if ref in terms],
            "unexplained": len(d.unexplained), "unresolved": [f.term or f.effect for f in d.unresolved]}


def _applied_proposal(ref: str, u: dict[str, Any], proposed: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """A generic term's record in the provenance: the proposal it came from and where; the proposal's residual
    RMS before and after only when every term of it was applied (else that RMS is not this term's)."""
    prop = u.get("proposal") or {}
    parts = (prop.get("term") or "").split(" + ")
    whole = all(n in PROPOSAL_TERMS and f"generic:{PROPOSAL_TERMS[n]}" in proposed for n in parts)
    return {"term": ref, "proposal": prop.get("term"), "where": u.get("where"),
            "rms_before": prop.get("rms_before") if whole else None,
            "rms_after": prop.get("rms_after") if whole else None}


def _given(d: Diagnosis, terms: list[str]) -> tuple[dict[str, float] | None, Any]:
    """The sting's compliance, tip mass and inertia as the diagnosis fitted them (with the free records'
    sting poles, which a tare does not use), handed to the tare with their covariance."""
    f = next((f for f in d.findings if f.term == "sting_motion:records" and f.term in terms), None)
    det = f.where.get("determination") if f is not None else None
    if det is None:
        return None, None
    return {n: f.parameters[n]["value"] for n in det["names"]}, np.array(det["covariance"])


def _proposed_terms(d: Diagnosis, have: set[str], t_stiffness_s: float | None = 0.0
                    ) -> tuple[dict[str, dict[str, Any]], list[dict[str, Any]]]:
    """The generic terms (``generic:NAME``) the diagnosis's unexplained entries propose, each with the entry,
    less those the versions already carry: only proposals of a physical generic term
    (:data:`stingcal.effects.generic.PROPOSAL_TERMS`), never per-record changes; and those refused, with why
    (a term whose residual does not follow what it must, :func:`stingcal.effects.generic.not_followed`; a
    stiffness trend where the calibration does not know when the bench measured the stiffness,
    ``t_stiffness_s`` None: a version stored before it was kept)."""
    out: dict[str, dict[str, Any]] = {}
    refused: list[dict[str, Any]] = []
    for u in d.unexplained:
        prop = u.get("proposal") or {}
        for name in (prop.get("term") or "").split(" + "):
            if name in PROPOSAL_TERMS:
                ref = f"generic:{PROPOSAL_TERMS[name]}"
                if ref in have or ref in out:
                    continue
                why = not_followed(PROPOSAL_TERMS[name], u.get("signature"))
                if why is None and ref == STIFFNESS_TREND and t_stiffness_s is None:
                    why = f"{NO_STIFFNESS_TIME}: refit the calibration from its sessions to apply it"
                if why is None:
                    out[ref] = u
                elif not any(r["term"] == ref for r in refused):
                    refused.append({"effect": "generic", "term": ref, "where": u.get("where"), "why": why})
    return out, [r for r in refused if r["term"] not in out]


def amend(store: Any, campaign: Campaign, alpha: float = 0.01, calibration: str | None = None,
          tare: str | None = None, approve: bool = False, reason: str = "",
          accept_proposals: bool = False, history: dict[str, Any] | None = None) -> AmendResult:
    """Diagnose ``campaign`` against the versions in effect and amend them with what is found.

    Parameters
    ----------
    store : :class:`~stingcal.store.repository.Store` holding the campaign and its versions
    alpha : the diagnosis's campaign-wide false-alarm level
    calibration, tare : pin the pair to diagnose against (default: the pair in effect for the runs)
    approve : approve the new versions (``process --amend``); otherwise they stay drafts
    accept_proposals : also apply the generic terms the diagnosis proposed for what it left unexplained
        (:mod:`stingcal.effects.generic`: a cubic flexure spring, a frequency-independent loss, a stiffness
        trend where the residual follows the records' times), as
        ``generic:NAME`` terms, "generic term, not a named effect"; without it nothing generic is applied
    history : the rig's history report (:func:`stingcal.store.history.history_report`), handed to the finder
    """
    if campaign.rig is None:
        raise StingcalError(f"{campaign.root}: no rig.json")
    cal, tv = versions_in_effect(store, campaign, calibration, tare)
    ci, ti = store.version_info(cal), store.version_info(tv)
    baseline = canonical_terms(tuple(ci["terms"]) + tuple(ti["terms"]))
    c_cal = store.constants(cal)
    d = diagnose_campaign(campaign, baseline, alpha, constants=c_cal, history=history)
    rec = store.record_diagnosis(campaign.rig.rig_id, cal, tv, list(baseline), d.to_dict())
    result = AmendResult(diagnosis=d, record=rec, against=(cal, tv), calibration=cal, tare=tv)
    have = set(baseline)
    new: list[str] = []
    for f in d.findings:
        if not f.term:
            result.not_applied.append({"effect": f.effect, "where": f.where,
                                       "why": "no version can carry it (no bench session of its bridge)"})
        elif f.term not in have and f.term not in new:
            new.append(f.term)
    proposed, refused = (_proposed_terms(d, have | set(new), c_cal.t_stiffness_s) if accept_proposals
                         else ({}, []))
    result.not_applied += refused
    new += [t for t in proposed if t not in new]
    if not new:
        return result
    stored = {v["version"] for v in store.list_versions()}
    bench = [t for t in new if version_for(t) == "calibration"]
    recs = [t for t in new if version_for(t) == "tare"]
    cal_new = cal
    cs = None
    if bench:
        cal_new, cs = store.fit_bench(campaign.rig.rig_id, ci["sessions"], effective_from=ci["effective_from"],
                                      terms=canonical_terms(tuple(ci["terms"]) + tuple(bench)),
                                      provenance=_provenance(rec, d, cal, bench, proposed), supersedes=cal, reuse=True)
    sting = None if "sting_motion" in recs else ti["sting_source"]  # None: measured or calculated, by the rig
    given, given_cov = _given(d, recs)
    tare_terms = [t for t in ti["terms"] if not (t == "sting_motion" and "sting_motion:records" in recs)]
    tare_new, tf = store.fit_tare(campaign.rig.rig_id, cal_new, ti["run_keys"], sting=sting,
                                  effective_from=ti["effective_from"],
                                  terms=canonical_terms(tuple(tare_terms) + tuple(recs)),
                                  provenance=_provenance(rec, d, tv, new, proposed), supersedes=tv, reuse=True,
                                  given=given, given_cov=given_cov)
    result.calibration, result.tare = cal_new, tare_new
    result.calset, result.tarefit = cs, tf
    result.created = [v for v in (cal_new, tare_new) if v not in stored]
    pars_cal = {t["term"]: t["parameters"] for t in (cs.term_parameters() if cs is not None else [])}
    pars_tare: dict[str, dict] = {}
    for n, p in tf.parameters().items():
        pars_tare.setdefault(p["term"], {})[n] = {"value": p["value"], "stderr": p["stderr"], "unit": p["unit"]}
    done: set[str] = set()
    for f in d.findings:  # one amendment per term (a bench finding and a record harmonic can name one term)
        if f.term in new and f.term not in done:
            done.add(f.term)
            pars = pars_cal.get(f.term) if f.term in bench else pars_tare.get(f.term, {})
            result.amendments.append(Amendment(effect=f.effect, term=f.term, where=f.where, parameters=pars or {},
                                               calibration=cal_new, tare=tare_new, diagnosis=rec["label"]))
    for ref, u in proposed.items():
        pars = pars_cal.get(ref) if ref in bench else pars_tare.get(ref, {})
        result.amendments.append(Amendment(effect="generic", term=ref, where=u["where"], parameters=pars or {},
                                           calibration=cal_new, tare=tare_new, diagnosis=rec["label"]))
    if approve:
        states = {v["version"]: v["state"] for v in store.list_versions()}
        for label in (cal_new, tare_new):
            if label in result.created and states.get(label) == "draft":
                store.approve(label, reason or f"amended from {rec['label']}")
    return result
