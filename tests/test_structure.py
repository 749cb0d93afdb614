"""The structural effects outside the catalogue (issue 20) act where the physics says: the bench session that
loads the structure and the records, at their times; nowhere else.  Truth: closed forms, independent of the
simulator's code paths."""

import math
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from stingcal.formats import RunHeader, load_campaign
from stingcal.model import Body, Flexure, RigDynamics
from stingcal.simulator import BenchPlan, Bridges, Effects, simulate_bench, simulate_campaign, simulate_record
from stingcal.simulator import spec_from_dict
from stingcal.simulator.structure import static_loop_moment
from conftest import paper_sting

BR = Bridges(K_b=1.2, K_f=0.007, K_s=8.0, zero_b=0.01, zero_f=-0.02, zero_s=0.03)
FL = Flexure(-938.0, -0.04, dM_theta_f_dN=-0.2, dM_theta_f_dA=0.05)
T0 = datetime(2026, 12, 1, 8, 30, tzinfo=timezone.utc)


def stiffness_plan(start=T0, unload=False):
    return BenchPlan("flexure_stiffness", "B3", start, levels=(-20.0, -10.0, 0.0, 10.0, 20.0), second_levels=(0.0, 100.0),
                     third_levels=(0.0, 40.0), noise_V=0.0, unload=unload)


def angle_plan(start=T0):
    return BenchPlan("flexure_angle", "B2", start, levels=(-0.035, -0.01, 0.0, 0.01, 0.035), noise_V=0.0)


def bench(plan, eff):
    return simulate_bench(plan, "X", BR, FL, paper_sting(), eff, np.random.default_rng(1)).points


def k_lin(p, K0=-938.0):
    """Restoring stiffness of each point from the loads (positive)."""
    return -(K0 - 0.2 * p["normal_load_lb"] + 0.05 * p["axial_load_lb"])


def theta(p):
    return 0.007 * (p["flexure_V"] + 0.02)


def rigid(k=-938.0, c=-0.04):
    return RigDynamics(Body(0.3226, 0.6), Flexure(k, c))


def header(technique="forced", at=T0, fs=2000.0):
    return RunHeader(run_id="R-1", rig_id="X", technique=technique, condition="vacuum", recorded_at=at,
                     sample_rate_hz=fs)


def harmonics(t, y, w, orders=(1, 2, 3)):
    """Complex amplitudes of ``y`` at ``k w`` for each order, and its mean (joint least squares)."""
    cols = [np.ones_like(t)]
    for k in orders:
        cols += [np.cos(k * w * t), -np.sin(k * w * t)]
    c = np.linalg.lstsq(np.column_stack(cols), y, rcond=None)[0]
    return {k: complex(c[1 + 2 * i], c[2 + 2 * i]) for i, k in enumerate(orders)} | {0: c[0]}


def harmonic(t, y, w):
    return harmonics(t, y, w)[1]


# --------------------------------------------------------------------------- nonlinear springs
@pytest.mark.parametrize("k2,k3", [(0.0, 2000.0), (0.0, -1500.0), (150.0, 0.0)])
def test_a_nonlinear_spring_bends_the_stiffness_session_not_the_angle_session(k2, k3):
    eff = Effects(cubic_stiffness=k3, quadratic_stiffness=k2)
    p = bench(stiffness_plan(), eff)
    th = theta(p)
    # the session's residual from the elastic line is the spring's closed form, to rounding
    resid = p["applied_moment_ftlb"] - k_lin(p) * th
    np.testing.assert_allclose(resid, k2 * th**2 + k3 * th**3, rtol=1e-7, atol=1e-12)
    assert float(np.max(np.abs(resid))) > 1e-3  # and it is there (the test can fail)
    # the flexure-angle session applies angles directly: the same bridge, exactly linear
    a = bench(angle_plan(), eff)
    np.testing.assert_array_equal(a["flexure_V"], bench(angle_plan(), Effects())["flexure_V"])
    np.testing.assert_allclose(theta(a), a["applied_angle_rad"], rtol=1e-12, atol=1e-15)


def test_cubic_spring_third_harmonic_matches_the_perturbation_estimate():
    """Forced 1-dof rig with ``-k3 theta^3``: to first order in ``k3 A^2 / k`` the third harmonic is
    ``(k3 A^3 / 4) / |k - 9 I w^2 + 3 i w c|`` and the first harmonic's stiffness rises by ``3 k3 A^2 / 4``."""
    k, c, I, k3, A = 938.0, 0.04, 0.3226, 2000.0, 0.02
    dyn = rigid(-k, -c)
    w = 0.9 * math.sqrt(k / I)
    T = 2 * math.pi / w
    fs = 4000.0
    n = int(round(20 * T * fs))
    rec, mo = simulate_record(dyn, BR, header(fs=fs), duration_s=n / fs, omega=w, amplitude_rad=A, steady=True,
                              effects=Effects(cubic_stiffness=k3, substeps=16))
    t, th = mo.t[: int(round(19 * T * fs))], mo.q[0][: int(round(19 * T * fs))]
    h = harmonics(t, th, w)
    a1, a3 = abs(h[1]), abs(h[3])
    est3 = k3 * a1**3 / 4 / abs(k - 9 * I * w**2 + 3j * w * c)
    assert a3 == pytest.approx(est3, rel=3e-3)
    # the describing function of the first harmonic: the amplitude the stiffened spring gives
    Mb = A * abs(k - I * w**2 + 1j * w * c)
    want = Mb / abs(k + 0.75 * k3 * a1**2 - I * w**2 + 1j * w * c)
    assert a1 == pytest.approx(want, rel=1e-4)
    assert a1 != pytest.approx(A, rel=1e-3)  # the spring moved it


def test_quadratic_spring_shifts_the_mean_and_adds_a_second_harmonic():
    """``-k2 theta^2`` at amplitude ``A``: mean ``-k2 A^2 / (2 k)``, second harmonic
    ``(k2 A^2 / 2) / |k - 4 I w^2 + 2 i w c|`` (first order in ``k2 A / k``)."""
    k, c, I, k2, A = 938.0, 0.04, 0.3226, 200.0, 0.02
    w = 0.8 * math.sqrt(k / I)
    T = 2 * math.pi / w
    fs = 4000.0
    m = int(round(19 * T * fs))
    _, mo = simulate_record(rigid(-k, -c), BR, header(fs=fs), duration_s=20 * T, omega=w, amplitude_rad=A,
                            steady=True, effects=Effects(quadratic_stiffness=k2, substeps=16))
    t, th = mo.t[:m], mo.q[0][:m]
    h = harmonics(t, th, w)
    a1 = abs(h[1])
    assert h[0] == pytest.approx(-k2 * a1**2 / (2 * k), rel=2e-2)
    assert abs(h[2]) == pytest.approx(k2 * a1**2 / 2 / abs(k - 4 * I * w**2 + 2j * w * c), rel=2e-2)


# --------------------------------------------------------------------------- the clock
def test_drifting_stiffness_follows_each_bench_points_time():
    r = 2e-3  # per hour
    epoch = T0 - timedelta(hours=5)
    p = bench(stiffness_plan(), Effects(stiffness_drift_per_h=r, clock_epoch=epoch))
    hours = 5 + p["time_s"] / 3600.0
    K = -938.0 * (1 + r * hours)
    np.testing.assert_allclose(-p["applied_moment_ftlb"][p["applied_moment_ftlb"] != 0] / theta(p)[p["applied_moment_ftlb"] != 0],
                               (K - 0.2 * p["normal_load_lb"] + 0.05 * p["axial_load_lb"])[p["applied_moment_ftlb"] != 0],
                               rtol=1e-12)
    with pytest.raises(Exception, match="clock_epoch"):
        bench(stiffness_plan(), Effects(stiffness_drift_per_h=r))


def test_daily_stiffness_follows_the_hour_of_day_not_the_date():
    a = 4e-3
    eff = Effects(stiffness_daily=a, stiffness_daily_peak_h=15.0, clock_epoch=T0)
    for start, factor in ((datetime(2026, 12, 1, 15, tzinfo=timezone.utc), 1 + a),
                          (datetime(2026, 12, 3, 15, tzinfo=timezone.utc), 1 + a),
                          (datetime(2026, 12, 2, 9, tzinfo=timezone.utc), 1.0),
                          (datetime(2026, 12, 2, 3, tzinfo=timezone.utc), 1 - a)):
        plan = BenchPlan("flexure_stiffness", "B3", start, levels=(10.0,), read_interval_s=0.0, noise_V=0.0)
        p = bench(plan, eff)
        assert float(-p["applied_moment_ftlb"][0] / theta(p)[0]) == pytest.approx(-938.0 * factor, rel=1e-12, abs=1e-9)


def test_drifting_stiffness_in_a_free_record_is_the_closed_form_release_at_its_time():
    """1-dof release: ``theta_0 e^{-s t} (cos w_d t + s / w_d sin w_d t)`` with the stiffness of the record's
    mid time."""
    r, I, c = 1e-2, 0.3226, 0.04
    at = T0 + timedelta(hours=30)
    dur = 1.0
    _, mo = simulate_record(rigid(-938.0, -c), BR, header("free", at), duration_s=dur, amplitude_rad=0.02,
                            effects=Effects(stiffness_drift_per_h=r, clock_epoch=T0))
    k = 938.0 * (1 + r * (30 + dur / 2 / 3600))
    s = c / (2 * I)
    wd = math.sqrt(k / I - s * s)
    t = mo.t
    want = 0.02 * np.exp(-s * t) * (np.cos(wd * t) + s / wd * np.sin(wd * t))
    np.testing.assert_allclose(mo.q[0], want, atol=1e-11)
    _, plain = simulate_record(rigid(-938.0, -c), BR, header("free", at), duration_s=dur, amplitude_rad=0.02)
    assert float(np.max(np.abs(plain.q[0] - want))) > 1e-4  # without the drift it is not


def test_a_campaign_drift_counts_from_its_earliest_time_in_bench_and_records(tmp_path):
    from stingcal.concealed import case_spec

    r = 5e-3
    raw = case_spec("stiffness_drift", r, 11)
    raw["runs"] = raw["runs"][6:7]  # one free record
    spec = spec_from_dict(raw)
    camp = load_campaign(simulate_campaign(spec, tmp_path / "c", seed=11))
    epoch = min([b.started_at for b in spec.bench] + [datetime.fromisoformat(raw["runs"][0]["recorded_at"])])
    K0 = spec.flexure.M_theta_f
    fs = next(s for s in camp.bench if s.header.kind == "flexure_stiffness")
    p = fs.points
    hours = ((fs.header.started_at - epoch).total_seconds() + p["time_s"]) / 3600.0
    K = K0 * (1 + r * hours) + spec.flexure.dM_theta_f_dN * p["normal_load_lb"] + spec.flexure.dM_theta_f_dA * p["axial_load_lb"]
    th = spec.bridges.K_f * (p["flexure_V"] - spec.bridges.zero_f)
    big = np.abs(p["applied_moment_ftlb"]) > 5
    rel = (-p["applied_moment_ftlb"] / th / K)[big] - 1
    assert float(np.max(np.abs(rel))) < 2e-3  # the bench noise; the drift to the session is 5e-3 x hours
    assert abs(float(np.mean(rel))) < 2e-4
    assert float(np.mean(-p["applied_moment_ftlb"][big] / th[big] / K0)) > 1.0 + 0.5 * r * float(hours.min())


def test_sting_compliance_drift_follows_each_sting_point_and_the_records():
    r = 3e-3
    st = paper_sting()
    epoch = T0 - timedelta(hours=10)
    plan = BenchPlan("sting", "B4", T0, levels=(-30.0, 30.0), second_levels=(-10.0, 10.0), noise_V=0.0, z_noise_ft=0.0,
                     theta_noise_rad=0.0)
    p = simulate_bench(plan, "X", BR, FL, st, Effects(sting_compliance_drift_per_h=r, clock_epoch=epoch),
                       np.random.default_rng(1)).points
    c = 1 + r * (10 + p["time_s"] / 3600.0)
    np.testing.assert_allclose(p["z_ft"], c * (st.dz_dF * p["pivot_force_lb"] + st.dz_dM * p["pivot_moment_ftlb"]),
                               rtol=1e-12)
    np.testing.assert_allclose(8.0 * (p["sting_V"] - 0.03), p["pivot_moment_ftlb"] + 0.5 * p["pivot_force_lb"])


# --------------------------------------------------------------------------- the hysteretic loss
def test_hysteretic_loss_is_a_complex_stiffness_in_a_forced_record():
    """1-dof steady response ``M_b / (k (1 + i eta) - I w^2 + i w c)``: the loss is frequency-independent."""
    k, c, I, eta = 938.0, 0.04, 0.3226, 3e-3
    for ratio in (0.7, 1.2):
        w = ratio * math.sqrt(k / I)
        T = 2 * math.pi / w
        fs = 4000.0
        m = int(round(10 * T * fs))
        _, mo = simulate_record(rigid(-k, -c), BR, header(fs=fs), duration_s=10 * T + 0.01, omega=w, steady=True,
                                effects=Effects(hysteretic_loss=eta))
        Mb = math.radians(1.0) * abs(k - I * w**2 + 1j * w * c)
        got = harmonic(mo.t[:m], mo.q[0][:m], w) / Mb
        assert got == pytest.approx(1 / (k * (1 + 1j * eta) - I * w**2 + 1j * w * c), rel=1e-8)


def test_hysteretic_loss_closes_a_static_loop_of_the_same_energy():
    eta = 5e-3
    p = bench(stiffness_plan(unload=True), Effects(hysteretic_loss=eta))
    M, th = p["applied_moment_ftlb"], theta(p)
    resid = M - k_lin(p) * th
    u = M / 20.0
    want = np.where(p["direction"] == "unload", -1.0, 1.0) * 3 * math.pi / 8 * eta * 20.0 * (1 - u**2)
    np.testing.assert_allclose(resid, want, rtol=1e-9, atol=1e-12)
    # the loop's area over one load cycle is the energy per cycle, pi eta k A^2, to the trapezoid rule's error
    up = p[(p["normal_load_lb"] == 0) & (p["axial_load_lb"] == 0)]
    fine = np.linspace(-20, 20, 2001)
    width = static_loop_moment(eta, fine, np.ones_like(fine)) - static_loop_moment(eta, fine, -np.ones_like(fine))
    area = float(np.trapezoid(width, fine / 938.0))
    assert area == pytest.approx(math.pi * eta * 938.0 * (20 / 938.0) ** 2, rel=1e-5)
    assert len(up) == 9


# --------------------------------------------------------------------------- unsettled records, and off is off
def test_an_unsettled_record_holds_the_start_transient_of_a_drive_switched_on_from_rest():
    """1-dof from rest since ``tau = 0``, ``tau = t + settle``, under ``M_b cos(w t)`` (the drive's phase is
    zero at the record's start): the closed-form transient."""
    k, c, I = 938.0, 0.04, 0.3226
    w = 1.1 * math.sqrt(k / I)
    settle = 0.37
    _, mo = simulate_record(rigid(-k, -c), BR, header(), duration_s=1.0, omega=w, settle_s=settle)
    Mb = math.radians(1.0) * abs(k - I * w**2 + 1j * w * c)
    X = Mb / (k - I * w**2 + 1j * w * c)
    s = c / (2 * I)
    wd = math.sqrt(k / I - s * s)
    pre = round(settle * 2000) / 2000
    tau = mo.t + pre
    Xp = X * np.exp(-1j * w * pre)  # the particular solution in tau
    C1 = -Xp.real  # theta(0) = 0
    C2 = (s * C1 - np.real(1j * w * Xp)) / wd  # theta'(0) = 0
    want = np.real(Xp * np.exp(1j * w * tau)) + np.exp(-s * tau) * (C1 * np.cos(wd * tau) + C2 * np.sin(wd * tau))
    np.testing.assert_allclose(mo.q[0], want, atol=1e-10)
    assert mo.t[0] == 0.0


def test_every_new_switch_off_is_the_old_simulator_bit_for_bit(paper_dyn):
    eff_off = Effects(cubic_stiffness=0.0, quadratic_stiffness=0.0, stiffness_drift_per_h=0.0, stiffness_daily=0.0,
                      hysteretic_loss=0.0, sting_compliance_drift_per_h=0.0, clock_epoch=T0)
    for tech in ("forced", "free"):
        a, _ = simulate_record(paper_dyn, BR, header(tech), duration_s=0.5, omega=50.0, steady=True if tech == "forced" else False,
                               effects=eff_off, noise_V=1e-3, rng=np.random.default_rng(2))
        b, _ = simulate_record(paper_dyn, BR, header(tech), duration_s=0.5, omega=50.0, steady=True if tech == "forced" else False,
                               noise_V=1e-3, rng=np.random.default_rng(2))
        for ch in b.channels:
            np.testing.assert_array_equal(a.channels[ch], b.channels[ch])
    for plan in (stiffness_plan(), angle_plan()):
        np.testing.assert_array_equal(bench(plan, eff_off)["flexure_V"], bench(plan, Effects())["flexure_V"])
