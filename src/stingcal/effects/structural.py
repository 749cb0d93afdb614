"""Structural terms: the flexure's load-dependent stiffness, its nonlinear damping, and the model's mass
properties that no header states (an undeclared unbalance, a gravity pendulum).

Dry friction ``M_c sign(theta_f')`` and velocity-squared damping ``c_2 |theta_f'| theta_f'`` enter the
linear records' model through their describing functions: the equivalent viscous damping at the record's
own amplitude, on the model mode and (in a free record that rings the sting) on the sting mode, with the
two-mode (dual-input) form when both ring.  The reduction adds the same equivalent damping to
``M_thetadot_f``, so that the ``D`` it returns is the aerodynamic part alone.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from typing import Any, Mapping

import numpy as np

from .base import Effect, Parameter, RecordInfo

__all__ = ["LoadDependentStiffness", "Unbalance", "GravityPendulum", "DryFriction", "AmplitudeDamping",
           "relay_gains", "square_gains", "damping_gains", "record_gains", "EFFECTS"]


# --------------------------------------------------------------------------- describing functions
def relay_gains(M_c: float, V_a: Any, k: Any) -> tuple[Any, Any]:
    """Equivalent viscous damping [ft-lb-s/rad] of dry friction ``M_c sign(theta_f')`` on each of two
    modes in the flexure rate, of velocity amplitudes ``V_a`` and ``k V_a`` (the dual-input describing
    function of an ideal relay; elliptic integrals of modulus ``k`` or ``1/k``).  Scalars or arrays.

    ``k -> 0`` gives ``4 M_c / (pi V_a)`` on the large mode and the incremental gain ``2 M_c / (pi V_a)``
    on the small one.  A second mode dithers the relay: at ``k = 0.35`` the large mode's damping is 3 %
    below the single-input value.
    """
    V_a = np.maximum(np.asarray(V_a, dtype=float), 1e-12)
    k = np.maximum(np.asarray(k, dtype=float), 0.0)
    swap = k > 1.0
    V_big = np.where(swap, k * V_a, V_a)
    q = np.minimum(np.where(swap, 1.0 / np.maximum(k, 1e-300), k), 0.999)
    m = q * q
    # deferred for start-up time: scipy
    import scipy.special

    E, K = scipy.special.ellipe(m), scipy.special.ellipk(m)
    # (E - (1 - m) K) / m -> pi/4 (1 + m/8) as m -> 0, where the difference loses its digits
    ratio = np.where(m > 1e-4, (E - (1 - m) * K) / np.where(m > 1e-4, m, 1.0), math.pi / 4 * (1 + m / 8))
    N_big = 8 * M_c / (math.pi**2 * V_big) * E
    N_small = 8 * M_c / (math.pi**2 * V_big) * ratio
    a, b = np.where(swap, N_small, N_big), np.where(swap, N_big, N_small)
    return (float(a), float(b)) if a.ndim == 0 else (a, b)


@functools.lru_cache(maxsize=1)
def _square_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``h_a(k), h_b(k)`` of the two-input describing function of ``|x| x`` for ``x = cos a + k cos b``
    (incommensurate), by harmonic averaging over both phases on a grid of ``k`` in [0, 30]."""
    k = np.concatenate([np.linspace(0.0, 3.0, 121), np.linspace(3.05, 30.0, 80)])
    ph = (np.arange(96) + 0.5) * 2 * np.pi / 96
    ca = np.cos(ph)[:, None, None]
    cb = np.cos(ph)[None, :, None]
    x = ca + k[None, None, :] * cb
    f = np.abs(x) * x
    h_a = 2 * (f * ca).mean(axis=(0, 1))
    # the small mode's incremental gain at k -> 0 is the mean of d(|x| x)/dx = 2 |cos a|: 4 / pi
    h_b = np.where(k > 0, 2 * (f * cb).mean(axis=(0, 1)) / np.where(k > 0, k, 1.0), 4 / math.pi)
    return k, h_a, h_b


def square_gains(c_2: float, V_a: Any, k: Any) -> tuple[Any, Any]:
    """Equivalent viscous damping [ft-lb-s/rad] of ``c_2 |theta_f'| theta_f'`` on two modes of flexure-rate
    amplitudes ``V_a`` and ``k V_a`` (``k -> 0``: ``8 c_2 V_a / (3 pi)`` and ``4 c_2 V_a / pi``)."""
    kt, ha, hb = _square_table()
    kk = np.minimum(np.asarray(k, dtype=float), kt[-1])
    V = np.asarray(V_a, dtype=float)
    a, b = c_2 * V * np.interp(kk, kt, ha), c_2 * V * np.interp(kk, kt, hb)
    return (float(a), float(b)) if np.ndim(a) == 0 else (a, b)


def damping_gains(V_a: float, k: float, lam_a: float = 0.0, lam_b: float = 0.0,
                  u0: float = 0.0, u1: float = 0.0, n: int = 400, law: Any = relay_gains) -> tuple[float, float]:
    """Equivalent viscous damping per unit size of a nonlinear damping (a friction moment M_c
    [ft-lb] by default; ``c_2`` with ``law=square_gains``) that one exponential per mode, fitted over
    ``u = t - t_ref`` in ``[u0, u1]``, sees on a record's two modes [ft-lb-s/rad per unit].

    ``V_a`` [rad/s] is the model mode's flexure-rate amplitude at ``t_ref``, ``k`` the sting mode's over
    it; the modes' envelopes go as ``e^{lam_a u}`` and ``e^{lam_b u}`` [1/s], so the ratio drifts during
    a free decay (a sting mode that outlives the model mode ends up the larger one and stops seeing the
    relay's incremental gain).  The instantaneous gains (``law``) lower each envelope's logarithm by
    their running integral; the fit turns that into a decay-rate change, the slope of the integral
    weighted by the mode's envelope squared.  A steady (forced) record, ``u1 <= u0``,
    gets the gains at ``V_a`` and ``k``; a slowly decaying one nearly so.
    """
    if u1 <= u0:
        return law(1.0, V_a, k)
    u = np.linspace(u0, u1, n)
    g_a, g_b = law(1.0, V_a * np.exp(lam_a * u), k * np.exp((lam_b - lam_a) * u))
    # deferred for start-up time: scipy
    import scipy.integrate

    out = []
    for g, lam in ((g_a, lam_a), (g_b, lam_b)):
        Phi = scipy.integrate.cumulative_trapezoid(g, u, initial=0.0)
        w = np.exp(2 * lam * u)
        X = np.column_stack([np.ones_like(u), u]) * np.sqrt(w)[:, None]
        out.append(float(np.linalg.lstsq(X, Phi * np.sqrt(w), rcond=None)[0][1]))
    return out[0], out[1]


def fitted_amplitude(dm: Any, K_f: float) -> float:
    """The flexure amplitude [rad] a record's fit sees for a term whose stiffness or damping goes as the
    amplitude squared (a cubic spring's ``0.75 k3 A^2``): ``|K_f a_flexure|`` in a forced record; in a free
    one the amplitude decays over the fitted span, and the one-exponential fit returns the envelope-weighted
    slope of the running integral of ``A(u)^2 = A_ref^2 e^{2 lam u}`` (as :func:`damping_gains` does for a
    damping), weighted by the envelope squared: the effective ``A`` is the square root of that slope, not the
    amplitude at the phasor's reference time ``t_ref``.  On a cubic spring's damped release the difference
    left the generic spring a noise-free misfit of 30.9 (whitened) in the free records; with it, 1.6."""
    # deferred for start-up time: the demodulation package
    from ..demod import FreeDemod

    a = abs(K_f * dm.phasors["flexure_V"]) if "flexure_V" in dm.phasors else 0.0
    if not isinstance(dm, FreeDemod) or dm.t_span[1] <= dm.t_span[0] or dm.lam == 0.0:
        return a
    u = np.linspace(dm.t_span[0] - dm.t_ref, dm.t_span[1] - dm.t_ref, 400)
    g = np.exp(2 * dm.lam * u)  # A(u)^2 / A_ref^2
    Phi = np.concatenate([[0.0], np.cumsum(0.5 * (g[1:] + g[:-1]) * np.diff(u))])
    w = np.sqrt(g)  # the fit's weights: the envelope squared
    X = np.column_stack([np.ones_like(u), u]) * w[:, None]
    slope = float(np.linalg.lstsq(X, Phi * w, rcond=None)[0][1])
    return a * math.sqrt(max(slope, 0.0))


def record_gains(dm: Any, K_f: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Dry friction's and velocity-squared damping's equivalent damping per unit size on a record's two
    modes, from its demodulation (:class:`~stingcal.demod.ForcedDemod` or ``FreeDemod``) and ``K_f`` [rad/V].

    The model mode's flexure-rate amplitude is ``|s| |K_f a_flexure|``; in a free record the sting mode's
    rate ratio to it comes from the two-pole fit, and both envelopes drift over the fitted span.
    """
    # deferred for start-up time: scipy
    from ..demod import FreeDemod

    if isinstance(dm, FreeDemod):
        V_a = abs(dm.omega_d) * abs(K_f * dm.phasors["flexure_V"])
        k_v, lam_b = 0.0, dm.lam
        if dm.sting_mode is not None and dm.sting_cov is not None:
            pole = complex(*dm.sting_mode)
            k_v = dm.extra.get("sting_to_model_amplitude", 0.0) * abs(pole) / abs(complex(dm.lam, dm.omega_d))
            lam_b = pole.real
        span = (dm.lam, lam_b, dm.t_span[0] - dm.t_ref, dm.t_span[1] - dm.t_ref)
        return damping_gains(V_a, k_v, *span), damping_gains(V_a, k_v, *span, law=square_gains)
    V_a = abs(dm.omega) * abs(K_f * dm.phasors["flexure_V"])
    return damping_gains(V_a, 0.0), damping_gains(V_a, 0.0, law=square_gains)


# --------------------------------------------------------------------------- the effects
@dataclass(frozen=True)
class LoadDependentStiffness(Effect):
    """Stiffness change with static loads: the ``N theta`` and ``A theta`` terms of the stiffness fit."""

    def version_for(self, where: str = "") -> str:
        return "calibration"

    def bench_terms(self, kind: str, columns: Any, where: str = "") -> tuple[str, ...]:
        if kind != "flexure_stiffness":
            return ()
        return ("normal_load_lb*flexure_V", "axial_load_lb*flexure_V", "normal_load_lb", "axial_load_lb")


@dataclass(frozen=True)
class Unbalance(Effect):
    """An undeclared offset ``delta_x_cg`` [ft] of the centre of gravity (forward positive)."""

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        return (Parameter("delta_x_cg", "ft", "delta_x_cg_ft", 0.01, bound="model_length_ft"),)

    def context(self, where: str, p: Mapping[str, float], ctx: Any) -> Any:
        return replace(ctx, x_cg=ctx.x_cg + p["delta_x_cg"])


@dataclass(frozen=True)
class GravityPendulum(Effect):
    """A centre of gravity off the sting axis: stiffness ``m g z_cg`` [ft-lb/rad] on ``theta_m``."""

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        return (Parameter("m_g_z_cg", "ft-lb/rad", "m_g_z_cg_ftlb_per_rad", 1.0, bound="pendulum_stiffness_ftlb_per_rad"),)

    def stiffness_on_theta_m(self, where: str, p: Mapping[str, float]) -> float:
        return p["m_g_z_cg"]


@dataclass(frozen=True)
class DryFriction(Effect):
    """Coulomb friction ``M_c`` [ft-lb] in the flexure or linkage (positive: it dissipates)."""

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        return (Parameter("M_c", "ft-lb", "M_c_ftlb", 0.01, sign=1, bound="drive_moment_ftlb"),)

    def damping(self, where: str, p: Mapping[str, float], info: RecordInfo) -> tuple[float, float]:
        g = info.relay_gains
        return -p["M_c"] * g[0], -p["M_c"] * g[1]


@dataclass(frozen=True)
class AmplitudeDamping(Effect):
    """Velocity-squared damping, moment ``-c_2 |theta_f'| theta_f'`` [c_2 in ft-lb-s^2/rad^2, positive]."""

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        return (Parameter("c_2", "ft-lb-s^2/rad^2", "c_2_ftlbs2_per_rad2", 0.01, sign=1),)

    def damping(self, where: str, p: Mapping[str, float], info: RecordInfo) -> tuple[float, float]:
        g = info.square_gains
        return -p["c_2"] * g[0], -p["c_2"] * g[1]


EFFECTS: list[Effect] = [
    LoadDependentStiffness(
        "load_dependent_stiffness", "structural", "bench",
        "The cross-flexure stiffens or softens under static normal and axial load. Left out, M_alpha is off by "
        "dM_theta_f(N, A), differently at each angle of attack.",
        "dM_theta_f = dM/dN N + dM/dA A (terms N*theta and A*theta in the flexure-stiffness fit)",
        "flexure-stiffness residuals ordered by normal or axial load show a slope",
        "M_theta_f_eff = M_theta_f + dM_theta_f(N, A) at each run's static loads",
        bench_detail="stiffness changes with normal and axial load"),
    Unbalance(
        "unbalance", "structural", "records",
        "The model's centre of gravity is forward or aft of the pivot (an unbalance weight, or a shift not in "
        "rig.json). With a flexible sting the term m x_cg wddot couples plunge into pitch and biases damping "
        "and stiffness.", "m x_cg s^2 W_r in the model moment and m x_cg s^2 (1 + eps) in the sting force",
        "after the sting correction the records still disagree on I_y, more where the plunge W_r is larger",
        "x_cg + delta_x_cg in the inertia-coupling terms of every run", needs_sting=True),
    GravityPendulum(
        "gravity_pendulum", "structural", "records",
        "A centre of gravity below (or above) the sting axis makes the model a pendulum with stiffness m g z_cg "
        "on theta_m. It looks like extra flexure stiffness in the oscillation but not on the bench, and biases "
        "M_alpha and omega_nf.", "+ m g z_cg (1 + eps) in the model moment",
        "I_y per record drifts as 1/omega^2 (a constant stiffness offset)",
        "the pendulum stiffness m g z_cg on theta_m is taken out of M_alpha"),
    DryFriction(
        "dry_friction", "structural", "records",
        "Coulomb (dry) friction in the flexure or the moment-beam linkage. Its equivalent viscous damping "
        "falls with amplitude, so damping measured at one amplitude is wrong at another.",
        "equivalent damping -4 M_c / (pi omega A) added to M_thetadot_f for a record of amplitude A; with a "
        "sting mode ringing in a free record, the two-mode (dual-input) describing function of the relay on "
        "both modes", "the damping residual of a record grows as its amplitude falls; free decays are more "
        "linear than exponential",
        "the describing function at the record's own amplitude is added to M_thetadot_f, so D is aerodynamic"),
    AmplitudeDamping(
        "amplitude_damping", "structural", "records",
        "Damping that grows with amplitude: velocity-squared damping in the flexure or linkage (air pumped "
        "through a gap, a fluid damper, a rubbing seal). Its equivalent viscous damping rises with the "
        "oscillation's rate amplitude, so damping measured at one amplitude is wrong at another, the other "
        "way from dry friction.", "equivalent damping -8 c_2 omega A / (3 pi) added to M_thetadot_f for a "
        "record of amplitude A (moment -c_2 |theta_f'| theta_f'); with a sting mode ringing in a free "
        "record, the two-mode describing function of |x| x on both modes", "the damping residual of a "
        "record grows with its amplitude; free decays die faster than exponentially at first",
        "the describing function at the record's own amplitude is added to M_thetadot_f, so D is aerodynamic"),
]
