"""Check loads against the simulator's truth: prediction intervals that cover, verdicts that detect a version off.

The check sessions are simulated from the same true constants as the calibration but with loads of their
own (other levels, beyond the calibration's range): the truth, not the fit, makes their readings.
"""

from dataclasses import replace
from datetime import datetime, timezone

import numpy as np
import pytest

from stingcal.calibration import calibrate, fit_regression
from stingcal.check_loads import CHECK_LOAD, check_model, check_session, full_scale_of
from stingcal.errors import InputDataError
from stingcal.model import Flexure
from stingcal.simulator import BenchPlan, Bridges, simulate_bench
from conftest import paper_sting

T0 = datetime(2026, 12, 1, 8, 0, tzinfo=timezone.utc)
BR = Bridges(K_b=1.2, K_f=0.007, K_s=8.0, zero_b=0.012, zero_f=-0.008, zero_s=0.02)
FL = Flexure(-938.0, dM_theta_f_dN=-0.2, dM_theta_f_dA=0.05)
ST = paper_sting()

CAL = [
    BenchPlan("beam", "B-1", T0, levels=(-5, -3, -1, 0, 1, 3, 5), repeats=2, noise_V=2e-4),
    BenchPlan("flexure_angle", "B-2", T0, levels=(-0.035, -0.02, -0.01, 0, 0.01, 0.02, 0.035), repeats=2,
              noise_V=2e-4),
    BenchPlan("flexure_stiffness", "B-3", T0, levels=(-20, -10, 0, 10, 20), second_levels=(0, 50, 100),
              third_levels=(0, 40), noise_V=2e-4),
    BenchPlan("sting", "B-4", T0, levels=(-60, -30, 0, 30, 60), second_levels=(-30, 0, 30), noise_V=2e-4,
              z_noise_ft=2e-5, theta_noise_rad=2e-5),
]
#: check loads the calibration never applied: other levels, other combinations
CHECK = [
    BenchPlan("beam", "C-1", T0, levels=(-4.2, -2.5, 2.0, 4.4, 6.0), noise_V=2e-4, purpose="check"),
    BenchPlan("flexure_angle", "C-2", T0, levels=(-0.03, -0.005, 0.015, 0.03), noise_V=2e-4, purpose="check"),
    BenchPlan("flexure_stiffness", "C-3", T0, levels=(-15, 5, 15), second_levels=(25, 75), third_levels=(20,),
              noise_V=2e-4, purpose="check"),
    BenchPlan("sting", "C-4", T0, levels=(-45, 15, 45), second_levels=(-20, 20), noise_V=2e-4, purpose="check"),
]


def _models(cs, tol=0.25):
    pts = [f for f in cs.fits]
    out = {}
    for kind, fits in cs.fits.items():
        fit = next(f for f in fits if f.response == {"beam": "beam_V", "flexure_angle": "flexure_V",
                                                      "flexure_stiffness": "applied_moment_ftlb",
                                                      "sting": "sting_V"}[kind])
        fs = full_scale_of(CHECK_LOAD[kind], None, [s.points for s in _CAL_SESSIONS if s.header.kind == kind])
        out[kind] = check_model(fit, fs, tol)
    assert pts
    return out


_CAL_SESSIONS = [simulate_bench(p, "R", BR, FL, ST, rng=np.random.default_rng(4)) for p in CAL]


def test_a_correct_calibration_passes_its_check_sessions_of_every_kind():
    cs = calibrate(_CAL_SESSIONS)
    models = _models(cs)
    rng = np.random.default_rng(2)
    for plan in CHECK:
        s = simulate_bench(plan, "R", BR, FL, ST, rng=rng)
        assert s.header.purpose == "check"
        res = check_session(models[plan.kind], s.points, plan.session_id)
        assert res.verdict == "pass", res.to_dict()
        assert len(res.points) == len(s.points)
        # the error as load: closed form for the beam (the load the reading indicates minus the one applied)
        if plan.kind == "beam":
            K_b, zero = cs.value("K_b"), cs.value("zero_b")
            want = K_b * (s.points["beam_V"] - zero) - s.points["applied_moment_ftlb"]
            assert np.allclose([p.error_load for p in res.points], want, rtol=1e-5, atol=1e-9)
            assert res.full_scale == 5.0
    d = res.to_dict()
    assert {"point", "verdict", "error_pct_fs", "z"} <= set(d["points"][0])
    assert "reading_V" in d["points"][0] and "error_load_ftlb" in d["points"][0]


def test_the_prediction_variance_is_the_versions_covariance_of_its_constants():
    """x0' Cov x0 of the beam regression equals the delta method over the calibration's own joint covariance of
    K_b and zero_b (beam_V = zero_b + M / K_b): the check uses the version's covariance, not a copy of its own."""
    cs = calibrate(_CAL_SESSIONS)
    model = _models(cs)["beam"]
    i, j = cs.names.index("K_b"), cs.names.index("zero_b")
    cov = cs.cov[np.ix_([i, j], [i, j])]
    K_b = cs.value("K_b")
    for M in (-7.0, 0.5, 4.0, 12.0):
        g = np.array([-M / K_b**2, 1.0])  # d(beam_V)/d(K_b, zero_b)
        x0 = np.array([1.0, M])
        assert x0 @ model.cov @ x0 == pytest.approx(g @ cov @ g, rel=1e-5)


def _coverage(drop: str = "") -> tuple[float, float]:
    """Coverage of the 95 % and 99.7 % intervals of beam check points on 40 simulated calibrations; three
    points in four inside the calibration's range (the reading noise dominates), one far beyond it (the
    coefficients' covariance dominates).  ``drop``: ``cov`` or ``noise`` leaves that part out (a broken
    variant, to show the bound can fail)."""
    rng = np.random.default_rng(11)
    inside = outside = n = 0
    for i in range(40):
        truth = Bridges(K_b=rng.uniform(0.5, 2.0), K_f=0.007, K_s=8.0, zero_b=rng.normal(0, 0.01))
        cal = simulate_bench(replace(CAL[0], levels=(-5, -2.5, 0, 2.5, 5), repeats=2), "R", truth, FL, ST, rng=rng)
        fit = fit_regression("beam", cal.points, "beam_V", ("const", "applied_moment_ftlb"))
        model = check_model(fit, 5.0, tolerance_pct_fs=100.0)
        if drop == "cov":
            model = replace(model, cov=0 * model.cov)
        if drop == "noise":
            model = replace(model, resid_var=0.0)
        chk = simulate_bench(BenchPlan("beam", "C", T0, levels=(-3.5, 1.5, 4.0, float(rng.choice([-60.0, 60.0]))), noise_V=2e-4,
                                       purpose="check"), "R", truth, FL, ST, rng=rng)
        res = check_session(model, chk.points, "C")
        for p in res.points:
            n += 1
            inside += p.pi95[0] <= p.reading <= p.pi95[1]
            outside += p.pi997[0] <= p.reading <= p.pi997[1]
    return inside / n, outside / n


def test_prediction_intervals_cover_and_need_both_the_covariance_and_the_reading_noise():
    c95, c997 = _coverage()
    assert 0.89 <= c95 <= 0.99 and c997 >= 0.97, (c95, c997)
    # the bound fails for a variant that leaves either part out
    for drop in ("cov", "noise"):
        b95, _ = _coverage(drop)
        assert b95 < 0.89, (drop, b95)


def test_a_constant_off_by_five_prediction_standard_errors_is_detected():
    rng = np.random.default_rng(5)
    hits = {"const": 0, "applied_moment_ftlb": 0}
    false = 0
    trials = 20
    for _ in range(trials):
        cal = simulate_bench(CAL[0], "R", BR, FL, ST, rng=rng)
        fit = fit_regression("beam", cal.points, "beam_V", ("const", "applied_moment_ftlb"))
        model = check_model(fit, 5.0)
        chk = simulate_bench(CHECK[0], "R", BR, FL, ST, rng=rng)
        false += check_session(model, chk.points).verdict != "pass"
        base = check_session(model, chk.points)
        se = np.array([p.stderr for p in base.points])
        for term in hits:
            x = np.ones(len(se)) if term == "const" else chk.points[term].to_numpy()
            delta = 5.0 / np.max(np.abs(x) / se)  # the largest shift over the points is 5 prediction stderrs
            res = check_session(model.with_coefficient(term, delta), chk.points)
            hits[term] += res.verdict in ("inconsistent", "fail")
    assert all(h >= 0.9 * trials for h in hits.values()), hits
    assert false <= 2, false


def test_a_point_beyond_the_tolerance_fails_the_session():
    fit = fit_regression("beam", _CAL_SESSIONS[0].points, "beam_V", ("const", "applied_moment_ftlb"))
    model = check_model(fit, 5.0, tolerance_pct_fs=0.25)
    chk = simulate_bench(CHECK[0], "R", BR, FL, ST, rng=np.random.default_rng(3))
    pts = chk.points.copy()
    pts.loc[2, "beam_V"] += 0.02 / BR.K_b  # 0.02 ft-lb: 0.4 % of the 5 ft-lb full scale
    res = check_session(model, pts, "C-1")
    assert res.verdict == "fail" and res.worst.point == 3 and res.points[2].verdict == "fail"
    assert res.worst.error_pct_fs == pytest.approx(0.4, abs=0.05)


def test_a_check_session_without_a_column_the_model_needs_is_refused():
    fit = fit_regression("beam", _CAL_SESSIONS[0].points.assign(direction="load"), "beam_V",
                         ("const", "applied_moment_ftlb"))
    model = replace(check_model(fit, 5.0), terms=("const", "applied_moment_ftlb", "unload"),
                    params=np.r_[fit.params, 0.0], cov=np.pad(fit.cov, ((0, 1), (0, 1))))
    chk = simulate_bench(CHECK[0], "R", BR, FL, ST, rng=np.random.default_rng(3))
    with pytest.raises(InputDataError, match="direction"):
        check_session(model, chk.points, "C-1")
