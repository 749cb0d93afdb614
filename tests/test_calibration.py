"""Bench calibration against known constants, closed forms and design defects."""

from dataclasses import replace
from datetime import datetime, timezone

import numpy as np
import pandas as pd
import pytest

from stingcal.calibration import calibrate, check_design, compare_models, fit_regression
from stingcal.errors import InputDataError, RankDeficientError
from stingcal.model import Flexure
from stingcal.simulator import BenchPlan, Bridges, Effects, simulate_bench
from conftest import P68, covers, paper_sting

T0 = datetime(2026, 12, 1, 8, 0, tzinfo=timezone.utc)
BR = Bridges(K_b=1.2, K_f=0.007, K_s=8.0, zero_b=0.012, zero_f=-0.008, zero_s=0.02)
FL = Flexure(-938.0, dM_theta_f_dN=-0.2, dM_theta_f_dA=0.05)
ST = paper_sting()
TRUE = {"K_b": 1.2, "zero_b": 0.012, "K_f": 0.007, "zero_f": -0.008, "M_theta_f": -938.0, "dM_theta_f_dN": -0.2,
        "dM_theta_f_dA": 0.05, "K_s": 8.0, "d": 0.5, "zero_s": 0.02, "dz_dF": ST.dz_dF, "dz_dM": ST.dz_dM,
        "dtheta_s_dF": ST.dtheta_s_dF, "dtheta_s_dM": ST.dtheta_s_dM}

PLANS = [
    BenchPlan("beam", "B-1", T0, levels=(-5, -3, -1, 0, 1, 3, 5), repeats=2, noise_V=2e-4),
    BenchPlan("flexure_angle", "B-2", T0, levels=(-0.035, -0.02, -0.01, 0, 0.01, 0.02, 0.035), repeats=2, noise_V=2e-4),
    BenchPlan("flexure_stiffness", "B-3", T0, levels=(-20, -10, 0, 10, 20), second_levels=(0, 50, 100),
              third_levels=(0, 40), noise_V=2e-4),
    BenchPlan("sting", "B-4", T0, levels=(-60, -30, 0, 30, 60), second_levels=(-30, 0, 30), noise_V=2e-4,
              z_noise_ft=2e-5, theta_noise_rad=2e-5),
]


def sessions(rng, effects=None, plans=PLANS):
    return [simulate_bench(p, "VKF-1B", BR, FL, ST, effects, rng) for p in plans]


def test_noise_free_bench_recovers_constants_exactly():
    plans = [replace(p, noise_V=0.0, z_noise_ft=0.0, theta_noise_rad=0.0) for p in PLANS]
    cs = calibrate(sessions(np.random.default_rng(0), plans=plans))
    for name, true in TRUE.items():
        assert cs.estimate(name).value == pytest.approx(true, rel=1e-9, abs=1e-12), name


def test_delta_method_matches_closed_form_for_K_b():
    cs = calibrate(sessions(np.random.default_rng(1))[:1])
    fit = cs.fits["beam"][0]
    slope, se_slope = fit.param("applied_moment_ftlb"), fit.stderr[fit.terms.index("applied_moment_ftlb")]
    K_b = cs.estimate("K_b")
    assert K_b.value == pytest.approx(1 / slope, rel=1e-12)
    assert K_b.stderr == pytest.approx(se_slope / slope**2, rel=1e-6)  # d(1/b) = -db / b^2


@pytest.mark.slow
def test_95_percent_intervals_cover_true_constants():
    """200 simulated bench campaigns: each constant's 95 % interval covers the truth at a binomially plausible rate."""
    rng = np.random.default_rng(20261214)
    n = 200
    hits, hits68 = dict.fromkeys(TRUE, 0), dict.fromkeys(TRUE, 0)
    recip = 0
    for _ in range(n):
        cs = calibrate(sessions(rng))
        for name, true in TRUE.items():
            est = cs.estimate(name)
            lo, hi = est.ci95
            hits[name] += lo <= true <= hi
            hits68[name] += abs(est.value - true) <= est.stderr
        recip += cs.reciprocity.ci95[0] <= 0.0 <= cs.reciprocity.ci95[1]
    # 3 sigma each side; the one-standard-error intervals (68 %) bound the error bars from above too
    for name in hits:
        assert covers(hits[name], n, 0.95) and covers(hits68[name], n, P68), (name, hits[name], hits68[name])
    assert covers(recip, n, 0.95)


def test_reciprocity_check_flags_a_sign_error():
    ss = sessions(np.random.default_rng(2))
    sting = ss[3]
    sting.points["theta_s_rad"] *= -1  # inclinometer mounted backwards
    cs = calibrate(ss)
    assert not (cs.reciprocity.ci95[0] <= 0 <= cs.reciprocity.ci95[1])
    assert any("reciprocity check fails" in w for w in cs.warnings)


def test_outlier_is_flagged_by_point_number():
    s = sessions(np.random.default_rng(3))[0]
    s.points.loc[5, "beam_V"] += 0.01  # a misread point (50 sigma)
    fit = calibrate([s]).fits["beam"][0]
    assert fit.diagnostics.outliers == [int(s.points.loc[5, "point"])]
    assert int(s.points.loc[5, "point"]) in fit.diagnostics.influential


def test_reset_and_f_test_find_bridge_nonlinearity():
    s = sessions(np.random.default_rng(4), Effects(bridge_nonlinearity_per_V={"beam_V": 2e-3}))[0]
    fit = calibrate([s]).fits["beam"][0]
    assert fit.diagnostics.reset_p < 1e-3
    F, p = compare_models("beam", s.points, "beam_V", ("const", "applied_moment_ftlb"),
                          ("const", "applied_moment_ftlb", "applied_moment_ftlb^2"))
    assert p < 1e-6
    clean = sessions(np.random.default_rng(4))[0]
    assert calibrate([clean]).fits["beam"][0].diagnostics.reset_p > 1e-3


def test_load_unload_term_finds_hysteresis():
    plan = replace(PLANS[0], unload=True)
    s = simulate_bench(plan, "X", BR, FL, ST, Effects(hysteresis_V={"beam_V": 2e-3}), np.random.default_rng(5))
    F, p = compare_models("beam", s.points, "beam_V", ("const", "applied_moment_ftlb"),
                          ("const", "applied_moment_ftlb", "unload"))
    assert p < 1e-6
    fit = fit_regression("beam", s.points, "beam_V", ("const", "applied_moment_ftlb", "unload"))
    assert fit.param("unload") == pytest.approx(2e-3, abs=4 * fit.stderr[2])


def test_vif_reported_for_multi_input_design():
    fit = calibrate(sessions(np.random.default_rng(6))[:3]).fits["flexure_stiffness"][0]
    assert set(fit.diagnostics.vif) == {"flexure_V", "normal_load_lb*flexure_V", "axial_load_lb*flexure_V",
                                        "normal_load_lb", "axial_load_lb"}
    # the variance inflation of each term, from its own regression on the others (centred: the design has a
    # constant), and what it means: the term's variance is s^2 VIF over its spread about its mean
    X = np.asarray(fit.result.model.exog)
    for j, t in enumerate(fit.terms):
        if t == "const":
            continue
        others = np.delete(X, j, axis=1)
        resid = X[:, j] - others @ np.linalg.lstsq(others, X[:, j], rcond=None)[0]
        spread = float(np.sum((X[:, j] - X[:, j].mean()) ** 2))
        assert fit.diagnostics.vif[t] == pytest.approx(spread / float(resid @ resid), rel=1e-9), t
        assert fit.stderr[j] ** 2 == pytest.approx(fit.resid_std**2 * fit.diagnostics.vif[t] / spread, rel=1e-9), t


# ----------------------------------------------------------------- design defects
def test_too_few_points():
    s = simulate_bench(replace(PLANS[0], levels=(0.0, 5.0), repeats=1), "X", BR, FL, ST, rng=np.random.default_rng(0))
    with pytest.raises(RankDeficientError, match="2 points for 2 terms"):
        calibrate([s])


def test_load_that_never_varies_names_constant_and_load():
    plan = replace(PLANS[2], second_levels=(50.0,))
    ss = [simulate_bench(p, "X", BR, FL, ST, rng=np.random.default_rng(0)) for p in (PLANS[1], plan)]
    with pytest.raises(RankDeficientError, match=r"cannot identify dM_theta_f_dN.*normal_load_lb never varies "
                                                 r"\(all 50\); vary the normal load"):
        calibrate(ss)


def test_collinear_loads_name_the_constant():
    s = simulate_bench(PLANS[2], "X", BR, FL, ST, rng=np.random.default_rng(0))
    s.points["axial_load_lb"] = 0.4 * s.points["normal_load_lb"]  # loads always applied together
    ss = [simulate_bench(PLANS[1], "X", BR, FL, ST, rng=np.random.default_rng(0)), s]
    with pytest.raises(RankDeficientError, match=r"cannot identify dM_theta_f_dA.*collinear"):
        calibrate(ss)


def test_one_sign_only_is_a_warning():
    s = simulate_bench(replace(PLANS[0], levels=(0.0, 1.0, 2.0, 3.0, 4.0)), "X", BR, FL, ST,
                       rng=np.random.default_rng(0))
    cs = calibrate([s])
    assert any("applied_moment_ftlb takes one sign only" in w for w in cs.warnings)


def test_missing_term_column_names_it():
    s = simulate_bench(PLANS[0], "X", BR, FL, ST, rng=np.random.default_rng(0))
    with pytest.raises(InputDataError, match=r"column 'time_s'.*term 'time_s'"):
        fit_regression("beam", s.points.drop(columns=["time_s"]), "beam_V", ("const", "applied_moment_ftlb", "time_s"))


def test_non_finite_value_names_point_and_column():
    s = simulate_bench(PLANS[0], "X", BR, FL, ST, rng=np.random.default_rng(0))
    s.points.loc[2, "applied_moment_ftlb"] = np.nan
    with pytest.raises(InputDataError, match=r"point 3, column 'applied_moment_ftlb'.*not finite"):
        calibrate([s])


def test_flexure_stiffness_needs_flexure_angle():
    s = simulate_bench(PLANS[2], "X", BR, FL, ST, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="flexure_angle session"):
        calibrate([s])


def test_check_design_weak_levels_warning():
    df = pd.DataFrame({"point": range(1, 7), "applied_moment_ftlb": [-5, 5, -5, 5, -5, 5], "beam_V": [0.0] * 6})
    warns = check_design("beam", df, ("const", "applied_moment_ftlb"))
    assert any("only 2 levels" in w for w in warns)


def test_drift_term_confounded_with_load_order_is_refused():
    """Loads taken in a fixed order: a drift-with-time term cannot be told from the load terms."""
    ss = sessions(np.random.default_rng(7))[1:3]
    from stingcal.calibration import extend_models
    with pytest.raises(RankDeficientError, match=r"cannot separate .*almost a linear combination.*randomised"):
        calibrate(ss, extend_models({"flexure_stiffness": ["time_s"]}))


def test_each_constant_names_the_regressions_it_comes_from_and_the_stored_version_keeps_them():
    # the intervals' effective dof counts one regression's constants as one source (numerics.effective_dof):
    # which session measures what is the bench procedure's (physics.md: the beam session gives K_b, the
    # flexure-angle session K_f, the stiffness session M_theta_f in volts, hence with K_f; the dial gage and
    # inclinometer the deflection constants)
    from stingcal.store.versions import calibration_constants

    cs = calibrate(sessions(np.random.default_rng(3)))
    want = {"K_b": ("beam:beam_V",), "K_f": ("flexure_angle:flexure_V",), "K_s": ("sting:sting_V",),
            "dz_dF": ("sting:z_ft",), "dtheta_s_dM": ("sting:theta_s_rad",),
            "M_theta_f": ("flexure_stiffness:applied_moment_ftlb", "flexure_angle:flexure_V")}
    for name, regs in want.items():
        assert cs.estimate(name).regressions == regs, name
    d = cs.to_dict()["constants"]

    class Version:  # what the store keeps of a calibration version: its constants' JSON and covariance
        constants = d
        covariance = {"names": list(cs.names), "matrix": cs.cov.tolist()}
        terms = None

    c = calibration_constants(Version())
    assert c.regressions["dz_dF"] == ("sting:z_ft",) and c.regressions["M_theta_f"] == want["M_theta_f"]
