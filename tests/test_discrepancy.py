"""The missing-physics finder on concealed effects, look-alikes, clean data and unexplained mismatches."""

import json
import math

import pytest
from typer.testing import CliRunner

from stingcal.concealed import EFFECT_SIZES, baseline_for, write_case
from stingcal.discrepancy import CATALOGUE, diagnose_campaign
from stingcal.formats import load_campaign
from stingcal_cli.main import app

IDS = ["sting_motion", "load_dependent_stiffness", "unbalance", "gravity_pendulum", "dry_friction", "amplitude_damping",
       "channel_delay", "bridge_crosstalk", "bridge_nonlinearity", "hysteresis", "zero_drift", "sting_mode",
       "sting_damping"]


def size_at(effect: str, frac: float) -> float:
    es = EFFECT_SIZES[effect]
    return math.exp(math.log(es.low) + frac * (math.log(es.high) - math.log(es.low)))


def diagnose_case(tmp_path, effect, frac, seed):
    folder = write_case(tmp_path / "c", effect, size_at(effect, frac) if effect else 0.0, seed)
    return diagnose_campaign(load_campaign(folder), baseline_for(effect))


def test_catalogue_names_every_effect_with_explanation_terms_and_signature():
    assert set(IDS) <= set(CATALOGUE)
    for h in CATALOGUE.values():
        assert len(h.explanation) > 80 and h.terms and h.signature and h.scope in ("bench", "records", "both")


# the effect, a look-alike it must not be taken for, a size (fraction up its log range) and a seed
CASES = [
    ("sting_motion", "unbalance", 0.6, 11),
    ("load_dependent_stiffness", "bridge_nonlinearity", 0.6, 12),
    ("unbalance", "gravity_pendulum", 0.8, 13),
    ("gravity_pendulum", "unbalance", 0.85, 14),
    ("dry_friction", "channel_delay", 0.8, 15),
    ("amplitude_damping", "dry_friction", 0.6, 23),
    ("channel_delay", "dry_friction", 0.7, 16),
    ("bridge_crosstalk", "channel_delay", 0.85, 17),
    ("bridge_nonlinearity", "hysteresis", 0.6, 18),
    ("hysteresis", "zero_drift", 0.8, 19),
    ("zero_drift", "hysteresis", 0.8, 20),
    ("sting_mode", "unbalance", 0.8, 21),
    ("sting_damping", "channel_delay", 0.7, 22),
]


@pytest.mark.parametrize("effect, look_alike, frac, seed", CASES, ids=[c[0] for c in CASES])
def test_concealed_effect_is_found_and_not_confused(tmp_path, effect, look_alike, frac, seed, shared_diagnoses):
    d = diagnose_case(tmp_path, effect, frac, seed)
    assert d.findings, (effect, d.to_dict())
    top = d.findings[0]
    assert top.effect == effect, [f.effect for f in d.findings]
    assert look_alike not in [f.effect for f in d.findings]
    assert top.p_value < 1e-3 and top.rms_after < top.rms_before
    assert top.where["records"] or top.where["sessions"]


# 1646015075 and 229645474: clean blind cases whose sting-pole fit once stalled (residual 1e9 x noise)
@pytest.mark.parametrize("seed", [31, 32, 33, 1646015075, 229645474])
def test_clean_campaign_comes_out_clean(tmp_path, seed):
    d = diagnose_case(tmp_path, None, 0.0, seed)
    assert not d.mismatch_found, d.to_dict()
    assert d.residuals["rms_end"] < 1.5  # at the noise floor (whitened units)


def test_sting_damping_size_is_recovered(tmp_path, shared_diagnoses):  # the sting_damping case above
    beta = size_at("sting_damping", 0.7)
    d = diagnose_case(tmp_path, "sting_damping", 0.7, 22)
    par = next(f for f in d.findings if f.effect == "sting_damping").parameters["sting_beta"]
    assert abs(par["value"] - beta) < 3 * par["stderr"], (par, beta)


def test_an_outlying_point_is_an_unexplained_mismatch_not_a_guess(tmp_path):
    folder = write_case(tmp_path / "c", None, 0.0, 41)
    import pandas as pd

    p = folder / "bench" / "B-0001.csv"
    df = pd.read_csv(p)
    df.loc[7, "beam_V"] += 0.02  # a misread point, 100 times the bench noise
    df.to_csv(p, index=False)
    d = diagnose_campaign(load_campaign(folder), baseline_for(None))
    assert d.mismatch_found and not d.findings
    (u,) = d.unexplained
    assert u["where"]["sessions"] == ["B-0001"] and "points [8]" in u["where"]["detail"]


def test_diagnose_on_a_20_record_campaign(tmp_path):
    """A 20-record campaign is diagnosed right.  Its time is a benchmark's to measure, not a test's (a wall-clock
    bound fails on a loaded machine and proves nothing on an idle one): benchmarks/concealed/groups.py records
    each case's diagnosis time."""
    folder = write_case(tmp_path / "c", "sting_damping", size_at("sting_damping", 0.6), 51, n_runs=20)
    camp = load_campaign(folder)
    assert len(camp.runs) == 20
    d = diagnose_campaign(camp, baseline_for("sting_damping"))
    assert d.findings and d.findings[0].effect == "sting_damping"


def test_diagnose_cli_json_shape_on_the_sample(tmp_path):
    r = CliRunner().invoke(app, ["diagnose", "sample_loads/paper_rig", "--json", "--plots", str(tmp_path)])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["mismatch_found"] is True
    effects = [f["effect"] for f in d["findings"]]
    # the sample hides 1 % sting damping (and has the paper's sting motion and load-dependent stiffness)
    assert effects[:3] == ["load_dependent_stiffness", "sting_motion", "sting_damping"]
    f = d["findings"][2]
    assert set(f) >= {"effect", "where", "explanation", "parameters", "statistic", "p_value", "rms_before",
                      "rms_after"}
    assert set(f["where"]) >= {"records", "sessions", "channel", "detail"}
    assert f["parameters"]["sting_beta"]["unit"] == "s"
    assert abs(f["parameters"]["sting_beta"]["value"] - 1.5e-4) < 1e-5  # sample_loads/paper_rig.toml: beta_s
    assert (tmp_path / "diagnose_records.png").exists()
    bad = CliRunner().invoke(app, ["diagnose", "sample_loads/paper_rig", "--baseline", "wobble"])
    assert bad.exit_code == 1 and "unknown baseline effect" in bad.output



def test_a_channel_the_data_cannot_pick_is_reported_as_uncertain(tmp_path):
    """A 1.5 us lag on beam_V (near threshold): on this seed the sting_V lag fits slightly better, so
    the finding names the true channel as an alternative; at 2.5 us the channel is certain."""
    weak = diagnose_campaign(load_campaign(write_case(tmp_path / "w", "channel_delay", 1.5e-6, 41)),
                             baseline_for("channel_delay"))
    f = weak.findings[0]
    assert f.effect == "channel_delay"
    named = {f.where["channel"]} | {a["channel"] for a in f.where.get("alternatives", [])}
    assert "beam_V" in named and len(named) == 2 and "not certain" in f.where["detail"]
    strong = diagnose_campaign(load_campaign(write_case(tmp_path / "s", "channel_delay", 2.5e-6, 41)),
                               baseline_for("channel_delay"))
    assert strong.findings[0].where["channel"] == "beam_V" and "alternatives" not in strong.findings[0].where


def test_diagnose_catalogue_lists_every_effect_without_a_campaign():
    r = CliRunner().invoke(app, ["diagnose", "--catalogue", "--json"])
    assert r.exit_code == 0, r.output
    assert [row["effect"] for row in json.loads(r.stdout)] == list(CATALOGUE)
    missing = CliRunner().invoke(app, ["diagnose"])
    assert missing.exit_code == 2 and "campaign folder" in missing.output


def test_noise_free_case_differs_only_by_the_noise(tmp_path):
    """The scoring's premise: noise_scale=1e-6 gives the same rig and physics, with the noise gone."""
    a = load_campaign(write_case(tmp_path / "a", "hysteresis", 2e-3, 77))
    b = load_campaign(write_case(tmp_path / "b", "hysteresis", 2e-3, 77, noise_scale=1e-6))
    beam_a, beam_b = (next(s for s in c.bench if s.header.kind == "beam").points for c in (a, b))
    diff = (beam_a["beam_V"] - beam_b["beam_V"]).to_numpy()
    noise_V = diff.std(ddof=1)
    assert 0.5e-4 < noise_V < 4e-4  # the bench noise of the cases is a tenth of the records' 1-3 mV
    assert abs(diff.mean()) < 4 * noise_V / len(diff) ** 0.5  # no offset: the hysteresis is in both
    ra, rb = a.runs[0].channels["flexure_V"], b.runs[0].channels["flexure_V"]
    assert 1e-3 * 0.5 < (ra - rb).std() < 3e-3 * 1.5


def test_accepted_model_leaves_only_noise(tmp_path):
    """After the finder adds channel_delay, the same fit on the noise-free case leaves (almost) nothing:
    the expected residual RMS is at the noise floor. Without the delay term it is far above it."""
    from stingcal.discrepancy import records_misfit

    size = size_at("channel_delay", 0.7)
    camp = load_campaign(write_case(tmp_path / "c", "channel_delay", size, 16))
    clean = load_campaign(write_case(tmp_path / "n", "channel_delay", size, 16, noise_scale=1e-6))
    d = diagnose_campaign(camp, baseline_for("channel_delay"))
    r = d.residuals
    assert d.findings[0].effect == "channel_delay" and "channel_delay:beam_V" in r["effects"]
    m = records_misfit(camp, clean, tuple(r["effects"]), tuple(r["bench_effects"]), r["sting_poles_used"])
    assert m["expected_ratio"] < 1.05
    without = tuple(e for e in r["effects"] if not e.startswith("channel_delay"))
    m0 = records_misfit(camp, clean, without, tuple(r["bench_effects"]), r["sting_poles_used"])
    assert m0["expected_ratio"] > 3


@pytest.mark.parametrize("k", [0.0, 0.2, 0.5, 2.0])
def test_dual_input_relay_gains_match_harmonic_averaging(k):
    """Friction's equivalent damping on two modes against the fundamental of sign(x) computed directly."""
    import numpy as np

    from stingcal.effects.structural import relay_gains as _relay_gains

    t = np.linspace(0, 600 * np.pi, 1_200_001)
    r = np.sqrt(7.3)  # incommensurate frequencies
    y = np.sign(np.cos(t) + k * np.cos(r * t + 0.3))
    N_a = 2 * np.mean(y * np.cos(t))
    N_b = 2 * np.mean(y * np.cos(r * t + 0.3)) / k if k else 2 / np.pi  # k = 0: the incremental-gain limit
    g_a, g_b = _relay_gains(1.0, 1.0, k)
    assert g_a == pytest.approx(N_a, rel=2e-3) and g_b == pytest.approx(N_b, rel=1e-2)


@pytest.mark.parametrize("k", [0.0, 0.2, 0.5, 2.0, 6.0])
def test_two_mode_square_damping_gains_match_harmonic_averaging(k):
    """Velocity-squared damping's equivalent damping on two modes against the fundamentals of |x| x
    computed directly over a long incommensurate record."""
    import numpy as np

    from stingcal.effects.structural import square_gains as _square_gains

    t = np.linspace(0, 600 * np.pi, 1_200_001)
    r = np.sqrt(7.3)
    x = np.cos(t) + k * np.cos(r * t + 0.3)
    y = np.abs(x) * x
    N_a = 2 * np.mean(y * np.cos(t))
    N_b = 2 * np.mean(y * np.cos(r * t + 0.3)) / k if k else 4 / np.pi  # k = 0: the incremental gain 2 <|x|>
    g_a, g_b = _square_gains(1.0, 1.0, k)
    assert g_a == pytest.approx(N_a, rel=3e-3) and g_b == pytest.approx(N_b, rel=1e-2)
    if k == 0.0:
        assert g_a == pytest.approx(8 / (3 * np.pi), rel=1e-3)  # the single-input describing function


def test_amplitude_damping_is_not_taken_for_negative_friction(tmp_path):
    """Velocity-squared damping: damping that grows with amplitude, which dry friction can only mimic with a
    negative friction moment (energy fed in).  That candidate is rejected as non-physical and the
    squared damping is found with its size."""
    c_2 = size_at("amplitude_damping", 0.7)
    d = diagnose_case(tmp_path, "amplitude_damping", 0.7, 24)
    assert [f.effect for f in d.findings] == ["amplitude_damping"] and not d.unexplained
    par = d.findings[0].parameters["c_2"]
    assert abs(par["value"] - c_2) < 4 * par["stderr"] + 0.03 * c_2
    rejected = [t for t in d.candidates_tested if t["effect"] == "dry_friction" and "rejected" in t]
    assert rejected, "dry friction fits this case only with M_c < 0"


def test_damping_gains_predict_the_fitted_decay_of_one_mode():
    """A decay dA/dt = lam_v A - beta (unit frequency: the relay's gain is 4 / (pi A)) fitted as one
    exponential: lam_fit = lam_v - (pi / 4) beta g, g the gain the fit sees."""
    import numpy as np
    from scipy.optimize import least_squares

    from stingcal.effects.structural import damping_gains as _damping_gains

    u = np.linspace(-1, 1, 2001)
    for lam_v, beta in ((-0.5, 0.01), (-1.0, 0.05), (-0.2, 0.03)):
        A = (1 - beta / lam_v) * np.exp(lam_v * u) + beta / lam_v  # exact envelope, A(0) = 1
        a, lam = least_squares(lambda p: p[0] * np.exp(p[1] * u) - A, [1.0, lam_v]).x
        pred = lam_v - math.pi / 4 * beta * _damping_gains(a, 0.0, lam, lam, -1.0, 1.0)[0]
        assert abs(pred - lam) < 0.02 * abs(lam - lam_v)  # within 2 % of the friction's share


@pytest.mark.parametrize("EI_factor, M_thetadot_f, M_c", [(1.0, -0.04, 0.01), (1.0, -0.3, 0.01), (0.5, -0.04, 0.02)])
def test_damping_gains_predict_both_fitted_poles_of_a_released_rig(EI_factor, M_thetadot_f, M_c):
    """A flexible-sting rig released with dry friction: the shift friction gives each fitted pole (model
    and sting mode, the demodulation's two-pole fit on the flexure signal) against the frictionless
    eigenvalues moved by the gains' equivalent damping.  The heavily damped case drifts the two modes'
    amplitude ratio by e^{0.1} over the span; the soft sting has them about equal (the relay's inputs
    swap roles)."""
    import numpy as np

    from stingcal.demod import demod_free
    from stingcal.effects.structural import damping_gains as _damping_gains
    from stingcal.model import Body, Flexure, RigDynamics, Sting, modes
    from stingcal.simulator import Effects, simulate_motion

    EI = 29e6 * 144 * math.pi * (1.5 / 12) ** 4 / 64 * EI_factor
    dyn = RigDynamics(Body(0.3, 0.6, 0.3), Flexure(-938.0, M_thetadot_f),
                      Sting.cantilever(2.4, EI, m_t=0.3, J_t=0.01, beta=0.0, d=0.5))
    t = np.arange(3000) / 1000.0

    def demod(mc):
        m = simulate_motion(dyn, t, "free", theta_0=0.02, effects=Effects(coulomb_friction_ftlb=mc))
        return demod_free(t, {"flexure_V": m.q[0]})

    d0, d1 = demod(0.0), demod(M_c)
    pole = complex(*d1.sting_mode)

    def eig_near(p0, Md):
        return min((m.eigenvalue for m in modes(dyn.with_(flexure=Flexure(-938.0, Md)))), key=lambda p: abs(p - p0))

    V_a = d1.omega_d * abs(d1.phasors["flexure_V"])
    k = d1.extra["sting_to_model_amplitude"] * abs(pole) / abs(complex(d1.lam, d1.omega_d))
    g = _damping_gains(V_a, k, d1.lam, pole.real, d1.t_span[0] - d1.t_ref, d1.t_span[1] - d1.t_ref)
    fitted = [(d1.lam, complex(d0.lam, d0.omega_d), g[0]), (pole.real, complex(*d0.sting_mode), g[1])]
    for lam_friction, frictionless, gain in fitted:
        p0 = eig_near(frictionless, M_thetadot_f)
        pred = eig_near(p0, M_thetadot_f - M_c * gain).real - p0.real
        assert pred == pytest.approx(lam_friction - frictionless.real, rel=0.03)
