"""The physics core where the mutation run (benchmarks/mutation) found it untested: the paper's closed forms
with static loads on both axes and without flow, the sting's equations with a damping other than the
flexure's, a singular sting system, the locked-sting frequencies and the aerodynamic derivatives from
coefficients.  Truth: the general phasor form, numpy's solve of the equations as physics.md states them,
the 2-DOF characteristic polynomial and eq. 21 written out.  Then the tare's survivors of the second run
(reduction and tare): its messages, two dampers, the chi-square of one ``I_y`` with a fitted term, against
the weighted least squares of the tare equations in ``test_tare_core``."""

import math

import numpy as np
import pytest

from stingcal.errors import FitError
from stingcal.model import Aero, Body, Flexure, RigDynamics, Sting, locked_sting_frequencies
from stingcal.phasor import paper_forced, paper_free, solve_general, sting_calculated
from stingcal.reduction import Constants, RunContext

LOADS = dict(normal_load=22.0, axial_load=-35.0)
C = Constants(K_b=1, K_f=1, M_theta_f=-938.0, I_y=0.32, M_thetadot_f=-0.04, dM_theta_f_dN=-0.2, dM_theta_f_dA=0.15)


@pytest.mark.parametrize("V", [1960.0, math.inf], ids=["wind", "vacuum"])
def test_paper_forced_with_normal_and_axial_loads_is_the_general_form(V):
    ctx = RunContext(m=0.6, x_cg=0.39, V=V, alpha_m=0.03, q=410.0 if math.isfinite(V) else 0.0, **LOADS)
    omega, eps, W_r = 55.0, 0.08, 0.004
    s = 1j * omega
    D, Ma = (-0.6, -210.0) if math.isfinite(V) else (0.0, 0.0)
    plunge = s * W_r / ctx.V_cos if math.isfinite(V) else 0.0
    M_eff = C.M_theta_f + C.dM_theta_f_dN * LOADS["normal_load"] + C.dM_theta_f_dA * LOADS["axial_load"]
    B = (s**2 * C.I_y * (1 + eps) + s**2 * 0.6 * 0.39 * W_r - M_eff - s * C.M_thetadot_f
         - Ma * ((1 + eps) - plunge) - s * (1 + eps) * D)
    ref = solve_general(s, eps, W_r, B, C, ctx)
    assert ref == pytest.approx((D, Ma), abs=1e-9)
    assert paper_forced(omega, abs(B), np.angle(B), eps, W_r, C, ctx) == pytest.approx(ref, rel=1e-12, abs=1e-9)


@pytest.mark.parametrize("V", [1960.0, math.inf], ids=["wind", "vacuum"])
def test_paper_free_with_normal_and_axial_loads_is_the_general_form(V):
    ctx = RunContext(m=0.6, x_cg=0.39, V=V, q=410.0 if math.isfinite(V) else 0.0, **LOADS)
    s, eps, W_r = complex(-0.8, 52.0), 0.1, 0.006
    D, Ma = solve_general(s, eps, W_r, 0j, C, ctx)
    assert paper_free(s.real, s.imag, eps, W_r, C, ctx) == pytest.approx((D, Ma), rel=1e-10)


def _sting_constants(**kw) -> Constants:
    base = dict(K_b=1, K_f=1, M_theta_f=-938.0, I_y=0.32, M_thetadot_f=-0.04, d=0.4, dz_dF=-1.2e-6,
                dz_dM=-2.0e-6, dtheta_s_dF=2.0e-6, dtheta_s_dM=5.0e-6, J_t=2e-3, m_t=0.05, sting_beta=1.5e-4,
                dM_theta_f_dN=-0.2, dM_theta_f_dA=0.15)
    base.update(kw)
    return Constants(**base)


@pytest.mark.parametrize("Mtd, V", [(None, 1960.0), (-0.04 - 0.35, 1960.0), (None, math.inf)],
                         ids=["flexure damping", "added damping", "no flow"])
def test_sting_equations_take_the_damping_the_record_sees(Mtd, V):
    """``M_p = -(M_theta_f_eff + s Mtd + B) - J_t s^2 eps``: with a term's equivalent damping the pivot
    moment carries ``Mtd``, not ``M_thetadot_f``; without flow ``alpha_hat = 1 + eps`` (no plunge) whatever
    ``F_N_alpha`` the header holds; numpy's solve of eqs. 15-20 written out."""
    c = _sting_constants()
    ctx = RunContext(m=0.6, x_cg=0.39, V=V, alpha_m=0.03, q=410.0, F_N_alpha=640.0, **LOADS)
    s, B = complex(-0.8, 57.0), complex(-120.0, 35.0)
    eps, W_r = sting_calculated(s, B, c, ctx, Mtd)
    md = c.M_thetadot_f if Mtd is None else Mtd
    M_eff = c.M_theta_f + c.dM_theta_f_dN * LOADS["normal_load"] + c.dM_theta_f_dA * LOADS["axial_load"]
    G = np.array([[-c.dz_dF, -c.dz_dM], [c.dtheta_s_dF, c.dtheta_s_dM]])

    def residual(v):
        w, e = v
        F_p = (ctx.F_N_alpha * ((1 + e) - s * w / ctx.V_cos) - (ctx.m + c.m_t) * s**2 * w
               - ctx.m * ctx.x_cg * s**2 * (1 + e))
        M_p = -(M_eff + s * md + B) - c.J_t * s**2 * e
        return (1 + c.sting_beta * s) * np.array([w, e]) - G @ np.array([F_p, M_p])

    r0 = residual((0j, 0j))
    A = np.column_stack([residual((1, 0)) - r0, residual((0, 1)) - r0])
    w_ref, e_ref = np.linalg.solve(A, -r0)
    assert abs(eps - e_ref) <= 1e-12 * abs(e_ref) and abs(W_r - w_ref) <= 1e-12 * abs(w_ref)


def test_a_singular_sting_system_is_an_error_that_says_so():
    """A rigid sting (G = 0) whose structural damping ``1 + beta s`` vanishes at ``s``: the 2x2 system of
    eqs. 15-20 has determinant 0."""
    s = complex(0.0, 50.0)
    c = _sting_constants(dz_dF=0.0, dz_dM=0.0, dtheta_s_dF=0.0, dtheta_s_dM=0.0, sting_beta=-1 / s)
    ctx = RunContext(m=0.6, x_cg=0.39)
    with pytest.raises(FitError, match="^the sting.s equations of motion are singular at this frequency$"):
        sting_calculated(s, complex(1.0, 0.0), c, ctx)


def _rig(x_cg: float = 0.39) -> RigDynamics:
    return RigDynamics(Body(I_y=0.32, m=0.6, x_cg=x_cg), Flexure(M_theta_f=-938.0, M_thetadot_f=-0.04),
                       Sting.cantilever(3.0, 6.0e5, m_t=0.05, J_t=2e-3, d=0.4))


def test_locked_sting_frequencies_are_the_roots_of_the_two_dof_polynomial():
    """``det(K - w^2 M) = 0`` with ``M = [[I_y + J_t, m x_cg], [m x_cg, m + m_t]]`` on ``[theta_s, w]`` and
    ``K = G^-1`` in that order: a quadratic in ``w^2``."""
    dyn = _rig()
    st, bd = dyn.sting, dyn.body
    L, EI = 3.0, 6.0e5  # the cantilever's compliance [w, theta_s] = G [F, M], inverted by hand
    g11, g12, g22 = L**3 / (3 * EI), L**2 / (2 * EI), L / EI
    det = g11 * g22 - g12**2
    k_ww, k_tt, k_tw = g22 / det, g11 / det, -g12 / det
    mx = bd.m * bd.x_cg
    a_tt, a_ww = bd.I_y + st.J_t, bd.m + st.m_t
    # (k_tt - x a_tt)(k_ww - x a_ww) - (k_tw - x mx)^2 = 0, x = w^2
    a = a_tt * a_ww - mx**2
    b = -(k_tt * a_ww + k_ww * a_tt - 2 * k_tw * mx)
    cc = k_tt * k_ww - k_tw**2
    x = np.sort(np.roots([a, b, cc]).real)
    np.testing.assert_allclose(locked_sting_frequencies(dyn), np.sqrt(x), rtol=1e-9)


def test_a_rig_without_a_sting_has_no_sting_frequency():
    dyn = RigDynamics(Body(I_y=0.32, m=0.6, x_cg=0.39), Flexure(M_theta_f=-938.0, M_thetadot_f=-0.04))
    out = locked_sting_frequencies(dyn)
    assert out.shape == (1,) and math.isinf(out[0])


def test_aero_from_coefficients_is_eq_21_with_the_damping_shared():
    q, V, A, l = 410.0, 1960.0, 0.974, 0.866
    a = Aero.from_coefficients(-0.62, -8.4, q, V, A, l, F_N_alpha=640.0, alphadot_share=0.3)
    D = -8.4 * q * A * l**2 / (2 * V)
    assert a.M_alpha == pytest.approx(-0.62 * q * A * l, rel=1e-14)
    assert (a.M_q, a.M_alphadot) == pytest.approx((0.7 * D, 0.3 * D), rel=1e-14)
    assert a.alpha_m == 0.0 and a.F_N_alpha == 640.0 and a.V == V


def test_general_form_takes_the_records_damping_and_a_stiffness_on_theta_m():
    """``Mtd`` replaces ``M_thetadot_f`` and ``K_m (1 + eps)`` joins the right side (physics.md section 4):
    ``B`` built from the equation with both, the 2x2 solve returns the ``D`` and ``M_alpha`` put in."""
    ctx = RunContext(m=0.6, x_cg=0.39, V=1960.0, alpha_m=0.03, q=410.0, **LOADS)
    s, eps, W_r, D, Ma, Mtd, K_m = complex(-0.8, 52.0), complex(0.1, 0.02), complex(0.006, -0.001), -0.6, -210.0, -0.3, 4.5
    alpha_hat = (1 + eps) - s * W_r / ctx.V_cos
    M_eff = C.M_theta_f + C.dM_theta_f_dN * LOADS["normal_load"] + C.dM_theta_f_dA * LOADS["axial_load"]
    B = (s**2 * C.I_y * (1 + eps) + s**2 * 0.6 * 0.39 * W_r - M_eff - s * Mtd + K_m * (1 + eps)
         - Ma * alpha_hat - s * (1 + eps) * D)
    assert solve_general(s, eps, W_r, B, C, ctx, Mtd=Mtd, K_m=K_m) == pytest.approx((D, Ma), rel=1e-12)


def test_a_record_without_oscillation_is_an_error_that_says_so():
    ctx = RunContext(m=0.6, x_cg=0.39)
    with pytest.raises(FitError, match=r"^the reduction's 2x2 system is singular \(no oscillation in the record\?\)$"):
        solve_general(0j, 0j, 0j, complex(1.0, 0.0), C, ctx)


@pytest.mark.parametrize("V, q", [(math.inf, 410.0), (1960.0, 0.0), (math.inf, 0.0)])
def test_no_coefficients_without_flow(V, q):
    from stingcal.phasor import coefficients

    assert coefficients(-0.6, -210.0, RunContext(m=0.6, x_cg=0.39, V=V, q=q)) == (None, None)


def test_coefficients_at_a_low_dynamic_pressure_are_eq_21():
    """Eq. 21 at q = 0.5 psf (a low-density tunnel): ``(Cmq + Cmalphadot) = 2 V D / (q A l^2)``,
    ``Cmalpha = M_alpha / (q A l)``."""
    from stingcal.phasor import coefficients

    q, V, A, l = 0.5, 300.0, 0.974, 0.866
    ctx = RunContext(m=0.6, x_cg=0.39, V=V, q=q, area=A, length=l)
    assert coefficients(-0.6, -210.0, ctx) == pytest.approx((-0.6 * 2 * V / (q * A * l**2), -210.0 / (q * A * l)),
                                                           rel=1e-14)


def test_an_overdamped_rig_has_no_oscillatory_mode():
    """A rigid rig damped beyond critical (``|M_thetadot_f| > 2 sqrt(|M_theta_f| I_y)`` = 34.6 ft-lb-s/rad):
    both roots are real, neither is a mode, and the model says so rather than report one."""
    from stingcal.errors import ModelError
    from stingcal.model import modes

    dyn = RigDynamics(Body(I_y=0.32, m=0.6, x_cg=0.39), Flexure(M_theta_f=-938.0, M_thetadot_f=-50.0))
    with pytest.raises(ModelError, match=r"^the rig model has no oscillatory mode \(overdamped or statically unstable\)$"):
        modes(dyn)
    under = RigDynamics(Body(I_y=0.32, m=0.6, x_cg=0.39), Flexure(M_theta_f=-938.0, M_thetadot_f=-30.0))
    (m,) = modes(under)  # below critical: one mode, at the closed form
    assert m.omega_n == pytest.approx(math.sqrt(938.0 / 0.32), rel=1e-12)
    assert m.zeta == pytest.approx(30.0 / (2 * math.sqrt(938.0 * 0.32)), rel=1e-12)


def test_a_mode_below_one_rad_per_s_is_a_mode():
    """A soft flexure (0.1 ft-lb/rad on 0.32 slug-ft^2): one mode at ``sqrt(k / I_y)`` = 0.56 rad/s."""
    from stingcal.model import modes

    (m,) = modes(RigDynamics(Body(I_y=0.32, m=0.6), Flexure(M_theta_f=-0.1, M_thetadot_f=-1e-3)))
    assert m.omega_n == pytest.approx(math.sqrt(0.1 / 0.32), rel=1e-12) and m.kind == "model"


@pytest.mark.parametrize("ratio", [0.6, 2.5])
def test_modes_are_named_by_their_flexure_share_and_scaled_to_their_largest_rotation(ratio):
    """A sting whose locked frequency is ``ratio`` x ``omega_nf``: the mode labelled ``model`` is the one near
    the flexure's own frequency whichever side the sting mode lies (below it at 0.6), and every shape has
    its larger rotation (``theta_f`` or ``theta_s``) exactly 1 (Mode.shape)."""
    from stingcal.model import modes
    from stingcal.simulator import place_sting_mode

    dyn = place_sting_mode(_rig(x_cg=0.05), ratio)
    ms = modes(dyn)
    model = [m for m in ms if m.kind == "model"]
    assert len(model) == 1
    w_nf = math.sqrt(938.0 / 0.32)
    near = min(ms, key=lambda m: abs(m.omega_n - w_nf))
    assert model[0] is near and abs(near.omega_n / w_nf - 1) < 0.2
    for m in ms:
        rot = np.abs(m.shape[:2])
        k = int(np.argmax(rot))
        assert m.shape[k] == pytest.approx(1.0, abs=1e-12) and rot[1 - k] <= 1.0


def test_the_measured_sting_motion_needs_the_bridge_station():
    from stingcal.errors import InputDataError
    from stingcal.phasor import sting_measured

    c = _sting_constants(d=0.0)
    with pytest.raises(InputDataError, match="sting gage distance d is zero: the measured sting motion needs the "
                                             "bridge station$"):
        sting_measured(complex(-0.8, 57.0), complex(-120.0, 35.0), complex(3.0, 1.0), c, RunContext(m=0.6, x_cg=0.39))


@pytest.mark.parametrize("Mtd", [None, -0.04 - 0.35], ids=["flexure damping", "added damping"])
def test_measured_sting_motion_takes_the_damping_the_record_sees(Mtd):
    """Eqs. 13-14 written out and solved by numpy: ``M_el = (M_p - J_t s^2 eps) / (1 + beta s)`` with
    ``M_p = -(M_theta_f_eff + s Mtd + B)``, ``F_el = (M_s - M_el) / d``, ``[W_r, eps] = G [F_el, M_el]``."""
    from stingcal.phasor import sting_measured

    c = _sting_constants()
    ctx = RunContext(m=0.6, x_cg=0.39, V=1960.0, alpha_m=0.03, q=410.0, **LOADS)
    s, B, Ms = complex(-0.8, 57.0), complex(-120.0, 35.0), complex(300.0, -40.0)
    eps, W_r = sting_measured(s, B, Ms, c, ctx, Mtd)
    md = c.M_thetadot_f if Mtd is None else Mtd
    M_eff = c.M_theta_f + c.dM_theta_f_dN * LOADS["normal_load"] + c.dM_theta_f_dA * LOADS["axial_load"]
    G = np.array([[-c.dz_dF, -c.dz_dM], [c.dtheta_s_dF, c.dtheta_s_dM]])

    def residual(v):
        w, e = v
        M_el = (-(M_eff + s * md + B) - c.J_t * s**2 * e) / (1 + c.sting_beta * s)
        F_el = (Ms - M_el) / c.d
        return np.array([w, e]) - G @ np.array([F_el, M_el])

    r0 = residual((0j, 0j))
    A = np.column_stack([residual((1, 0)) - r0, residual((0, 1)) - r0])
    w_ref, e_ref = np.linalg.solve(A, -r0)
    assert abs(eps - e_ref) <= 1e-12 * abs(e_ref) and abs(W_r - w_ref) <= 1e-12 * abs(w_ref)


def test_phasor_rhs_defaults_are_the_flexure_damping_and_no_stiffness_on_theta_m():
    from stingcal.phasor import phasor_rhs

    ctx = RunContext(m=0.6, x_cg=0.39, **LOADS)
    s, eps, W_r, B = complex(-0.8, 52.0), complex(0.1, 0.02), complex(0.006, -0.001), complex(-120.0, 35.0)
    M_eff = C.M_theta_f + C.dM_theta_f_dN * LOADS["normal_load"] + C.dM_theta_f_dA * LOADS["axial_load"]
    want = s**2 * C.I_y * (1 + eps) + s**2 * 0.6 * 0.39 * W_r - M_eff - s * C.M_thetadot_f - B
    assert phasor_rhs(s, eps, W_r, B, C, ctx) == pytest.approx(want, rel=1e-14)
    assert phasor_rhs(s, eps, W_r, B, C, ctx, Mtd=-0.3, K_m=4.5) == pytest.approx(
        want + s * (C.M_thetadot_f + 0.3) + 4.5 * (1 + eps), rel=1e-14)


def test_a_zero_among_an_array_of_values_is_found():
    """The phasor functions take equal-length arrays (the reduction's Jacobian): a singular entry anywhere is
    a singular system."""
    from stingcal.phasor import _any_zero

    assert _any_zero(np.array([1.0, 0.0, 2.0])) and not _any_zero(np.array([1.0, 2.0]))
    assert _any_zero(0.0) and not _any_zero(1.0)


def test_the_sting_compliance_must_be_2x2_and_symmetric_to_rounding():
    from stingcal.errors import ModelError

    with pytest.raises(ModelError, match=r"^sting compliance G must be 2x2, found shape \(3,\)$"):
        Sting(G=np.array([1e-6, 2e-6, 3e-6]), m_t=0.05, J_t=2e-3)
    G = np.array([[1.2e-6, 2.0e-7], [2.0e-7 * (1 + 1e-8), 5.0e-6]])  # reciprocity broken by 1e-8 relative
    with pytest.raises(ModelError, match=r"^sting compliance G must be symmetric \(reciprocity: "
                                         r"dtheta_s/dF_p = -dz/dM_p\)$"):
        Sting(G=G, m_t=0.05, J_t=2e-3)


def test_a_cantilever_is_undamped_with_its_gage_at_the_pivot_unless_told():
    """``G = [[L^3/3EI, L^2/2EI], [L^2/2EI, L/EI]]``, no structural damping and ``d = 0`` by default; a rigid
    rig's sting-bridge row is the single zero of its one coordinate."""
    st = Sting.cantilever(3.0, 6.0e5, m_t=0.05, J_t=2e-3)
    np.testing.assert_allclose(st.G, [[27 / 1.8e6, 9 / 1.2e6], [9 / 1.2e6, 3 / 6.0e5]], rtol=1e-14)
    assert st.beta == 0.0 and st.d == 0.0
    rigid = RigDynamics(Body(I_y=0.32, m=0.6, x_cg=0.39), Flexure(M_theta_f=-938.0, M_thetadot_f=-0.04))
    row = rigid.sting_bridge_row()
    assert row.shape == (1,) and row[0] == 0.0


def test_the_sting_compliance_must_be_positive_definite_and_the_tip_physical():
    """A compliance with a zero eigenvalue (a mechanism), a tip with no rotary inertia, a negative tip mass:
    each refused with what is wrong; a tip of no mass is a sting; G is kept as a float array."""
    from stingcal.errors import ModelError

    with pytest.raises(ModelError, match="^sting compliance G must be positive definite$"):
        Sting(G=np.array([[1e-6, 1e-6], [1e-6, 1e-6]]), m_t=0.05, J_t=2e-3)
    G = [[2, 1], [1, 3]]  # integers, as a spec file may give them
    with pytest.raises(ModelError, match=r"^sting tip needs J_t > 0 and m_t >= 0, found J_t=0.0, m_t=0.05$"):
        Sting(G=G, m_t=0.05, J_t=0.0)
    with pytest.raises(ModelError, match=r"^sting tip needs J_t > 0 and m_t >= 0, found J_t=0.002, m_t=-0.01$"):
        Sting(G=G, m_t=-0.01, J_t=2e-3)
    st = Sting(G=G, m_t=0.0, J_t=2e-3)
    assert isinstance(st.G, np.ndarray) and st.G.dtype == np.float64 and st.G[0, 1] == 1.0


def test_the_flexure_stiffness_change_is_linear_in_the_loads_and_zero_without_them():
    f = Flexure(M_theta_f=-938.0, M_thetadot_f=-0.04, dM_theta_f_dN=-0.2, dM_theta_f_dA=0.15)
    assert f.dM_theta_f() == 0.0 and f.dM_theta_f(axial_lb=-35.0) == pytest.approx(0.15 * -35.0, rel=1e-15)
    assert f.dM_theta_f(22.0) == pytest.approx(-0.2 * 22.0, rel=1e-15)


def test_a_gravity_pendulum_raises_the_rigid_rigs_frequency_by_m_g_z_cg():
    """A rigid rig with the centre of gravity ``z_cg`` below the axis: ``omega^2 = (k + m g z_cg) / I_y``."""
    from stingcal.model import G_ACCEL_FPS2, modes

    dyn = RigDynamics(Body(I_y=0.32, m=0.6, z_cg=0.05), Flexure(M_theta_f=-938.0, M_thetadot_f=0.0))
    (m,) = modes(dyn)
    assert m.omega_n == pytest.approx(math.sqrt((938.0 + 0.6 * G_ACCEL_FPS2 * 0.05) / 0.32), rel=1e-12)


def test_the_rigid_rigs_response_is_the_one_dof_closed_form():
    """``theta_f / M_b = 1 / (k - omega^2 I_y + i omega c)`` (``M_theta_f = -k``, ``M_thetadot_f = -c``), the
    sting's rotation, deflection and bridge moment zero, at the frequency asked."""
    from stingcal.model import frequency_response

    dyn = RigDynamics(Body(I_y=0.32, m=0.6, x_cg=0.39), Flexure(M_theta_f=-938.0, M_thetadot_f=-0.04))
    r = frequency_response(dyn, 40.0)
    assert r.omega == 40.0 and (r.theta_s, r.w, r.M_s) == (0j, 0j, 0j)
    assert r.theta_f == pytest.approx(1 / (938.0 - 40.0**2 * 0.32 + 1j * 40.0 * 0.04), rel=1e-12)


def test_the_flexible_rigs_bridge_moment_is_the_bridge_row_times_the_response():
    """``M_s = (K u)_theta + d (K u)_w`` with ``u = [w, theta_s]`` of the response (the gage station's elastic
    moment), at the frequency asked; a wind-off rig's damping is the flexure's alone."""
    from stingcal.model import frequency_response

    dyn = _rig()
    r = frequency_response(dyn, 40.0)
    K, d = np.linalg.inv(dyn.sting.G), dyn.sting.d
    u = np.array([r.w, r.theta_s])
    Ku = K @ u
    assert r.omega == 40.0 and r.M_s == pytest.approx(Ku[1] + d * Ku[0], rel=1e-10)


def test_the_aerodynamic_damping_is_the_sum_of_M_q_and_M_alphadot():
    """Two rigid rigs in wind with the same ``M_q + M_alphadot`` split differently have one response."""
    from stingcal.model import frequency_response

    def rig(share):
        aero = Aero.from_coefficients(-0.62, -8.4, 410.0, 1960.0, 0.974, 0.866, F_N_alpha=0.0, alphadot_share=share)
        return RigDynamics(Body(I_y=0.32, m=0.6), Flexure(M_theta_f=-938.0, M_thetadot_f=-0.04), aero=aero)

    assert frequency_response(rig(0.0), 40.0).theta_f == pytest.approx(frequency_response(rig(0.7), 40.0).theta_f,
                                                                       rel=1e-12)


# ---------------------------------------------------------------- the tare's messages (stingcal.tare.fit)
def test_a_tare_of_damper_runs_only_cannot_part_the_flexure_damping_from_the_dampers():
    """Every record a damper run: each one's imaginary equation holds ``M_thetadot_f + C_k`` only, so the
    fit cannot part them; the null direction weighs ``M_thetadot_f`` most (it is in every record), and the
    message names it and says no term was fitted."""
    from stingcal.tare import fit_tare
    from test_tare_core import consts, forced_item, rigid_B

    items = [forced_item("R-1", 45.0, rigid_B(45.0, C=-0.35), damper=-0.35),
             forced_item("R-2", 62.0, rigid_B(62.0, C=-0.20), damper=-0.20)]
    with pytest.raises(FitError) as err:
        fit_tare(items, consts(), sting="none")
    assert str(err.value) == ("the tare records do not determine M_thetadot_f (terms none): record at more "
                              "frequencies, or drop the term")


def test_a_bench_regression_term_in_a_tare_is_refused_naming_it():
    from stingcal.errors import InputDataError
    from stingcal.tare import fit_tare

    with pytest.raises(InputDataError) as err:
        fit_tare([None], C, sting="none", terms=("generic:cubic_spring", "sting_mode", "bridge_crosstalk:beam"))
    (p,) = err.value.problems
    assert (p.file, p.where) == ("tare terms", "generic:cubic_spring, bridge_crosstalk:beam")
    assert p.what == "bench-regression terms belong to the calibration (stingcal bench fit --with ...), not to the tare"


def test_two_damper_runs_each_take_their_own_damping_and_its_error():
    from stingcal.tare import fit_tare
    from test_tare_core import CAL_COV, closed_form, consts, d_closed_form, forced_item, rigid_B, rigid_items

    items = rigid_items()[:3] + [forced_item("R-5", 45.0, rigid_B(45.0, C=-0.35) + 0.01, damper=-0.35),
                                 forced_item("R-6", 66.0, rigid_B(66.0, C=-0.20) - 0.02j, damper=-0.20)]
    tf = fit_tare(items, consts(), sting="none")
    x, N, W = closed_form(items)
    Jc = d_closed_form(items, lambda kb, kf, m: closed_form(items, kb, kf, m, weights=W)[0])
    cov_x = np.linalg.inv(N) + Jc @ CAL_COV @ Jc.T
    for r, j in zip(tf.records[3:], (2, 3)):
        assert r.damper_fit == pytest.approx(x[j], rel=1e-8)
        assert r.damper_se == pytest.approx(math.sqrt(cov_x[j, j]), rel=1e-5)
    assert abs(math.sqrt(cov_x[2, 2]) / math.sqrt(cov_x[3, 3]) - 1) > 0.1  # the two errors differ


def test_the_chi_square_of_one_I_y_carries_a_fitted_terms_covariance():
    """As test_tare_core's chi-square, with ``generic:frequency_independent_loss`` fitted: its parameter is
    among what the per-record ``I_y`` share (it enters through the record with an error on omega)."""
    import scipy.stats

    from stingcal.tare import fit_tare
    from test_tare_core import closed_form, consts, d_closed_form, per_record_I_y, rigid_items

    items = rigid_items(c_loss=-3.0)
    tf = fit_tare(items, consts(), sting="none", terms=("generic:frequency_independent_loss",))
    x, N, W = closed_form(items, c_loss="fit")
    Is, Ise = per_record_I_y(items, W, x, c_loss="fit")

    def shared_fn(kb, kf, m, mtd, c):
        xh = np.array(x, dtype=float)
        xh[1], xh[2] = mtd, c
        return per_record_I_y(items, W, xh, kb, kf, m, c_loss="fit")[0]

    Jr = d_closed_form(items, shared_fn, base=(1.2, 0.007, -938.0, x[1], x[2]))
    idx = [tf.names.index(n) for n in ("K_b", "K_f", "M_theta_f", "M_thetadot_f", "generic_c_loss")]
    S = np.diag(Ise**2) + Jr @ tf.cov[np.ix_(idx, idx)] @ Jr.T
    Si = np.linalg.inv(S)
    one = np.ones(len(Is))
    dev = Is - (one @ Si @ Is) / (one @ Si @ one)
    chi2 = dev @ Si @ dev
    assert tf.chi2 == pytest.approx(chi2, rel=1e-4) and tf.p_one_I_y == pytest.approx(scipy.stats.chi2.sf(chi2, 3),
                                                                                      rel=1e-3)


def test_two_records_test_one_I_y_on_one_degree_of_freedom_and_one_record_on_none():
    import scipy.stats

    from stingcal.tare import fit_tare
    from test_tare_core import consts, rigid_items

    two = fit_tare(rigid_items()[:2], consts(), sting="none")
    assert two.dof == 1 and two.chi2 > 0.05
    assert two.p_one_I_y == pytest.approx(scipy.stats.chi2.sf(two.chi2, 1), rel=1e-12) and two.p_one_I_y < 0.9
    one = fit_tare(rigid_items()[:1], consts(), sting="none")
    assert one.dof == 0 and one.p_one_I_y == 1.0 and one.one_I_y


def test_a_sign_physics_rules_out_is_warned_of_beyond_two_standard_errors():
    """A loss that feeds energy (``c < 0``) fitted 2.5 standard errors below zero is warned of; 1.5 is not."""
    from stingcal.tare import fit_tare
    from test_tare_core import consts, rigid_items

    term = ("generic:frequency_independent_loss",)
    below = fit_tare(rigid_items(c_loss=-0.5, perturb=False), consts(), sting="none", terms=term)
    c, se = below.params["generic_c_loss"], below.params_se["generic_c_loss"]
    assert c == pytest.approx(-0.5, rel=1e-6) and 2.2 < -c / se < 2.8 and len(below.warnings) == 1
    near = fit_tare(rigid_items(c_loss=-0.3, perturb=False), consts(), sting="none", terms=term)
    assert 1.2 < -near.params["generic_c_loss"] / near.params_se["generic_c_loss"] < 1.8 and near.warnings == ()


def test_a_sting_the_bench_found_rigid_does_not_move_in_a_calculated_tare():
    from stingcal.tare import fit_tare
    from test_tare_core import consts, rigid_items

    tf = fit_tare(rigid_items(), consts(), sting="calculated", terms=())
    assert tf.terms == () and tf.rigid is not None and tf.I_y == pytest.approx(tf.rigid.I_y, rel=1e-12)


def test_noise_free_records_still_whiten_and_give_the_tare_exactly(monkeypatch):
    """Records whose demodulation covariance is zero (exact phasors): the whitening's ``1e-30`` keeps each
    record's 2x2 covariance positive definite, and the tare is the records' own ``I_y`` and damping."""
    import test_tare_core
    from stingcal.tare import fit_tare

    monkeypatch.setattr(test_tare_core, "SIG", 0.0)
    items = test_tare_core.rigid_items(perturb=False)
    tf = fit_tare(items, test_tare_core.consts(cov=None, cov_names=()), sting="none")
    assert tf.I_y == pytest.approx(0.32, rel=1e-12) and tf.M_thetadot_f == pytest.approx(-0.04, rel=1e-9)


def test_the_default_tip_inertia_is_kept_within_its_error_of_zero_and_the_refit_keeps_the_sources():
    from stingcal.tare import fit_tare
    from test_tare_core import STING, consts, sting_items

    items, _ = sting_items(0.0)  # a sting tip without rotary inertia: J_t fitted at 0 (rounding) +- its error
    tf = fit_tare(items, consts(**STING), sting="calculated", sources=(("R-1", "a"),))
    assert tf.terms == ("sting_motion", "sting_mode") and abs(tf.J_t) < 1e-6 * tf.J_t_se and tf.notes == ()
    assert tf.rigid is not None
    assert fit_tare(items, consts(**STING), sting="calculated", with_rigid=False).rigid is None
    neg, _ = sting_items(-0.01)
    left = fit_tare(neg, consts(**STING), sting="calculated", sources=(("R-1", "a"),), with_rigid=False)
    assert left.J_t is None and left.sources == (("R-1", "a"),) and left.rigid is None


def test_a_record_is_reduced_by_default_with_the_sting_bridge_it_records():
    """The simulator's rigid rig read by a sting bridge too (``G = 0``: no sting motion whatever it reads):
    by default the measured sting motion, and the rig's ``D = M_alpha = 0`` within three errors."""
    from datetime import datetime, timezone

    from stingcal.demod import demod_record
    from stingcal.formats import ModelInfo, RunHeader
    from stingcal.reduction import channel_means, reduce_demodulated, reduce_record
    from stingcal.simulator import Bridges, simulate_record

    dyn = RigDynamics(body=Body(I_y=0.32, m=0.6, x_cg=0.39), flexure=Flexure(M_theta_f=-938.0, M_thetadot_f=-0.04))
    h = RunHeader("R-2", "VKF-1B", "forced", "vacuum", datetime(2026, 12, 3, tzinfo=timezone.utc), 1000.0)
    rec, _ = simulate_record(dyn, Bridges(K_b=1.2, K_f=0.007, K_s=8.0), h, duration_s=2.0, omega=50.0, steady=True,
                             noise_V=2e-3, rng=np.random.default_rng(5))
    model = ModelInfo("M", mass_slug=0.6, x_cg_ft=0.39, ref_area_ft2=0.974, ref_chord_ft=0.866, ref_span_ft=1.5)
    c = Constants(K_b=1.2, K_f=0.007, K_s=8.0, d=0.4, M_theta_f=-938.0, I_y=0.32, M_thetadot_f=-0.04)
    red = reduce_record(rec, model, c)
    assert "sting_V" in rec.channels and red.sting_source == "measured"
    assert abs(red.values["D"]) < 3 * red.stderr["D"] and abs(red.values["M_alpha"]) < 3 * red.stderr["M_alpha"]
    dm = demod_record(rec.t_s, rec.channels, "forced")
    assert reduce_demodulated(h, dm, channel_means(rec), model, c).sting_source == "measured"


def test_a_tare_takes_the_sting_bridge_by_default():
    """Records of the simulator's rigid rig with a sting bridge (``G = 0``): the default is the measured
    sting motion, and the tare the rig's ``I_y`` within three errors."""
    from stingcal.demod import demod_record
    from stingcal.reduction import channel_means
    from stingcal.tare import fit_tare
    from stingcal.tare.equations import _Item
    from test_tare_core import I_Y, VAC, _sim, consts

    items = []
    for r in (_sim("R-1", "forced", "vacuum", 45.0, sting_V=True, seed=1),
              _sim("R-2", "forced", "vacuum", 62.0, sting_V=True, seed=2)):
        dm = demod_record(r.t_s, r.channels, "forced")
        items.append(_Item(r.header.run_id, "forced", "vacuum", dm, VAC, ("flexure_V", "beam_V", "sting_V"), None,
                           channel_means(r)))
    tf = fit_tare(items, consts(d=0.4))
    assert tf.sting_source == "measured" and abs(tf.I_y - I_Y) < 3 * tf.I_y_se
