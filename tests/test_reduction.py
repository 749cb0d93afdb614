"""Reduction against the simulator's truth, the paper's equations and a coverage test."""

import math
from dataclasses import replace

import numpy as np
import pytest

from stingcal.demod import demod_forced, demod_free
from stingcal.formats import RunHeader
from stingcal.model import Aero
from stingcal import reduction
from stingcal.numerics import jacobian
from stingcal.phasor import pivot_moment, sting_calculated
from stingcal.reduction import (Constants, RunContext, coefficients, paper_forced, paper_free, reduce_demod,
                                solve_general)
from stingcal.simulator import Bridges, place_sting_mode, simulate_record
from conftest import P68, covers, paper_sting

BR = Bridges(K_b=1.2, K_f=0.007, K_s=8.0, zero_b=0.01, zero_f=-0.02, zero_s=0.03)
Q, V, AREA, CHORD = 410.0, 1960.0, 0.974, 0.866
CMA, CMQ = -0.62, -8.4
NOISE_FREE = 1e-10  # a noise-free record of a rig the reduction models exactly: its error is 1e-13 relative


def consts(dyn, **kw) -> Constants:
    st = dyn.sting
    base = dict(K_b=BR.K_b, K_f=BR.K_f, K_s=BR.K_s, M_theta_f=dyn.flexure.M_theta_f, I_y=dyn.body.I_y,
                M_thetadot_f=dyn.flexure.M_thetadot_f)
    if st is not None:
        base.update(d=st.d, dz_dF=st.dz_dF, dz_dM=st.dz_dM, dtheta_s_dF=st.dtheta_s_dF, dtheta_s_dM=st.dtheta_s_dM,
                    J_t=st.J_t, m_t=st.m_t, sting_beta=st.beta)
    base.update(kw)
    return Constants(**base)


def wind(dyn, alpha_m=math.radians(2.0), FNa=640.0):
    aero = Aero.from_coefficients(CMA, CMQ, Q, V, AREA, CHORD, F_N_alpha=FNa, alpha_m=alpha_m)
    ctx = RunContext(m=dyn.body.m, x_cg=dyn.body.x_cg, V=V, alpha_m=alpha_m, q=Q, area=AREA, length=CHORD,
                     F_N_alpha=FNa)
    return dyn.with_(aero=aero), ctx


def run(dyn, t0, technique, condition="wind", omega=2 * math.pi * 9.0, noise=0.0, rng=None, duration=4.0,
        fs=1000.0, **kw):
    h = RunHeader("R-1", "VKF-1B", technique, condition, t0, fs)
    rec, _ = simulate_record(dyn, BR, h, duration_s=duration, omega=omega, steady=True, noise_V=noise, rng=rng,
                             amplitude_rad=math.radians(1.0 if technique == "forced" else 2.0), **kw)
    dm = demod_forced(rec.t_s, rec.channels) if technique == "forced" else demod_free(rec.t_s, rec.channels)
    return rec, dm


# ------------------------------------------------------------------ paper's equations
@pytest.mark.parametrize("eps, W_r", [(0.08, 0.004), (-0.12, -0.01), (0.0, 0.0)])
def test_paper_forced_equations_agree_with_general_when_gamma_is_0_or_180(eps, W_r):
    c = Constants(K_b=1, K_f=1, M_theta_f=-938.0, I_y=0.32, M_thetadot_f=-0.04, dM_theta_f_dN=-0.2)
    ctx = RunContext(m=0.6, x_cg=0.39, V=1960.0, alpha_m=0.03, q=410.0, normal_load=22.0)
    omega, D, Ma = 55.0, -0.6, -210.0
    s = 1j * omega
    # B from the general equation with the true D and M_alpha, eps and W_r real (Gamma = 0 or 180 deg)
    alpha_hat = (1 + eps) - s * W_r / ctx.V_cos
    M_eff = -938.0 - 0.2 * 22.0
    B = s**2 * c.I_y * (1 + eps) + s**2 * 0.6 * 0.39 * W_r - M_eff - s * c.M_thetadot_f - Ma * alpha_hat - s * (1 + eps) * D
    assert solve_general(s, eps, W_r, B, c, ctx) == pytest.approx((D, Ma), rel=1e-12)
    assert paper_forced(omega, abs(B), np.angle(B), eps, W_r, c, ctx) == pytest.approx((D, Ma), rel=1e-12)


@pytest.mark.parametrize("eps, W_r", [(0.1, 0.006), (-0.05, -0.002)])
def test_paper_free_equations_agree_with_general(eps, W_r):
    c = Constants(K_b=1, K_f=1, M_theta_f=-938.0, I_y=0.32, M_thetadot_f=-0.04)
    ctx = RunContext(m=0.6, x_cg=0.39, V=1960.0, q=410.0)
    s = complex(-0.8, 52.0)
    D, Ma = solve_general(s, eps, W_r, 0j, c, ctx)
    assert paper_free(s.real, s.imag, eps, W_r, c, ctx) == pytest.approx((D, Ma), rel=1e-10)


def test_paper_and_general_part_near_a_sting_mode(paper_dyn, t0):
    """Sting mode at 1.3 omega_nf with 1 % sting damping: Gamma is neither 0 nor 180 deg."""
    near = place_sting_mode(paper_dyn, 1.3)
    near = near.with_(sting=replace(near.sting, beta=2 * 0.01 / (1.3 * near.omega_nf)))
    dyn, ctx = wind(near)
    rec, dm = run(dyn, t0, "forced", omega=2 * math.pi * 7.0)
    c = consts(dyn)
    red = reduce_demod(dm, c, ctx, sting="measured")
    assert red.values["D"] == pytest.approx(dyn.aero.D, rel=NOISE_FREE)
    assert 0.2 < abs(red.Gamma_deg) % 180 < 179.8
    # the paper's forced equations with the magnitudes and cos(Gamma) projections
    theta_f = BR.K_f * dm.phasors["flexure_V"]
    B = BR.K_b * dm.phasors["beam_V"] / theta_f
    Gam = np.angle(red.eps)
    D6, _ = paper_forced(dm.omega, abs(B), np.angle(B), abs(red.eps) * math.cos(Gam), abs(red.W_r) * math.cos(Gam),
                         c, ctx)
    assert abs(D6 / dyn.aero.D - 1) > 0.05


# ------------------------------------------------------------------ acceptance on simulated data
@pytest.mark.parametrize("sting", ["measured", "calculated"])
def test_wind_on_mach_2_5_corrected_within_half_percent_uncorrected_biased(paper_dyn, t0, sting):
    dyn, ctx = wind(paper_dyn.with_(sting=paper_sting(beta=1.5e-4)))
    _, dm = run(dyn, t0, "forced")
    red = reduce_demod(dm, consts(dyn), ctx, sting=sting)
    assert red.values["Cmq_plus_Cmalphadot"] == pytest.approx(CMQ, rel=NOISE_FREE)
    assert red.values["Cmalpha"] == pytest.approx(CMA, rel=NOISE_FREE)
    # the paper's bias: too much dynamic stability, too little static stability, and by a lot here
    assert red.uncorrected["Cmq_plus_Cmalphadot"] < CMQ * 1.1
    assert red.uncorrected["Cmalpha"] > CMA * 0.9
    assert red.correction["Cmq_plus_Cmalphadot"] > 0.1 * abs(CMQ)


def test_yaw_coefficients_use_span_and_beta_sign():
    ctx = RunContext(m=0.6, x_cg=0.0, V=1960.0, q=410.0, area=0.974, length=1.5, plane="yaw")
    damp, stiff = coefficients(-0.6, -200.0, ctx)
    assert damp == pytest.approx(-0.6 * 2 * 1960.0 / (410.0 * 0.974 * 1.5**2))
    assert stiff == pytest.approx(200.0 / (410.0 * 0.974 * 1.5))


@pytest.mark.parametrize("technique", ["forced", "free"])
def test_magnetic_damper_bench_check(paper_dyn, t0, technique):
    """The paper's bench check: damper of known damping, rigid and flexible unbalanced sting."""
    C_mag = -0.35
    rigid = paper_dyn.with_(sting=None, C_mag=C_mag)
    _, dm = run(rigid, t0, technique, condition="bench", omega=2 * math.pi * 7.5, sting_gage=False)
    red = reduce_demod(dm, consts(rigid), RunContext(m=0.6, x_cg=0.39), sting="none")
    assert red.values["D"] == pytest.approx(C_mag, rel=NOISE_FREE)  # a rigid sting: the model is the simulator's
    flex = paper_dyn.with_(sting=paper_sting(beta=1.5e-4), C_mag=C_mag)
    _, dm = run(flex, t0, technique, condition="bench", omega=2 * math.pi * 7.5)
    c = consts(flex)
    ctx = RunContext(m=0.6, x_cg=0.39)
    red = reduce_demod(dm, c, ctx, sting="measured")
    assert red.values["D"] == pytest.approx(C_mag, rel=2e-3)  # noise-free, off by 3e-4 (forced) and 5e-4 (free)
    assert abs(red.uncorrected["D"] / C_mag - 1) > 0.1  # uncorrected is measurably off
    assert red.values["Cmq_plus_Cmalphadot"] is None  # no flow, no coefficients


def test_measured_frequency_is_low_without_correction(paper_dyn, t0):
    """omega_nf from a vacuum free record without the correction is below the true value (paper: 49.72 vs 53.92):
    it is the coupled model mode's eigenvalue (noise-free, to 3e-8), 8.7 % below omega_nf."""
    from stingcal.model import modes

    _, dm = run(paper_dyn, t0, "free", condition="vacuum")
    uncorrected_omega_nf = math.hypot(dm.lam, dm.omega_d)
    model_mode = next(m for m in modes(paper_dyn) if m.kind == "model")
    assert uncorrected_omega_nf == pytest.approx(model_mode.omega_n, rel=1e-7)
    assert uncorrected_omega_nf < 0.95 * paper_dyn.omega_nf
    red = reduce_demod(dm, consts(paper_dyn), RunContext(m=0.6, x_cg=0.39), sting="measured")
    assert abs(red.values["M_alpha"]) < 0.5  # corrected: no spurious stiffness in vacuum


def test_free_and_forced_agree_within_uncertainty(paper_dyn, t0):
    dyn, ctx = wind(paper_dyn.with_(sting=paper_sting(beta=1.5e-4)))
    rng = np.random.default_rng(11)
    _, dmf = run(dyn, t0, "forced", noise=2e-3, rng=rng)
    _, dmr = run(dyn, t0, "free", noise=2e-3, rng=rng)
    c = consts(dyn)
    a = reduce_demod(dmf, c, ctx, sting="measured")
    b = reduce_demod(dmr, c, ctx, sting="measured")
    for k in ("D", "M_alpha"):
        assert abs(a.values[k] - b.values[k]) < 3 * math.hypot(a.stderr[k], b.stderr[k])
    assert dmr.sting_mode_status == "fitted"


def test_free_demod_does_not_fold_a_stiff_sting_mode_into_the_band(paper_dyn, t0):
    """A sting 50 x stiffer than the paper's puts its mode at 860 rad/s, above the Nyquist frequency
    (785 rad/s) of the 250 samples/s the model mode alone would allow: block means would fold it to
    711 rad/s.  The fitted sting pole is the simulator's eigenvalue."""
    from stingcal.model import modes

    stiff = paper_dyn.with_(sting=replace(paper_dyn.sting, G=paper_dyn.sting.G * 0.02))
    _, dm = run(stiff, t0, "free", condition="vacuum", noise=1e-3, rng=np.random.default_rng(5))
    assert dm.sting_mode_status == "fitted"
    got = complex(*dm.sting_mode)
    want = min((m.eigenvalue for m in modes(stiff) if m.kind == "sting"), key=lambda p: abs(p - got))
    sd = np.sqrt(np.diag(dm.sting_cov))
    assert abs(got.imag - want.imag) < 5 * sd[1] and abs(got.real - want.real) < 5 * sd[0]


def test_free_demod_keeps_a_folded_second_sting_mode_off_the_first(t0):
    """A blind case's rig (tip inertia 0.032 slug-ft^2) whose sting's second mode, 1455 rad/s, folds at
    250 samples/s to 0.5 rad/s from its first (116 rad/s): the fitted sting pole is the simulator's
    eigenvalue within its uncertainty (folded, its decay rate was 1.5 % off: 6 standard errors)."""
    from stingcal.concealed import case_spec
    from stingcal.model import modes
    from stingcal.simulator import run_dynamics, spec_from_dict

    raw = case_spec("sting_mode", 0.0319002611457052, 1000785578)
    spec = spec_from_dict(raw)
    run_spec = next(r for r in raw["runs"] if r["technique"] == "free")
    dyn, h = run_dynamics(spec, run_spec)
    rec, _ = simulate_record(dyn, spec.bridges, h, duration_s=2.0, amplitude_rad=math.radians(1.2),
                             noise_V=run_spec["noise_V"], rng=np.random.default_rng(8))
    dm = demod_free(rec.t_s, rec.channels)
    got = complex(*dm.sting_mode)
    want = min((m.eigenvalue for m in modes(dyn) if m.kind == "sting"), key=lambda p: abs(p - got))
    sd = np.sqrt(np.diag(dm.sting_cov))
    assert abs(got.real - want.real) < 4 * sd[0] and abs(got.imag - want.imag) < 4 * sd[1]


def test_start_transient_is_detected_and_skipped(paper_dyn, t0):
    dyn, ctx = wind(paper_dyn)
    h = RunHeader("R-1", "VKF-1B", "forced", "wind", t0, 1000.0)
    rec, _ = simulate_record(dyn, BR, h, duration_s=12.0, omega=2 * math.pi * 9.0, steady=False)
    dm = demod_forced(rec.t_s, rec.channels)
    assert dm.t_start > 0.5
    red = reduce_demod(dm, consts(dyn), ctx)
    assert red.values["Cmq_plus_Cmalphadot"] == pytest.approx(CMQ, rel=3e-3)  # noise-free: 1.2e-3 left of the transient


@pytest.mark.slow
def test_95_percent_intervals_cover_truth(paper_dyn, t0):
    """Over 200 noisy runs with randomly perturbed calibration constants, 95 % intervals cover the truth."""
    dyn, ctx = wind(paper_dyn.with_(sting=paper_sting(beta=1.5e-4)))
    truth = consts(dyn)
    names = ("K_b", "K_f", "M_theta_f", "I_y", "M_thetadot_f", "dtheta_s_dM")
    sd = np.array([abs(getattr(truth, n)) * 0.003 for n in names])
    sd[names.index("M_thetadot_f")] = 0.004
    cov = np.diag(sd**2)
    rng = np.random.default_rng(2026)
    n, hits, hits68 = 200, {"D": 0, "M_alpha": 0}, {"D": 0, "M_alpha": 0}
    for _ in range(n):
        _, dm = run(dyn, t0, "forced", noise=5e-3, rng=rng, duration=2.0)
        draw = rng.multivariate_normal([getattr(truth, k) for k in names], cov)
        c = replace(truth, **dict(zip(names, draw)), cov=cov, cov_names=names)
        red = reduce_demod(dm, c, ctx, sting="measured")
        for k, true in (("D", dyn.aero.D), ("M_alpha", dyn.aero.M_alpha)):
            hits[k] += abs(red.values[k] - true) <= 1.96 * red.stderr[k]
            hits68[k] += abs(red.values[k] - true) <= red.stderr[k]
    # binomial tolerance, 3 sigma each side: at 95 % the upper side is near n, so the one-standard-error
    # intervals (68 %) bound the error bars from both sides (too wide would cover too often)
    for k in hits:
        assert covers(hits[k], n, 0.95) and covers(hits68[k], n, P68), (k, hits[k], hits68[k])


@pytest.mark.parametrize("technique", ["forced", "free"])
def test_decimated_fit_equals_full_rate_fit(paper_dyn, t0, technique):
    """Block averaging keeps the poles and a known gain: noise-free, the two fits agree to 1e-7."""
    dyn, ctx = wind(paper_dyn.with_(sting=paper_sting(beta=1.5e-4)))
    h = RunHeader("R-1", "VKF-1B", technique, "wind", t0, 2000.0)
    rec, _ = simulate_record(dyn, BR, h, duration_s=6.0, omega=2 * math.pi * 9.0, steady=True)
    fn = demod_forced if technique == "forced" else demod_free
    fast, full = fn(rec.t_s, rec.channels), fn(rec.t_s, rec.channels, decimate=False)
    assert fast.decimation > 4 and full.decimation == 1
    a, b = reduce_demod(fast, consts(dyn), ctx), reduce_demod(full, consts(dyn), ctx)
    for k in ("D", "M_alpha"):
        assert a.values[k] == pytest.approx(b.values[k], rel=1e-7)
    assert a.values["D"] == pytest.approx(dyn.aero.D, rel=1e-6)


def test_long_free_record_that_decays_into_noise(paper_dyn, t0):
    dyn, ctx = wind(paper_dyn.with_(sting=paper_sting(beta=1.5e-4)))
    h = RunHeader("R-1", "VKF-1B", "free", "wind", t0, 2000.0)
    rec, _ = simulate_record(dyn, BR, h, duration_s=60.0, noise_V=2e-3, rng=np.random.default_rng(4),
                             amplitude_rad=math.radians(2.0))
    red = reduce_demod(demod_free(rec.t_s, rec.channels), consts(dyn), ctx)
    assert abs(red.values["D"] - dyn.aero.D) < 4 * red.stderr["D"]
    assert red.demod.n_samples < 0.5 * len(rec.t_s)  # the dead tail was left out


# ------------------------------------------------------------------ the covariance's Jacobian
def test_sting_calculated_solves_the_sting_equations_of_motion(paper_dyn):
    """The written-out 2x2 solution against numpy's solve of physics.md eq. 15-20 as stated:
    ``(1 + beta s) [W_r, eps] = G [F_p, M_p]`` with ``F_p``, ``M_p`` linear in ``W_r`` and ``eps``."""
    dyn, ctx = wind(paper_dyn.with_(sting=paper_sting(beta=1.5e-4)))
    c = consts(dyn)
    s, B = complex(-0.8, 57.0), complex(-120.0, 35.0)
    eps, W_r = sting_calculated(s, B, c, ctx)
    G = np.array([[-c.dz_dF, -c.dz_dM], [c.dtheta_s_dF, c.dtheta_s_dM]])
    plunge = s / ctx.V_cos

    def residual(v):
        w, e = v
        alpha_hat = (1 + e) - plunge * w
        F_p = ctx.F_N_alpha * alpha_hat - (ctx.m + c.m_t) * s**2 * w - ctx.m * ctx.x_cg * s**2 * (1 + e)
        M_p = pivot_moment(s, B, c, ctx) - c.J_t * s**2 * e
        return (1 + c.sting_beta * s) * np.array([w, e]) - G @ np.array([F_p, M_p])

    r0 = residual((0j, 0j))
    A = np.column_stack([residual((1, 0)) - r0, residual((0, 1)) - r0])  # the system is affine in (W_r, eps)
    w_ref, e_ref = np.linalg.solve(A, -r0)
    assert abs(eps - e_ref) <= 1e-12 * abs(e_ref) and abs(W_r - w_ref) <= 1e-12 * abs(w_ref)


@pytest.mark.parametrize("technique, sting", [("forced", "measured"), ("forced", "calculated"),
                                              ("free", "measured"), ("free", "calculated")])
def test_array_jacobian_gives_the_stderr_of_one_column_at_a_time(paper_dyn, t0, technique, sting, monkeypatch):
    """Without terms the reduction evaluates every column of its Jacobian at once on arrays; the standard
    errors equal those of the one-at-a-time forward differences (to their rounding, 1e-7 steps)."""
    dyn, ctx = wind(paper_dyn.with_(sting=paper_sting(beta=1.5e-4)))
    names = ("K_b", "K_f", "M_theta_f", "I_y", "M_thetadot_f", "dtheta_s_dM", "dz_dF", "J_t")
    truth = consts(dyn)
    cov = np.diag([(0.003 * abs(getattr(truth, n)) or 1e-6) ** 2 for n in names])
    c = replace(truth, cov=cov, cov_names=names)
    _, dm = run(dyn, t0, technique, noise=2e-3, rng=np.random.default_rng(7), duration=2.0)
    calls = []

    def counting(*a, **k):
        calls.append(k.get("vectorized"))
        return jacobian(*a, **k)

    monkeypatch.setattr(reduction, "jacobian", counting)
    arrays = reduce_demod(dm, c, ctx, sting=sting)
    monkeypatch.setattr(reduction, "jacobian", lambda *a, **k: jacobian(*a, **{**k, "vectorized": False}))
    columns = reduce_demod(dm, c, ctx, sting=sting)
    assert calls == [True]
    for k, v in columns.values.items():
        assert arrays.values[k] == v
        assert arrays.stderr[k] == pytest.approx(columns.stderr[k], rel=1e-5), k
