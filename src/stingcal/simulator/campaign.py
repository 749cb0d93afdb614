"""Campaign specs (TOML/JSON parameter files), whole simulated campaigns in the facility format, and
their truth."""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..constants import Constants
from ..errors import InputDataError, Problem
from ..formats import Flow, ModelInfo, Rig, RunHeader, StaticLoads, write_bench, write_rig, write_run
from ..model import Aero, Body, Flexure, RigDynamics, Sting
from .bench import BenchPlan, simulate_bench
from .records import Bridges, Effects, place_sting_mode, simulate_record
from .structure import campaign_epoch, clock_effects_on


# --------------------------------------------------------------------------- campaign specs
@dataclass
class CampaignSpec:
    """A parsed campaign parameter file (TOML or JSON): truth, effects, bench plans, runs.

    See ``sample_loads/paper_rig.toml`` for a complete, commented example.
    """

    seed: int
    rig: Rig
    bridges: Bridges
    flexure: Flexure
    sting: Sting | None
    I_y: float
    effects: Effects
    bench: list[BenchPlan]
    runs: list[dict[str, Any]]
    raw: dict[str, Any]


def _t(value: Any) -> datetime:
    if isinstance(value, datetime):
        return value if value.tzinfo else value.replace(tzinfo=timezone.utc)
    return datetime.fromisoformat(str(value)).astimezone(timezone.utc)


def _req(d: dict[str, Any], key: str, where: str, file: str) -> Any:
    if key not in d:
        raise InputDataError(Problem(file, f"field {where}{key}", "required field is missing"))
    return d[key]


def read_parameter_file(path: str | Path) -> dict[str, Any]:
    """A parameter file's dictionary (``.toml``, else JSON); an unreadable file is an :class:`InputDataError`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        return tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (OSError, tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise InputDataError(Problem(str(path), "", f"cannot read parameter file: {exc}")) from exc


def load_spec(path: str | Path) -> CampaignSpec:
    """Read a campaign parameter file (``.toml`` or ``.json``)."""
    return spec_from_dict(read_parameter_file(path), str(path))


def spec_from_dict(raw: dict[str, Any], file: str = "<spec>") -> CampaignSpec:
    """Build a :class:`CampaignSpec` from its dictionary form (see :func:`load_spec`)."""
    r = _req(raw, "rig", "", file)
    m = _req(r, "model", "rig.", file)
    rig = Rig(rig_id=_req(r, "rig_id", "rig.", file), plane=r.get("plane", "pitch"),
              description=r.get("description", ""), sting_gage_instrumented=r.get("sting_gage_instrumented", True),
              model=ModelInfo(name=m.get("name", ""), mass_slug=_req(m, "mass_slug", "rig.model.", file),
                              x_cg_ft=m.get("x_cg_ft", 0.0), ref_area_ft2=_req(m, "ref_area_ft2", "rig.model.", file),
                              ref_chord_ft=_req(m, "ref_chord_ft", "rig.model.", file),
                              ref_span_ft=_req(m, "ref_span_ft", "rig.model.", file), z_cg_ft=m.get("z_cg_ft")))
    tr = _req(raw, "truth", "", file)
    bridges = Bridges(K_b=_req(tr, "K_b_ftlb_per_V", "truth.", file), K_f=_req(tr, "K_f_rad_per_V", "truth.", file),
                      K_s=tr.get("K_s_ftlb_per_V", 1.0), zero_b=tr.get("zero_b_V", 0.0),
                      zero_f=tr.get("zero_f_V", 0.0), zero_s=tr.get("zero_s_V", 0.0))
    fl = _req(tr, "flexure", "truth.", file)
    flexure = Flexure(M_theta_f=_req(fl, "M_theta_f_ftlb_per_rad", "truth.flexure.", file),
                      M_thetadot_f=fl.get("M_thetadot_f_ftlbs_per_rad", 0.0),
                      dM_theta_f_dN=fl.get("dM_theta_f_dN_ftlb_per_rad_per_lb", 0.0),
                      dM_theta_f_dA=fl.get("dM_theta_f_dA_ftlb_per_rad_per_lb", 0.0))
    sting = None
    if "sting" in tr:
        s = tr["sting"]
        kw = dict(m_t=s.get("tip_mass_slug", 0.0), J_t=s.get("tip_inertia_slugft2", 0.01),
                  beta=s.get("beta_s", 0.0), d=s.get("gage_distance_ft", 0.0))
        if "G" in s:
            sting = Sting(G=np.array(s["G"], dtype=float), **kw)
        else:
            sting = Sting.cantilever(_req(s, "length_ft", "truth.sting.", file),
                                     _req(s, "EI_lbft2", "truth.sting.", file), **kw)
    e = raw.get("effects", {})
    effects = Effects(channel_delay_s=e.get("channel_delay_s", {}), crosstalk=e.get("crosstalk", {}),
                      bridge_nonlinearity_per_V=e.get("bridge_nonlinearity_per_V", {}),
                      zero_drift_V_per_s=e.get("zero_drift_V_per_s", {}), hysteresis_V=e.get("hysteresis_V", {}),
                      hysteresis_shape=e.get("hysteresis_shape", {}),
                      bridge_cubic_per_V2=e.get("bridge_cubic_per_V2", {}), zero_warmup_V=e.get("zero_warmup_V", {}),
                      coulomb_friction_ftlb=e.get("coulomb_friction_ftlb", 0.0),
                      quadratic_damping=e.get("quadratic_damping_ftlbs2_per_rad2", 0.0),
                      cubic_stiffness=e.get("cubic_stiffness_ftlb_per_rad3", 0.0),
                      quadratic_stiffness=e.get("quadratic_stiffness_ftlb_per_rad2", 0.0),
                      stiffness_drift_per_h=e.get("stiffness_drift_per_h", 0.0),
                      stiffness_daily=e.get("stiffness_daily", 0.0),
                      stiffness_daily_peak_h=e.get("stiffness_daily_peak_h", 15.0),
                      hysteretic_loss=e.get("hysteretic_loss_eta", 0.0),
                      sting_compliance_drift_per_h=e.get("sting_compliance_drift_per_h", 0.0),
                      clock_epoch=_t(e["clock_epoch"]) if e.get("clock_epoch") else None)
    bench = []
    for i, b in enumerate(raw.get("bench", [])):
        where = f"bench[{i}]."
        bench.append(BenchPlan(
            kind=_req(b, "kind", where, file), session_id=_req(b, "session_id", where, file),
            started_at=_t(_req(b, "started_at", where, file)), levels=tuple(_req(b, "levels", where, file)),
            second_levels=tuple(b.get("second_levels", (0.0,))), third_levels=tuple(b.get("third_levels", (0.0,))),
            repeats=b.get("repeats", 1), unload=b.get("unload", False), read_interval_s=b.get("read_interval_s", 30.0),
            noise_V=b.get("noise_V", 1e-4), scatter=b.get("scatter", 0.0), z_noise_ft=b.get("z_noise_ft", 1e-5),
            theta_noise_rad=b.get("theta_noise_rad", 1e-5), notes=b.get("notes", ""),
            purpose=b.get("purpose", "calibration")))
    runs = list(raw.get("runs", []))
    for i, run in enumerate(runs):
        for key in ("run_id", "technique", "condition", "recorded_at"):
            _req(run, key, f"runs[{i}].", file)
    if sting is not None and "sting_mode_ratio" in tr:
        dyn = place_sting_mode(RigDynamics(Body(tr["I_y_slugft2"], rig.model.mass_slug, rig.model.x_cg_ft),
                                           flexure, sting), tr["sting_mode_ratio"])
        sting = dyn.sting
    return CampaignSpec(seed=int(raw.get("seed", 0)), rig=rig, bridges=bridges, flexure=flexure, sting=sting,
                        I_y=_req(tr, "I_y_slugft2", "truth.", file), effects=effects, bench=bench, runs=runs, raw=raw)


def run_dynamics(spec: CampaignSpec, run: dict[str, Any]) -> tuple[RigDynamics, RunHeader]:
    """The true dynamics and the header of one run of a spec."""
    m = {**{"mass_slug": spec.rig.model.mass_slug, "x_cg_ft": spec.rig.model.x_cg_ft,
            "z_cg_ft": spec.rig.model.z_cg_ft or 0.0, "I_y_slugft2": spec.I_y}, **run.get("model", {})}
    hidden = spec.raw.get("truth", {}).get("hidden", {})  # true, but in no header: concealed physics
    body = Body(I_y=m["I_y_slugft2"], m=m["mass_slug"], x_cg=m["x_cg_ft"] + hidden.get("x_cg_offset_ft", 0.0),
                z_cg=(m.get("z_cg_ft") or 0.0) + hidden.get("z_cg_ft", 0.0))
    overrides = {k: v for k, v in run.get("model", {}).items() if k in ("mass_slug", "x_cg_ft")}
    sl = run.get("static_loads", {})
    static = StaticLoads(normal_force_lb=sl.get("normal_force_lb", 0.0), axial_force_lb=sl.get("axial_force_lb", 0.0),
                         normal_force_slope_lb_per_rad=sl.get("normal_force_slope_lb_per_rad", 0.0))
    flow = None
    aero = None
    if run["condition"] == "wind":
        f = run["flow"]
        flow = Flow(mach=f["mach"], q_psf=f["q_psf"], velocity_fps=f["velocity_fps"],
                    alpha_m_rad=math.radians(f.get("alpha_m_deg", 0.0)))
        a = run["aero"]
        length = spec.rig.model.ref_chord_ft if spec.rig.plane == "pitch" else spec.rig.model.ref_span_ft
        aero = Aero.from_coefficients(a["Cm_alpha"], a["Cmq_plus_Cmalphadot"], flow.q_psf, flow.velocity_fps,
                                      spec.rig.model.ref_area_ft2, length,
                                      F_N_alpha=static.normal_force_slope_lb_per_rad, alpha_m=flow.alpha_m_rad,
                                      alphadot_share=a.get("alphadot_share", 0.0))
    damper = run.get("damper", {}).get("damping_ftlbs_per_rad")
    # a run's own flexure where the truth says it differs (temperature, a shifted clamp): never in a header
    fl = run.get("flexure", {})
    flexure = replace(spec.flexure, M_theta_f=fl.get("M_theta_f_ftlb_per_rad", spec.flexure.M_theta_f),
                      M_thetadot_f=fl.get("M_thetadot_f_ftlbs_per_rad", spec.flexure.M_thetadot_f))
    dyn = RigDynamics(body=body, flexure=flexure, sting=spec.sting, aero=aero,
                      C_mag=damper or 0.0, normal_load=static.normal_force_lb, axial_load=static.axial_force_lb)
    header = RunHeader(run_id=run["run_id"], rig_id=spec.rig.rig_id, technique=run["technique"],
                       condition=run["condition"], recorded_at=_t(run["recorded_at"]),
                       sample_rate_hz=run.get("sample_rate_hz", 2000.0), flow=flow, static_loads=static,
                       static_loads_given=bool(sl) and run.get("write_static_loads", True),
                       model_overrides=overrides, damper_ftlbs_per_rad=damper)
    return dyn, header


def simulate_campaign(spec: CampaignSpec, out: str | Path, seed: int | None = None,
                      progress=None, spec_at: Callable[[datetime], CampaignSpec] | None = None) -> Path:
    """Write a whole campaign folder from a spec; the same spec and seed give the same files.

    ``progress``, if given, is called with a label after each file pair is written.  ``spec_at``, if
    given, is the truth at a time (a history's drifting or stepped constants,
    :mod:`stingcal.simulator.history`): each bench session is simulated with the truth at its start,
    each record with the truth at its ``recorded_at``.
    """
    out = Path(out)
    at = spec_at or (lambda _when: spec)
    rng = np.random.default_rng(spec.seed if seed is None else seed)
    out.mkdir(parents=True, exist_ok=True)
    write_rig(out / "rig.json", spec.rig)
    effects = spec.effects
    if clock_effects_on(effects) and effects.clock_epoch is None:  # drifts count from the campaign's start
        effects = replace(effects, clock_epoch=campaign_epoch([p.started_at for p in spec.bench],
                                                              [_t(r["recorded_at"]) for r in spec.runs]))
    for plan in spec.bench:
        now = at(plan.started_at)
        session = simulate_bench(plan, spec.rig.rig_id, now.bridges, now.flexure, now.sting, effects, rng)
        write_bench(out / "bench", session, units={"z_ft": "in"} if plan.kind == "sting" else None)
        if progress:
            progress(plan.session_id)
    for run in spec.runs:
        now = at(_t(run["recorded_at"]))
        dyn, header = run_dynamics(now, run)
        omega = 2 * math.pi * run.get("frequency_hz", 0.0)
        rec, _ = simulate_record(dyn, now.bridges, header, duration_s=run.get("duration_s", 10.0), omega=omega,
                                 amplitude_rad=math.radians(run.get("amplitude_deg", 1.0)),
                                 steady=run.get("steady", False), sting_gage=spec.rig.sting_gage_instrumented,
                                 effects=effects, noise_V=run.get("noise_V", 0.0), adc_bits=run.get("adc_bits"),
                                 adc_range_V=run.get("adc_range_V", 10.0), rng=rng, settle_s=run.get("settle_s", 0.0))
        write_run(out / "runs", rec)
        if progress:
            progress(header.run_id)
    return out


def run_truth(spec: CampaignSpec) -> dict[str, dict[str, float]]:
    """Each run's true derivatives and coefficients, keyed as a reduction's JSON keys them.

    Wind runs: ``D_ftlbs_per_rad``, ``M_alpha_ftlb_per_rad`` and the coefficients (pitch
    ``Cmq_plus_Cmalphadot``, ``Cmalpha``; yaw ``Cnr_minus_Cnbetadot_cos_alpha`` and ``Cnbeta_cos_alpha``,
    whose stiffness sign is flipped, physics.md section 3); bench damper runs the damper's ``D``; vacuum
    runs zero.  ``"tare"`` holds the true ``M_thetadot_f_ftlbs_per_rad`` and ``I_y_slugft2``.
    """
    out: dict[str, dict[str, float]] = {}
    for run in spec.runs:
        dyn, h = run_dynamics(spec, run)
        if dyn.aero is not None:
            a = run["aero"]
            coef = ({"Cmq_plus_Cmalphadot": a["Cmq_plus_Cmalphadot"], "Cmalpha": a["Cm_alpha"]}
                    if spec.rig.plane == "pitch" else
                    {"Cnr_minus_Cnbetadot_cos_alpha": a["Cmq_plus_Cmalphadot"], "Cnbeta_cos_alpha": -a["Cm_alpha"]})
            out[h.run_id] = {"D_ftlbs_per_rad": dyn.aero.D, "M_alpha_ftlb_per_rad": dyn.aero.M_alpha, **coef}
        else:
            out[h.run_id] = {"D_ftlbs_per_rad": dyn.C_mag, "M_alpha_ftlb_per_rad": 0.0}
    out["tare"] = {"M_thetadot_f_ftlbs_per_rad": spec.flexure.M_thetadot_f, "I_y_slugft2": spec.I_y}
    return out


def true_constants(spec: CampaignSpec) -> "Constants":
    """The spec's true calibration and tare constants as a (exact, zero-covariance) constants set."""
    st = spec.sting
    kw = {}
    if st is not None:
        kw = dict(K_s=spec.bridges.K_s, d=st.d, dz_dF=st.dz_dF, dz_dM=st.dz_dM, dtheta_s_dF=st.dtheta_s_dF,
                  dtheta_s_dM=st.dtheta_s_dM, J_t=st.J_t, m_t=st.m_t, sting_beta=st.beta)
    fl = spec.flexure
    return Constants(K_b=spec.bridges.K_b, K_f=spec.bridges.K_f, M_theta_f=fl.M_theta_f, I_y=spec.I_y,
                     M_thetadot_f=fl.M_thetadot_f, dM_theta_f_dN=fl.dM_theta_f_dN, dM_theta_f_dA=fl.dM_theta_f_dA, **kw)
