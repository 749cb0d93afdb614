"""The free records' sting-mode pole as the records' fit models it: the root of the 3-DOF model's determinant
nearest the measured pole (physics.md section 3), for one parameter vector or, on arrays, for many parameter
vectors and several records at once (the fit's Jacobian in one evaluation)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..effects.records import mechanics

__all__: list[str] = []


def _det3(Z: list[list[complex]]) -> complex:
    return (Z[0][0] * (Z[1][1] * Z[2][2] - Z[1][2] * Z[2][1]) - Z[0][1] * (Z[1][0] * Z[2][2] - Z[1][2] * Z[2][0])
            + Z[0][2] * (Z[1][0] * Z[2][1] - Z[1][1] * Z[2][0]))


def _sting_pole_residual(it: Any, cc: Any, p: dict[str, float], terms: tuple[str, ...] = (),
                         pp: dict[str, float] | None = None) -> np.ndarray:
    """Measured minus modelled sting-mode pole of a free record [1/s, rad/s].

    The modelled pole is the root of det(s^2 M + s C + K) of the 3-DOF model (physics.md section 3) nearest
    the measured one, found by Newton's method from it (the matrices are written out as in
    :meth:`stingcal.model.RigDynamics.matrices`, without aerodynamics).
    """
    G = cc.G
    g12 = 0.5 * (G[0][1] + G[1][0])
    det = G[0][0] * G[1][1] - g12 * g12
    if det <= 0:
        return np.array([1e3, 1e3])
    kww, ktt, kwt = G[1][1] / det, G[0][0] / det, -g12 / det  # K = G^-1, [w, theta_s] order
    beta = cc.sting_beta
    # the terms' mechanics as the sting mode sees them (dry friction: for a small sting mode riding on the
    # model mode's motion, the relay's mean incremental gain)
    _, dM_s, Kg, ctx, dK = mechanics(terms, pp if pp is not None else p, it.info, it.ctx)
    m = ctx.m
    mx = m * ctx.x_cg
    I, Jt, mt = cc.I_y, max(cc.J_t, 1e-6), max(p.get("m_t", 0.3), 1e-6)
    k_eff = cc.M_theta_f + dK + cc.dM_theta_f_dN * ctx.normal_load + cc.dM_theta_f_dA * ctx.axial_load
    Md = cc.M_thetadot_f + dM_s
    Cm = p.get(f"C_{it.run_id}", 0.0) if it.damper is not None else 0.0

    Mc, mm = -Md - Cm, m + mt

    def f(s: complex) -> complex:
        s2 = s * s
        bs = 1 + beta * s
        a, b, c = s2 * I, s2 * mx, bs * kwt  # each repeated subexpression once (the same digits)
        # _det3 of [[z00, z01, b], [z10, z11, c], [b, b + c, z22]], written out in its order
        z00, z01, z10 = a + s * Mc - k_eff + Kg, a - s * Cm + Kg, s * Md + k_eff
        z11, z21, z22 = s2 * Jt + bs * ktt, b + c, s2 * mm + bs * kww
        return z00 * (z11 * z22 - c * z21) - z01 * (z10 * z22 - c * b) + b * (z10 * z21 - z11 * b)

    z = complex(it.sting_pole)
    for _ in range(8):
        h = 1e-7 * abs(z)
        d = (f(z + h) - f(z - h)) / (2 * h)
        if d == 0:
            break
        step = f(z) / d
        z -= step
        if abs(step) < 1e-12 * abs(z):
            break
    return np.array([it.sting_pole.real - z.real, it.sting_pole.imag - z.imag])


def _pole_quantities(it: Any, cc: Any, p: dict[str, Any], terms: tuple[str, ...], pp: dict[str, Any] | None
                     ) -> tuple[np.ndarray, ...]:
    """One free record's sting-pole model on arrays (an entry per parameter vector): the stiffness entries
    ``kww, ktt, kwt``, ``beta, I, Jt, mt, m, mx, k_eff, Md, Cm, Kg``, whether the compliance is not positive
    definite, and the measured pole, numbers or arrays (:func:`_sting_pole_residual`'s expressions, in its
    order)."""
    g11, g12, g22 = (np.asarray(v, dtype=float) for v in (-cc.dz_dF, -0.5 * (cc.dz_dM - cc.dtheta_s_dF),
                                                          cc.dtheta_s_dM))
    # Constants.G = [[-dz_dF, -dz_dM], [dtheta_s_dF, dtheta_s_dM]]: its symmetric part, as the scalar form
    det = g11 * g22 - g12 * g12
    bad = det <= 0
    det = np.where(bad, 1.0, det)
    kww, ktt, kwt = g22 / det, g11 / det, -g12 / det
    _, dM_s, Kg, ctx, dK = mechanics(terms, pp if pp is not None else p, it.info, it.ctx)
    m = ctx.m
    mx = m * ctx.x_cg
    Jt = np.maximum(cc.J_t, 1e-6)
    mt = np.maximum(p.get("m_t", 0.3), 1e-6)
    k_eff = cc.M_theta_f + dK + cc.dM_theta_f_dN * ctx.normal_load + cc.dM_theta_f_dA * ctx.axial_load
    Md = cc.M_thetadot_f + dM_s
    Cm = p.get(f"C_{it.run_id}", 0.0) if it.damper is not None else 0.0
    z0 = complex(it.sting_pole)
    return kww, ktt, kwt, cc.sting_beta, cc.I_y, Jt, mt, m, mx, k_eff, Md, Cm, Kg, bad, z0


def _sting_poles_many(pairs: list[tuple[Any, Any]], p: dict[str, Any], terms: tuple[str, ...] = (),
                      pp: dict[str, Any] | None = None) -> np.ndarray:
    """:func:`_sting_pole_residual` for arrays of constants and parameters (one entry per parameter vector)
    and several free records at once (``pairs``: each record with its constants), each entry's Newton
    iteration stopping where the scalar one does; terms whose hooks take arrays
    (:func:`stingcal.effects.records.takes_arrays`).  Returns an array of records x 2 x entries.

    Every entry is computed by the same elementwise operations as one record's alone: stacking the records
    changes no digit, it only evaluates the determinant once for all of them.
    """
    q = [_pole_quantities(it, cc, p, terms, pp) for it, cc in pairs]
    n = max(np.size(a) for qq in q for a in qq)
    stacked = []
    for i, dtype in enumerate([float] * 13 + [bool, complex]):
        a = np.empty((len(q), n), dtype=dtype)
        for j, qq in enumerate(q):
            a[j] = qq[i]
        stacked.append(a)
    kww, ktt, kwt, beta, I, Jt, mt, m, mx, k_eff, Md, Cm, Kg, bad, z0 = stacked

    Mc, mm = -Md - Cm, m + mt

    def f(s: np.ndarray) -> np.ndarray:
        # the scalar form's entries, each repeated subexpression computed once (the same digits)
        s2 = s * s
        bs = 1 + beta * s
        a, b, c = s2 * I, s2 * mx, bs * kwt
        return _det3([[a + s * Mc - k_eff + Kg, a - s * Cm + Kg, b],
                      [s * Md + k_eff, s2 * Jt + bs * ktt, c],
                      [b, b + c, s2 * mm + bs * kww]])

    z = z0.copy()
    active = np.ones(z.shape, dtype=bool)
    for _ in range(8):
        h = 1e-7 * np.abs(z)
        fp, fm, f0 = f(np.stack([z + h, z - h, z]))  # the three evaluations in one
        d = (fp - fm) / (2 * h)
        active &= d != 0
        step = np.where(active, f0 / np.where(d == 0, 1.0, d), 0.0)
        z = z - step
        active &= ~(np.abs(step) < 1e-12 * np.abs(z))
        if not active.any():
            break
    out = np.stack([z0.real - z.real, z0.imag - z.imag], axis=1)
    out[np.broadcast_to(bad[:, None, :], out.shape)] = 1e3
    return out


def _sting_pole_residual_many(it: Any, cc: Any, p: dict[str, Any], terms: tuple[str, ...] = (),
                              pp: dict[str, Any] | None = None) -> np.ndarray:
    """:func:`_sting_poles_many` of one record: a 2 x m array."""
    return _sting_poles_many([(it, cc)], p, terms, pp)[0]
