"""Vacuum tare against the simulator's truth: the paper's bench configuration and its sting correction."""

import copy
import math
import tomllib
from pathlib import Path

import pytest

from stingcal.calibration import calibrate
from stingcal.errors import FitError
from stingcal.formats import load_campaign
from stingcal.simulator import simulate_campaign, spec_from_dict
from stingcal.tare import combine_constants, tare_from_records
from conftest import rigid_sting_readings

BASE = tomllib.loads(Path("sample_loads/paper_rig.toml").read_text())
I_Y = BASE["truth"]["I_y_slugft2"]
OMEGA_NF = math.sqrt(938.0 / I_Y)


def run(run_id, technique, f_hz=None, damper=None, condition=None):
    r = {"run_id": run_id, "technique": technique, "condition": condition or ("bench" if damper else "vacuum"),
         "recorded_at": "2026-12-02T09:00:00Z", "amplitude_deg": 1.0 if technique == "forced" else 2.0,
         "duration_s": 4.0, "sample_rate_hz": 1000.0, "steady": True, "noise_V": 2e-3, "adc_bits": 16}
    if f_hz:
        r["frequency_hz"] = f_hz
    if damper is not None:
        r["damper"] = {"damping_ftlbs_per_rad": damper}
    return r


TARE_RUNS = [run("R-1", "forced", 6.0), run("R-2", "forced", 7.5), run("R-3", "forced", 9.0), run("R-4", "free"),
             run("R-5", "forced", 7.5, damper=-0.35), run("R-6", "forced", 7.5, damper=-0.20),
             run("R-7", "free", damper=-0.35)]


def spec(beta=0.0, runs=TARE_RUNS, rigid=False):
    raw = copy.deepcopy(BASE)
    raw["truth"]["sting"]["beta_s"] = beta
    if rigid:
        del raw["truth"]["sting"]
        raw["bench"] = [b for b in raw["bench"] if b["kind"] != "sting"]
        raw["rig"]["sting_gage_instrumented"] = False
    raw["runs"] = runs
    return raw


def campaign(tmp_path, seed=1, beta=0.0, runs=TARE_RUNS, rigid=False):
    folder = simulate_campaign(spec_from_dict(spec(beta, runs, rigid)), tmp_path / f"c{seed}", seed=seed)
    camp = load_campaign(folder)
    cs = calibrate(camp.bench)
    return camp, cs


def tare(camp, cs, sting="measured"):
    return tare_from_records(camp.runs, [camp.model_for(r) for r in camp.runs], cs, sting=sting)


@pytest.mark.parametrize("seed", [1, 2])
def test_corrected_omega_nf_is_true_and_uncorrected_is_low(tmp_path, seed):
    camp, cs = campaign(tmp_path, seed)
    tf = tare(camp, cs)
    assert abs(tf.omega_nf - OMEGA_NF) < 3 * tf.omega_nf_se
    assert abs(tf.I_y - I_Y) < 3 * tf.I_y_se
    assert abs(tf.M_thetadot_f - (-0.040)) < 4 * tf.M_thetadot_f_se
    # the paper's direction: without the sting correction omega_nf comes out low (49.72 against 53.92), between
    # the rigid readings of its records the true model gives (47.24 rad/s at 9 Hz to 51.43 at 6 Hz)
    readings = rigid_sting_readings(spec())
    assert min(readings.values()) - 3 * tf.rigid.omega_nf_se < tf.rigid.omega_nf
    assert tf.rigid.omega_nf < max(readings.values()) + 3 * tf.rigid.omega_nf_se < 0.955 * OMEGA_NF
    assert abs(tf.rigid.omega_nf - OMEGA_NF) > 100 * tf.rigid.omega_nf_se


def test_one_I_y_only_when_corrected(tmp_path):
    """Several frequencies and damper settings: one I_y with the sting correction, a drifting one without."""
    camp, cs = campaign(tmp_path, 3)
    tf = tare(camp, cs)
    assert tf.one_I_y, tf.p_one_I_y
    assert not tf.rigid.one_I_y and tf.rigid.p_one_I_y < 1e-6
    forced = sorted((r for r in tf.rigid.records if r.technique == "forced" and r.damper_known is None),
                    key=lambda r: r.s.imag)
    assert forced[0].I_y < forced[1].I_y < forced[2].I_y  # rigid-sting I_y drifts with frequency


def test_damper_runs_measured_against_known_damping(tmp_path):
    camp, cs = campaign(tmp_path, 4)
    tf = tare(camp, cs)
    dampers = [r for r in tf.records if r.damper_known is not None]
    assert len(dampers) == 3
    for r in dampers:  # the records' own standard error: 0.05 % forced, 3 % free
        assert abs(r.damper_fit - r.damper_known) < 3 * r.damper_se, (r.run_id, r.damper_fit, r.damper_se)
    rigid = [r for r in tf.rigid.records if r.damper_known is not None]
    assert any(abs(r.damper_fit / r.damper_known - 1) > 0.05 for r in rigid)


def test_rigid_rig_tare_matches_closed_form(tmp_path):
    runs = [run("R-1", "forced", 6.0), run("R-2", "forced", 9.0), run("R-3", "free")]
    camp, cs = campaign(tmp_path, 5, runs=runs, rigid=True)
    tf = tare(camp, cs, sting="none")
    assert abs(tf.I_y - I_Y) < 3 * tf.I_y_se
    assert abs(tf.M_thetadot_f + 0.040) < 3 * tf.M_thetadot_f_se
    assert tf.one_I_y


def test_combined_constants_carry_the_joint_covariance(tmp_path):
    camp, cs = campaign(tmp_path, 6)
    tf = tare(camp, cs)
    c = combine_constants(cs, tf)
    assert c.I_y == tf.I_y and c.stderr("I_y") == pytest.approx(tf.I_y_se)
    i, j = c.cov_names.index("I_y"), c.cov_names.index("M_theta_f")
    assert abs(c.cov[i, j]) > 0  # I_y is correlated with the flexure stiffness it was fitted with
    assert c.J_t == pytest.approx(0.010, abs=4 * tf.J_t_se)


def test_wind_run_is_refused(tmp_path):
    camp, cs = campaign(tmp_path, 7, runs=[run("R-1", "forced", 6.0), run("R-2", "forced", 7.5)])
    wind = copy.deepcopy(camp.runs[0])
    wind.header = type(wind.header)(**{**wind.header.__dict__, "condition": "wind", "run_id": "R-9"})
    with pytest.raises(FitError, match="R-9 is a wind run"):
        tare_from_records([wind], [camp.rig.model], cs)


def test_tip_inertia_is_left_out_with_a_note_when_the_records_cannot_carry_it(tmp_path):
    """A sting 1000 times stiffer than the reference (a blind case whose default tare once failed with a
    singular matrix): J_t does nothing the records can see, so the default tare leaves it out and says so;
    asking for it explicitly is an error that names it."""
    from stingcal.concealed import write_case
    from stingcal.tare import tare_campaign

    camp = load_campaign(write_case(tmp_path / "c", "sting_motion", 7.4e-4, 56731232))
    cs = calibrate(camp.bench)
    tf = tare_campaign(camp, cs)
    assert "sting_mode" not in tf.terms and tf.J_t is None
    assert any("sting_mode left out" in n for n in tf.notes)
    assert abs(tf.M_thetadot_f - camp_truth_Mtd(56731232)) < 3 * tf.M_thetadot_f_se
    with pytest.raises(FitError, match="do not determine J_t"):
        tare_campaign(camp, cs, terms=("sting_mode",))


def camp_truth_Mtd(seed):
    from stingcal.concealed import case_spec

    return case_spec("sting_motion", 7.4e-4, seed)["truth"]["flexure"]["M_thetadot_f_ftlbs_per_rad"]
