"""Falsify before naming (issue 20): each rule the finder tests before a candidate becomes a finding,
checked on campaigns whose truth is known independently of the finder."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stingcal.concealed import baseline_for, write_case
from stingcal.discrepancy import diagnose_campaign
from stingcal.effects import Parameter, RigLimits, inadmissible
from stingcal.formats import load_campaign


def _session(camp, kind):
    return next(s for s in camp.bench if s.header.kind == kind)


def _bend_stiffness_session(camp, k3: float) -> float:
    """Give the flexure-stiffness session a hardening spring after the fact: the applied moment that holds
    each measured angle grows by ``k3 theta^3`` (the bridge stays linear, so the angle session does not
    change).  Returns the angle session's slope a_1 [V/rad]."""
    ang = _session(camp, "flexure_angle").points
    a1, z = np.polyfit(ang["applied_angle_rad"], ang["flexure_V"], 1)
    pts = _session(camp, "flexure_stiffness").points
    theta = (pts["flexure_V"].to_numpy() - z) / a1
    pts["applied_moment_ftlb"] = pts["applied_moment_ftlb"].to_numpy() + k3 * theta**3
    return a1


@pytest.fixture(scope="module")
def clean_case(tmp_path_factory):
    return write_case(tmp_path_factory.mktemp("clean") / "c", None, 0.0, 31)


def test_a_spring_curve_is_not_named_a_bridge_nonlinearity(clean_case):
    camp = load_campaign(clean_case)
    k3 = 4.0e5  # ft-lb/rad^3: at the session's ~0.02 rad, 3 ft-lb of 18 (far above the bench noise)
    _bend_stiffness_session(camp, k3)
    d = diagnose_campaign(camp, baseline_for(None))
    named = [f.effect for f in d.findings + d.unresolved]
    assert "bridge_nonlinearity" not in named, named
    rej = [r for r in d.rejected if r["effect"] == "bridge_nonlinearity"]
    assert rej and "not the bridge's" in rej[0]["reason"], d.rejected
    spring = [u for u in d.unexplained if u.get("proposal") and u["proposal"].get("scope") == "bench"]
    assert spring, d.unexplained
    k = spring[0]["proposal"]["parameters"]["stiffness k3 theta^3 (hardening spring)"]
    assert k["symbol"] == "k3" and k["unit"] == "ft-lb/rad^3"
    assert abs(k["value"] - k3) < 3 * k["stderr"] + 1e-9, (k, k3)


def test_a_flexure_bridge_curve_seen_by_both_sessions_is_still_the_bridge(tmp_path):
    """The same flexure-bridge cubic in the angle and stiffness sessions (the simulator's channel effect
    acts on every session that reads flexure_V): the prediction holds and nothing is rejected for it."""
    from stingcal.concealed import case_spec
    from stingcal.simulator import simulate_campaign, spec_from_dict

    import dataclasses

    raw = case_spec(None, 0.0, 32)
    raw.setdefault("effects", {})["bridge_cubic_per_V2"] = {"flexure_V": 2.0e-1}
    folder = simulate_campaign(spec_from_dict(raw), tmp_path / "c", seed=32)
    # the bench sessions are what this rule reads (the records of a curved flexure bridge take minutes to fit)
    d = diagnose_campaign(dataclasses.replace(load_campaign(folder), runs=[]), baseline_for(None))
    assert not [r for r in d.rejected if r["effect"] == "bridge_nonlinearity"], d.rejected
    assert any(f.effect == "bridge_nonlinearity" for f in d.findings), [f.effect for f in d.findings]


# --------------------------------------------------------------------------- physical bounds (part 2)
def test_bounds_reject_undetermined_wrong_signed_and_oversized_parameters():
    lim = RigLimits(model_length_ft=2.6, drive_moment_ftlb=0.5, sample_period_s=1e-3)
    dx = Parameter("delta_x_cg", "ft", "dx", 0.01, bound="model_length_ft")
    mc = Parameter("M_c", "ft-lb", "mc", 0.01, sign=1, bound="drive_moment_ftlb")
    tau = Parameter("tau_beam_V", "s", "t", 1e-4, bound="sample_period_s", bound_factor=20)
    assert inadmissible((dx,), {"delta_x_cg": -3155.0}, {"delta_x_cg": math.inf}, lim)[0].endswith(
        "(an infinite or undefined standard error)")
    assert "beyond the rig's limit" in inadmissible((dx,), {"delta_x_cg": -3155.0}, {"delta_x_cg": 1.0}, lim)[0]
    assert inadmissible((dx,), {"delta_x_cg": 0.05}, {"delta_x_cg": 0.01}, lim) == []
    assert "non-physical sign" in inadmissible((mc,), {"M_c": -0.1}, {"M_c": 0.01}, lim)[0]
    assert inadmissible((mc,), {"M_c": -0.01}, {"M_c": 0.01}, lim) == []  # within 2 se of zero: noise
    assert "beyond" in inadmissible((mc,), {"M_c": 0.8}, {"M_c": 0.01}, lim)[0]
    assert inadmissible((mc,), {"M_c": 0.49}, {"M_c": 0.01}, lim) == []
    assert "beyond" in inadmissible((tau,), {"tau_beam_V": 0.03}, {"tau_beam_V": 1e-4}, lim)[0]
    assert inadmissible((tau,), {"tau_beam_V": 2e-4}, {"tau_beam_V": 1e-5}, lim) == []
    assert inadmissible((tau,), {"tau_beam_V": float("nan")}, {"tau_beam_V": 1e-5}, lim)
    # a pendulum m g z_cg with z_cg beyond one reference length (0.866 ft on a 0.6 slug model) is not this model's
    pend = Parameter("m_g_z_cg", "ft-lb/rad", "p", 1.0, bound="pendulum_stiffness_ftlb_per_rad")
    lim_p = RigLimits(pendulum_stiffness_ftlb_per_rad=0.6 * 32.174 * 0.866)
    assert "beyond" in inadmissible((pend,), {"m_g_z_cg": 0.6 * 32.174 * 1.2}, {"m_g_z_cg": 0.1}, lim_p)[0]
    assert inadmissible((pend,), {"m_g_z_cg": 0.6 * 32.174 * 0.3}, {"m_g_z_cg": 0.1}, lim_p) == []


# --------------------------------------------------------------------------- steady records (part 6)
def test_the_steady_check_passes_a_steady_sine_and_measures_a_growing_one():
    from stingcal.steady import steady_state

    rng = np.random.default_rng(4)
    t = np.arange(0.0, 2.0, 1e-3)
    w = 2 * math.pi * 7.0
    flags = sum(not steady_state(t, 0.5 * np.cos(w * t + 0.3) + 0.01 + rng.normal(0, 2e-3, t.size), w, 0.0).steady
                for _ in range(100))
    assert flags <= 2  # the test's level is 1e-3 a record
    env = 1 - 0.05 * np.exp(-t / 0.6)  # a start transient still dying: +4.3 % from t = 0 to 1.72 s
    chk = steady_state(t, 0.5 * env * np.cos(w * t + 0.3) + rng.normal(0, 2e-3, t.size), w, 0.0)
    assert not chk.steady
    # the blocks (of three whole 7 Hz cycles, 429 samples) follow the envelope's block means, within their noise
    n_blk = round(3 * 1000 / 7.0)
    for k, a in enumerate(chk.amplitudes_V):
        assert abs(a - 0.5 * env[k * n_blk:(k + 1) * n_blk].mean()) < 3 * 2e-3 * math.sqrt(2 / n_blk)  # 3 se
    assert "not steady" in chk.detail and "%" in chk.detail


M_C = 0.02  # ft-lb: the unsettled case's friction moment


@pytest.fixture(scope="module")
def unsettled_case(tmp_path_factory):
    """Coulomb friction with forced records that start from rest (recording began too soon)."""
    from stingcal.concealed import case_spec
    from stingcal.simulator import simulate_campaign, spec_from_dict

    raw = case_spec("dry_friction", M_C, 5)
    for r in raw["runs"]:
        if r["technique"] == "forced":
            r["steady"] = False
    return simulate_campaign(spec_from_dict(raw), tmp_path_factory.mktemp("uns") / "c", seed=5)


def test_unsettled_friction_records_are_flagged_and_the_friction_still_named(unsettled_case, shared_diagnoses):
    """The records whose amplitude still grows are named as signal problems and set aside; the friction is
    named from the rest, within three of its standard errors of the simulator's M_c."""
    M_c = M_C
    d = diagnose_campaign(load_campaign(unsettled_case), baseline_for("dry_friction"))
    assert d.signal_problems and all(p["set_aside"] for p in d.signal_problems)
    assert all("not steady" in p["detail"] for p in d.signal_problems)
    f = next(f for f in d.findings if f.effect == "dry_friction")
    assert abs(f.parameters["M_c"]["value"] - M_c) < 3 * f.parameters["M_c"]["stderr"], f.parameters


def test_a_failed_fit_beside_the_generic_terms_does_not_demote_a_finding(tmp_path):
    """Dry friction in forced records that start from rest (the unsettled group's case-0091 of seed 2029).
    The second look fits the model with the friction and with the best generic damping terms beside it;
    that fit nests the one without the friction, yet its Gauss-Newton steps left the valley (RSS 1.5e6
    against 1291, F = -20) and the friction was demoted as "explained as well".  A nesting model fitted
    worse than the model it nests is no evidence: the friction stays named, within three of its standard
    errors of the simulator's M_c."""
    from stingcal.concealed import case_spec
    from stingcal.simulator import simulate_campaign, spec_from_dict

    M_c, seed = 0.008315822498830594, 233402684
    folder = simulate_campaign(spec_from_dict(case_spec("dry_friction", M_c, seed, settle_s=(0.2, 1.0))),
                               tmp_path / "c", seed=seed)
    d = diagnose_campaign(load_campaign(folder), ("sting_motion", "load_dependent_stiffness"))
    assert "dry_friction" not in [f.effect for f in d.unresolved]
    f = next(f for f in d.findings if f.effect == "dry_friction")
    assert abs(f.parameters["M_c"]["value"] - M_c) < 3 * f.parameters["M_c"]["stderr"], f.parameters


def test_check_and_the_reduction_name_an_unsettled_record(unsettled_case, shared_diagnoses):
    """`check --steady` names every forced record the finder sets aside, and reducing one puts the signal
    problem first among its warnings; a steady record gets no such warning."""
    import json

    from typer.testing import CliRunner

    from stingcal.reduction import reduce_record
    from stingcal.simulator import true_constants
    from stingcal_cli.main import app

    camp = load_campaign(unsettled_case)
    aside = {p["record"] for p in diagnose_campaign(camp, baseline_for("dry_friction")).signal_problems}
    plain = CliRunner().invoke(app, ["check", str(unsettled_case), "--json"])
    assert plain.exit_code == 0, plain.output  # the formats alone see nothing wrong
    r = CliRunner().invoke(app, ["check", str(unsettled_case), "--steady", "--json"])
    assert r.exit_code == 1
    named = {p["file"].rsplit("/", 1)[-1].split(".")[0] for p in json.loads(r.stdout)}
    assert {p["kind"] for p in json.loads(r.stdout)} == {"steady"}
    assert aside and all(any(rid in n for n in named) for rid in aside), (aside, named)
    from stingcal.concealed import case_spec
    from stingcal.simulator import spec_from_dict

    c = true_constants(spec_from_dict(case_spec("dry_friction", M_C, 5)))
    for run in camp.runs:
        if run.header.technique != "forced":
            continue
        w = reduce_record(run, camp.model_for(run), c).warnings
        assert (bool(w) and w[0].startswith("signal problem: forced record not steady")) == (run.header.run_id in aside)


# --------------------------------------------------------------------------- a harmonic of the motion
def test_a_second_harmonic_on_both_motion_channels_is_not_a_bridge_nonlinearity(clean_case):
    """A bridge's curve puts its harmonic on its own channel; the same harmonic on flexure_V and sting_V in
    the same records is the motion's.  Put 2 % of a second harmonic on both channels of every forced record."""
    from stingcal.concealed import case_spec

    camp = load_campaign(clean_case)
    drive_hz = {r["run_id"]: r.get("frequency_hz") for r in case_spec(None, 0.0, 31)["runs"]}  # the simulator's
    for r in camp.runs:
        if r.header.technique != "forced":
            continue
        w = 2 * math.pi * drive_hz[r.header.run_id]
        for ch in ("flexure_V", "sting_V"):
            y = r.channels[ch]
            amp = 0.5 * np.ptp(y)
            r.channels[ch] = y + 0.02 * amp * np.cos(2 * w * r.t_s + 0.4)
    d = diagnose_campaign(camp, baseline_for(None))
    named = [(f.effect, f.where["channel"]) for f in d.findings]
    assert ("bridge_nonlinearity", "flexure_V") not in named and ("bridge_nonlinearity", "sting_V") not in named
    assert {r["where"]["channel"] for r in d.rejected if r["effect"] == "bridge_nonlinearity"} == {"flexure_V",
                                                                                                   "sting_V"}
    assert any("nonlinearity of the motion" in u["detail"] for u in d.unexplained)


# --------------------------------------------------------------------------- fair generic terms (part 3)
def test_a_generic_term_that_is_a_catalogue_effect_or_saturated_cannot_demote_it():
    from stingcal.unexplained import CATALOGUE_EQUIVALENT, is_saturated, propose

    assert CATALOGUE_EQUIVALENT["damping c sign(thetadot)"] == "dry_friction"
    assert is_saturated("per-record damping change [3]") and not is_saturated("damping c sign(thetadot)")
    # a residual that one low-order column explains exactly and a saturated group explains as well (it can
    # fit anything): the low-order term is proposed
    rng = np.random.default_rng(2)
    n_rec = 8
    x = rng.normal(size=2 * n_rec)
    r = 5.0 * x + rng.normal(size=x.size)
    J = np.zeros((x.size, 0))
    eye = {f"per-record damping change [{k}]": (np.eye(2 * n_rec)[:, 2 * k], "ft-lb-s/rad") for k in range(1, n_rec)}
    out = propose(r, J, {"stiffness k3 theta^3 (hardening spring)": (x, "ft-lb/rad^3"), **eye}, max_terms=1)
    assert out["term"] == "stiffness k3 theta^3 (hardening spring)"
    assert abs(out["parameters"][out["term"]]["value"] - 5.0) < 3 * out["parameters"][out["term"]]["stderr"]


def test_a_lag_standing_in_for_a_frequency_independent_loss_is_demoted_by_the_loss(tmp_path):
    """A hysteretic loss (loss per cycle independent of frequency) in forced and free records: a lag on the
    beam channel is the catalogue's nearest look-alike and takes 88 % of its signal (found at p = 1e-10 with
    tau = -1.1e-5 s).  Beside the generic "damping c / omega", which explains the records to their noise, the
    lag adds nothing: the second look, which refits the model without the lag, must demote it.  Truth: no lag;
    the loss c = eta |M_theta_f| = 2.605 ft-lb/rad (the simulator's parameters, case-0035 of issue 20's seed)."""
    eta, seed = 0.0022019080406725654, 720623435
    folder = write_case(tmp_path / "loss", "hysteretic_loss", eta, seed, sting_variant="flexible", flexure_unload=True)
    d = diagnose_campaign(load_campaign(folder), ("sting_motion", "load_dependent_stiffness"))
    assert "channel_delay" not in [f.effect for f in d.findings]
    lag = next(f for f in d.unresolved if f.effect == "channel_delay")
    assert "explains its signal as well" in lag.status
    prop = d.unexplained[0]["proposal"]
    c = prop["parameters"]["damping c / omega (frequency-independent loss)"]
    assert abs(c["value"] - 2.604637919945995) < 3 * c["stderr"]


def test_a_winner_whose_own_size_is_zero_within_its_errors_is_not_named():
    """The Wald test of a step winner's own parameters (records_scope._size_unresolved): one parameter at
    0.5 of its standard error is zero within its errors (the F test's fall was the other parameters moving);
    at 3 standard errors it is a size. Two parameters each under 2 standard errors but jointly far from zero
    (strongly correlated) are a size too: the joint test, not each parameter alone. A sting fitted from the
    records is judged by its held-out records instead."""
    from stingcal.discrepancy.records_fit import _RecFit
    from stingcal.discrepancy.records_scope import _size_unresolved
    from stingcal.effects import record_parameters_of

    def fit(effects, x, cov):
        return _RecFit(effects, np.array(x, float), np.array(cov, float), 0.0, 10, len(x), np.zeros(0))

    base = [0.3, -0.04]
    cov1 = np.diag([1e-6, 1e-6, 1e-4])  # M_c's standard error 0.01 ft-lb
    note = _size_unresolved(fit(("dry_friction",), base + [0.005], cov1), "dry_friction", [], ())
    assert note is not None and "M_c = 0.005 +- 0.01" in note and "zero within its errors" in note
    assert _size_unresolved(fit(("dry_friction",), base + [0.03], cov1), "dry_friction", [], ()) is None
    # an undetermined size (an infinite covariance: the bounds reject it) gets no verdict from this rule
    assert _size_unresolved(fit(("dry_friction",), base + [0.005], np.full((3, 3), np.inf)), "dry_friction",
                            [], ()) is None
    # bridge_nonlinearity:beam's records parameters: q_beam_V and zero_beam_V, correlation 0.995
    assert len(record_parameters_of("bridge_nonlinearity:beam")) == 2
    s1, s2, rho = 1.0, 1.0, 0.995
    cov2 = np.zeros((4, 4))
    cov2[:2, :2] = np.diag([1e-6, 1e-6])
    cov2[2:, 2:] = [[s1 * s1, rho * s1 * s2], [rho * s1 * s2, s2 * s2]]
    # each 1.5 se from zero, but along the direction the correlation leaves narrow: Wald chi2 about 450
    x2 = base + [1.5, -1.5]
    assert _size_unresolved(fit(("bridge_nonlinearity:beam",), x2, cov2), "bridge_nonlinearity:beam", [], ()) is None
    x3 = base + [1.5, 1.5]  # along the wide direction: chi2 2.26 on 2 dof, zero within its errors
    assert _size_unresolved(fit(("bridge_nonlinearity:beam",), x3, cov2), "bridge_nonlinearity:beam", [], ())
    assert _size_unresolved(fit(("sting_motion:records",), base + [1e-9] * 5, np.eye(7)), "sting_motion:records",
                            [], ()) is None


@pytest.mark.parametrize("seed", [1, 6])
def test_a_nearly_rigid_stings_unreachable_pole_is_left_out_from_the_first_fit(tmp_path, seed):
    """A clean rig whose sting is nearly rigid (EI 3e7 to 7e7 lb-ft^2: its plunge mode near or above the 1 kHz
    records' Nyquist frequency): the free records' second pole is not one the model can reach. Its rows were
    kept from the first fit whenever the baseline had the sting moving, and the fit then asked for a tip
    inertia of 8 slug-ft^2 or reported the clean rig unexplained (chi2 1.45e6). Now they are left out, as they
    already were when the sting joined at a later step: nothing concealed, nothing reported."""
    from stingcal.concealed import case_spec
    from stingcal.simulator import simulate_campaign, spec_from_dict

    raw = case_spec(None, 0.0, seed, sting_variant="rigid", flexure_unload=True)
    assert raw["truth"]["sting"]["EI_lbft2"] > 3e7
    camp = load_campaign(simulate_campaign(spec_from_dict(raw), tmp_path / "c", seed=seed))
    d = diagnose_campaign(camp, ("sting_motion", "load_dependent_stiffness"))
    assert [f.term for f in d.findings] == [] and d.unexplained == []
    assert d.residuals["sting_poles_used"] is False
