"""Oscillation records from true constants: the rig's exact motion (forced or free, with the optional
nonlinear effects), the bridges that measure it, the effect switches."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from datetime import datetime, timedelta
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg

from ..errors import ModelError
from ..formats import RunHeader, RunRecord
from ..model import RigDynamics, frequency_response, locked_sting_frequencies
from .structure import dynamics_at

if TYPE_CHECKING:  # the reduction's constants, only named in an annotation
    pass


@dataclass(frozen=True)
class Bridges:
    """True bridge constants and zero offsets.

    Attributes
    ----------
    K_b : float [ft-lb/V]  moment beam, ``M_b = K_b (V_b - zero_b)``
    K_f : float [rad/V]    cross-flexure, ``theta_f = K_f (V_f - zero_f)``
    K_s : float [ft-lb/V]  sting, ``M_s = K_s (V_s - zero_s)``
    zero_b, zero_f, zero_s : float [V]  bridge outputs at zero load
    """

    K_b: float
    K_f: float
    K_s: float
    zero_b: float = 0.0
    zero_f: float = 0.0
    zero_s: float = 0.0


CHANNELS = ("flexure_V", "beam_V", "sting_V")


@dataclass(frozen=True)
class Effects:
    """Instrument, bench and nonlinear-damping effects; all off by default.

    Attributes
    ----------
    channel_delay_s : dict [s]
        Time lag of a channel, e.g. ``{"beam_V": 4e-4}`` (a bandpass filter's group delay).
    crosstalk : dict
        ``{target: {source: c}}`` adds ``c * source`` [V/V] to ``target``'s output; on the
        bench a source may also be a load column, e.g. ``{"beam_V": {"normal_load_lb": 1e-4}}`` [V/lb].
    bridge_nonlinearity_per_V : dict [1/V]
        Quadratic bridge nonlinearity, ``V_out = V + k V^2`` (``V`` the linear output less its zero).
    zero_drift_V_per_s : dict [V/s]
        Linear drift of a channel's zero, in runs over the record and on the bench over the session.
    hysteresis_V : dict [V]
        Bench load/unload hysteresis of a bridge: ``+h`` on unloading points, ``0`` on loading.
    hysteresis_shape : dict
        ``"offset"`` (default: ``+h`` on every unloading point) or ``"loop"``: a loop that closes at the
        load cycle's turning points, ``+-h/2 (1 - u^2)`` on unloading/loading (``u`` the load over the
        half range about the range's centre), largest at mid-range as real loops are.
    bridge_cubic_per_V2 : dict [1/V^2]
        Cubic bridge nonlinearity, ``V_out = V + k3 V^3`` (with the quadratic, on the zero-less output).
    zero_warmup_V : dict
        Exponential warm-up of a channel's zero on the bench, ``{ch: [A_V, tau_s]}``: ``A (1 - e^{-t/tau})``.
    coulomb_friction_ftlb : float [ft-lb]
        Dry friction in the flexure/linkage, moment ``-M_c sign(thetadot_f)`` on the model.
    quadratic_damping : float [ft-lb-s^2/rad^2]
        Amplitude-dependent damping, moment ``-c2 |thetadot_f| thetadot_f`` on the model.
    cubic_stiffness : float [ft-lb/rad^3]
        A hardening (positive) or softening flexure spring, moment ``-k3 theta_f^3`` on the model; the
        bench flexure-stiffness session shows it too (:mod:`stingcal.simulator.structure`).
    quadratic_stiffness : float [ft-lb/rad^2]
        An asymmetric flexure spring, moment ``-k2 theta_f^2`` on the model (records and bench).
    stiffness_drift_per_h : float [1/h]
        Flexure stiffness creeping with the clock, ``M_theta_f (1 + r (t - clock_epoch))`` (bench points
        and records at their times).
    stiffness_daily : float [-], stiffness_daily_peak_h : float [h]
        Flexure stiffness following the day's temperature, ``M_theta_f (1 + a cos(2 pi (h - h_p) / 24))``
        with ``h`` the UTC hour of day.
    hysteretic_loss : float [-]
        Frequency-independent loss factor ``eta`` of the flexure: ``eta M_theta_f_eff / omega`` of damping in
        a record at ``omega``, a static loop in the bench flexure-stiffness session.
    sting_compliance_drift_per_h : float [1/h]
        Sting compliance creeping with the clock, ``G (1 + r_s (t - clock_epoch))`` (bench sting session
        and records at their times).
    clock_epoch : datetime or None
        Origin of the drifts; :func:`~stingcal.simulator.simulate_campaign` sets it to the campaign's
        earliest time when it is None.
    substeps : int
        Substeps per sample when a nonlinear effect is on.
    """

    channel_delay_s: dict[str, float] = field(default_factory=dict)
    crosstalk: dict[str, dict[str, float]] = field(default_factory=dict)
    bridge_nonlinearity_per_V: dict[str, float] = field(default_factory=dict)
    zero_drift_V_per_s: dict[str, float] = field(default_factory=dict)
    hysteresis_V: dict[str, float] = field(default_factory=dict)
    hysteresis_shape: dict[str, str] = field(default_factory=dict)
    bridge_cubic_per_V2: dict[str, float] = field(default_factory=dict)
    zero_warmup_V: dict[str, list[float]] = field(default_factory=dict)
    coulomb_friction_ftlb: float = 0.0
    quadratic_damping: float = 0.0
    cubic_stiffness: float = 0.0
    quadratic_stiffness: float = 0.0
    stiffness_drift_per_h: float = 0.0
    stiffness_daily: float = 0.0
    stiffness_daily_peak_h: float = 15.0
    hysteretic_loss: float = 0.0
    sting_compliance_drift_per_h: float = 0.0
    clock_epoch: datetime | None = None
    substeps: int = 8

    @property
    def nonlinear_dynamics(self) -> bool:
        return (self.coulomb_friction_ftlb != 0.0 or self.quadratic_damping != 0.0 or self.cubic_stiffness != 0.0
                or self.quadratic_stiffness != 0.0)


@dataclass
class Motion:
    """Physical time histories of a simulated record (base units).

    ``q`` has rows ``theta_f, theta_s, w`` (or only ``theta_f`` for a rigid sting) [rad, rad, ft];
    ``M_b`` and ``M_s`` [ft-lb].  ``delayed`` maps a channel with a delay to its own
    (exactly delayed) ``(q, M_b)`` pair.
    """

    t: np.ndarray
    q: np.ndarray
    M_b: np.ndarray
    M_s: np.ndarray
    delayed: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)


def _augmented(dyn: RigDynamics, omega: float, Mb_bar: float) -> np.ndarray:
    """State matrix of ``[x, c, s]`` where ``c + i s = e^{i(omega t + gamma)}`` drives ``M_b = Mb_bar c``."""
    A, B = dyn.state_space()
    n = A.shape[0]
    Aa = np.zeros((n + 2, n + 2))
    Aa[:n, :n] = A
    Aa[:n, n] = B * Mb_bar
    Aa[n, n + 1] = -omega
    Aa[n + 1, n] = omega
    return Aa


def _propagate(Phi: np.ndarray, x0: np.ndarray, n_steps: int, block: int = 256) -> np.ndarray:
    """``x_k = Phi^k x0`` for k < n_steps, in blocks of precomputed powers (exact, fast)."""
    m = len(x0)
    block = max(1, min(block, n_steps))
    P = np.empty((block, m, m))
    P[0] = np.eye(m)
    for i in range(1, block):
        P[i] = Phi @ P[i - 1]
    Phi_block = Phi @ P[-1]
    out = np.empty((n_steps, m))
    s = x0.astype(float).copy()
    for j in range(0, n_steps, block):
        k = min(block, n_steps - j)
        out[j:j + k] = np.einsum("kij,j->ki", P[:k], s)
        s = Phi_block @ s
    return out


def simulate_motion(dyn: RigDynamics, t: np.ndarray, technique: str, *, omega: float = 0.0,
                    Mb_bar: float = 0.0, gamma: float = 0.0, theta_0: float = 0.0, steady: bool = False,
                    effects: Effects | None = None) -> Motion:
    """Exact time histories of the rig at evenly spaced times ``t`` [s] (``t[0]`` is the start).

    Parameters
    ----------
    dyn : RigDynamics
    t : ndarray [s], evenly spaced
    technique : ``"forced"`` (``M_b = Mb_bar cos(omega t + gamma)``) or ``"free"``
        (release from ``theta_f = theta_0`` with everything else at rest)
    omega : float [rad/s], Mb_bar : float [ft-lb], gamma : float [rad]
    theta_0 : float [rad]
    steady : bool
        Forced only: start on the steady-state response (no start transient).
    effects : Effects, optional
        Only ``channel_delay_s`` and the nonlinear damping terms act here.
    """
    eff = effects or Effects()
    n = dyn.n_dof
    t = np.asarray(t, dtype=float)
    dt = float(t[1] - t[0])
    if technique == "forced":
        Aa = _augmented(dyn, omega, Mb_bar)
    elif technique == "free":
        Aa = _augmented(dyn, 0.0, 0.0)
    else:
        raise ValueError(f"technique must be 'forced' or 'free', found {technique!r}")
    x0 = np.zeros(2 * n + 2)
    x0[2 * n] = math.cos(omega * t[0] + gamma) if technique == "forced" else 1.0
    x0[2 * n + 1] = math.sin(omega * t[0] + gamma) if technique == "forced" else 0.0
    if technique == "free":
        x0[0] = theta_0
    elif steady:
        r = _steady_response(dyn, omega, Mb_bar, eff)
        ph = np.exp(1j * (omega * t[0] + gamma)) * Mb_bar
        amp = np.array([r.theta_f, r.theta_s, r.w][:n])
        x0[:n] = np.real(amp * ph)
        x0[n:2 * n] = np.real(1j * omega * amp * ph)
        if eff.nonlinear_dynamics:
            x0 = _periodic_start(dyn, Aa, x0, omega, dt, eff)
    if eff.nonlinear_dynamics:
        X = _propagate_nonlinear(dyn, Aa, x0, len(t), dt, eff)
    else:
        X = _propagate(scipy.linalg.expm(Aa * dt), x0, len(t))
    motion = _motion_from_states(dyn, t, X, Mb_bar if technique == "forced" else 0.0)
    for ch, tau in eff.channel_delay_s.items():
        if tau == 0.0:
            continue
        if eff.nonlinear_dynamics:  # no exact back-propagation: interpolate the states
            Xd = np.stack([np.interp(t - tau, t, X[:, i], left=X[0, i]) for i in range(X.shape[1])], axis=1)
        else:
            Xd = X @ scipy.linalg.expm(-Aa * tau).T
        md = _motion_from_states(dyn, t, Xd, Mb_bar if technique == "forced" else 0.0)
        motion.delayed[ch] = (md.q, md.M_b, md.M_s)
    return motion


def _steady_response(dyn: RigDynamics, omega: float, Mb_bar: float, eff: Effects):
    """Steady forced response; with dry friction or quadratic damping, that of the describing function
    (the estimate :func:`_periodic_start` refines to the periodic orbit).

    The first harmonic of ``-M_c sign(theta_f')`` is viscous damping ``4 M_c / (pi omega A)`` and that of
    ``-c2 |theta_f'| theta_f'`` is ``8 c2 omega A / (3 pi)``; ``A`` (the flexure amplitude) is found by
    fixed-point iteration.
    """
    r = frequency_response(dyn, omega)
    if not eff.nonlinear_dynamics or omega <= 0 or Mb_bar == 0:
        return r
    Mc, c2, k3 = eff.coulomb_friction_ftlb, eff.quadratic_damping, eff.cubic_stiffness
    A = abs(r.theta_f) * abs(Mb_bar)
    for _ in range(100):
        c_eq = 4 * Mc / (math.pi * omega * max(A, 1e-12)) + 8 * c2 * omega * A / (3 * math.pi)
        fl = replace(dyn.flexure, M_thetadot_f=dyn.flexure.M_thetadot_f - c_eq,
                     M_theta_f=dyn.flexure.M_theta_f - 0.75 * k3 * A * A)
        r = frequency_response(dyn.with_(flexure=fl), omega)
        A_new = abs(r.theta_f) * abs(Mb_bar)
        if abs(A_new - A) <= 1e-12 * max(A, 1e-300):
            break
        A = 0.5 * (A + A_new)  # damped: the map is steep when friction nearly stops the motion
    return r


def _motion_from_states(dyn: RigDynamics, t: np.ndarray, X: np.ndarray, Mb_bar: float) -> Motion:
    n = dyn.n_dof
    q = X[:, :n].T
    M_b = Mb_bar * X[:, 2 * n]
    M_s = dyn.sting_bridge_row() @ q if n > 1 else np.zeros(len(t))
    return Motion(t=t, q=q, M_b=M_b, M_s=M_s)


def _friction_transition(dyn: RigDynamics, Aa: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact transition over ``h`` [s] of ``[x, c, s]`` with a friction moment held constant: ``Phi, Gam``.

    Friction acts between model and sting like the flexure moment: +1 on the model row, -1 on the
    sting row.
    """
    n = dyn.n_dof
    M, _, _, _ = dyn.matrices()
    m = Aa.shape[0]
    b_fric = np.zeros(m)
    b_fric[n:2 * n] = np.linalg.solve(M, np.array([1.0, -1.0, 0.0][:n]))
    E = scipy.linalg.expm(np.block([[Aa, b_fric[:, None]], [np.zeros((1, m + 1))]]) * h)
    return E[:m, :m], E[:m, m]


def _substeps(x: np.ndarray, Phi: np.ndarray, Gam: np.ndarray, k: int, n: int, eff: Effects) -> np.ndarray:
    """``k`` substeps from ``x`` with the friction and damping moments held over each.

    Where the flexure rate changes sign within a substep the moment is the time average of its values
    either side of the crossing (located by linear interpolation of the rate), so the impulse is right to
    second order in the substep: holding the start value instead leaves an error of order ``M_c h`` at
    every reversal, which rings the lightly damped modes.
    """
    Mc, c2, k3, k2 = eff.coulomb_friction_ftlb, eff.quadratic_damping, eff.cubic_stiffness, eff.quadratic_stiffness
    g = float(Gam[n])  # flexure-rate change over a substep per unit moment
    for _ in range(k):
        free = Phi @ x
        r0 = x[n]
        if r0 == 0.0 and Mc:  # at rest (a release): friction opposes the motion the step starts
            r0 = float(free[n])
        u_c = -Mc * np.sign(r0)
        if k3 or k2:  # the nonlinear spring's moment at the substep's mid angle (second order in the substep)
            th = 0.5 * (x[0] + free[0])
            if k3:
                u_c = u_c - k3 * th * th * th
            if k2:
                u_c = u_c - k2 * th * th
        u_d = 0.0
        if c2:
            # velocity-squared damping -c2 |r| r taken implicit in the step's end rate: held at its start
            # value it is unstable where a stiff sting mode makes the flexure rate large (c2 |r| h > 2 I_eff)
            c_eq = c2 * abs(r0)
            u_d = -c_eq * (float(free[n]) + g * u_c) / (1.0 + g * c_eq)
        x1 = free + Gam * (u_c + u_d)
        r1 = x1[n]
        if Mc and r0 * r1 < 0:
            f = r0 / (r0 - r1)
            x1 = free + Gam * (f * u_c - (1 - f) * Mc * np.sign(r1) + u_d)
        x = x1
    return x


def _stable_substeps(dyn: RigDynamics, Aa: np.ndarray, span: float, k: int, eff: Effects
                     ) -> tuple[int, np.ndarray, np.ndarray]:
    """Substeps over ``span`` [s] and their transition ``Phi, Gam`` (:func:`_friction_transition`): ``k``,
    doubled while the flexure rate's response to a moment held over a substep is not positive.

    The velocity-squared damping is implicit in the substep's end rate through that response (``_substeps``'s
    ``g``); a stiff sting mode that turns within the substep (a small tip inertia: 4 kHz against 8 substeps of
    a 1 kHz record) makes it negative, the damping then feeds the motion and the record grows without bound.
    """
    Phi, Gam = _friction_transition(dyn, Aa, span / k)
    while eff.quadratic_damping and k < 4096 and Gam[dyn.n_dof] <= 0:
        k *= 2
        Phi, Gam = _friction_transition(dyn, Aa, span / k)
    return k, Phi, Gam


def _propagate_nonlinear(dyn: RigDynamics, Aa: np.ndarray, x0: np.ndarray, n_steps: int, dt: float,
                         eff: Effects) -> np.ndarray:
    """Substepped exact transition with the friction moment held over each substep."""
    k_sub, Phi, Gam = _stable_substeps(dyn, Aa, dt, eff.substeps, eff)
    out = np.empty((n_steps, len(x0)))
    x = x0.copy()
    for k in range(n_steps):
        out[k] = x
        x = _substeps(x, Phi, Gam, k_sub, dyn.n_dof, eff)
    return out


def _periodic_start(dyn: RigDynamics, Aa: np.ndarray, x0: np.ndarray, omega: float, dt: float, eff: Effects,
                    tol: float = 1e-11, max_iter: int = 60) -> np.ndarray:
    """The start state on the forced record's periodic orbit (shooting), from the estimate ``x0``.

    A rig recorded "steady" has run long enough for every transient to die, so the record starts on
    the periodic orbit of the nonlinear system, not on its describing-function estimate: that estimate
    leaves the model mode ringing at about 5e-4 of the amplitude (the light damping keeps it for
    tens of seconds) and misses the sting mode the friction's odd harmonics drive.  The period map
    ``P`` (one forcing period in substeps of at most the record's) is solved for ``P(x) = x`` by
    iterating ``x += (I - Phi_T)^-1 (P(x) - x)`` with the frictionless period transition ``Phi_T``;
    the forcing phase is the record's start, so only the mechanical states move.
    """
    n2 = 2 * dyn.n_dof
    T = 2 * math.pi / omega
    k, Phi, Gam = _stable_substeps(dyn, Aa, T, max(int(math.ceil(T / (dt / eff.substeps))), 1), eff)
    step = np.linalg.inv(np.eye(n2) - scipy.linalg.expm(Aa * T)[:n2, :n2])
    x = x0.copy()
    scale = max(float(np.max(np.abs(x0[:n2]))), 1e-300)
    for _ in range(max_iter):
        r = _substeps(x, Phi, Gam, k, dyn.n_dof, eff)[:n2] - x[:n2]
        x[:n2] += step @ r
        if float(np.max(np.abs(r))) <= tol * scale:
            break
    return x


def _finish_channel(name: str, clean: np.ndarray, t: np.ndarray, sources: dict[str, np.ndarray], zero: float,
                    eff: Effects, noise_V: float, rng: np.random.Generator, adc_lsb_V: float | None) -> np.ndarray:
    """Linear bridge output [V] -> recorded volts: nonlinearity, crosstalk, drift, zero, noise, ADC."""
    v = clean.copy()
    k2 = eff.bridge_nonlinearity_per_V.get(name, 0.0)
    k3 = eff.bridge_cubic_per_V2.get(name, 0.0)
    if k2 or k3:
        v = v + k2 * v**2 + k3 * v**3
    for src, c in eff.crosstalk.get(name, {}).items():
        if src not in sources:
            if src in CHANNELS:  # a bridge this record does not carry (no beam in a free record): no signal
                continue
            raise ModelError(f"crosstalk source {src!r} for {name!r} is neither a channel nor a bench load")
        v = v + c * sources[src]
    v = v + zero + eff.zero_drift_V_per_s.get(name, 0.0) * (t - t[0])
    if noise_V:
        v = v + rng.normal(0.0, noise_V, size=v.shape)
    if adc_lsb_V:
        v = np.round(v / adc_lsb_V) * adc_lsb_V
    return v


def record_from_motion(motion: Motion, bridges: Bridges, header: RunHeader, *, sting_gage: bool = True,
                       effects: Effects | None = None, noise_V: float = 0.0, adc_bits: int | None = None,
                       adc_range_V: float = 10.0, rng: np.random.Generator | None = None) -> RunRecord:
    """Turn physical histories into bridge volts as the data system records them."""
    eff = effects or Effects()
    rng = rng or np.random.default_rng()

    def phys(ch: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return motion.delayed.get(ch, (motion.q, motion.M_b, motion.M_s))

    clean = {"flexure_V": phys("flexure_V")[0][0] / bridges.K_f}
    if header.technique == "forced":
        clean["beam_V"] = phys("beam_V")[1] / bridges.K_b
    if sting_gage and motion.q.shape[0] > 1:
        clean["sting_V"] = phys("sting_V")[2] / bridges.K_s
    elif sting_gage:
        clean["sting_V"] = np.zeros_like(motion.t)
    zeros = {"flexure_V": bridges.zero_f, "beam_V": bridges.zero_b, "sting_V": bridges.zero_s}
    lsb = (2 * adc_range_V / 2**adc_bits) if adc_bits else None
    channels = {ch: _finish_channel(ch, v, motion.t, clean, zeros[ch], eff, noise_V, rng, lsb)
                for ch, v in clean.items()}
    return RunRecord(header=header, t_s=motion.t - motion.t[0], channels=channels)


def simulate_record(dyn: RigDynamics, bridges: Bridges, header: RunHeader, *, duration_s: float,
                    omega: float = 0.0, amplitude_rad: float = math.radians(1.0), theta_0: float | None = None,
                    steady: bool = False, sting_gage: bool = True, effects: Effects | None = None,
                    noise_V: float = 0.0, adc_bits: int | None = None, adc_range_V: float = 10.0,
                    rng: np.random.Generator | None = None, settle_s: float = 0.0) -> tuple[RunRecord, Motion]:
    """Simulate one oscillation record as the facility writes it.

    For a forced record ``Mb_bar`` is chosen so that the steady ``theta_f`` amplitude is
    ``amplitude_rad`` (of the rig without the structural effects of :mod:`.structure`, which act as the
    rig would: a drifted stiffness moves the response, the drive stays); a free record is released from
    ``theta_0`` (default ``amplitude_rad``).  The structural effects are taken at the record's
    ``recorded_at`` plus half its duration.

    ``settle_s`` [s] (forced, not steady): the drive was switched on, with the rig at rest, that long
    before the record starts (an operator recording before the start transient has died): the record
    holds the transient's tail, its amplitude still changing.

    Returns
    -------
    (RunRecord, Motion): what the data system writes, and the physical truth behind it.
    """
    eff = effects or Effects()
    fs = header.sample_rate_hz
    t = np.arange(int(round(duration_s * fs))) / fs
    if settle_s and (steady or header.technique != "forced"):
        raise ModelError("settle_s is for a forced record that is not steady (the drive started before the record)")
    true_dyn = dynamics_at(dyn, eff, header.recorded_at + timedelta(seconds=duration_s / 2), header.technique,
                           omega)
    if header.technique == "forced":
        r = frequency_response(dyn, omega)
        Mb_bar = amplitude_rad / abs(r.theta_f)
        n_pre = int(round(settle_s * fs))
        t_sim = (np.arange(-n_pre, len(t)) / fs) if n_pre else t
        motion = simulate_motion(true_dyn, t_sim, "forced", omega=omega, Mb_bar=Mb_bar, steady=steady,
                                 effects=effects)
        if n_pre:
            motion = Motion(t=motion.t[n_pre:] - motion.t[n_pre], q=motion.q[:, n_pre:], M_b=motion.M_b[n_pre:],
                            M_s=motion.M_s[n_pre:],
                            delayed={ch: (q[:, n_pre:], mb[n_pre:], ms[n_pre:]) for ch, (q, mb, ms)
                                     in motion.delayed.items()})
    else:
        motion = simulate_motion(true_dyn, t, "free", theta_0=amplitude_rad if theta_0 is None else theta_0,
                                 effects=effects)
    rec = record_from_motion(motion, bridges, header, sting_gage=sting_gage, effects=effects, noise_V=noise_V,
                             adc_bits=adc_bits, adc_range_V=adc_range_V, rng=rng)
    return rec, motion


def place_sting_mode(dyn: RigDynamics, ratio: float) -> RigDynamics:
    """Scale the sting compliance so the sting's lowest locked-flexure frequency is ``ratio`` x ``omega_nf``.

    The effect switch "a sting mode near the model frequency": with ``ratio`` near 1 the
    sting phase ``Gamma`` is neither 0 nor 180 deg and the quasi-static sting formulas fail.
    """
    if dyn.sting is None:
        raise ModelError("place_sting_mode needs a flexible sting")
    if ratio <= 0:
        raise ModelError(f"sting mode ratio must be positive, found {ratio}")
    # scaling G by c scales every locked frequency by 1/sqrt(c)
    now = locked_sting_frequencies(dyn)[0]
    c = (now / (ratio * dyn.omega_nf)) ** 2
    return dyn.with_(sting=replace(dyn.sting, G=dyn.sting.G * c))
