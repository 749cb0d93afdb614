"""Rig model against closed forms and independent constructions."""

import math

import numpy as np
import pytest
import scipy.linalg

from stingcal.model import Aero, Body, Flexure, RigDynamics, Sting, frequency_response, modes, sting_ratios
from stingcal.errors import ModelError
from conftest import PAPER_I_Y, paper_sting


def test_rigid_sting_is_single_dof_oscillator():
    I_y, Mt, Md = PAPER_I_Y, -938.0, -0.05
    dyn = RigDynamics(Body(I_y=I_y, m=0.6, x_cg=0.39), Flexure(Mt, Md))
    (mode,) = modes(dyn)
    sigma = Md / (2 * I_y)  # closed-form decay rate
    omega_n = math.sqrt(-Mt / I_y)
    assert mode.eigenvalue.real == pytest.approx(sigma, rel=1e-12)
    assert mode.eigenvalue.imag == pytest.approx(math.sqrt(omega_n**2 - sigma**2), rel=1e-12)
    assert mode.omega_n == pytest.approx(omega_n, rel=1e-12)
    assert dyn.omega_nf == pytest.approx(53.92, rel=1e-6)


def hand_written_eigenvalues(I_y, m, x, Mt, Md, G, m_t, J_t, beta):
    """The modes' eigenvalues (positive imaginary part, by magnitude) written out from physics.md section 3."""
    K = np.linalg.inv(G)  # [w, theta_s]
    M = np.array([[I_y, I_y, m * x], [0, J_t, 0], [m * x, m * x, m + m_t]])
    C = np.array([[-Md, 0, 0], [Md, beta * K[1, 1], beta * K[1, 0]], [0, beta * K[0, 1], beta * K[0, 0]]])
    Kq = np.array([[-Mt, 0, 0], [Mt, K[1, 1], K[1, 0]], [0, K[0, 1], K[0, 0]]])
    # quadratic eigenproblem (s^2 M + s C + K) v = 0 as a generalised linear one
    n = 3
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Kq, -C]])
    B = np.block([[np.eye(n), np.zeros((n, n))], [np.zeros((n, n)), M]])
    return sorted([e for e in scipy.linalg.eig(A, B, right=False) if e.imag > 0], key=abs)


def test_eigenvalues_match_hand_written_matrices():
    # small case written out by hand from physics.md section 3
    I_y, m, x, m_t, J_t = 0.3, 0.5, 0.2, 0.25, 0.02
    Mt, Md = -900.0, -0.1
    G = np.array([[4e-4, 2e-4], [2e-4, 1.6e-4]])
    beta = 1e-4
    dyn = RigDynamics(Body(I_y, m, x), Flexure(Mt, Md), Sting(G=G, m_t=m_t, J_t=J_t, beta=beta))
    got = modes(dyn)
    np.testing.assert_allclose([mo.eigenvalue for mo in got],
                               hand_written_eigenvalues(I_y, m, x, Mt, Md, G, m_t, J_t, beta), rtol=1e-10)
    assert [mo.kind for mo in got].count("model") == 1


def test_calculated_sting_relation_is_exact_without_sting_damping(paper_dyn):
    """physics.md section 6: [W_r, eps] = G [F_p, M_p] / theta_f, solved here independently."""
    aero = Aero(M_alpha=-200.0, M_q=-0.5, M_alphadot=0.0, F_N_alpha=640.0, V=1960.0, alpha_m=0.03)
    dyn = paper_dyn.with_(aero=aero, normal_load=20.0)
    omega = 2 * math.pi * 8.0
    r = frequency_response(dyn, omega)
    eps, W_r = sting_ratios(r)
    s = 1j * omega
    B = 1.0 / r.theta_f  # M_b per unit theta_f
    st, bd = dyn.sting, dyn.body
    Vc = aero.V * math.cos(aero.alpha_m)
    # unknowns x = [W_r, eps]; F_p and M_p per unit theta_f are linear in them
    # F_p = F_Na (1 + eps - s W_r / Vc) - W_e s^2 W_r - m x s^2 (1 + eps)
    # M_p = -(M_theta_f + s M_thetadot_f + B) - J_t s^2 eps
    W_e = bd.m + st.m_t
    F0 = aero.F_N_alpha - bd.m * bd.x_cg * s**2
    F_coef = np.array([-aero.F_N_alpha * s / Vc - W_e * s**2, aero.F_N_alpha - bd.m * bd.x_cg * s**2])
    M0 = -(dyn.M_theta_f_eff + s * dyn.flexure.M_thetadot_f + B)
    M_coef = np.array([0.0, -st.J_t * s**2])
    G = st.G
    A = np.eye(2) - G @ np.vstack([F_coef, M_coef])
    rhs = G @ np.array([F0, M0])
    W_exp, eps_exp = np.linalg.solve(A, rhs)
    assert eps == pytest.approx(eps_exp, rel=1e-9)
    assert W_r == pytest.approx(W_exp, rel=1e-9)


def test_low_frequency_sting_ratio_tends_to_quasi_static(paper_dyn):
    """Far below the sting mode, tip inertia is negligible: eps -> G row of the quasi-static loads."""
    dyn = paper_dyn
    omega = 2 * math.pi * 0.5
    r = frequency_response(dyn, omega)
    eps, W_r = sting_ratios(r)
    s2 = -omega**2
    # quasi-static loads from the model alone (sting inertia dropped): M_p = -(I_y s^2 (1+eps) + m x s^2 W_r),
    # F_p = -m s^2 W_r - m x s^2 (1+eps); to first order in s^2 with eps, W_r -> 0 on the right
    bd = dyn.body
    M_p = -(bd.I_y * s2)
    F_p = -(bd.m * bd.x_cg * s2)
    W_qs, eps_qs = dyn.sting.G @ np.array([F_p, M_p])
    assert eps.real == pytest.approx(eps_qs, rel=2e-2)
    assert W_r.real == pytest.approx(W_qs, rel=2e-2)


def test_deflection_constants_and_reciprocity():
    st = paper_sting()
    assert st.dz_dF == -st.G[0, 0] and st.dz_dF < 0  # an upward force moves the pivot up (z down is +)
    assert st.dtheta_s_dF == pytest.approx(-st.dz_dM)  # reciprocity, physics.md section 3
    L, EI = 2.4, 29e6 * 144 * math.pi * (1.5 / 12) ** 4 / 64
    assert st.dtheta_s_dM == pytest.approx(L / EI)


def test_asymmetric_compliance_is_rejected():
    with pytest.raises(ModelError, match="symmetric"):
        Sting(G=np.array([[1e-4, 2e-5], [3e-5, 1e-4]]), m_t=0.1, J_t=0.01)


def test_sting_makes_measured_frequency_low_with_unbalance(paper_dyn):
    """The paper's direction: the system frequency is below omega_nf on the flexible, unbalanced sting."""
    model_mode = [m for m in modes(paper_dyn) if m.kind == "model"][0]
    bd, fl, st = paper_dyn.body, paper_dyn.flexure, paper_dyn.sting
    lowest = hand_written_eigenvalues(bd.I_y, bd.m, bd.x_cg, fl.M_theta_f, fl.M_thetadot_f, st.G, st.m_t, st.J_t,
                                      st.beta)[0]  # the model mode is the lowest here
    assert model_mode.eigenvalue == pytest.approx(lowest, rel=1e-10)
    assert model_mode.omega_n < 0.95 * paper_dyn.omega_nf  # 49.25 against 53.92 rad/s


def test_aero_stiffness_raises_frequency_and_damping_increases_decay(paper_dyn):
    base = [m for m in modes(paper_dyn.with_(sting=None)) if m.kind == "model"][0]
    aero = Aero(M_alpha=-300.0, M_q=-0.6, M_alphadot=0.0, F_N_alpha=0.0, V=2000.0)
    wind = [m for m in modes(paper_dyn.with_(sting=None, aero=aero)) if m.kind == "model"][0]
    assert wind.omega_n == pytest.approx(math.sqrt((938.0 + 300.0) / PAPER_I_Y), rel=1e-9)
    assert wind.eigenvalue.real == pytest.approx((-0.04 - 0.6) / (2 * PAPER_I_Y), rel=1e-9)
    assert wind.eigenvalue.real < base.eigenvalue.real
