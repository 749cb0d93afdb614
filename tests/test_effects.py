"""Each catalogue term, one definition: the reduction corrects a simulated wind record for it.

Independent truth: the simulator's parameters.  Every record term is simulated into a Mach 2.5 wind
record of the paper's rig; the reduction with the term at its true value recovers D and M_alpha within
3 stated standard errors, and without it (the same record, the same constants) it is off by more than 5:
so each test can fail.
"""

import math
from dataclasses import replace

import numpy as np
import pytest

from stingcal.effects import EFFECTS, check_terms, parameters_of, parse_terms, record_parameters_of, version_for
from stingcal.effects.base import RecordInfo
from stingcal.errors import InputDataError
from stingcal.model import G_ACCEL_FPS2
from stingcal.reduction import reduce_demod
from stingcal.simulator import Effects
from conftest import paper_sting
from test_reduction import consts, run, wind

NOISE = 2e-3

# term, what the simulator hides, how the rig differs, the term's parameters at their true values
CASES = [
    ("channel_delay:beam_V", Effects(channel_delay_s={"beam_V": 2e-4}), {}, {"tau_beam_V": 2e-4}),
    ("channel_delay:sting_V", Effects(channel_delay_s={"sting_V": 4e-4}), {}, {"tau_sting_V": 4e-4}),
    ("bridge_crosstalk:sting_V", Effects(crosstalk={"sting_V": {"beam_V": 0.05}}), {}, {"k_sting_V": 0.05}),
    ("dry_friction", Effects(coulomb_friction_ftlb=0.02), {}, {"M_c": 0.02}),
    ("amplitude_damping", Effects(quadratic_damping=0.03), {}, {"c_2": 0.03}),
    ("gravity_pendulum", Effects(), {"z_cg": 0.1}, {"m_g_z_cg": 0.6 * G_ACCEL_FPS2 * 0.1}),
    ("unbalance", Effects(), {"dx_cg": 0.15}, {"delta_x_cg": 0.15}),
    ("sting_damping", Effects(), {"beta": 4e-4}, {"sting_beta": 4e-4}),
    ("sting_mode", Effects(), {"J_t": 0.08}, {"J_t": 0.08}),
]


@pytest.mark.parametrize("term, hidden, rig, params", CASES, ids=[c[0] for c in CASES])
def test_the_reduction_corrects_a_wind_record_for_each_records_term(paper_dyn, t0, term, hidden, rig, params):
    sting = paper_sting(beta=rig.get("beta", 0.0))
    if "J_t" in rig:
        sting = replace(sting, J_t=rig["J_t"])
    body = replace(paper_dyn.body, z_cg=rig.get("z_cg", 0.0), x_cg=paper_dyn.body.x_cg + rig.get("dx_cg", 0.0))
    dyn, ctx = wind(paper_dyn.with_(sting=sting, body=body))
    ctx = replace(ctx, x_cg=paper_dyn.body.x_cg)  # what the headers say: the offset is concealed
    rec, dm = run(dyn, t0, "forced", noise=NOISE, rng=np.random.default_rng(7), effects=hidden)
    truth = {"D": dyn.aero.D, "M_alpha": dyn.aero.M_alpha}
    fields = {k: v for k, v in params.items() if k in ("sting_beta", "J_t")}
    others = {k: v for k, v in params.items() if k not in fields}
    base = consts(dyn, **{k: 0.0 for k in fields})  # the term's own field left out
    with_term = replace(base, **fields, terms=(term,), params=others)
    red = reduce_demod(dm, with_term, ctx, sting="measured")
    for k in ("D", "M_alpha"):
        assert abs(red.values[k] - truth[k]) < 3 * red.stderr[k] + 1e-9 * abs(truth[k]), (k, red.values[k], truth[k])
    assert red.terms == (term,)
    bare = reduce_demod(dm, base, ctx, sting="measured")
    off = max(abs(bare.values[k] - truth[k]) / bare.stderr[k] for k in ("D", "M_alpha"))
    assert off > 5, f"{term} leaves the reduction within {off:.1f} standard errors: the test cannot fail"


def test_nonlinear_bridge_local_slope_matches_the_fundamental_of_the_curve():
    """A bridge V - zero = b1 (x + q x^2) read about a mean load x0: the record's phasor is b1 (1 + 2 q x0)
    times the load's.  The hook's correction against a least-squares fundamental of the simulated curve."""
    e = EFFECTS["bridge_nonlinearity"]
    b1, q, zero, K = 1 / 1.2, 0.004, 0.012, 1.2  # beam bridge: x = K (V - zero) to first order
    t = np.arange(4000) / 2000.0  # 18 whole cycles
    omega, x0, A = 2 * math.pi * 9, 6.0, 3.0
    x = x0 + A * np.cos(omega * t)
    v = zero + b1 * (x + q * x * x)
    X = np.column_stack([np.cos(omega * t), np.sin(omega * t), np.ones_like(t)])
    c = np.linalg.lstsq(X, v, rcond=None)[0]
    ph = {"beam_V": complex(c[0], -c[1])}
    info = RecordInfo(means_V={"beam_V": float(v.mean())})
    consts_ = type("C", (), {"K_b": K})()
    e.phasors("beam", {"q_beam_V": q, "zero_beam_V": zero}, 1j * omega, ph, info, consts_)
    assert abs(ph["beam_V"]) * K == pytest.approx(A, rel=1e-9)  # the corrected phasor reads the true load


def test_term_references_are_checked_and_each_names_where_it_lives():
    assert parse_terms("sting_damping, channel_delay:beam_V") == ("channel_delay:beam_V", "sting_damping")
    assert check_terms(["channel_delay"]) and check_terms(["wobble"]) and check_terms(["sting_damping:beam_V"])
    with pytest.raises(InputDataError, match="--with.*wobble"):
        parse_terms("wobble")
    assert version_for("hysteresis:beam") == "calibration" and version_for("bridge_crosstalk:beam") == "calibration"
    assert version_for("bridge_crosstalk:sting_V") == "tare" and version_for("dry_friction") == "tare"
    for e in EFFECTS.values():  # one definition each: explanation, terms, signature and what the reduction does
        assert e.explanation and e.terms and e.signature and e.correction and e.family in (
            "bridges", "structural", "sting", "channel", "generic")
    assert [p.name for p in record_parameters_of("bridge_nonlinearity:beam")] == ["q_beam_V", "zero_beam_V"]
    assert [p.name for p in parameters_of("hysteresis:beam")] == ["beam_V:unload"]
    assert {p.sign for p in record_parameters_of("dry_friction")} == {1}
