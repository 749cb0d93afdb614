"""Model what the catalogue lacks (issue 20, part 4): generic terms applied like catalogue terms, checked
against the simulator's own parameters of physics the catalogue does not hold."""

from __future__ import annotations

import math

import pytest

from stingcal.calibration import calibrate
from stingcal.concealed import case_spec
from stingcal.effects import parse_terms
from stingcal.formats import load_campaign
from stingcal.simulator import run_truth, simulate_campaign, spec_from_dict
from stingcal.tare import tare_campaign


def _campaign(tmp_path, raw, seed):
    return load_campaign(simulate_campaign(spec_from_dict(raw), tmp_path / "c", seed=seed))


def test_the_generic_terms_are_terms_like_the_catalogues():
    assert parse_terms("generic:cubic_spring,generic:frequency_independent_loss") == (
        "generic:cubic_spring", "generic:frequency_independent_loss")
    with pytest.raises(Exception, match="generic"):
        parse_terms("generic:per_record")


def test_a_frequency_independent_loss_is_fitted_by_the_tare(tmp_path):
    """A hysteretic loss eta |M_theta_f| / omega in the flexure: the tare with the generic term recovers c =
    eta |M_theta_f| and the structural damping, which it misses by a factor of two without it."""
    eta = 0.003
    raw = case_spec("hysteretic_loss", eta, 11)
    camp = _campaign(tmp_path, raw, 11)
    cs = calibrate(camp.bench)
    fl = raw["truth"]["flexure"]
    c_true, Mtd_true = eta * abs(fl["M_theta_f_ftlb_per_rad"]), fl["M_thetadot_f_ftlbs_per_rad"]
    plain = tare_campaign(camp, cs)
    tf = tare_campaign(camp, cs, terms=("generic:frequency_independent_loss",))
    c = tf.parameters()["generic_c_loss"]
    assert abs(c["value"] - c_true) < 3 * c["stderr"], (c, c_true)
    assert abs(tf.M_thetadot_f - Mtd_true) < 3 * tf.M_thetadot_f_se
    assert abs(plain.M_thetadot_f - Mtd_true) > 20 * plain.M_thetadot_f_se  # what the term is for


def test_a_generic_spring_in_the_calibration_gives_k3_and_an_unbiased_stiffness(tmp_path):
    """A hardening flexure spring bends the stiffness session: with generic:cubic_spring the calibration's
    stiffness regression carries theta_f^3, k3 = b3 / K_f^3 comes out within 3 standard errors of the
    simulator's, and M_theta_f is as close to the truth as its error says."""
    k3 = 2000.0
    raw = case_spec("cubic_spring", k3, 9)
    camp = _campaign(tmp_path, raw, 9)
    cs = calibrate(camp.bench, terms=("load_dependent_stiffness", "generic:cubic_spring"))
    i = list(cs.names).index("generic_k3")
    assert abs(cs.values[i] - k3) < 3 * math.sqrt(cs.cov[i, i]), (cs.values[i], math.sqrt(cs.cov[i, i]))
    j = list(cs.names).index("M_theta_f")
    assert abs(cs.values[j] - raw["truth"]["flexure"]["M_theta_f_ftlb_per_rad"]) < 3 * math.sqrt(cs.cov[j, j])


def test_accept_proposals_models_the_spring_and_nothing_generic_without_it(tmp_path, shared_diagnoses):
    """process --amend on a rig with a hardening spring and wind runs: without --accept-proposals nothing
    generic is applied; with it the spring the diagnosis proposed joins the versions as a generic term,
    k3 within 3 standard errors of the truth, and every wind run's interval covers the truth."""
    from typer.testing import CliRunner

    from stingcal.store.repository import Store
    from stingcal.workflow import process_campaign
    from stingcal_cli.main import app

    k3 = 1500.0
    raw = case_spec("cubic_spring", k3, 7, n_wind=4)
    spec = spec_from_dict(raw)
    folder = simulate_campaign(spec, tmp_path / "c", seed=7)
    truth = run_truth(spec)
    outs = {}
    for accept in (False, True):
        st = Store(str(tmp_path / f"s{accept}.sqlite"))
        st.upgrade()
        outs[accept] = process_campaign(st, folder, None, amend=True, accept_proposals=accept)
    assert not [a for a in outs[False]["amendments"] if a["term"].startswith("generic:")]
    (a,) = [a for a in outs[True]["amendments"] if a["term"] == "generic:cubic_spring"]
    p = a["parameters"]["generic_k3"]
    assert abs(p["value"] - k3) < 3 * p["stderr"], p
    for r in outs[True]["runs"]:
        if r["condition"] != "wind":
            continue
        for key in ("Cmq_plus_Cmalphadot", "Cmalpha"):
            lo, hi = r[key]["ci95"]
            assert lo <= truth[r["run_id"]][key] <= hi, (r["run_id"], key, r[key], truth[r["run_id"]][key])
        assert any("generic term" in n for n in r["notes"])
    listing = CliRunner().invoke(app, ["list", "versions", "--db", str(tmp_path / "sTrue.sqlite")],
                                 env={"COLUMNS": "400"})
    text = " ".join(listing.output.replace("│", " ").split())  # the table wraps the cell
    assert listing.exit_code == 0 and "generic:cubic_spring (generic" in text and "not a named effect)" in text
    # the audit says who added it: the diagnosis's proposal, accepted, not a finding's F test
    wind = next(r["run_id"] for r in outs[True]["runs"] if r["condition"] == "wind")
    page = tmp_path / "audit.html"
    res = CliRunner().invoke(app, ["audit", wind, "--db", str(tmp_path / "sTrue.sqlite"), "--out", str(page)])
    assert res.exit_code == 0, res.output
    body = " ".join(page.read_text().split())
    assert "proposed for an unexplained residual (stiffness k3 theta^3 (hardening spring)" in body
    assert "accepted with --accept-proposals" in body


def test_the_generic_spring_fits_a_damped_release_at_the_amplitude_its_fit_sees(tmp_path):
    """A hardening spring k3 = 178.38 ft-lb/rad^3 on a rigid gaged sting (issue 20's case-0000): its free
    records decay (a damper release loses most of its amplitude over the span), so the stiffness the one-pole
    fit sees is the envelope-weighted mean of 0.75 k3 A(t)^2, not 0.75 k3 A(t_ref)^2.  Fitted to the
    noise-free twin with the noisy campaign's weights, the generic spring must leave the residual within 10 %
    of the noise floor, the benchmark's standard for a right model (1.054 measured; 1.79 with the amplitude at
    t_ref, where the damper release alone left a misfit of 21 noise variances)."""
    from stingcal.concealed import write_case
    from stingcal.discrepancy import records_misfit

    k3, seed = 178.38272247046817, 130359352
    kw = {"sting_variant": "rigid", "flexure_unload": True}
    camp = load_campaign(write_case(tmp_path / "n", "cubic_spring", k3, seed, **kw))
    twin = load_campaign(write_case(tmp_path / "t", "cubic_spring", k3, seed, noise_scale=1e-6, **kw))
    base = ("sting_motion", "load_dependent_stiffness")
    m = records_misfit(camp, twin, ("sting_motion", "generic:cubic_spring"), base)
    assert m["expected_ratio"] < 1.1
    assert records_misfit(camp, twin, ("sting_motion",), base)["expected_ratio"] > 10  # the spring is there


def test_a_spring_the_bench_confirms_is_proposed_over_a_records_only_look_alike(tmp_path):
    """A hardening spring k3 = 157.26 ft-lb/rad^3 on a rigid gaged sting (issue 20's case-0002): in the records
    `k theta thetadot^2` mimics it (the two differ by omega^2 / 3 per record) and these noisy records favour it
    by 4.7 in chi-square; the flexure-stiffness session shows the spring's curve at 2.3 standard errors, which
    the look-alike (no rate on the bench) cannot give.  Judged on both, the proposal must be the spring, its k3
    within 3 standard errors of the simulator's."""
    from stingcal.concealed import write_case
    from stingcal.discrepancy import diagnose_campaign

    k3, seed = 157.26455184117953, 930941422
    folder = write_case(tmp_path / "s", "cubic_spring", k3, seed, sting_variant="rigid", flexure_unload=True)
    d = diagnose_campaign(load_campaign(folder), ("sting_motion", "load_dependent_stiffness"))
    prop = next(u["proposal"] for u in d.unexplained if (u.get("proposal") or {}).get("scope") == "records")
    assert prop["term"].startswith("stiffness k3 theta^3")
    par = prop["parameters"]["stiffness k3 theta^3 (hardening spring)"]
    assert abs(par["value"] - k3) < 3 * par["stderr"]
    assert any("bench flexure-stiffness session" in e for e in prop["evidence"])


def test_a_stiffness_trend_is_fitted_by_the_tare_from_the_bench_time(tmp_path):
    """A flexure stiffness drifting as ``M_theta_f (1 + r t)`` through the campaign, bench included (the
    simulator's clock): the bench measures it at its session's time and the vacuum records a day later see it
    changed.  The tare with ``generic:stiffness_trend`` recovers ``dK/dt = M_theta_f r`` [ft-lb/rad per h]
    within 3 of its standard errors and gives one ``I_y``; without it the records do not."""
    r = 3e-4
    raw = case_spec("stiffness_drift", r, 11, flexure_unload=True)
    camp = _campaign(tmp_path, raw, 11)
    cs = calibrate(camp.bench)
    assert cs.t_stiffness_s is not None
    truth = raw["truth"]["flexure"]["M_theta_f_ftlb_per_rad"] * r
    plain = tare_campaign(camp, cs)
    tf = tare_campaign(camp, cs, terms=("sting_motion", "generic:stiffness_trend"))
    k = tf.parameters()["generic_dK_dt"]
    assert abs(k["value"] - truth) < 3 * k["stderr"], (k, truth)
    assert k["stderr"] < 0.2 * abs(truth)  # a size the test can tell from zero
    assert tf.one_I_y and not plain.one_I_y


def test_a_stiffness_trend_needs_the_time_the_bench_measured_the_stiffness(tmp_path):
    from dataclasses import replace

    from stingcal.errors import FitError

    raw = case_spec("stiffness_drift", 3e-4, 11, flexure_unload=True)
    camp = _campaign(tmp_path, raw, 11)
    cs = replace(calibrate(camp.bench), t_stiffness_s=None)
    with pytest.raises(FitError, match="refit the calibration"):
        tare_campaign(camp, cs, terms=("generic:stiffness_trend",))


def test_a_stiffness_trend_is_applied_only_where_the_residual_follows_the_records_times():
    """The signatures of two diagnoses of the closed loop (seed 2031): a drifting flexure (case-007, the residual
    follows time of day) and a softening spring (case-002, it follows amplitude; the proposal there was
    "k3 theta^3 + stiffness trend", and applying the trend extrapolated the bench-to-records offset to the wind
    runs: Cmalpha 2.3 standard errors off on all four).  The trend is applied to the first only."""
    from stingcal.effects.generic import not_followed

    drift = {"depends_on": [{"on": "time of day", "spearman_rho": -0.70, "p_value": 0.025},
                            {"on": "frequency", "spearman_rho": -0.27, "p_value": 0.45},
                            {"on": "amplitude", "spearman_rho": -0.24, "p_value": 0.51}]}
    spring = {"depends_on": [{"on": "amplitude", "spearman_rho": 0.92, "p_value": 0.0002},
                             {"on": "time of day", "spearman_rho": 0.33, "p_value": 0.35},
                             {"on": "frequency", "spearman_rho": 0.03, "p_value": 0.93}]}
    both = {"depends_on": [{"on": "amplitude", "spearman_rho": 0.9, "p_value": 0.001},
                           {"on": "time of day", "spearman_rho": 0.8, "p_value": 0.01}]}
    assert not_followed("stiffness_trend", drift) is None
    assert "p = 0.35" in not_followed("stiffness_trend", spring)
    assert "follows amplitude" in not_followed("stiffness_trend", both)
    assert "not tested" in not_followed("stiffness_trend", {})
    assert not_followed("cubic_spring", spring) is None  # a term that asks for no covariate
    assert not_followed("stiffness_trend", {**drift, "part": "stiffness-like (in phase with theta_f)"}) is None
    assert "damping-like" in not_followed("stiffness_trend", {**drift, "part": "damping-like (in quadrature)"})


def test_a_refused_proposal_is_said_not_applied_with_its_reason():
    from types import SimpleNamespace

    from stingcal.amend import _proposed_terms

    spring = {"depends_on": [{"on": "amplitude", "spearman_rho": 0.92, "p_value": 0.0002},
                             {"on": "time of day", "spearman_rho": 0.33, "p_value": 0.35}]}
    u = {"where": {"records": ["R-0001"]}, "signature": spring,
         "proposal": {"term": "stiffness k3 theta^3 (hardening spring) + stiffness trend with time of day"}}
    out, refused = _proposed_terms(SimpleNamespace(unexplained=[u]), set())
    assert list(out) == ["generic:cubic_spring"]
    assert [r["term"] for r in refused] == ["generic:stiffness_trend"]
    assert "follows time of day" in refused[0]["why"] and refused[0]["where"] == {"records": ["R-0001"]}


def test_a_constants_file_keeps_the_stiffness_trends_zero(tmp_path):
    """``tare fit --out c.json`` then ``reduce --constants c.json``: the file carries the time the bench measured
    the stiffness (else a trend in it would be reduced as at the bench, silently but for a warning)."""
    from stingcal.constants import Constants, load_constants, write_constants

    c = Constants(K_b=1.0, K_f=0.006, M_theta_f=-700.0, I_y=0.3, terms=("generic:stiffness_trend",),
                  params={"generic_dK_dt": -0.2}, t_stiffness_s=1796119995.5)
    back = load_constants(write_constants(tmp_path / "c.json", c))
    assert back.t_stiffness_s == pytest.approx(1796119995.5, abs=1e-3)
    assert back.params["generic_dK_dt"] == -0.2 and back.terms == ("generic:stiffness_trend",)
    assert load_constants(write_constants(tmp_path / "d.json", Constants(K_b=1.0, K_f=0.006, M_theta_f=-700.0,
                                                                         I_y=0.3))).t_stiffness_s is None


def test_a_trend_is_not_amended_in_where_the_calibration_does_not_know_the_stiffness_time():
    from types import SimpleNamespace

    from stingcal.amend import _proposed_terms

    drift = {"depends_on": [{"on": "time of day", "spearman_rho": -0.7, "p_value": 0.01}]}
    u = {"where": {}, "signature": drift, "proposal": {"term": "stiffness trend with time of day"}}
    out, refused = _proposed_terms(SimpleNamespace(unexplained=[u]), set(), t_stiffness_s=None)
    assert not out and "refit the calibration" in refused[0]["why"]
    out, _ = _proposed_terms(SimpleNamespace(unexplained=[u]), set(), t_stiffness_s=1.8e9)
    assert list(out) == ["generic:stiffness_trend"]


def test_the_stiffness_trends_zero_is_the_mean_time_of_every_stiffness_point(tmp_path):
    """Two flexure-stiffness sessions a day apart pool into one regression: its ``M_theta_f`` belongs to their
    points' mean time, not to the first session's."""
    from dataclasses import replace as rp
    from datetime import timedelta

    from stingcal.calibration import stiffness_time
    from stingcal.formats.types import BenchSession

    raw = case_spec("stiffness_drift", 3e-4, 11, flexure_unload=True)
    camp = _campaign(tmp_path, raw, 11)
    (s1,) = [s for s in camp.bench if s.header.kind == "flexure_stiffness"]
    s2 = BenchSession(rp(s1.header, session_id="B-0099", started_at=s1.header.started_at + timedelta(days=1)),
                      s1.points)
    t1 = s1.header.started_at.timestamp() + float(s1.points["time_s"].mean())
    assert stiffness_time([s1]) == pytest.approx(t1)
    assert stiffness_time([s2, s1]) == pytest.approx(t1 + 43200.0)  # equal sizes: half a day later, any order
