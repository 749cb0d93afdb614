"""The phasor equations of the reduction and the tare (physics.md sections 4-6), as pure functions.

Per unit ``theta_f`` at ``s = i omega`` (forced) or ``s = lambda + i omega_d`` (free),
with the complex sting ratios ``eps = theta_s/theta_f`` and ``W_r = w/theta_f`` and the
forcing ``B = M_b/theta_f``::

    alpha_hat = (1 + eps) - s W_r / (V cos alpha_m)
    M_alpha alpha_hat + s (1 + eps) (D + C_k)
        = s^2 I_y (1 + eps) + s^2 m x_cg W_r - M_theta_f_eff - s M_thetadot_f - B + K_m (1 + eps)

``D = M_q + M_alphadot`` and ``M_alpha`` are real, so the complex equation is a 2x2 real
system (:func:`solve_general`); a vacuum record (``M_alpha = D = 0``) makes the tare
equation (:func:`phasor_rhs`), with ``C_k`` a bench damper's damping.  ``K_m`` [ft-lb/rad]
is a stiffness acting on ``theta_m`` that the flexure does not carry (a gravity pendulum,
:mod:`stingcal.effects.structural`); ``Mtd``, where given, replaces ``M_thetadot_f`` by
the damping the record's motion sees (dry friction's describing function adds to it).
The paper's closed forms, eqs. (6), (7), (11), (12), are separate functions for the
special case ``Gamma`` = 0 or 180 deg.

Every function takes the constants duck-typed (any object with the fields of
:class:`stingcal.constants.Constants`), so a fit's inner loop can pass a light stand-in; the constants
and phasors may also be equal-length numpy arrays (one entry per evaluation: the reduction's Jacobian).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .quantities import RunContext
from .errors import FitError, InputDataError

__all__ = ["M_theta_f_eff", "phasor_rhs", "solve_general", "paper_forced", "paper_free", "pivot_moment",
           "sting_measured", "sting_calculated", "coefficients"]


def M_theta_f_eff(c: Any, ctx: RunContext) -> float:
    """``M_theta_f + dM_theta_f(N, A)`` [ft-lb/rad] at the run's static loads."""
    return c.M_theta_f + c.dM_theta_f_dN * ctx.normal_load + c.dM_theta_f_dA * ctx.axial_load


def phasor_rhs(s: complex, eps: complex, W_r: complex, B: complex, c: Any, ctx: RunContext,
               Mtd: float | None = None, K_m: float = 0.0) -> complex:
    """Right side of the model-moment equation per unit ``theta_f`` [ft-lb/rad] (physics.md section 4).

    ``s^2 I_y (1 + eps) + s^2 m x_cg W_r - M_theta_f_eff - s M_thetadot_f - B + K_m (1 + eps)``;
    it equals ``M_alpha alpha_hat + s (1 + eps) D`` (plus ``s (1 + eps) C_k`` for a damper).
    """
    Mtd = c.M_thetadot_f if Mtd is None else Mtd
    return (s * s * c.I_y * (1 + eps) + s * s * ctx.m * ctx.x_cg * W_r - M_theta_f_eff(c, ctx) - s * Mtd - B
            + K_m * (1 + eps))


def solve_general(s: complex, eps: complex, W_r: complex, B: complex, c: Any, ctx: RunContext,
                  aero: bool = True, Mtd: float | None = None, K_m: float = 0.0) -> tuple[float, float]:
    """``(D, M_alpha)`` from the general phasor form (physics.md section 4); no assumption on ``Gamma``.

    With ``aero=False`` (vacuum/bench without flow) ``M_alpha`` still comes out (it should be ~0;
    a bench damper shows as ``D``).
    """
    Vc = ctx.V_cos
    alpha_hat = (1 + eps) - (s * W_r / Vc if math.isfinite(Vc) else 0.0)
    rhs = phasor_rhs(s, eps, W_r, B, c, ctx, Mtd, K_m)
    a1, a2 = alpha_hat, s * (1 + eps)
    # [[Re a1, Re a2], [Im a1, Im a2]] [M_alpha, D] = [Re rhs, Im rhs], by Cramer's rule
    det = a1.real * a2.imag - a2.real * a1.imag
    if _any_zero(det):
        raise FitError("the reduction's 2x2 system is singular (no oscillation in the record?)")
    M_alpha = (rhs.real * a2.imag - a2.real * rhs.imag) / det
    D = (a1.real * rhs.imag - rhs.real * a1.imag) / det
    return (float(D), float(M_alpha)) if _is_scalar(D) else (D, M_alpha)


def paper_forced(omega: float, Mb_over_theta: float, gamma: float, eps: float, zeta: float, c: Any,
                 ctx: RunContext) -> tuple[float, float]:
    """The paper's eqs. (6) and (7): ``(D, M_alpha)`` for a forced run with ``Gamma`` = 0 or 180 deg.

    ``eps = (theta_s/theta_f) cos Gamma``, ``zeta = (z/theta_f) cos Gamma`` taken as ``W_r`` (physics.md
    section 5), ``gamma`` [rad] the phase of ``M_b`` ahead of ``theta_f``.
    """
    dM = c.dM_theta_f_dN * ctx.normal_load + c.dM_theta_f_dA * ctx.axial_load
    Mt = c.M_theta_f
    M_alpha = Mt * ((omega / c.omega_nf) ** 2 - 1) + (
        Mt * eps - dM - Mb_over_theta * math.cos(gamma) - ctx.m * ctx.x_cg * omega**2 * zeta) / (1 + eps)
    Vc = ctx.V_cos
    plunge = M_alpha * zeta / Vc if math.isfinite(Vc) else 0.0
    D = (-Mb_over_theta * math.sin(gamma) / omega + plunge - c.M_thetadot_f) / (1 + eps)
    return D, M_alpha


def paper_free(lam: float, omega: float, eps: float, zeta: float, c: Any, ctx: RunContext) -> tuple[float, float]:
    """The paper's eqs. (11) and (12) (keeping ``lambda^2``): ``(D, M_alpha)`` for a free run."""
    dM = c.dM_theta_f_dN * ctx.normal_load + c.dM_theta_f_dA * ctx.axial_load
    a = c.I_y * (1 + eps) + ctx.m * ctx.x_cg * zeta
    M_alpha = (-a * (omega**2 + lam**2) - c.M_theta_f - dM) / (1 + eps)
    Vc = ctx.V_cos
    plunge = M_alpha * zeta / Vc if math.isfinite(Vc) else 0.0
    D = (2 * lam * a - c.M_thetadot_f + plunge) / (1 + eps)
    return D, M_alpha


def pivot_moment(s: complex, B: complex, c: Any, ctx: RunContext, Mtd: float | None = None) -> complex:
    """``M_p / theta_f = -(M_theta_f_eff + s M_thetadot_f + B)`` (moment applied to the sting)."""
    Mtd = c.M_thetadot_f if Mtd is None else Mtd
    return -(M_theta_f_eff(c, ctx) + s * Mtd + B)


def sting_measured(s: complex, B: complex, Ms: complex, c: Any, ctx: RunContext, Mtd: float | None = None
                   ) -> tuple[complex, complex]:
    """``(eps, W_r)`` from the sting bridge (physics.md section 6, eqs. 13-14).

    ``Ms`` is the sting-gage moment per unit ``theta_f`` [ft-lb/rad].  The elastic tip moment is
    ``M_el = (M_p - J_t s^2 eps) / (1 + beta s)``, the elastic force ``F_el = (M_s - M_el)/d`` and
    ``[W_r, eps] = G [F_el, M_el]``; linear in ``eps``, solved exactly.
    """
    if _any_zero(c.d):
        raise InputDataError("sting gage distance d is zero: the measured sting motion needs the bridge station")
    # the entries of G (see Constants.G) as plain floats: this runs in the Jacobian's inner loop
    G00, G01, G10, G11 = -c.dz_dF, -c.dz_dM, c.dtheta_s_dF, c.dtheta_s_dM
    Mp = pivot_moment(s, B, c, ctx, Mtd)
    damp = 1 + c.sting_beta * s
    # eps = G21 (Ms - M_el)/d + G22 M_el, M_el = (Mp - J s^2 eps)/damp
    k = G11 - G10 / c.d
    eps = (G10 * Ms / c.d + k * Mp / damp) / (1 + k * c.J_t * s**2 / damp)
    M_el = (Mp - c.J_t * s**2 * eps) / damp
    W_r = G00 * (Ms - M_el) / c.d + G01 * M_el
    return _complex(eps), _complex(W_r)


def sting_calculated(s: complex, B: complex, c: Any, ctx: RunContext, Mtd: float | None = None
                     ) -> tuple[complex, complex]:
    """``(eps, W_r)`` from the sting's equations of motion and ``F_Nalpha`` (physics.md section 6, eqs. 15-20).

    ``F_p = F_Nalpha alpha_hat - (m + m_t) s^2 W_r - m x_cg s^2 (1 + eps)``,
    ``M_p = -(M_theta_f_eff + s M_thetadot_f + B) - J_t s^2 eps``,
    ``(1 + beta s) [W_r, eps] = G [F_p, M_p]``: a 2x2 complex linear system.
    """
    G00, G01, G10, G11 = -c.dz_dF, -c.dz_dM, c.dtheta_s_dF, c.dtheta_s_dM  # Constants.G, as plain numbers
    Vc = ctx.V_cos
    FNa = ctx.F_N_alpha
    mx = ctx.m * ctx.x_cg
    W_e = ctx.m + c.m_t
    plunge = s / Vc if math.isfinite(Vc) else 0.0
    # F_p = F0 + F_W W_r + F_e eps ;  M_p = M0 + M_e eps
    F0 = FNa - mx * s**2
    F_W = -FNa * plunge - W_e * s**2
    F_e = FNa - mx * s**2
    M0 = pivot_moment(s, B, c, ctx, Mtd)
    M_e = -c.J_t * s**2
    damp = 1 + c.sting_beta * s
    # A [W_r, eps] = b with A = damp I - G [[F_W, F_e], [0, M_e]] and b = G [F0, M0], by Cramer's rule
    # (written out so that it also takes arrays of values: the reduction's Jacobian evaluates columns at once)
    a00, a01 = damp - G00 * F_W, -(G00 * F_e + G01 * M_e)
    a10, a11 = -G10 * F_W, damp - (G10 * F_e + G11 * M_e)
    b0, b1 = G00 * F0 + G01 * M0, G10 * F0 + G11 * M0
    det = a00 * a11 - a01 * a10
    if _any_zero(det):
        raise FitError("the sting's equations of motion are singular at this frequency")
    W_r = (b0 * a11 - a01 * b1) / det
    eps = (a00 * b1 - a10 * b0) / det
    return _complex(eps), _complex(W_r)


def _is_scalar(x: Any) -> bool:
    return not isinstance(x, np.ndarray)


def _any_zero(x: Any) -> bool:
    """``x == 0`` for a number, any entry zero for an array of them."""
    return x == 0 if _is_scalar(x) else bool((x == 0).any())


def _complex(x: Any) -> Any:
    """A Python complex from a number; an array of values stays an array."""
    return complex(x) if _is_scalar(x) else x


def coefficients(D: float, M_alpha: float, ctx: RunContext) -> tuple[float | None, float | None]:
    """Coefficients by eq. 21; ``None`` without flow.

    Pitch: ``(Cmq + Cmalphadot, Cmalpha)``.  Yaw: ``(Cnr - Cnbetadot cos alpha_m, Cnbeta cos alpha_m)``;
    yaw angle ``psi`` is nose-right positive and ``beta = -psi``, so the stiffness sign flips:
    ``Cnbeta cos alpha_m = -M_psi / (q A b)``.
    """
    if not math.isfinite(ctx.V) or ctx.q <= 0:
        return None, None
    damp = D * 2 * ctx.V / (ctx.q * ctx.area * ctx.length**2)
    stiff = M_alpha / (ctx.q * ctx.area * ctx.length)
    return damp, (stiff if ctx.plane == "pitch" else -stiff)
