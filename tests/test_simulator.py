"""Simulator against the frequency response, eigenvalues and the effect switches' contracts."""

import math
from dataclasses import replace

import numpy as np
import pytest

from stingcal.formats import RunHeader, load_campaign
from stingcal.model import Flexure, frequency_response, modes
from stingcal.simulator import (BenchPlan, Bridges, Effects, load_spec, place_sting_mode, simulate_bench,
                                simulate_campaign, simulate_motion, simulate_record)
from conftest import fit_sine, paper_sting

BR = Bridges(K_b=1.2, K_f=0.007, K_s=8.0)


def header(t0, technique="forced", condition="vacuum", fs=2000.0):
    return RunHeader(run_id="R-1", rig_id="VKF-1B", technique=technique, condition=condition,
                     recorded_at=t0, sample_rate_hz=fs)


def test_forced_steady_state_matches_frequency_response(paper_dyn, t0):
    omega = 2 * math.pi * 7.3
    rec, mo = simulate_record(paper_dyn, BR, header(t0), duration_s=5.0, omega=omega, steady=True)
    r = frequency_response(paper_dyn, omega)
    Mb = math.radians(1.0) / abs(r.theta_f)
    t = mo.t
    for got, want in [(mo.q[0], r.theta_f), (mo.q[1], r.theta_s), (mo.q[2], r.w), (mo.M_s, r.M_s)]:
        assert fit_sine(t, got, omega) == pytest.approx(want * Mb, rel=1e-6)
    # the recorded volts are the physical signals over the bridge constants
    assert fit_sine(t, rec.channels["beam_V"], omega) == pytest.approx(Mb / BR.K_b, rel=1e-9)
    assert fit_sine(t, rec.channels["sting_V"], omega) == pytest.approx(r.M_s * Mb / BR.K_s, rel=1e-6)


def test_forced_start_transient_present_unless_steady(paper_dyn, t0):
    omega = 2 * math.pi * 7.3
    _, mo = simulate_record(paper_dyn, BR, header(t0), duration_s=1.0, omega=omega, steady=False)
    r = frequency_response(paper_dyn, omega)
    Mb = math.radians(1.0) / abs(r.theta_f)
    steady = np.real(r.theta_f * Mb * np.exp(1j * omega * mo.t))
    assert mo.q[0][0] == 0.0  # starts at rest
    assert np.max(np.abs(mo.q[0] - steady)) > 0.3 * math.radians(1.0)


def test_free_record_envelope_matches_model_eigenvalue(paper_dyn, t0):
    rigid = paper_dyn.with_(sting=None)
    (mode,) = modes(rigid)
    _, mo = simulate_record(rigid, BR, header(t0, "free"), duration_s=8.0, amplitude_rad=0.03)
    th = mo.q[0]
    # peaks of a damped cosine from rest: envelope ~ exp(sigma t)
    idx = np.where((th[1:-1] > th[:-2]) & (th[1:-1] >= th[2:]))[0] + 1
    slope = np.polyfit(mo.t[idx], np.log(th[idx]), 1)[0]
    assert slope == pytest.approx(mode.eigenvalue.real, rel=2e-3)


def test_free_record_excites_sting_mode_and_starts_from_rest(paper_dyn, t0):
    _, mo = simulate_record(paper_dyn, BR, header(t0, "free"), duration_s=2.0, amplitude_rad=0.03)
    assert mo.q[0][0] == 0.03 and mo.q[1][0] == 0.0 and mo.q[2][0] == 0.0
    sting_mode = [m for m in modes(paper_dyn) if m.kind == "sting"][0]
    spec = np.abs(np.fft.rfft(mo.q[1] * np.hanning(len(mo.t))))
    f = np.fft.rfftfreq(len(mo.t), mo.t[1] - mo.t[0]) * 2 * math.pi
    near = spec[np.abs(f - sting_mode.omega_n) < 5].max()
    background = np.median(spec)
    assert near > 100 * background


def test_exact_discretisation_is_step_independent(paper_dyn):
    omega = 2 * math.pi * 7.0
    fine = simulate_motion(paper_dyn, np.arange(0, 1.0, 1 / 8000), "forced", omega=omega, Mb_bar=10.0)
    coarse = simulate_motion(paper_dyn, np.arange(0, 1.0, 1 / 500), "forced", omega=omega, Mb_bar=10.0)
    np.testing.assert_allclose(coarse.q, fine.q[:, ::16], rtol=0, atol=1e-12)


def _record(dyn, t0, effects=None, technique="forced"):
    rec, _ = simulate_record(dyn, BR, header(t0, technique), duration_s=2.0, omega=2 * math.pi * 7.0,
                             steady=True, effects=effects)
    return rec


def test_channel_delay_shifts_only_its_channel(paper_dyn, t0):
    tau = 4e-4
    base = _record(paper_dyn, t0)
    lag = _record(paper_dyn, t0, Effects(channel_delay_s={"beam_V": tau}))
    omega = 2 * math.pi * 7.0
    np.testing.assert_array_equal(base.channels["flexure_V"], lag.channels["flexure_V"])
    np.testing.assert_array_equal(base.channels["sting_V"], lag.channels["sting_V"])
    ratio = fit_sine(base.t_s, lag.channels["beam_V"], omega) / fit_sine(base.t_s, base.channels["beam_V"], omega)
    assert abs(ratio) == pytest.approx(1.0, rel=1e-9)
    assert np.angle(ratio) == pytest.approx(-omega * tau, rel=1e-6)


def test_crosstalk_adds_only_to_target(paper_dyn, t0):
    base = _record(paper_dyn, t0)
    xt = _record(paper_dyn, t0, Effects(crosstalk={"sting_V": {"beam_V": 0.02}}))
    np.testing.assert_array_equal(base.channels["flexure_V"], xt.channels["flexure_V"])
    np.testing.assert_array_equal(base.channels["beam_V"], xt.channels["beam_V"])
    np.testing.assert_allclose(xt.channels["sting_V"] - base.channels["sting_V"], 0.02 * base.channels["beam_V"],
                               atol=1e-12)


def test_bridge_nonlinearity_is_quadratic_in_its_channel(paper_dyn, t0):
    base = _record(paper_dyn, t0)
    nl = _record(paper_dyn, t0, Effects(bridge_nonlinearity_per_V={"flexure_V": 0.01}))
    v = base.channels["flexure_V"]
    np.testing.assert_allclose(nl.channels["flexure_V"], v + 0.01 * v**2, atol=1e-12)
    np.testing.assert_array_equal(base.channels["beam_V"], nl.channels["beam_V"])


def test_zero_drift_is_linear_in_time(paper_dyn, t0):
    base = _record(paper_dyn, t0)
    dr = _record(paper_dyn, t0, Effects(zero_drift_V_per_s={"beam_V": 1e-3}))
    np.testing.assert_allclose(dr.channels["beam_V"] - base.channels["beam_V"], 1e-3 * base.t_s, atol=1e-12)
    np.testing.assert_array_equal(base.channels["flexure_V"], dr.channels["flexure_V"])


def _coulomb_release(t, theta_0, omega, delta):
    """Exact release of an undamped oscillator with dry friction: half-cycles of frequency ``omega`` about
    ``+-delta = M_c / k``, each ending ``2 delta`` closer to zero (until the motion sticks)."""
    out = np.empty_like(t)
    half, a, centre = math.pi / omega, theta_0, delta
    for j in range(int(t[-1] / half) + 2):
        sel = (t >= j * half) & (t < (j + 1) * half)
        out[sel] = centre + (a - centre) * np.cos(omega * (t[sel] - j * half))
        a, centre = 2 * centre - a, -centre
        if abs(a) <= delta:
            out[t >= (j + 1) * half] = a
            break
    return out


def test_coulomb_friction_release_matches_the_closed_form(paper_dyn, t0):
    """Every reversal is integrated to second order: with the default substeps the history stays within
    2e-6 of the release angle of the exact piecewise solution over 27 cycles (holding the moment of each
    substep's start left 3e-4: an impulse error of order M_c h at each reversal)."""
    k, Mc, theta_0 = 938.0, 0.05, 0.03
    rigid = paper_dyn.with_(sting=None, flexure=Flexure(-k, 0.0))
    t = np.arange(6000) / 2000.0
    mo = simulate_motion(rigid, t, "free", theta_0=theta_0, effects=Effects(coulomb_friction_ftlb=Mc))
    exact = _coulomb_release(t, theta_0, math.sqrt(k / rigid.body.I_y), Mc / k)
    assert np.max(np.abs(mo.q[0] - exact)) < 2e-6 * theta_0


def test_strong_velocity_squared_damping_stays_stable_on_a_stiff_sting(t0):
    """A blind case's rig released with c_2 = 0.011 ft-lb-s^2/rad^2: held at each substep's start the
    damping moment went unstable in the stiff sting mode within 30 ms (a record of NaN); taken
    implicit in the step's end rate, the release decays."""
    from stingcal.concealed import case_spec
    from stingcal.simulator import run_dynamics, spec_from_dict

    raw = case_spec("amplitude_damping", 0.011379649190495802, 8019224)
    spec = spec_from_dict(raw)
    run = next(r for r in raw["runs"] if r["technique"] == "free" and r["amplitude_deg"] == 2.0)
    dyn, h = run_dynamics(spec, run)
    _, mo = simulate_record(dyn, spec.bridges, h, duration_s=2.0, amplitude_rad=math.radians(2.0),
                            effects=spec.effects)
    th = mo.q[0]
    assert np.all(np.isfinite(th))
    env = np.array([np.abs(th[i:i + 200]).max() for i in range(0, len(th), 200)])
    assert env[0] <= math.radians(2.0) * 1.001 and env[-1] < env[0]


def test_quadratic_damping_beside_a_sting_mode_above_the_substeps_stays_bounded():
    """A sting rotation mode at 4.4 kHz (tip inertia 1.2e-4 slug-ft^2) on a 1 kHz free record: with 8 substeps a
    substep is half its period, the flexure rate's response to a held moment turns negative and the implicit
    velocity-squared damping fed the motion (the record overflowed to inf). The substeps are refined until that
    response is positive; truth: the same record sampled at 8 kHz (8 substeps resolve the mode there), to 0.5 %
    of the release angle at every common sample (measured 0.32 %)."""
    from stingcal.model import Body, RigDynamics, Sting
    from conftest import PAPER_I_Y

    EI = 29e6 * 144 * math.pi * (1.5 / 12) ** 4 / 64
    dyn = RigDynamics(body=Body(I_y=PAPER_I_Y, m=0.6, x_cg=0.233 / 0.6), flexure=Flexure(-938.0, -0.04),
                      sting=Sting.cantilever(2.4, EI, m_t=0.30, J_t=1.2e-4, d=0.5))
    assert max(m.omega_n for m in modes(dyn)) / (2 * math.pi) > 4000.0
    eff = Effects(quadratic_damping=0.02)
    coarse = simulate_motion(dyn, np.arange(0, 2.0, 1e-3), "free", theta_0=0.05, effects=eff)
    fine = simulate_motion(dyn, np.arange(0, 2.0, 1.25e-4), "free", theta_0=0.05, effects=eff)
    assert np.all(np.isfinite(coarse.q))
    assert np.max(np.abs(coarse.q[0] - fine.q[0][::8])) < 0.005 * 0.05


def test_quadratic_damping_decays_faster_at_large_amplitude(paper_dyn, t0):
    rigid = paper_dyn.with_(sting=None, flexure=Flexure(-938.0, 0.0))
    _, mo = simulate_record(rigid, BR, header(t0, "free"), duration_s=4.0, amplitude_rad=0.05,
                            effects=Effects(quadratic_damping=0.02))
    th = mo.q[0]
    idx = np.where((th[1:-1] > th[:-2]) & (th[1:-1] >= th[2:]))[0] + 1
    logdec = -np.diff(np.log(th[idx]))
    # equivalent viscous damping of -c2|x'|x' is 8 c2 omega A / (3 pi): log decrement 8 c2 A / (3 I_y)
    expected = 8 * 0.02 * th[idx][:-1] / (3 * rigid.body.I_y)
    np.testing.assert_allclose(logdec, expected, rtol=0.03)
    assert logdec[0] > logdec[-1]


def test_load_dependent_stiffness_and_gravity_shift_frequency(paper_dyn):
    rigid = paper_dyn.with_(sting=None)
    f0 = modes(rigid)[0].omega_n
    loaded = rigid.with_(flexure=replace(rigid.flexure, dM_theta_f_dN=-0.2), normal_load=100.0)
    assert modes(loaded)[0].omega_n == pytest.approx(math.sqrt((938 + 20) / rigid.body.I_y), rel=1e-6)
    hung = rigid.with_(body=replace(rigid.body, z_cg=0.05))
    k = 938 + 0.6 * 32.174 * 0.05
    assert modes(hung)[0].omega_n == pytest.approx(math.sqrt(k / rigid.body.I_y), rel=1e-6)
    assert f0 == pytest.approx(math.sqrt(938 / rigid.body.I_y), rel=1e-6)


def test_place_sting_mode_puts_it_where_asked(paper_dyn):
    near = place_sting_mode(paper_dyn, 1.2)
    # independent: the locked-flexure sting frequency from the 2x2 problem written out here
    bd, st = near.body, near.sting
    M = np.array([[bd.I_y + st.J_t, bd.m * bd.x_cg], [bd.m * bd.x_cg, bd.m + st.m_t]])
    Kl = np.linalg.inv(st.G)[::-1, ::-1]  # [theta_s, w] order
    lowest = math.sqrt(min(np.linalg.eigvals(np.linalg.solve(M, Kl)).real))
    assert lowest == pytest.approx(1.2 * paper_dyn.omega_nf, rel=1e-9)
    # near the sting mode the sting phase is far from 0 or 180 deg
    eps = frequency_response(near.with_(sting=replace(near.sting, beta=5e-4)), 0.95 * near.omega_nf)
    gamma = math.degrees(np.angle(eps.theta_s / eps.theta_f))
    assert 2.0 < abs(gamma) % 180 < 178.0


def test_bench_sessions_follow_the_true_constants(t0):
    st = paper_sting()
    fl = Flexure(-938.0, dM_theta_f_dN=-0.2, dM_theta_f_dA=0.05)
    br = Bridges(K_b=1.2, K_f=0.007, K_s=8.0, zero_b=0.01, zero_f=-0.02, zero_s=0.03)
    rng = np.random.default_rng(1)
    beam = simulate_bench(BenchPlan("beam", "B1", t0, levels=(-5, 0, 5), noise_V=0.0), "X", br, fl, st, rng=rng)
    np.testing.assert_allclose(beam.points["beam_V"], beam.points["applied_moment_ftlb"] / 1.2 + 0.01)
    fs = simulate_bench(BenchPlan("flexure_stiffness", "B2", t0, levels=(-10, 10), second_levels=(0, 100),
                                  third_levels=(0, 40), noise_V=0.0), "X", br, fl, st, rng=rng)
    p = fs.points
    theta = 0.007 * (p["flexure_V"] + 0.02)
    np.testing.assert_allclose(-p["applied_moment_ftlb"] / theta,
                               -938 - 0.2 * p["normal_load_lb"] + 0.05 * p["axial_load_lb"], rtol=1e-12)
    sting = simulate_bench(BenchPlan("sting", "B3", t0, levels=(-30, 30), second_levels=(-10, 10), noise_V=0.0,
                                     z_noise_ft=0.0, theta_noise_rad=0.0), "X", br, fl, st, rng=rng)
    p = sting.points
    np.testing.assert_allclose(8.0 * (p["sting_V"] - 0.03), p["pivot_moment_ftlb"] + 0.5 * p["pivot_force_lb"])
    np.testing.assert_allclose(p["z_ft"], st.dz_dF * p["pivot_force_lb"] + st.dz_dM * p["pivot_moment_ftlb"])


def test_bench_hysteresis_only_on_unloading_and_drift_with_time(t0):
    br = Bridges(1.2, 0.007, 8.0)
    plan = BenchPlan("beam", "B1", t0, levels=(0, 2, 4), unload=True, noise_V=0.0, read_interval_s=10.0)
    base = simulate_bench(plan, "X", br, Flexure(-938.0), None).points
    hyst = simulate_bench(plan, "X", br, Flexure(-938.0), None, Effects(hysteresis_V={"beam_V": 0.01})).points
    diff = hyst["beam_V"] - base["beam_V"]
    np.testing.assert_allclose(diff, np.where(base["direction"] == "unload", 0.01, 0.0), atol=1e-15)
    drift = simulate_bench(plan, "X", br, Flexure(-938.0), None, Effects(zero_drift_V_per_s={"beam_V": 1e-5})).points
    np.testing.assert_allclose(drift["beam_V"] - base["beam_V"], 1e-5 * base["time_s"], atol=1e-15)


def test_adc_quantisation_and_noise(paper_dyn, t0):
    rec, _ = simulate_record(paper_dyn, BR, header(t0), duration_s=1.0, omega=40.0, steady=True, noise_V=1e-3,
                             adc_bits=16, adc_range_V=10.0, rng=np.random.default_rng(3))
    lsb = 20.0 / 2**16
    v = rec.channels["flexure_V"]
    np.testing.assert_allclose(v / lsb, np.round(v / lsb), atol=1e-6)


def test_campaign_is_reproducible_from_spec_and_seed(tmp_path):
    spec = load_spec("sample_loads/paper_rig.toml")
    spec.runs = spec.runs[:2]
    a = simulate_campaign(spec, tmp_path / "a")
    b = simulate_campaign(spec, tmp_path / "b")
    c = simulate_campaign(spec, tmp_path / "c", seed=spec.seed + 1)
    for f in ["bench/B-0004.csv", "runs/R-0001.csv", "runs/R-0002.json", "rig.json"]:
        assert (a / f).read_bytes() == (b / f).read_bytes()
    assert (a / "runs/R-0001.csv").read_bytes() != (c / "runs/R-0001.csv").read_bytes()
    load_campaign(a)  # and the written campaign reads back clean


def test_shipped_sample_is_what_its_spec_generates(tmp_path):
    """sample_loads/paper_rig must be regenerated when the spec or the simulator changes."""
    spec = load_spec("sample_loads/paper_rig.toml")
    new = simulate_campaign(spec, tmp_path / "s")
    for f in sorted(p.relative_to(new) for p in new.rglob("*") if p.is_file()):
        assert (new / f).read_bytes() == (Path("sample_loads/paper_rig") / f).read_bytes(), f


from pathlib import Path  # noqa: E402


def test_hidden_unbalance_and_pendulum_change_the_dynamics_not_the_headers(tmp_path):
    import copy
    import tomllib

    from stingcal.simulator import run_dynamics, spec_from_dict

    raw = tomllib.loads(Path("sample_loads/paper_rig.toml").read_text())
    raw["runs"] = raw["runs"][:1]
    hidden = copy.deepcopy(raw)
    hidden["truth"]["hidden"] = {"x_cg_offset_ft": 0.05, "z_cg_ft": 0.02}
    plain, conc = spec_from_dict(raw), spec_from_dict(hidden)
    d0, h0 = run_dynamics(plain, raw["runs"][0])
    d1, h1 = run_dynamics(conc, hidden["runs"][0])
    assert d1.body.x_cg == pytest.approx(d0.body.x_cg + 0.05) and d1.body.z_cg == pytest.approx(0.02)
    assert h0 == h1  # nothing in the header hints at it
    a = simulate_campaign(plain, tmp_path / "a")
    b = simulate_campaign(conc, tmp_path / "b")
    assert (a / "rig.json").read_bytes() == (b / "rig.json").read_bytes()
    assert (a / "runs/R-0001.json").read_bytes() == (b / "runs/R-0001.json").read_bytes()


def test_steady_forced_record_with_dry_friction_starts_on_its_periodic_orbit():
    """'steady' with Coulomb friction is what the rig gives after running long enough for every transient
    to die: the record matches the last 2 s of a 30 s run started from rest to 1e-5 of the amplitude
    (the describing-function start was 1e-3 off: it rings the model mode and misses the sting's
    response to the friction's harmonics)."""
    import math

    from stingcal.model import Body, Flexure, RigDynamics, Sting
    from stingcal.simulator import Effects, simulate_motion

    EI = 29e6 * 144 * math.pi * (1.5 / 12) ** 4 / 64
    dyn = RigDynamics(Body(0.3, 0.6, 0.3), Flexure(-938.0, -0.4),  # damped: the start transient dies in 30 s
                      Sting.cantilever(2.4, EI, m_t=0.3, J_t=0.01, beta=0.0, d=0.5))
    t = np.arange(30000) / 1000.0
    w = 1.1 * math.sqrt(938 / 0.3)
    eff = Effects(coulomb_friction_ftlb=0.03)
    long = simulate_motion(dyn, t, "forced", omega=w, Mb_bar=2.0, steady=False, effects=eff).q[0][-2000:]
    steady = simulate_motion(dyn, t[-2000:], "forced", omega=w, Mb_bar=2.0, steady=True, effects=eff).q[0]
    assert np.max(np.abs(steady - long)) < 1e-5 * np.max(np.abs(long))
