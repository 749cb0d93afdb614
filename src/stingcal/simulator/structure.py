"""Structural effects of the flexure and sting that act on the bench AND the records (issue 20).

One home per effect: its parameters are fields of :class:`~stingcal.simulator.records.Effects`
(all off by default), and the functions here give what each does to a bench point and to a record,
so that the bench sessions (:func:`~stingcal.simulator.bench.simulate_bench`) and the records
(:func:`~stingcal.simulator.records.simulate_record`) see the same physics (physics.md section 8.1:
a fault of the structure is in the motion and the moments, and the static session that loads the
structure shows it; a change with time follows the clock).

Signs: ``M_theta_f`` is negative (restoring); the flexure's elastic moment on the model is
``M_theta_f_eff theta_f - k2 theta_f^2 - k3 theta_f^3`` (and its reaction on the sting).  A bench
flexure-stiffness point in equilibrium under the applied moment ``M`` about the pivot therefore has

    M = -M_theta_f_eff(t) theta_f + k2 theta_f^2 + k3 theta_f^3 + b H(u)

with ``b = +1`` on a loading branch (moment increasing), ``-1`` unloading, and ``H`` the static
hysteresis loop of the flexure's material loss (:func:`static_loop_moment`).

Effects (field of ``Effects``; equation; where it acts; unit):

- ``cubic_stiffness`` (``k3``) [ft-lb/rad^3]: a hardening (``k3 > 0``) or softening spring, moment
  ``-k3 theta_f^3`` on the model.  Records: in the dynamics.  Bench: the flexure-stiffness session
  (moments applied, ``theta_f`` read by the flexure bridge) is cubic in the moment; the
  flexure-angle session (angles applied directly) stays linear (the bridge is linear).
- ``quadratic_stiffness`` (``k2``) [ft-lb/rad^2]: an asymmetric flexure (stiffer nose-up than nose-down
  or the reverse), moment ``-k2 theta_f^2``.  Records: a mean shift and second harmonic of ``theta_f``
  and, through the sting, of every channel.  Bench: the flexure-stiffness session's curve bends
  quadratically.
- ``stiffness_drift_per_h`` (``r``) [1/h]: the flexure's unloaded stiffness creeps with time,
  ``M_theta_f(t) = M_theta_f (1 + r (t - t_0))`` with ``t - t_0`` in hours from ``clock_epoch``.
  Bench: every flexure-stiffness point at its own time (``started_at + time_s``).  Records: each at
  its ``recorded_at`` plus half its duration (the change over one record, under 1e-5, is neglected).
- ``stiffness_daily`` (``a``) and ``stiffness_daily_peak_h`` (``h_p``) [-, h]: the flexure follows the
  day's temperature, ``M_theta_f(t) = M_theta_f (1 + a cos(2 pi (h(t) - h_p) / 24))`` with ``h(t)`` the
  UTC hour of day (``a = c_T Delta_T``: the stiffness's temperature coefficient times the day's
  temperature swing).  Same times as the drift: the same hour on another day gives the same stiffness.
- ``hysteretic_loss`` (``eta``) [-]: a frequency-independent (structural, "hysteretic") loss in the
  flexure: a complex stiffness ``M_theta_f_eff (1 + i eta sgn(omega))``, energy ``pi eta |M_theta_f_eff| A^2``
  per cycle at amplitude ``A`` whatever the rate.  Records: its viscous equivalent at the record's
  frequency, ``M_thetadot_f += eta M_theta_f_eff / omega`` (forced: the drive; free: the model mode's
  damped frequency; the sting mode of a free record sees the same viscous term, a small error since
  the flexure barely moves in it).  Bench: the static loop of the same loss (:func:`static_loop_moment`):
  the loading branch of each pass lies above the elastic line, the unloading one below.
- ``sting_compliance_drift_per_h`` (``r_s``) [1/h]: the sting's compliance creeps with time (a
  loosening joint or clamp), ``G(t) = G (1 + r_s (t - t_0))``.  Bench: every sting-session point at its
  time (deflections and the sting bridge, which reads ``M_p + d F_p``, unchanged in form).  Records:
  each at its time, as the drift.
"""

from __future__ import annotations

import math
from dataclasses import replace
from datetime import datetime
from typing import TYPE_CHECKING

import numpy as np

from ..errors import ModelError
from ..model import Flexure, RigDynamics, Sting, modes

if TYPE_CHECKING:
    from .records import Effects

__all__ = ["structural_flexure", "clock_effects_on", "flexure_at", "sting_at", "dynamics_at", "hysteretic_damping",
           "static_loop_moment", "bench_flexure_angle", "campaign_epoch"]


def structural_flexure(eff: "Effects") -> bool:
    """Whether an effect of the flexure's structure acts on the bench flexure-stiffness session."""
    return bool(eff.cubic_stiffness or eff.quadratic_stiffness or eff.stiffness_drift_per_h or eff.stiffness_daily
                or eff.hysteretic_loss)


def clock_effects_on(eff: "Effects") -> bool:
    """Whether an effect that follows the clock is on (then ``clock_epoch`` is needed)."""
    return bool(eff.stiffness_drift_per_h or eff.stiffness_daily or eff.sting_compliance_drift_per_h)


def _hours(eff: "Effects", when: datetime) -> float:
    if eff.clock_epoch is None:
        raise ModelError("an effect that follows the clock (stiffness or sting drift, daily stiffness) needs "
                         "Effects.clock_epoch, the time its change is counted from: set it, or simulate through "
                         "simulate_campaign, which takes the campaign's earliest time")
    return (when - eff.clock_epoch).total_seconds() / 3600.0


def stiffness_factor(eff: "Effects", when: datetime) -> float:
    """``M_theta_f(t) / M_theta_f``: the drift and the daily cycle at ``when`` (1 when both are off)."""
    f = 1.0
    if eff.stiffness_drift_per_h:
        f += eff.stiffness_drift_per_h * _hours(eff, when)
    if eff.stiffness_daily:
        h = when.hour + when.minute / 60 + (when.second + when.microsecond * 1e-6) / 3600
        f += eff.stiffness_daily * math.cos(2 * math.pi * (h - eff.stiffness_daily_peak_h) / 24.0)
    return f


def flexure_at(flexure: Flexure, eff: "Effects", when: datetime) -> Flexure:
    """The flexure at ``when``: its unloaded stiffness drifted (the load dependence is unchanged)."""
    if not (eff.stiffness_drift_per_h or eff.stiffness_daily):
        return flexure
    return replace(flexure, M_theta_f=flexure.M_theta_f * stiffness_factor(eff, when))


def sting_at(sting: Sting | None, eff: "Effects", when: datetime) -> Sting | None:
    """The sting at ``when``: its compliance drifted."""
    if sting is None or not eff.sting_compliance_drift_per_h:
        return sting
    c = 1.0 + eff.sting_compliance_drift_per_h * _hours(eff, when)
    if c <= 0:
        raise ModelError(f"sting compliance drift makes the compliance non-positive at {when.isoformat()}")
    return replace(sting, G=sting.G * c)


def hysteretic_damping(dyn: RigDynamics, eta: float, technique: str, omega: float) -> float:
    """Viscous equivalent of the loss factor ``eta`` at the record's frequency [ft-lb-s/rad] (negative).

    ``eta M_theta_f_eff / omega`` with ``omega`` the drive (forced) or the model mode's damped frequency
    (free) of ``dyn`` without the loss.
    """
    if not eta:
        return 0.0
    if technique == "forced":
        w = omega
    else:
        m = next(m for m in modes(dyn) if m.kind == "model")
        w = float(m.eigenvalue.imag)
    if w <= 0:
        raise ModelError(f"hysteretic loss needs a positive frequency, found {w}")
    return eta * dyn.M_theta_f_eff / w


def dynamics_at(dyn: RigDynamics, eff: "Effects", when: datetime, technique: str, omega: float) -> RigDynamics:
    """A record's dynamics with the structural effects at its time and frequency."""
    out = dyn
    if eff.stiffness_drift_per_h or eff.stiffness_daily:
        out = out.with_(flexure=flexure_at(out.flexure, eff, when))
    if eff.sting_compliance_drift_per_h and out.sting is not None:
        out = out.with_(sting=sting_at(out.sting, eff, when))
    if eff.hysteretic_loss:
        c = hysteretic_damping(out, eff.hysteretic_loss, technique, omega)
        out = out.with_(flexure=replace(out.flexure, M_thetadot_f=out.flexure.M_thetadot_f + c))
    return out


def static_loop_moment(eta: float, moment: np.ndarray, branch: np.ndarray) -> np.ndarray:
    """The static hysteresis loop of a loss factor ``eta`` in a bench pass over ``moment`` [ft-lb].

    ``b (3 pi / 8) eta M_h (1 - u^2)`` with ``M_h`` the half range of the applied moment, ``u`` the
    moment over ``M_h`` about the range's centre and ``b`` the branch (+1 loading, -1 unloading): a
    lens closing at the turning points, ``(3 pi / 4) eta M_h (1 - u^2)`` wide in moment, whose area
    ``int (3 pi / 4) eta M_h (1 - u^2) A du = pi eta M_h A = pi eta k A^2`` is the energy the same loss
    takes per cycle of amplitude ``A = M_h / k`` in the records.
    """
    if not eta:
        return np.zeros_like(moment, dtype=float)
    centre, half = 0.5 * (moment.max() + moment.min()), max(0.5 * (moment.max() - moment.min()), 1e-300)
    u = (moment - centre) / half
    return branch * (3 * math.pi / 8) * eta * half * (1.0 - u * u)


def bench_flexure_angle(M: np.ndarray, k_lin: np.ndarray, k2: float, k3: float, loop: np.ndarray) -> np.ndarray:
    """``theta_f`` [rad] with ``M = k_lin theta + k2 theta^2 + k3 theta^3 + loop`` (``k_lin = -M_theta_f_eff > 0``).

    Newton from the linear solution (the root nearest it: the spring's branch through the origin).
    """
    th = (M - loop) / k_lin
    if not (k2 or k3):
        return th
    for _ in range(60):
        f = k_lin * th + k2 * th**2 + k3 * th**3 + loop - M
        df = k_lin + 2 * k2 * th + 3 * k3 * th**2
        if np.any(df <= 0):
            raise ModelError("the flexure spring's nonlinearity turns it over within the bench loads "
                             "(the applied moment has no equilibrium on the spring's branch through zero)")
        step = f / df
        th = th - step
        if float(np.max(np.abs(step))) <= 1e-16 * max(float(np.max(np.abs(th))), 1e-300):
            break
    return th


def campaign_epoch(bench_times: list[datetime], run_times: list[datetime]) -> datetime | None:
    """The clock's origin of a campaign: its earliest bench session start or record."""
    times = list(bench_times) + list(run_times)
    return min(times) if times else None
