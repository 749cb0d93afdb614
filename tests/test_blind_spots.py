"""The finder's blind spots (issue 12): a sting with no bench session, pairs of effects, second shapes, physics
outside the catalogue, and never a traceback.  Truth: the simulator's parameters of each case."""

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from stingcal.concealed import EFFECT_SHAPES, EFFECT_SIZES, case_spec
from stingcal.discrepancy import diagnose_campaign
from stingcal.formats import load_campaign
from stingcal.simulator import simulate_campaign, spec_from_dict
from stingcal_cli.main import app

BASE = ("sting_motion", "load_dependent_stiffness")


def size_at(es, frac: float) -> float:
    return math.exp(math.log(es.low) + frac * (math.log(es.high) - math.log(es.low)))


def campaign(tmp_path, raw, seed):
    return load_campaign(simulate_campaign(spec_from_dict(raw), tmp_path / "c", seed=seed))


def test_sting_motion_is_fitted_from_the_records_of_a_rig_without_sting_calibration(tmp_path):
    """No sting gage, no sting bench session: the compliance (with reciprocity), tip mass and inertia
    come from the vacuum records and the free records' sting poles."""
    raw = case_spec(None, 0.0, 5, uncalibrated_sting=True)
    camp = campaign(tmp_path, raw, 5)
    assert not camp.rig.sting_gage_instrumented and "sting" not in {s.header.kind for s in camp.bench}
    d = diagnose_campaign(camp, ("load_dependent_stiffness",))
    f = next(f for f in d.findings if f.effect == "sting_motion")
    assert f.term == "sting_motion:records" and not d.unexplained
    st = raw["truth"]["sting"]
    L, EI = st["length_ft"], st["EI_lbft2"]
    for name, truth in (("sting_G11", L**3 / (3 * EI)), ("sting_G12", L**2 / (2 * EI)), ("sting_G22", L / EI)):
        p = f.parameters[name]
        assert abs(p["value"] - truth) < 3 * p["stderr"], (name, p, truth)
    det = f.where["determination"]
    assert det["names"] == ["sting_G11", "sting_G12", "sting_G22", "m_t", "J_t"]
    cov = np.array(det["covariance"])  # the five's correlation and its condition number, from their covariance
    corr = cov / np.outer(np.sqrt(np.diag(cov)), np.sqrt(np.diag(cov)))
    np.testing.assert_allclose(det["correlation"], corr, atol=5e-5)  # given to 4 decimals
    assert det["condition_number"] == pytest.approx(np.linalg.cond(corr), rel=1e-6)


def test_a_lag_and_dry_friction_at_once_are_two_findings(tmp_path):
    """The pair the issue saw fail: the lag found, the friction rejected by its held-out records."""
    lag = size_at(EFFECT_SIZES["channel_delay"], 0.8)
    mc = size_at(EFFECT_SIZES["dry_friction"], 0.8)
    d = diagnose_campaign(campaign(tmp_path, case_spec("channel_delay", lag, 15, also=(("dry_friction", mc, ""),)), 15),
                          BASE)
    found = {f.effect: f for f in d.findings}
    assert {"channel_delay", "dry_friction"} <= set(found) and not d.unexplained
    m_c = found["dry_friction"].parameters["M_c"]
    assert abs(m_c["value"] - mc) < 3 * m_c["stderr"], (m_c, mc)
    tau = found["channel_delay"].parameters["tau_beam_V"]
    assert abs(tau["value"] - lag) < 3 * tau["stderr"], (tau, lag)


@pytest.mark.parametrize("shape, term", [("", "hysteresis:beam"), ("loop", "hysteresis:beam/loop")])
def test_the_hysteresis_shape_is_chosen_by_the_data(tmp_path, shape, term):
    es = EFFECT_SHAPES[("hysteresis", "loop")] if shape else EFFECT_SIZES["hysteresis"]
    d = diagnose_campaign(campaign(tmp_path, case_spec("hysteresis", size_at(es, 0.6), 3, shape=shape), 3), BASE)
    assert [f.term for f in d.findings if f.effect == "hysteresis"] == [term]
    tried = [t for t in d.candidates_tested if t["effect"] == "hysteresis" and "shapes_tried" in t]
    assert tried and tried[0]["shapes_tried"] == ["default", "loop"]


def _outside(raw, kind, size):
    """Issue 12's out-of-catalogue physics, set on the records' truth only (moved here from the benchmark, which
    since issue 20 draws its outside cases from the simulator's switches, acting on the bench too).

    Records only: the bench sessions stay linear and constant, which a real cubic spring or drifting
    stiffness would not leave them (physics.md 8.1).  These tests check the proposal library on records alone;
    the physically consistent cases are the benchmark's ``outside`` group (``stingcal.concealed.OUTSIDE_EFFECTS``).
    """
    fl = raw["truth"]["flexure"]
    K0 = fl["M_theta_f_ftlb_per_rad"]
    runs = raw["runs"]
    if kind == "stiffness_drift":  # the flexure stiffens through the morning, record by record
        for i, r in enumerate(runs):
            r["flexure"] = {"M_theta_f_ftlb_per_rad": K0 * (1 + size * (i - (len(runs) - 1) / 2) / len(runs))}
    elif kind == "cubic_spring":  # the records' dynamics only (the bench is left linear)
        raw["effects"]["cubic_stiffness_ftlb_per_rad3"] = size
    else:
        raise ValueError(kind)
    return raw


def test_a_cubic_spring_is_unexplained_with_the_right_generic_term(tmp_path):
    raw = _outside(case_spec(None, 0.0, 3), "cubic_spring", 300.0)
    d = diagnose_campaign(campaign(tmp_path, raw, 3), BASE)
    assert not d.findings
    # the spring bends the bench stiffness session too (issue 20): one entry there, one for the records; each
    # proposes the spring, and each says what the other found
    bench = [u for u in d.unexplained if (u.get("proposal") or {}).get("scope") == "bench"]
    (u,) = [u for u in d.unexplained if (u.get("proposal") or {}).get("scope") == "records"]
    assert [b["proposal"]["term"] for b in bench] in ([], ["stiffness k3 theta^3 (hardening spring)"])
    prop = u["proposal"]
    assert prop["term"].startswith("stiffness k3 theta^3")
    k3 = prop["parameters"]["stiffness k3 theta^3 (hardening spring)"]
    assert abs(k3["value"] - 300.0) < 3 * k3["stderr"]
    assert prop["rms_after"] < 0.5 * prop["rms_before"]
    sig = u["signature"]
    assert sig["part"].startswith("stiffness") and sig["depends_on"][0]["on"] == "amplitude"
    assert any("order 3" in h for h in sig["harmonics"].get("sting_V", {}))


def test_flexure_stiffness_changing_from_record_to_record_gives_a_signature_not_a_crash(tmp_path):
    """Physics outside the catalogue on a campaign check accepts: a flexure that stiffens through the
    morning.  It once ended in ZeroDivisionError in the leave-one-out stability test."""
    # the simulator's drift acts on the bench sessions at their times as well as on the records (issue 20): the
    # trend the proposal fits is counted from the bench's stiffness session
    raw = case_spec("stiffness_drift", 3e-4, 4)
    d = diagnose_campaign(campaign(tmp_path, raw, 4), BASE)
    (u,) = d.unexplained
    assert u["signature"]["depends_on"][0]["on"] == "time of day"
    assert u["proposal"]["term"] == "stiffness trend with time of day"
    assert u["proposal"]["rms_after"] < 1.5  # at the noise


def test_a_step_that_fails_is_reported_never_a_traceback(tmp_path, monkeypatch):
    import stingcal.discrepancy.finder as D  # where diagnose_campaign looks its scopes up

    def broken(*a, **k):
        raise ZeroDivisionError("Weights sum to zero, can't be normalized")

    monkeypatch.setattr(D, "_records_scope", broken)
    folder = simulate_campaign(spec_from_dict(case_spec(None, 0.0, 6)), tmp_path / "c", seed=6)
    d = diagnose_campaign(load_campaign(folder), BASE)
    (u,) = [u for u in d.unexplained if u.get("failed_step")]
    assert "ZeroDivisionError" in u["where"]["detail"] and u["proposal"] is None
    r = CliRunner().invoke(app, ["diagnose", str(folder), "--baseline", ",".join(BASE), "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert all({"signature", "proposal"} <= set(x) for x in out["unexplained"])


def test_amend_hands_the_records_sting_to_the_tare_and_the_calculated_form_corrects_the_wind_runs(tmp_path):
    """--amend on a rig with no sting calibration: the first pass has no sting correction at all; the
    amended tare holds the diagnosis's compliance, tip mass and inertia (with their covariance) and every
    wind run's interval covers the truth."""
    from stingcal.simulator import run_truth
    from stingcal.store.repository import Store
    from stingcal.workflow import process_campaign

    raw = case_spec(None, 0.0, 5, n_wind=4, uncalibrated_sting=True)
    folder = simulate_campaign(spec_from_dict(raw), tmp_path / "c", seed=5)
    truth = run_truth(spec_from_dict(raw))
    st = Store(str(tmp_path / "s.sqlite"))
    st.upgrade()
    out = process_campaign(st, folder, None, amend=True)
    assert [a["term"] for a in out["amendments"]] == ["sting_motion:records"]
    pars = out["tare"]["parameters"]
    assert all(pars[n].get("given") for n in ("sting_G11", "sting_G12", "sting_G22", "m_t", "J_t"))
    for r in out["runs"]:
        if r["condition"] != "wind":
            continue
        t, v, u = truth[r["run_id"]]["Cmq_plus_Cmalphadot"], r["Cmq_plus_Cmalphadot"], r["unamended"]["Cmq_plus_Cmalphadot"]
        assert v["ci95"][0] <= t <= v["ci95"][1], (r["run_id"], v, t)
        # the first pass had no sting correction: off by 50 of its propagated standard errors, which its failed
        # consistency test widens by a Birge ratio (issue 20, part 5)
        assert r["unamended"]["stderr_scale"]["factor"] > 1
        assert abs(u["value"] - t) > 50 * u["stderr"] / r["unamended"]["stderr_scale"]["factor"]
        assert r["sting"]["source"] == "calculated"
