"""Bench and wind plans (stingcal.plan) against closed forms and the simulator."""

from __future__ import annotations

import math
from datetime import datetime, timezone

import numpy as np
import pytest

from stingcal.calibration import calibrate
from stingcal.errors import InputDataError
from stingcal.formats import read_bench, write_bench
from stingcal.model import Flexure
from stingcal.plan.bench import plan_bench, points_by_kind, simulate_plan, template_sessions
from stingcal.plan.design import check_full_scale
from stingcal.plan.target import Target, constant_target
from stingcal.plan.wind import plan_wind
from stingcal.simulator.bench import BenchPlan, simulate_bench
from stingcal.simulator.records import Bridges

T0 = datetime(2026, 12, 1, 8, 0, tzinfo=timezone.utc)
TRUE = Bridges(K_b=1.2, K_f=0.007, K_s=8.0, zero_b=0.01, zero_f=-0.008)
NOISE_V = 2e-3


def beam_sessions(levels=(-5.0, -2.5, 0.0, 2.5, 5.0), seed=3):
    plan = BenchPlan(kind="beam", session_id="B-1", started_at=T0, levels=levels, noise_V=NOISE_V)
    return [simulate_bench(plan, "R1", TRUE, Flexure(M_theta_f=-900.0), None, rng=np.random.default_rng(seed))]


def test_d_optimal_line_fit_takes_the_end_points_and_matches_the_closed_form():
    sessions = beam_sessions()
    cs = calibrate(sessions)
    plan = plan_bench(cs, sessions, constant_target(cs, "K_b"), 4, criterion="D")
    loads = sorted(p["applied_moment_ftlb"] for p in plan.points)
    assert loads == [-5.0, -5.0, 5.0, 5.0]  # D-optimal for a line: half at each end of the range
    # closed form: var(slope) = s^2 / Sxx, K_b = 1 / slope (delta method: var K_b = var(slope) / slope^4)
    fit = cs.fits["beam"][0]
    x = np.concatenate([sessions[0].points["applied_moment_ftlb"].to_numpy(), loads])
    sxx = float(((x - x.mean()) ** 2).sum())
    slope = fit.param("applied_moment_ftlb")
    assert plan.stderr_after_predicted == pytest.approx(fit.resid_std / math.sqrt(sxx) / slope**2, rel=1e-6)
    x0 = sessions[0].points["applied_moment_ftlb"].to_numpy()
    assert plan.stderr_before == pytest.approx(
        fit.resid_std / math.sqrt(float(((x0 - x0.mean()) ** 2).sum())) / slope**2, rel=1e-6)


def test_a_optimal_plan_for_the_zero_goes_to_the_middle_of_an_asymmetric_design():
    # a zero (intercept) is best known near x = 0 once the slope is well known: far from the end points
    sessions = beam_sessions(levels=(0.0, 1.0, 2.0, 3.0, 4.0, 5.0))
    cs = calibrate(sessions)
    plan = plan_bench(cs, sessions, constant_target(cs, "zero_b"), 3)
    assert all(p["applied_moment_ftlb"] <= 1.25 for p in plan.points)
    assert plan.stderr_after_predicted < plan.stderr_before


def test_simulated_plan_scatter_is_within_the_stated_bound_of_the_prediction():
    sessions = beam_sessions()
    cs = calibrate(sessions)
    tg = constant_target(cs, "K_b")
    plan = plan_bench(cs, sessions, tg, 6)
    sim = simulate_plan(cs, sessions, tg, points_by_kind(plan.points), repeats=200, seed=7)
    # 200 repeats: the scatter's own relative uncertainty is 1/sqrt(2 * 199) = 5 %; 4 of those is 20 %
    assert sim["realised_rel_uncertainty"] == pytest.approx(1 / math.sqrt(398))
    assert abs(sim["stderr_after_realised"] / plan.stderr_after_predicted - 1) < 4 * sim["realised_rel_uncertainty"]


def test_simulation_on_the_truth_scatters_like_the_true_noise():
    """Independent of the fit's own residual estimate: simulating on the true rig with the true noise gives the
    closed-form standard error of 1/slope with the true sigma."""
    sessions = beam_sessions()
    cs = calibrate(sessions)
    tg = constant_target(cs, "K_b")
    plan = plan_bench(cs, sessions, tg, 4, criterion="D")
    sim = simulate_plan(cs, sessions, tg, points_by_kind(plan.points), repeats=200, seed=11,
                        truth=(TRUE, Flexure(M_theta_f=-900.0), None), noise={"beam": {"noise_V": NOISE_V}})
    x = np.concatenate([sessions[0].points["applied_moment_ftlb"].to_numpy(), [-5.0, -5.0, 5.0, 5.0]])
    exact = NOISE_V / math.sqrt(float(((x - x.mean()) ** 2).sum())) * TRUE.K_b**2
    assert abs(sim["stderr_after_realised"] / exact - 1) < 4 * sim["realised_rel_uncertainty"]


def test_loads_beyond_full_scale_are_refused_naming_the_column_the_load_and_the_limit():
    sessions = beam_sessions()
    cs = calibrate(sessions)
    with pytest.raises(InputDataError, match=r"applied_moment_ftlb.*load 9 is beyond the rig's full scale 8"):
        plan_bench(cs, sessions, constant_target(cs, "K_b"), 2, full_scale={"applied_moment_ftlb": 8.0},
                   limits={"applied_moment_ftlb": 9.0})
    with pytest.raises(InputDataError, match=r"load 9 is beyond 5, the largest load the calibration"):
        plan_bench(cs, sessions, constant_target(cs, "K_b"), 2, limits={"applied_moment_ftlb": 9.0})
    import pandas as pd
    with pytest.raises(InputDataError, match=r"column 'applied_moment_ftlb'.*load -12 is beyond .* full scale 10"):
        check_full_scale("beam", pd.DataFrame({"applied_moment_ftlb": [3.0, -12.0]}), {"applied_moment_ftlb": 10.0})
    # with a policy full scale beyond the sessions' loads, the plan uses it (and never more)
    plan = plan_bench(cs, sessions, constant_target(cs, "K_b"), 4, full_scale={"applied_moment_ftlb": 8.0})
    assert sorted(abs(p["applied_moment_ftlb"]) for p in plan.points) == [8.0] * 4


def test_the_planned_session_is_a_template_that_read_bench_refuses_until_filled(tmp_path):
    sessions = beam_sessions()
    cs = calibrate(sessions)
    plan = plan_bench(cs, sessions, constant_target(cs, "K_b"), 3)
    (tpl,) = template_sessions(plan, "R1", T0)
    path = write_bench(tmp_path, tpl)
    with pytest.raises(InputDataError, match="beam_V'.*empty value"):
        read_bench(path)
    text = path.read_text().splitlines()
    assert text[0].startswith("point,") and all(line.endswith(",") for line in text[1:])  # the reading is empty


def test_wind_repeats_follow_the_closed_form_and_the_versions_share_cannot_be_repeated_away():
    def tg(run, alpha, vb, vt, vr):
        return Target(f"Cmq_plus_Cmalphadot@{run}", "1/rad", -8.0, np.zeros(1), vt + vr, run, vt, vr, vb,
                      (math.radians(alpha), 2.5))

    plan = plan_wind([tg("R1", 2.0, 1.0, 0.0, 4.0), tg("R2", 4.0, 3.0, 1.0, 1.0)], math.sqrt(2.0))
    a, b = plan.points
    assert a["repeats_needed"] == 4 and a["repeats_to_add"] == 3  # 1 + 4/n <= 2  ->  n >= 4
    assert a["stderr_after"] == pytest.approx(math.sqrt(2.0))
    assert b["repeats_needed"] is None and b["stderr_after"] == pytest.approx(b["stderr_now"])  # 3 + 1 > 2
    assert plan.notes and "bench points" in plan.notes[0]


def test_plans_and_their_simulations_are_deterministic_for_a_seed():
    sessions = beam_sessions()
    cs = calibrate(sessions)
    tg = constant_target(cs, "K_b")
    a, b = plan_bench(cs, sessions, tg, 5), plan_bench(cs, sessions, tg, 5)
    assert a.points == b.points and a.stderr_after_predicted == b.stderr_after_predicted
    pts = points_by_kind(a.points)
    s1, s2 = (simulate_plan(cs, sessions, tg, pts, repeats=5, seed=3) for _ in range(2))
    assert s1["stderr_after_realised"] == s2["stderr_after_realised"]
    assert simulate_plan(cs, sessions, tg, pts, repeats=5, seed=4)["stderr_after_realised"] != s1["stderr_after_realised"]


@pytest.fixture(scope="module")
def sample_chain():
    """The shipped sample's calibration and tare (its default terms), and its wind run R-0008."""
    from stingcal.formats import load_campaign
    from stingcal.tare import combine_constants, tare_campaign

    camp = load_campaign("sample_loads/paper_rig")
    cs = calibrate(camp.bench)
    tf = tare_campaign(camp, cs, sting="measured")
    run = next(r for r in camp.runs if r.header.run_id == "R-0008")
    return camp, cs, tf, combine_constants(cs, tf), run


def test_run_target_chain_matches_a_direct_refit_and_the_reduction_stderr(sample_chain):
    """The bench constants' total gradient of Cmq + Cmalphadot (the reduction's, folded through the tare's
    dependence recovered from its joint covariance) against an independent route: nudge K_s, refit the tare
    with the nudged constants, reduce again."""
    from dataclasses import replace as dc_replace

    from stingcal.demod import demod_record
    from stingcal.plan.design import design_problem
    from stingcal.plan.target import run_target
    from stingcal.quantities import RunContext
    from stingcal.reduction import channel_means, reduce_demod
    from stingcal.tare import combine_constants, tare_campaign

    camp, cs, tf, c, run = sample_chain
    tg = run_target(cs, c, run, camp.model_for(run), "Cmq_plus_Cmalphadot", sting="measured")
    # the shares add up to the reduction's own standard error
    dm = demod_record(run.t_s, run.channels, run.header.technique)
    ctx = RunContext.from_header(run.header, camp.model_for(run), "pitch")
    red = reduce_demod(dm, c, ctx, sting="measured", means_V=channel_means(run) if c.terms else None)
    assert math.sqrt(tg.var_bench + tg.var_other) == pytest.approx(red.stderr["Cmq_plus_Cmalphadot"], rel=1e-6)
    # the design's bench share (regressions -> constants -> target) equals the tare covariance's route
    prob = design_problem(cs, camp.bench, tg.g)
    assert prob.variance() == pytest.approx(tg.var_bench, rel=1e-3)
    # the chain's d target / d K_s against a refit of the tare with K_s nudged (records unchanged)
    i = cs.names.index("K_s")
    h = 1e-4 * cs.values[i]
    vals = []
    for sgn in (1, -1):
        cs2 = dc_replace(cs, values=cs.values + sgn * h * np.eye(len(cs.names))[i])
        tf2 = tare_campaign(camp, cs2, sting="measured")
        vals.append(reduce_demod(dm, combine_constants(cs2, tf2), ctx, sting="measured",
                                 means_V=channel_means(run) if c.terms else None).values["Cmq_plus_Cmalphadot"])
    direct = (vals[0] - vals[1]) / (2 * h)
    assert tg.g[i] == pytest.approx(direct, rel=2e-2)


def test_a_store_plan_keeps_to_the_rig_policy_full_scale(tmp_path):
    """End to end through the store: the rig's policy full scale (rig.json) bounds the planned loads, a limit
    beyond it is refused naming the column, the load and the limit, and the session written is a template."""
    import json as _json

    from conftest import small_campaign
    from stingcal.plan.campaign import bench_plan, write_templates
    from stingcal.store.repository import Store

    folder = small_campaign(tmp_path / "camp", keep_wind=False, duration=1.0)
    rig = _json.loads((folder / "rig.json").read_text())
    rig["policy"] = {"full_scale": {"applied_moment_ftlb": 8.0}}
    (folder / "rig.json").write_text(_json.dumps(rig))
    st = Store(tmp_path / "s.sqlite")
    st.upgrade()
    st.import_campaign(folder)
    st.fit_bench("VKF-1B")
    assert st.rig_policy("VKF-1B").full_scale == {"applied_moment_ftlb": 8.0}
    plan, inp = bench_plan(st, "VKF-1B", target="K_b", points=4)
    assert inp.full_scale == {"applied_moment_ftlb": 8.0}
    assert sorted(abs(p["applied_moment_ftlb"]) for p in plan.points) == [8.0] * 4  # beyond the sessions' 5
    with pytest.raises(InputDataError, match=r"'applied_moment_ftlb'.*load 9 is beyond the rig's full scale 8"):
        bench_plan(st, "VKF-1B", target="K_b", points=2, limits={"applied_moment_ftlb": 9.0})
    (path,) = write_templates(plan, inp, tmp_path / "plan")
    with pytest.raises(InputDataError, match="empty value"):
        read_bench(path)


def test_records_candidates_are_made_when_the_tare_put_the_tip_inertia_just_below_zero():
    # a tare keeps a J_t fitted below zero by less than its standard error (tare.fit): the candidates' rig needs a
    # positive one (it raised "sting tip needs J_t > 0" on 1 of the first 12 random rigs of records_plans.py)
    from dataclasses import replace

    from stingcal.constants import Constants
    from stingcal.formats import ModelInfo
    from stingcal.plan.records import _dynamics

    c = Constants(K_b=1.0, K_f=0.008, M_theta_f=-1000.0, I_y=0.3, M_thetadot_f=-0.03, dz_dF=-1e-4, dz_dM=-6e-5,
                  dtheta_s_dF=6e-5, dtheta_s_dM=5e-5, d=0.5, J_t=-0.0041)
    model = ModelInfo("m", 0.5, 0.0, 0.1, 0.3, 0.3)
    dyn = _dynamics(c, model)
    assert dyn.sting is not None and dyn.sting.J_t == 1e-3 and dyn.sting.m_t == 0.0
    assert _dynamics(replace(c, J_t=0.02), model).sting.J_t == 0.02


def test_a_records_plan_above_omega_nf_says_when_the_tare_cannot_see_the_stings_second_mode():
    # two of 50 random rigs scattered 4.5 times the prediction: I_y plans at 1.25 and 1.5 omega_nf on tares
    # without sting_mode (benchmarks/plan/records_plans.py); the plan must say so beside its number
    from dataclasses import replace

    from stingcal.constants import Constants
    from stingcal.plan.records import unseen_sting_mode

    c = Constants(K_b=1.0, K_f=0.008, M_theta_f=-1000.0, I_y=0.3, dz_dF=-1e-4, dtheta_s_dM=5e-5)
    above, below = [{"run_id": "PLAN-V05", "frequency_ratio": 1.5}], [{"run_id": "PLAN-V01", "frequency_ratio": 0.8}]
    (msg,) = unseen_sting_mode(above, c, ())
    assert "PLAN-V05" in msg and "sting_mode" in msg
    assert unseen_sting_mode(below, c, ()) == []
    assert unseen_sting_mode(above + [{"run_id": "PLAN-V07", "frequency_ratio": None}], c, ("sting_mode",)) == []
    assert unseen_sting_mode(above, replace(c, J_t=0.01), ()) == []
    assert unseen_sting_mode(above, replace(c, dz_dF=0.0, dtheta_s_dM=0.0), ()) == []  # a rigid sting has none
