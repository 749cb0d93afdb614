"""Record plans: the vacuum records to add so that the tare's share of a target's uncertainty drops most.

A target's variance has a share from the tare records' noise: ``g_t^T C_d g_t``, ``g_t`` its gradient
over the tare's fitted quantities (``I_y``, ``M_thetadot_f``, the terms' parameters; from
:func:`stingcal.plan.target.run_target`, or a unit vector for ``I_y`` or ``M_thetadot_f``) and ``C_d``
the tare fit's covariance from the records alone (the fit with the bench constants held exact).  A
candidate record (forced at a frequency ratio of the vacuum mode, or free; the existing records'
amplitude, duration, sample rate and noise) is simulated on the rig's current estimates and the tare is
refitted with it (:func:`stingcal.tare.tare_from_records`): the new ``C_d`` is the prediction.  Records
are chosen greedily.  What records cannot change (the bench constants' share, the run's own
demodulation) is stated beside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from datetime import timedelta
from typing import Any

import numpy as np

from ..constants import Constants
from ..demod import ForcedDemod, demod_record
from ..errors import FitError, InputDataError, Problem
from ..formats import ModelInfo, RunHeader, RunRecord
from ..model import Body, Flexure, RigDynamics, Sting
from ..simulator.records import Bridges, simulate_record
from ..tare import tare_from_records

__all__ = ["RecordsPlan", "FREQUENCY_RATIOS", "records_share", "candidate_records", "plan_records",
           "simulate_records_plan", "unseen_sting_mode"]

#: forced records' candidate frequencies, as a ratio of the vacuum mode ``omega_nf``
FREQUENCY_RATIOS = (0.6, 0.8, 0.9, 1.1, 1.25, 1.5)


@dataclass
class RecordsPlan:
    """Vacuum records to add, with the target's standard error before and after [``unit``].

    ``records``: ``{"run_id", "technique", "condition", "frequency_ratio" (forced; of omega_nf),
    "frequency_hz", "amplitude_deg", "duration_s", "sample_rate_hz", "stderr_after_predicted"}`` in the order
    chosen (each one's figure with it and those before it).  ``stderr_records_*`` is the tare records'
    share, ``stderr_fixed`` what records cannot change.
    """

    target: str
    unit: str
    value: float
    stderr_before: float
    stderr_after_predicted: float
    stderr_records_before: float
    stderr_records_after: float
    stderr_fixed: float
    records: list[dict[str, Any]]
    notes: list[str] = field(default_factory=list)
    #: :func:`simulate_records_plan`'s result, when the plan was checked
    simulation: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        sim = {} if self.simulation is None else {
            "stderr_after_realised": self.simulation["stderr_after_realised"],
            "realised_rel_uncertainty": self.simulation["realised_rel_uncertainty"], "simulation": self.simulation}
        return {**sim, "target": self.target, "unit": self.unit, "value": self.value, "stderr_before": self.stderr_before,
                "stderr_after_predicted": self.stderr_after_predicted,
                "shares": {"tare_records_before": self.stderr_records_before,
                           "tare_records_after": self.stderr_records_after, "fixed": self.stderr_fixed,
                           "unit": self.unit},
                "records": self.records, "notes": self.notes}


def records_share(records: list[RunRecord], models: list[ModelInfo], cal: Constants, g_tare: dict[str, float], *,
                  plane: str, sting: str, terms: tuple[str, ...]) -> float:
    """The tare records' share of the target's variance [unit^2]: the tare refitted on ``records`` with the
    bench constants ``cal`` held exact, ``g^T C_d g`` over the tare's fitted quantities."""
    exact = replace(cal, cov=None, cov_names=(), dof={})
    tf = tare_from_records(records, models, exact, plane=plane, sting=sting, terms=terms)
    names = list(tf.names)
    g = np.array([g_tare.get(n, 0.0) for n in names])
    missing = [n for n, v in g_tare.items() if v and n not in names]
    if missing:
        raise FitError(f"the tare refitted from its records has no {', '.join(missing)}: plan records for the "
                       "tare version's own terms")
    return float(g @ np.asarray(tf.cov) @ g)


def _dynamics(c: Constants, model: ModelInfo) -> RigDynamics:
    """The rig at the current estimates (the sting's compliance made symmetric; a tip inertia the tare did not
    fit, or fitted at or below zero within its error, taken as 1e-3 slug-ft^2: the simulator needs one)."""
    sting = None
    if c.dz_dF or c.dtheta_s_dM:
        off = 0.5 * (-c.dz_dM + c.dtheta_s_dF)
        sting = Sting(G=np.array([[-c.dz_dF, off], [off, c.dtheta_s_dM]]), m_t=max(c.m_t, 0.0),
                      J_t=c.J_t if c.J_t > 0 else 1e-3,
                      beta=c.sting_beta, d=c.d)
    return RigDynamics(body=Body(I_y=c.I_y, m=model.mass_slug, x_cg=model.x_cg_ft),
                       flexure=Flexure(M_theta_f=c.M_theta_f, M_thetadot_f=c.M_thetadot_f,
                                       dM_theta_f_dN=c.dM_theta_f_dN, dM_theta_f_dA=c.dM_theta_f_dA), sting=sting)


def candidate_records(records: list[RunRecord], model: ModelInfo, c: Constants, seed: int = 0,
                      ratios: tuple[float, ...] = FREQUENCY_RATIOS, free: bool = True
                      ) -> list[tuple[dict[str, Any], RunRecord]]:
    """Vacuum records one could take next, simulated on the estimates ``c`` (calibration and tare): forced at
    each of ``ratios`` of ``omega_nf`` (default :data:`FREQUENCY_RATIOS`), and free (``free``); the existing
    vacuum records' median amplitude, duration, sample rate and bridge noise; one fixed seed per candidate
    (deterministic)."""
    vac = [r for r in records if r.header.condition == "vacuum"]
    if not vac:
        raise InputDataError(Problem("plan records", "tare records", "the tare has no vacuum records to take the "
                                     "amplitude, duration and noise of"))
    dms = [demod_record(r.t_s, r.channels, r.header.technique) for r in vac]
    amp = float(np.median([abs(dm.phasors["flexure_V"]) * abs(c.K_f) for dm in dms if isinstance(dm, ForcedDemod)]
                          or [math.radians(1.0)]))
    noise = float(np.median([v for dm in dms for v in dm.noise_V.values()]))
    dur = float(np.median([r.t_s[-1] - r.t_s[0] for r in vac]))
    rate = float(np.median([r.header.sample_rate_hz for r in vac]))
    gage = all("sting_V" in r.channels for r in vac)
    last = max(r.header.recorded_at for r in records)
    dyn = _dynamics(c, model)
    bridges = Bridges(K_b=c.K_b, K_f=c.K_f, K_s=c.K_s)
    w_nf = c.omega_nf
    out = []
    specs = [("forced", r) for r in ratios] + ([("free", None)] if free else [])
    for i, (tech, ratio) in enumerate(specs):
        rid = f"PLAN-V{i + 1:02d}"
        hdr = RunHeader(run_id=rid, rig_id=vac[0].header.rig_id, technique=tech, condition="vacuum",
                        recorded_at=last + timedelta(hours=1 + i), sample_rate_hz=rate,
                        notes="planned by stingcal plan records")
        omega = (ratio or 0.0) * w_nf
        rec, _ = simulate_record(dyn, bridges, hdr, duration_s=dur, omega=omega, amplitude_rad=amp,
                                 steady=True, sting_gage=gage, noise_V=noise, rng=np.random.default_rng([seed, i]))
        desc = {"run_id": rid, "technique": tech, "condition": "vacuum", "frequency_ratio": ratio,
                "frequency_hz": omega / (2 * math.pi) if ratio else None, "amplitude_deg": math.degrees(amp),
                "duration_s": dur, "sample_rate_hz": rate, "noise_V": noise}
        out.append((desc, rec))
    return out


def plan_records(records: list[RunRecord], models: list[ModelInfo], cal: Constants, c: Constants,
                 g_tare: dict[str, float], var_fixed: float, *, target: str, unit: str, value: float, runs: int = 2,
                 plane: str = "pitch", sting: str = "measured", terms: tuple[str, ...] = (), seed: int = 0
                 ) -> RecordsPlan:
    """The ``runs`` vacuum records that shrink the tare records' share of the target most (greedy).

    Parameters
    ----------
    records, models : the tare version's records and their models
    cal : the calibration's constants (held exact in the refits: the records' share alone)
    c : the calibration and tare constants (the estimates the candidates are simulated on)
    g_tare : d target / d tare quantity (``I_y`` [slug-ft^2], ``M_thetadot_f`` [ft-lb-s/rad], term parameters)
    var_fixed : [unit^2] the target's variance that records cannot change
    terms : the tare's fitted terms
    """
    if runs < 1:
        raise InputDataError(Problem("--runs", str(runs), "plan at least one record"))
    share = lambda recs, mods: records_share(recs, mods, cal, g_tare, plane=plane, sting=sting, terms=terms)  # noqa: E731
    v0 = share(records, models)
    cands = candidate_records(records, models[0], c, seed)
    chosen: list[dict[str, Any]] = []
    recs, mods = list(records), list(models)
    v = v0
    for _ in range(runs):
        best = None
        for desc, rec in cands:
            try:
                vi = share(recs + [rec], mods + [models[0]])
            except FitError:
                continue
            if best is None or vi < best[0] * (1 - 1e-9):
                best = (vi, desc, rec)
        if best is None:
            break
        v, desc, rec = best
        recs.append(rec)
        mods.append(models[0])
        chosen.append({**desc, "stderr_after_predicted": math.sqrt(v + var_fixed)})
        cands = [(d, r) for d, r in cands if d["run_id"] != desc["run_id"]] + [
            ({**desc, "run_id": desc["run_id"] + "b"}, replace(rec, header=replace(rec.header, run_id=rec.header.run_id + "b")))]
    notes = ["candidates are vacuum records at the existing records' amplitude, duration and noise; the unbalance "
             "weight is not varied (the model's mass properties are the rig's)"]
    notes += unseen_sting_mode(chosen, c, terms)
    return RecordsPlan(target, unit, value, math.sqrt(v0 + var_fixed), math.sqrt(v + var_fixed), math.sqrt(v0),
                       math.sqrt(v), math.sqrt(var_fixed), chosen, notes)


def unseen_sting_mode(chosen: list[dict[str, Any]], c: Constants, terms: tuple[str, ...]) -> list[str]:
    """A warning when forced records above ``omega_nf`` are planned on a moving sting whose tip inertia the tare
    did not fit: the sting's second mode is not in the model the prediction is made with, and a record near it
    scatters more than predicted (4.5 times on two of 50 random rigs, ``benchmarks/plan/records_plans.py``)."""
    above = [d["run_id"] for d in chosen if d.get("frequency_ratio") and d["frequency_ratio"] > 1.0]
    moving = bool(c.dz_dF or c.dtheta_s_dM)
    if not above or not moving or "sting_mode" in terms or c.J_t > 0:
        return []
    return [f"{', '.join(above)} above omega_nf on a sting whose tip inertia the tare did not determine (no "
            "sting_mode): the sting's second mode is outside the model these predictions use, and a record near "
            "it can scatter several times more than predicted; prefer records below omega_nf, or fit sting_mode "
            "first"]


def simulate_records_plan(records: list[RunRecord], models: list[ModelInfo], cal: Constants, c: Constants,
                          g_tare: dict[str, float], var_fixed: float, planned: list[dict[str, Any]], *,
                          repeats: int = 100, seed: int = 0, plane: str = "pitch", sting: str = "measured",
                          terms: tuple[str, ...] = ()) -> dict[str, Any]:
    """Do the plan on the simulator at the estimates ``c``: the tare's records (each at its own technique,
    frequency, amplitude, duration, damper and noise) and the ``planned`` ones, ``repeats`` times with fresh
    noise; the tare refitted each time with the bench constants ``cal`` held exact.  The scatter of
    ``g_tare . (tare quantities)`` is the records' realised share [unit]; ``stderr_after_realised`` adds the
    share records cannot change (``var_fixed`` [unit^2]); ``realised_rel_uncertainty`` is that scatter's own
    relative standard error, ``1 / sqrt(2 (repeats - 1))``.  The tare's terms other than the sting's motion
    are not simulated (the rig at the estimates is linear)."""
    if repeats < 2:
        raise InputDataError(Problem("--repeats", str(repeats), "simulate a plan at least twice to see its scatter"))
    exact = replace(c, cov=None, cov_names=(), dof={})
    cal_exact = replace(cal, cov=None, cov_names=(), dof={})
    bridges = Bridges(K_b=c.K_b, K_f=c.K_f, K_s=c.K_s)
    specs = []
    for r, m in zip(records, models):
        dm = demod_record(r.t_s, r.channels, r.header.technique)
        forced = isinstance(dm, ForcedDemod)
        specs.append((r.header, m, dm.omega if forced else 0.0, abs(dm.phasors["flexure_V"]) * abs(c.K_f),
                      float(r.t_s[-1] - r.t_s[0] + 1.0 / r.header.sample_rate_hz),
                      float(np.median(list(dm.noise_V.values()))), "sting_V" in r.channels))
    last = max(r.header.recorded_at for r in records)
    for i, d in enumerate(planned):
        hdr = RunHeader(run_id=d["run_id"], rig_id=records[0].header.rig_id, technique=d["technique"],
                        condition="vacuum", recorded_at=last + timedelta(hours=1 + i),
                        sample_rate_hz=d["sample_rate_hz"], notes="planned by stingcal plan records")
        specs.append((hdr, models[0], 2 * math.pi * (d["frequency_hz"] or 0.0), math.radians(d["amplitude_deg"]),
                      d["duration_s"], d["noise_V"], all("sting_V" in r.channels for r in records)))
    names = None
    vals = []
    for k in range(repeats):
        rng = np.random.default_rng([seed, 23, k])
        recs, mods = [], []
        for hdr, m, omega, amp, dur, noise, gage in specs:
            dyn = replace(_dynamics(exact, m), C_mag=hdr.damper_ftlbs_per_rad or 0.0)
            rec, _ = simulate_record(dyn, bridges, hdr, duration_s=dur, omega=omega, amplitude_rad=amp, steady=True,
                                     sting_gage=gage, noise_V=noise, rng=rng)
            recs.append(rec)
            mods.append(m)
        tf = tare_from_records(recs, mods, cal_exact, plane=plane, sting=sting, terms=terms)
        names = list(tf.names)
        vals.append(sum(g * float(tf.values[names.index(n)]) for n, g in g_tare.items() if n in names))
    share = float(np.std(vals, ddof=1))
    return {"repeats": repeats, "seed": seed, "stderr_records_realised": share,
            "stderr_after_realised": math.sqrt(share**2 + var_fixed),
            "realised_rel_uncertainty": 1.0 / math.sqrt(2.0 * (repeats - 1)),
            "note": "the tare's records and the planned ones simulated at the estimates with fresh noise, the tare "
                    "refitted with the bench constants held exact; the scatter of the target's tare part"}
