"""Blind test cases for the missing-physics finder: simulated campaigns with one concealed effect.

A case is a random rig (flexure stiffness, inertia, sting, bridges, noise all drawn
at random), the base physics every case has (a flexible sting and load-dependent
flexure stiffness), and at most one concealed effect of a chosen physical size.
Nothing in the written headers hints at the effect.  The finder is run with the base
physics as its baseline, less the concealed effect when that is one of them.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .simulator import simulate_campaign, spec_from_dict

__all__ = ["BASE_PHYSICS", "EFFECT_SIZES", "EFFECT_SHAPES", "OUTSIDE_EFFECTS", "STING_VARIANTS", "case_spec",
           "baseline_for", "write_case"]

#: physics every generated rig has (and the finder's baseline holds, unless it is the concealed effect)
BASE_PHYSICS = ("sting_motion", "load_dependent_stiffness")


@dataclass(frozen=True)
class EffectSize:
    """Range of a concealed effect's size (log-uniform) and its unit."""

    low: float
    high: float
    unit: str
    apply: Callable[[dict, float], None]


def _effects(raw: dict) -> dict:
    return raw.setdefault("effects", {})


def _set_sting_scale(raw: dict, s: float) -> None:
    raw["truth"]["sting"]["EI_lbft2"] /= s  # compliance times s


def _set_ldm(raw: dict, s: float) -> None:
    raw["truth"]["flexure"]["dM_theta_f_dN_ftlb_per_rad_per_lb"] = -s
    raw["truth"]["flexure"]["dM_theta_f_dA_ftlb_per_rad_per_lb"] = s / 4


EFFECT_SIZES: dict[str, EffectSize] = {
    "sting_motion": EffectSize(2e-4, 0.3, "x reference compliance", _set_sting_scale),
    "load_dependent_stiffness": EffectSize(1e-3, 0.3, "ft-lb/rad per lb", _set_ldm),
    "unbalance": EffectSize(2e-3, 0.3, "ft", lambda r, s: r["truth"].setdefault("hidden", {}).update(x_cg_offset_ft=s)),
    "gravity_pendulum": EffectSize(3e-3, 0.3, "ft", lambda r, s: r["truth"].setdefault("hidden", {}).update(z_cg_ft=s)),
    "dry_friction": EffectSize(5e-4, 0.05, "ft-lb", lambda r, s: _effects(r).update(coulomb_friction_ftlb=s)),
    "amplitude_damping": EffectSize(1e-4, 0.03, "ft-lb-s^2/rad^2",
                                    lambda r, s: _effects(r).update(quadratic_damping_ftlbs2_per_rad2=s)),
    "channel_delay": EffectSize(5e-7, 2e-4, "s", lambda r, s: _effects(r).update(channel_delay_s={"beam_V": s})),
    "bridge_crosstalk": EffectSize(1e-4, 0.1, "V/V",
                                   lambda r, s: _effects(r).update(crosstalk={"sting_V": {"beam_V": s}})),
    "bridge_nonlinearity": EffectSize(1e-6, 3e-3, "1/V",
                                      lambda r, s: _effects(r).update(bridge_nonlinearity_per_V={"beam_V": s})),
    "hysteresis": EffectSize(1e-4, 1e-2, "V", lambda r, s: _effects(r).update(hysteresis_V={"beam_V": s})),
    "zero_drift": EffectSize(1e-7, 3e-5, "V/s", lambda r, s: _effects(r).update(zero_drift_V_per_s={"beam_V": s})),
    "sting_mode": EffectSize(2e-3, 0.2, "slug-ft^2",
                             lambda r, s: r["truth"]["sting"].update(tip_inertia_slugft2=s)),
    "sting_damping": EffectSize(2e-6, 5e-4, "s", lambda r, s: r["truth"]["sting"].update(beta_s=s)),
}


#: the second shapes of the bench families (the defaults are EFFECT_SIZES'): (effect, shape) -> size range
EFFECT_SHAPES: dict[tuple[str, str], EffectSize] = {
    ("hysteresis", "loop"): EffectSize(
        2e-4, 2e-2, "V", lambda r, s: _effects(r).update(hysteresis_V={"beam_V": s}, hysteresis_shape={"beam_V": "loop"})),
    ("bridge_nonlinearity", "cubic"): EffectSize(
        1e-7, 3e-4, "1/V^2", lambda r, s: _effects(r).update(bridge_cubic_per_V2={"beam_V": s})),
    # a zero warming up over a quarter of the beam session (its 28 points are read 30 s apart)
    ("zero_drift", "warmup"): EffectSize(
        1e-5, 3e-3, "V", lambda r, s: _effects(r).update(zero_warmup_V={"beam_V": [s, 0.25 * 27 * 30.0]})),
}


#: physics the finder's catalogue does not hold (issue 20), each a switch of the simulator acting on every
#: measurement it physically touches (``stingcal.simulator.structure``): sizes from below detection to
#: well above it.  ``softening_spring`` is the cubic spring with ``k3 = -size``.
OUTSIDE_EFFECTS: dict[str, EffectSize] = {
    "cubic_spring": EffectSize(20.0, 5000.0, "ft-lb/rad^3 (k3, moment -k3 theta_f^3)",
                               lambda r, s: _effects(r).update(cubic_stiffness_ftlb_per_rad3=s)),
    "softening_spring": EffectSize(20.0, 3000.0, "ft-lb/rad^3 (-k3, moment -k3 theta_f^3 with k3 = -size)",
                                   lambda r, s: _effects(r).update(cubic_stiffness_ftlb_per_rad3=-s)),
    "quadratic_spring": EffectSize(1.0, 300.0, "ft-lb/rad^2 (k2, moment -k2 theta_f^2)",
                                   lambda r, s: _effects(r).update(quadratic_stiffness_ftlb_per_rad2=s)),
    "stiffness_drift": EffectSize(3e-6, 1e-3, "1/h (M_theta_f (1 + r t))",
                                  lambda r, s: _effects(r).update(stiffness_drift_per_h=s)),
    "stiffness_daily": EffectSize(1e-5, 1e-2, "- (M_theta_f (1 + a cos(2 pi (h - 15) / 24)))",
                                  lambda r, s: _effects(r).update(stiffness_daily=s, stiffness_daily_peak_h=15.0)),
    "hysteretic_loss": EffectSize(1e-4, 1e-2, "- (loss factor eta)",
                                  lambda r, s: _effects(r).update(hysteretic_loss_eta=s)),
    "sting_compliance_drift": EffectSize(1e-5, 3e-3, "1/h (G (1 + r_s t))",
                                         lambda r, s: _effects(r).update(sting_compliance_drift_per_h=s)),
}

#: the rigs a blind case can be on: ``flexible`` (the drawn sting, gaged, with its bench session), ``rigid``
#: (gaged, its compliance 1/2000 to 1/500 of the drawn one: the gage and the bench session show it rigid),
#: ``ungaged`` (the drawn sting, no gage and no sting bench session)
STING_VARIANTS = ("flexible", "rigid", "ungaged")
RIGID_SCALE = (5e-4, 2e-3)


def baseline_for(effect: str | None) -> tuple[str, ...]:
    """The finder's baseline for a case concealing ``effect`` (None: a clean case)."""
    return tuple(b for b in BASE_PHYSICS if b != effect)


def _base_spec() -> dict:
    here = Path(__file__).resolve()
    for p in (here.parents[2] / "sample_loads" / "paper_rig.toml",):
        if p.exists():
            return tomllib.loads(p.read_text())
    raise FileNotFoundError("sample_loads/paper_rig.toml (the base rig of the blind cases) is missing")


def case_spec(effect: str | None, size: float, seed: int, n_runs: int = 10, duration_s: float = 2.0,
              noise_scale: float = 1.0, n_wind: int = 0, uncalibrated_sting: bool = False, shape: str = "",
              also: tuple[tuple[str, float, str], ...] = (), sting_variant: str = "", flexure_unload: bool = False,
              settle_s: tuple[float, float] | None = None) -> dict:
    """The simulator spec of one blind case (a plain dict, for :func:`stingcal.simulator.spec_from_dict`).

    ``noise_scale`` multiplies every noise (bridges, dial gage, inclinometer) and, when it is not 1,
    drops the ADC quantisation: ``noise_scale=1e-6`` gives the case as it would be without noise.
    ``n_wind`` adds Mach 2.5 wind runs after the vacuum and bench ones (forced at alpha_m 0, 2, 4 deg,
    then free), with coefficients drawn at random (``Cmq + Cmalphadot`` -10 to -6, ``Cmalpha`` -0.8 to
    -0.4); the concealed effect acts on them too.  The draws come after every other, so a case's rig
    does not depend on ``n_wind``.  ``uncalibrated_sting``: a rig whose sting has no gage and no bench
    session (the rig the paper's calculated form is for); the sting still bends as the case draws it.
    ``shape``: a bench effect's second shape (:data:`EFFECT_SHAPES`); ``also``: more concealed effects,
    ``(effect, size, shape)`` each (a pair of effects at once).  An effect may also be one of
    :data:`OUTSIDE_EFFECTS` (physics outside the finder's catalogue).

    Issue 20's variants (their draws come from a second generator of the seed, after everything else, so
    the rig is the same without them): ``sting_variant`` one of :data:`STING_VARIANTS` (``ungaged`` is
    ``uncalibrated_sting``; ``rigid`` scales the compliance by a factor drawn log-uniformly in
    :data:`RIGID_SCALE`); ``flexure_unload``: the flexure-stiffness session loads up and back down (a
    ``direction`` column); ``settle_s = (lo, hi)``: every forced record starts that long (uniform) after
    its drive was switched on with the rig at rest, so it holds the start transient (not steady).
    """
    rng = np.random.default_rng(seed)
    raw = copy.deepcopy(_base_spec())
    raw["seed"] = seed
    t = raw["truth"]
    t["I_y_slugft2"] = float(rng.uniform(0.2, 0.45))
    t["flexure"]["M_theta_f_ftlb_per_rad"] = float(-rng.uniform(700, 1200))
    t["flexure"]["M_thetadot_f_ftlbs_per_rad"] = float(-rng.uniform(0.02, 0.08))
    t["flexure"]["dM_theta_f_dN_ftlb_per_rad_per_lb"] = -0.2
    t["flexure"]["dM_theta_f_dA_ftlb_per_rad_per_lb"] = 0.05
    t["sting"]["EI_lbft2"] = float(rng.uniform(0.7, 1.4) * 50046.0)
    t["sting"]["tip_inertia_slugft2"] = 1e-4
    t["sting"]["beta_s"] = 0.0
    for k in ("K_b_ftlb_per_V", "K_f_rad_per_V", "K_s_ftlb_per_V"):
        t[k] = float(t[k] * rng.uniform(0.8, 1.25))
    m = raw["rig"]["model"]
    m["mass_slug"] = float(rng.uniform(0.4, 0.8))
    m["x_cg_ft"] = float(rng.uniform(0.1, 0.3) / m["mass_slug"])
    noise = float(rng.uniform(1e-3, 3e-3))
    f_n = math.sqrt(-t["flexure"]["M_theta_f_ftlb_per_rad"] / t["I_y_slugft2"]) / (2 * math.pi)
    for b in raw["bench"]:
        b["noise_V"] = float(noise / 10)
        if b["kind"] == "beam":
            b["read_interval_s"] = 30.0
    runs = []
    plans = [("forced", 0.72, 0.6), ("forced", 0.72, 1.5), ("forced", 0.9, 1.0), ("forced", 1.1, 0.6),
             ("forced", 1.1, 1.5), ("forced", 1.25, 1.0), ("free", None, 1.2), ("free", None, 2.0),
             ("forced", 0.9, 1.0, -0.3), ("free", None, 2.0, -0.3)]
    extra_i = 0
    while len(plans) < n_runs:  # more records: forced runs spread over frequency
        plans.append(("forced", 0.7 + 0.05 * (extra_i % 12), 0.6 + 0.3 * (extra_i % 4)))
        extra_i += 1
    for i, p in enumerate(plans[:n_runs]):
        tech, fr, amp = p[0], p[1], p[2]
        damper = p[3] if len(p) > 3 else None
        r: dict[str, Any] = {"run_id": f"R-{i + 1:04d}", "technique": tech,
                             "condition": "bench" if damper is not None else "vacuum",
                             "recorded_at": f"2026-12-02T{9 + i // 6:02d}:{(i % 6) * 10:02d}:00Z",
                             "amplitude_deg": amp, "duration_s": duration_s, "sample_rate_hz": 1000.0,
                             "steady": True, "noise_V": noise, "adc_bits": 16}
        if fr is not None:
            r["frequency_hz"] = float(fr * f_n)
        if damper is not None:
            r["damper"] = {"damping_ftlbs_per_rad": damper}
        runs.append(r)
    for i in range(n_wind):
        alpha = (0.0, 2.0, 4.0)[i % 3]
        free = i % 4 == 3
        r = {"run_id": f"R-{len(runs) + 1:04d}", "technique": "free" if free else "forced", "condition": "wind",
             "recorded_at": f"2026-12-03T{14 + i // 6:02d}:{(i % 6) * 10:02d}:00Z", "amplitude_deg": 1.5 if free else 1.0,
             "duration_s": duration_s, "sample_rate_hz": 1000.0, "steady": True, "noise_V": noise, "adc_bits": 16,
             "flow": {"mach": 2.5, "q_psf": 410.0, "velocity_fps": 1960.0, "alpha_m_deg": alpha},
             "aero": {"Cm_alpha": float(rng.uniform(-0.8, -0.4)), "Cmq_plus_Cmalphadot": float(rng.uniform(-10, -6))},
             "static_loads": {"normal_force_lb": 640.0 * math.radians(alpha), "axial_force_lb": 12.0,
                              "normal_force_slope_lb_per_rad": 640.0}}
        if not free:
            r["frequency_hz"] = float(1.05 * f_n)
        runs.append(r)
    if noise_scale != 1.0:
        for b in raw["bench"]:
            for key, default in (("noise_V", 1e-4), ("z_noise_ft", 1e-5), ("theta_noise_rad", 1e-5)):
                b[key] = float(b.get(key, default) * noise_scale)
        for r in runs:
            r["noise_V"] *= noise_scale
            r.pop("adc_bits")
    raw["runs"] = runs
    raw["effects"] = {}
    if sting_variant not in ("",) + STING_VARIANTS:
        raise ValueError(f"sting_variant must be one of {STING_VARIANTS}, found {sting_variant!r}")
    rng2 = np.random.default_rng([seed, 20])
    if sting_variant == "ungaged":
        uncalibrated_sting = True
    elif sting_variant == "rigid":
        t["sting"]["EI_lbft2"] /= float(math.exp(rng2.uniform(*np.log(RIGID_SCALE))))
    if flexure_unload:
        for b in raw["bench"]:
            if b["kind"] == "flexure_stiffness":
                b["unload"] = True
    if settle_s is not None:
        for r in runs:
            if r["technique"] == "forced":
                r["steady"] = False
                r["settle_s"] = float(rng2.uniform(*settle_s))
    if uncalibrated_sting:
        raw["rig"]["sting_gage_instrumented"] = False
        raw["bench"] = [b for b in raw["bench"] if b["kind"] != "sting"]
    for eff, sz, sh in ((effect, size, shape),) + tuple(also):
        if eff is not None:
            (EFFECT_SHAPES[(eff, sh)] if sh else EFFECT_SIZES.get(eff) or OUTSIDE_EFFECTS[eff]).apply(raw, sz)
    return raw


def write_case(folder: str | Path, effect: str | None, size: float, seed: int, **kw: Any) -> Path:
    """Simulate one blind case into ``folder`` (the label is not written into it)."""
    return simulate_campaign(spec_from_dict(case_spec(effect, size, seed, **kw)), folder, seed=seed)
