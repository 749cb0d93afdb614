"""The reduction's outputs against the equations written out (benchmarks/mutation: the functions of
``stingcal.reduction`` the fast files did not reach).  Records are built from physics.md section 4: with the
sting taken as rigid (``eps = W_r = 0``) the moment equation at ``s = i omega`` is

    B = -omega^2 I_y - M_theta_f - i omega (M_thetadot_f + D) - M_alpha

so ``D = -Im(B)/omega - M_thetadot_f`` and ``M_alpha = -omega^2 I_y - M_theta_f - Re(B)`` with
``B = K_b beam / (K_f flex)``: the values, their first-order standard errors (the partial derivatives by
hand), the Welch-Satterthwaite degrees of freedom and the t intervals follow in closed form.  With a moving
sting the records come from numpy's solve of the moment equation and eqs. 15-20 written out."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.stats

from stingcal.demod import ForcedDemod, FreeDemod, demod_record
from stingcal.errors import InputDataError
from stingcal.formats import ModelInfo, RunHeader, StaticLoads
from stingcal.model import Body, Flexure, RigDynamics
from stingcal.reduction import (Constants, RunContext, channel_means, default_sting_source,
                                demod_vector, hold_stderr, reduce_demod, reduce_demodulated, reduce_record,
                                scale_warning)
from stingcal.simulator import Bridges, simulate_record
from conftest import moving_sting_record

KB, KF, F = 1.2, 0.007, 0.5  # ft-lb/V, rad/V, the flexure phasor [V] (real)
I_Y, MTF, MTD = 0.32, -938.0, -0.04
D_TRUE, MA_TRUE = -0.6, -210.0
SIG = 1e-4  # V, the beam phasor's standard error per component
Q, V, AREA, CHORD, SPAN = 410.0, 1960.0, 0.974, 0.866, 1.5
COV_NAMES = ("K_b", "K_f", "M_theta_f", "I_y", "M_thetadot_f")
COV = np.array([[1e-6, 0, 0, 0, 0], [0, 4e-12, 0, 0, 0], [0, 0, 4.0, 1.2e-3, 0], [0, 0, 1.2e-3, 1e-6, 0],
                [0, 0, 0, 0, 4e-6]])


def consts(**kw) -> Constants:
    return Constants(**{**dict(K_b=KB, K_f=KF, M_theta_f=MTF, I_y=I_Y, M_thetadot_f=MTD), **kw})


def wind(plane="pitch") -> RunContext:
    return RunContext(m=0.6, x_cg=0.39, V=V, q=Q, area=AREA, length=CHORD if plane == "pitch" else SPAN, plane=plane)


def forced(omega, B, omega_se=0.0, t_start=0.0, sting=None) -> ForcedDemod:
    ph = {"flexure_V": complex(F), "beam_V": B * KF * F / KB}
    cov = {"flexure_V": np.zeros((2, 2)), "beam_V": SIG**2 * np.eye(2)}
    if sting is not None:
        ph["sting_V"], cov["sting_V"] = sting, np.zeros((2, 2))
    return ForcedDemod(omega=omega, omega_se=omega_se, phasors=ph, phasor_cov=cov, noise_V={k: 1e-3 for k in ph},
                       t_start=t_start, n_samples=4000)


def rigid_B(omega, D=D_TRUE, Ma=MA_TRUE, Mtd=MTD):
    return -omega**2 * I_Y - MTF - 1j * omega * (Mtd + D) - Ma


def rigid_partials(omega, B):
    """d(D, M_alpha) / d(K_b, K_f, M_theta_f, I_y, M_thetadot_f, omega, Re beam, Im beam), by hand."""
    gD = [-B.imag / (KB * omega), B.imag / (KF * omega), 0, 0, -1, B.imag / omega**2, 0, -KB / (KF * F * omega)]
    gM = [-B.real / KB, B.real / KF, -1, -omega**2, 0, -2 * omega * I_Y, -KB / (KF * F), 0]
    return np.array(gD), np.array(gM)


def test_a_rigid_sting_forced_record_is_the_moment_equation_with_its_errors_and_intervals():
    omega, omega_se = 55.0, 2e-3
    B = rigid_B(omega)
    dof = {"I_y": 6.0, "M_theta_f": 11.0, "K_b": 20.0}
    c = consts(cov=COV, cov_names=COV_NAMES, dof=dof)
    red = reduce_demod(forced(omega, B, omega_se), c, wind(), sting="none", run_id="R-3", condition="wind")
    assert (red.run_id, red.technique, red.condition, red.sting_source) == ("R-3", "forced", "wind", "none")
    assert red.s == 1j * omega and red.eps == 0 and red.W_r == 0 and red.Gamma_deg == 0.0
    assert red.values["D"] == pytest.approx(D_TRUE, rel=1e-12)
    assert red.values["M_alpha"] == pytest.approx(MA_TRUE, rel=1e-12)
    kd, ks = 2 * V / (Q * AREA * CHORD**2), 1 / (Q * AREA * CHORD)  # eq. 21
    assert red.values["Cmq_plus_Cmalphadot"] == pytest.approx(D_TRUE * kd, rel=1e-12)
    assert red.values["Cmalpha"] == pytest.approx(MA_TRUE * ks, rel=1e-12)
    full = np.zeros((8, 8))
    full[:5, :5] = COV
    full[5, 5] = omega_se**2
    full[6:, 6:] = SIG**2 * np.eye(2)
    in_dof = np.array([dof.get(n, math.inf) for n in COV_NAMES] + [math.inf] * 3)
    for (key, coef, k), g in zip((("D", "Cmq_plus_Cmalphadot", kd), ("M_alpha", "Cmalpha", ks)),
                                 rigid_partials(omega, B)):
        var = g @ full @ g
        # Welch-Satterthwaite over independent sources: K_b alone; M_theta_f and I_y correlated (0.6), one
        # source known as well as the worse of the two (6 dof), its share with the correlation
        u_mi = g[2:4] @ full[2:4, 2:4] @ g[2:4]
        nu = var**2 / ((g[0] ** 2 * full[0, 0]) ** 2 / in_dof[0] + u_mi**2 / 6.0)
        t = scipy.stats.t.ppf(0.975, nu)
        for name, scale in ((key, 1.0), (coef, k)):
            assert red.stderr[name] == pytest.approx(math.sqrt(var) * scale, rel=1e-5), name
            assert red.dof[name] == pytest.approx(nu, rel=1e-4), name
            lo, hi = red.ci95[name]
            v = red.values[name]
            assert (v - lo, hi - v) == pytest.approx((t * red.stderr[name],) * 2, rel=1e-9), name
        assert red.uncorrected[key] == pytest.approx(red.values[key], rel=1e-12) and red.correction[key] == 0.0
    assert red.stderr_scale == (1.0, "") and red.warnings == () and red.notes == () and red.terms == ()


def test_without_degrees_of_freedom_the_intervals_are_normal_and_the_dict_says_so():
    omega = 55.0
    red = reduce_demod(forced(omega, rigid_B(omega)), consts(), wind(), sting="none")
    gD, gM = rigid_partials(omega, rigid_B(omega))
    se_D, se_M = SIG * abs(gD[7]), SIG * abs(gM[6])
    assert red.stderr["D"] == pytest.approx(se_D, rel=1e-6) and red.stderr["M_alpha"] == pytest.approx(se_M, rel=1e-6)
    for n in ("D", "M_alpha", "Cmq_plus_Cmalphadot", "Cmalpha"):
        assert red.dof[n] == math.inf
        lo, hi = red.ci95[n]
        assert (red.values[n] - lo, hi - red.values[n]) == pytest.approx((1.959963984540054 * red.stderr[n],) * 2,
                                                                         rel=1e-12)
    d = red.to_dict()
    assert d["D_ftlbs_per_rad"] == {"value": red.values["D"], "stderr": red.stderr["D"],
                                    "ci95": list(red.ci95["D"]), "dof": None}
    assert d["M_alpha_ftlb_per_rad"]["value"] == red.values["M_alpha"]
    assert d["Cmalpha"]["stderr"] == red.stderr["Cmalpha"]
    assert d["frequency_rad_per_s"] == omega and d["decay_rate_per_s"] == 0.0
    assert d["stderr_scale"] == {"factor": 1.0, "source": "",
                                 "method": "none: every fit behind the versions passed its consistency test"}


def test_a_failed_fit_widens_every_error_by_its_birge_ratio_and_says_so():
    omega = 55.0
    dm = forced(omega, rigid_B(omega))
    plain = reduce_demod(dm, consts(), wind(), sting="none")
    red = reduce_demod(dm, consts(stderr_scale=2.5, stderr_scale_source="the tare fit"), wind(), sting="none")
    for n in ("D", "M_alpha", "Cmq_plus_Cmalphadot", "Cmalpha"):
        assert red.stderr[n] == pytest.approx(2.5 * plain.stderr[n], rel=1e-12)
        assert red.ci95[n][1] - red.values[n] == pytest.approx(1.959963984540054 * 2.5 * plain.stderr[n], rel=1e-12)
    text = ("standard errors and intervals widened by 2.5 (the Birge ratio sqrt(chi2/dof) of the tare fit): "
            "the model is known to be incomplete")
    assert red.warnings == (text,) and scale_warning(2.5, "the tare fit") == text
    assert scale_warning(1.5, "").endswith("of a fit behind the versions): the model is known to be incomplete")
    assert red.stderr_scale == (2.5, "the tare fit")
    assert red.to_dict()["stderr_scale"] == {"factor": 2.5, "source": "the tare fit",
                                             "method": "Birge ratio sqrt(chi2/dof) of the failed fit"}
    # a ratio below 1 never narrows them
    low = reduce_demod(dm, consts(stderr_scale=0.5, stderr_scale_source="x"), wind(), sting="none")
    assert low.stderr == plain.stderr and low.warnings == () and low.stderr_scale == (1.0, "")


def test_a_yaw_record_takes_the_span_and_flips_the_stiffness_sign():
    omega = 55.0
    red = reduce_demod(forced(omega, rigid_B(omega)), consts(), wind("yaw"), sting="none")
    assert "Cmalpha" not in red.values
    assert red.values["Cnr_minus_Cnbetadot_cos_alpha"] == pytest.approx(D_TRUE * 2 * V / (Q * AREA * SPAN**2),
                                                                         rel=1e-12)
    assert red.values["Cnbeta_cos_alpha"] == pytest.approx(-MA_TRUE / (Q * AREA * SPAN), rel=1e-12)
    d = red.to_dict()
    assert d["Cnbeta_cos_alpha"]["value"] == red.values["Cnbeta_cos_alpha"]
    assert d["Cnr_minus_Cnbetadot_cos_alpha"]["stderr"] == red.stderr["Cnr_minus_Cnbetadot_cos_alpha"]
    assert "Cmalpha" not in d and "Cmq_plus_Cmalphadot" not in d


def test_a_vacuum_record_has_no_coefficients():
    omega = 55.0
    B = rigid_B(omega, D=0.0, Ma=0.0)
    red = reduce_demod(forced(omega, B), consts(), RunContext(m=0.6, x_cg=0.39), sting="none", condition="vacuum")
    assert red.values["D"] == pytest.approx(0.0, abs=1e-12) and red.values["M_alpha"] == pytest.approx(0, abs=1e-9)
    for n in ("Cmq_plus_Cmalphadot", "Cmalpha"):
        assert red.values[n] is None and red.stderr[n] is None and red.uncorrected[n] is None
        assert red.correction[n] is None and n not in red.dof and n not in red.ci95
    d = red.to_dict()
    assert d["Cmalpha"] is None and d["Cmq_plus_Cmalphadot"] is None and d["condition"] == "vacuum"
    assert d["D_ftlbs_per_rad"]["ci95"] == list(red.ci95["D"])


def test_a_free_record_reduces_its_pole_with_the_poles_covariance():
    """``0 = s^2 I_y - M_theta_f - s (M_thetadot_f + D) - M_alpha`` at ``s = lambda + i omega_d``:
    ``D = 2 lambda I_y - M_thetadot_f``, ``M_alpha = (lambda^2 - omega_d^2) I_y - M_theta_f - lambda D``."""
    a, b, cc = I_Y, -(MTD + D_TRUE), -(MTF + MA_TRUE)
    s = (-b + 1j * math.sqrt(4 * a * cc - b * b)) / (2 * a)
    lam, om = s.real, s.imag
    cov_s = np.array([[4e-4, 1e-5], [1e-5, 9e-4]])
    dm = FreeDemod(lam=lam, omega_d=om, cov_s=cov_s, phasors={"flexure_V": complex(F)},
                   phasor_cov={"flexure_V": np.zeros((2, 2))}, noise_V={"flexure_V": 1e-3}, sting_mode=None,
                   sting_mode_status="not detected", n_samples=4000)
    red = reduce_demod(dm, consts(), wind(), sting="none", run_id="R-4")
    assert red.technique == "free" and red.s == s
    assert red.values["D"] == pytest.approx(D_TRUE, rel=1e-10)
    assert red.values["M_alpha"] == pytest.approx(MA_TRUE, rel=1e-10)
    gD = np.array([2 * I_Y, 0.0])
    gM = np.array([-D_TRUE, -2 * om * I_Y])  # d/d(lambda, omega_d), D's own dependence on lambda included
    assert red.stderr["D"] == pytest.approx(math.sqrt(gD @ cov_s @ gD), rel=1e-5)
    assert red.stderr["M_alpha"] == pytest.approx(math.sqrt(gM @ cov_s @ gM), rel=1e-5)
    assert red.notes == ("sting mode in the free record: not detected",)
    d = red.to_dict()
    assert d["decay_rate_per_s"] == lam and d["frequency_rad_per_s"] == om and d["technique"] == "free"


def test_a_forced_records_start_transient_and_a_generic_term_are_noted():
    """``generic:frequency_independent_loss`` adds ``-c/omega`` to the damping the record sees."""
    omega, c_loss = 55.0, 2.2
    B = rigid_B(omega, Mtd=MTD - c_loss / omega)
    c = consts(terms=("generic:frequency_independent_loss",), params={"generic_c_loss": c_loss},
               cov=np.array([[0.01]]), cov_names=("generic_c_loss",))
    red = reduce_demod(forced(omega, B, t_start=0.25), c, wind(), sting="none")
    assert red.values["D"] == pytest.approx(D_TRUE, rel=1e-12)
    assert red.stderr["D"] == pytest.approx(math.hypot(0.1 / omega, SIG * KB / (KF * F * omega)), rel=1e-5)
    assert red.notes == ("start transient skipped: fitted from t = 0.250 s",
                         "the model includes generic:frequency_independent_loss: generic term(s), not a named "
                         "effect (what the data showed, not a mechanism anyone has identified)")
    assert red.terms == ("generic:frequency_independent_loss",)
    assert red.to_dict()["terms"] == ["generic:frequency_independent_loss"]


STING = dict(d=0.4, dz_dF=-1.2e-6 * 40, dz_dM=-2.0e-6 * 40, dtheta_s_dF=2.0e-6 * 40, dtheta_s_dM=5.0e-6 * 40,
             J_t=2e-3, m_t=0.05, sting_beta=1.5e-4)


def test_the_calculated_sting_correction_is_the_change_from_the_rigid_sting_reduction():
    omega = 55.0
    s = 1j * omega
    c = consts(**STING)
    ctx = RunContext(m=0.6, x_cg=0.39, V=V, q=Q, area=AREA, length=CHORD, F_N_alpha=640.0, alpha_m=0.03)
    W, e, B = moving_sting_record(s, c, ctx, D_TRUE, MA_TRUE)
    red = reduce_demod(forced(omega, B), c, ctx, sting="calculated")
    assert red.sting_source == "calculated"
    assert abs(red.eps - e) < 1e-12 * abs(e) and abs(red.W_r - W) < 1e-12 * abs(W) and abs(e) > 0.01
    assert red.Gamma_deg == pytest.approx(math.degrees(np.angle(e)), rel=1e-9)
    assert red.values["D"] == pytest.approx(D_TRUE, rel=1e-9)
    assert red.values["M_alpha"] == pytest.approx(MA_TRUE, rel=1e-9)
    D0, M0 = -B.imag / omega - MTD, -omega**2 * I_Y - MTF - B.real  # the rigid-sting reading of the same B
    assert red.uncorrected["D"] == pytest.approx(D0, rel=1e-9) and red.uncorrected["M_alpha"] == pytest.approx(M0)
    assert red.correction["D"] == pytest.approx(D_TRUE - D0, rel=1e-7)
    assert red.correction["M_alpha"] == pytest.approx(MA_TRUE - M0, rel=1e-7)
    kd = 2 * V / (Q * AREA * CHORD**2)
    assert red.uncorrected["Cmq_plus_Cmalphadot"] == pytest.approx(D0 * kd, rel=1e-9)
    assert red.correction["Cmq_plus_Cmalphadot"] == pytest.approx((D_TRUE - D0) * kd, rel=1e-7)
    st = red.to_dict()["sting"]
    assert st == {"source": "calculated", "eps_abs": abs(red.eps), "Gamma_deg": red.Gamma_deg,
                  "eps_re": red.eps.real, "eps_im": red.eps.imag, "W_r_re_ft_per_rad": red.W_r.real,
                  "W_r_im_ft_per_rad": red.W_r.imag}
    assert red.to_dict()["uncorrected"] == red.uncorrected and red.to_dict()["correction"] == red.correction


def test_the_sting_source_is_checked_and_a_measured_one_needs_the_sting_bridge():
    dm = forced(55.0, rigid_B(55.0))
    with pytest.raises(ValueError, match=r"^sting must be 'measured', 'calculated' or 'none', found 'rigid'$"):
        reduce_demod(dm, consts(), wind(), sting="rigid")
    with pytest.raises(InputDataError) as err:
        reduce_demod(dm, consts(), wind(), run_id="R-7")
    assert str(err.value) == ("<input>: run R-7: sting motion 'measured' needs a sting_V channel; use sting='calculated' "
                              "(static force data) or 'none'")


def test_a_measured_sting_record_carries_the_sting_channel_into_the_reduction():
    """A rigid sting read by its bridge (``G = 0``): ``eps = W_r = 0`` whatever ``M_s``; the sting channel's
    covariance enters nothing, and the result is the rigid-sting form."""
    omega = 55.0
    dm = forced(omega, rigid_B(omega), sting=complex(0.3, 0.1))
    red = reduce_demod(dm, consts(d=0.4), wind())
    assert red.sting_source == "measured" and red.eps == 0 and red.W_r == 0
    assert red.values["D"] == pytest.approx(D_TRUE, rel=1e-12)


def test_demod_vector_lays_out_s_then_each_channels_phasor_with_a_block_covariance():
    dm = forced(55.0, complex(3.0, -4.0), omega_se=0.01, sting=complex(0.7, 0.2))
    dm = ForcedDemod(**{**dm.__dict__, "phasor_cov": {**dm.phasor_cov, "sting_V": np.array([[4.0, 1.0], [1.0, 9.0]])}})
    x, cov = demod_vector(dm, ["flexure_V", "beam_V", "sting_V"])
    b = complex(3.0, -4.0) * KF * F / KB
    assert x.tolist() == [0.0, 55.0, F, 0.0, b.real, b.imag, 0.7, 0.2]
    ref = np.zeros((8, 8))
    ref[1, 1] = 1e-4
    ref[4:6, 4:6] = SIG**2 * np.eye(2)
    ref[6:, 6:] = [[4.0, 1.0], [1.0, 9.0]]
    assert np.array_equal(cov, ref)
    free = FreeDemod(lam=-0.8, omega_d=52.0, cov_s=np.array([[1.0, 0.5], [0.5, 2.0]]), phasors={"flexure_V": 1 + 2j},
                     phasor_cov={"flexure_V": np.array([[3.0, 0.0], [0.0, 5.0]])}, noise_V={}, sting_mode=None,
                     sting_mode_status="fitted", n_samples=10)
    x, cov = demod_vector(free, ["flexure_V"])
    assert x.tolist() == [-0.8, 52.0, 1.0, 2.0]
    assert cov.tolist() == [[1.0, 0.5, 0, 0], [0.5, 2.0, 0, 0], [0, 0, 3.0, 0], [0, 0, 0, 5.0]]


def test_hold_stderr_keeps_no_error_below_the_earlier_reductions():
    new = {"D_ftlbs_per_rad": {"value": 1.0, "stderr": 0.1, "ci95": [0.7, 1.2]},
           "M_alpha_ftlb_per_rad": {"value": -5.0, "stderr": 0.4, "ci95": [-6.0, -4.0]},
           "Cmalpha": {"value": 2.0, "stderr": 0.05},
           "Cmq_plus_Cmalphadot": {"value": 2.0, "stderr": None}, "warnings": ["w"]}
    old = {"D_ftlbs_per_rad": {"value": 1.1, "stderr": 0.2}, "M_alpha_ftlb_per_rad": {"value": -5.0, "stderr": 0.3},
           "Cmalpha": {"value": 2.0, "stderr": 0.1}, "Cmq_plus_Cmalphadot": {"value": 2.0, "stderr": 1.0}}
    out = hold_stderr(new, old, "the residual is unexplained")
    assert out["D_ftlbs_per_rad"]["stderr"] == 0.2
    assert out["D_ftlbs_per_rad"]["ci95"] == pytest.approx([1.0 - 2 * 0.3, 1.0 + 2 * 0.2], rel=1e-14)
    assert set(out["D_ftlbs_per_rad"]) == {"value", "stderr", "ci95"} and out["D_ftlbs_per_rad"]["value"] == 1.0
    assert out["M_alpha_ftlb_per_rad"] == new["M_alpha_ftlb_per_rad"]  # it grew: kept
    assert out["Cmalpha"] == {"value": 2.0, "stderr": 0.1}  # held, without an interval to widen
    assert out["Cmq_plus_Cmalphadot"] == new["Cmq_plus_Cmalphadot"]
    assert out["warnings"] == ["standard error of D_ftlbs_per_rad, Cmalpha held at the earlier reduction's: "
                               "the residual is unexplained", "w"]
    assert out["stderr_held"] == {"keys": ["D_ftlbs_per_rad", "Cmalpha"], "why": "the residual is unexplained"}
    assert new["D_ftlbs_per_rad"]["stderr"] == 0.1  # the input is left alone
    same = hold_stderr({"D_ftlbs_per_rad": {"value": 1.0, "stderr": 0.3}}, old, "x")
    assert same == {"D_ftlbs_per_rad": {"value": 1.0, "stderr": 0.3}}
    assert hold_stderr({"Cmalpha": {"value": 1.0, "stderr": 0.0}}, old, "x") == {"Cmalpha": {"value": 1.0, "stderr": 0.0}}
    assert hold_stderr({"Cmalpha": {"value": 1.0, "stderr": 0.05}}, {"Cmalpha": {"stderr": None}}, "x") == {
        "Cmalpha": {"value": 1.0, "stderr": 0.05}}


BR = Bridges(K_b=KB, K_f=KF, K_s=8.0)
MODEL = ModelInfo("M", mass_slug=0.6, x_cg_ft=0.39, ref_area_ft2=AREA, ref_chord_ft=CHORD, ref_span_ft=SPAN)


def _record(loads: StaticLoads | None):
    from datetime import datetime, timezone

    dyn = RigDynamics(body=Body(I_y=I_Y, m=0.6, x_cg=0.39), flexure=Flexure(M_theta_f=MTF, M_thetadot_f=MTD))
    h = RunHeader("R-2", "VKF-1B", "forced", "vacuum", datetime(2026, 12, 3, tzinfo=timezone.utc), 1000.0,
                  static_loads=loads or StaticLoads(), static_loads_given=loads is not None)
    rec, _ = simulate_record(dyn, BR, h, duration_s=2.0, omega=50.0, steady=True, sting_gage=False, noise_V=2e-3,
                             rng=np.random.default_rng(5))
    return rec


def test_a_record_reduces_to_the_simulated_rigs_zero_aerodynamics_and_says_when_loads_were_absent():
    """The simulator's rigid rig in vacuum: ``D = M_alpha = 0`` within three standard errors."""
    rec = _record(None)
    means = channel_means(rec)
    assert means == {k: float(np.mean(v)) for k, v in rec.channels.items()} and set(means) == set(rec.channels)
    red = reduce_record(rec, MODEL, consts(K_s=8.0), sting="none")
    assert abs(red.values["D"]) < 3 * red.stderr["D"] and abs(red.values["M_alpha"]) < 3 * red.stderr["M_alpha"]
    assert red.stderr["D"] < 1e-3
    assert red.run_id == "R-2" and red.condition == "vacuum" and red.technique == "forced"
    assert red.notes[-1] == "no static_loads in the header: dM_theta_f and F_Nalpha taken as zero"
    assert red.warnings == ()
    given = reduce_record(_record(StaticLoads(0.0, 0.0, 0.0)), MODEL, consts(K_s=8.0), sting="none")
    assert not any("static_loads" in n for n in given.notes)
    dm = demod_record(rec.t_s, rec.channels, "forced")
    unsteady = reduce_demodulated(rec.header, dm, means, MODEL, consts(K_s=8.0), sting="none",
                                  steadiness=SimpleNamespace(steady=False, detail="the amplitude drifts 4 %"))
    assert unsteady.warnings[0] == "signal problem: the amplitude drifts 4 %"
    steady = reduce_demodulated(rec.header, dm, means, MODEL, consts(K_s=8.0), sting="none",
                                steadiness=SimpleNamespace(steady=True, detail="x"))
    assert steady.warnings == () and steady.values == red.values


def test_the_default_sting_source_is_measured_only_with_a_recorded_instrumented_bridge():
    assert default_sting_source(True, ["flexure_V", "sting_V"]) == "measured"
    assert default_sting_source(False, ["flexure_V", "sting_V"]) == "calculated"
    assert default_sting_source(True, ["flexure_V", "beam_V"]) == "calculated"
    assert default_sting_source(True, SimpleNamespace(channels={"sting_V": None})) == "measured"


def test_the_flexure_phasors_error_and_the_gage_constants_enter_as_their_partials_say():
    """``B = K_b beam / (K_f flex)``: ``d Im(b/f) / d Im f = -Re(b) / F^2`` at ``Im f = 0`` (an input at zero
    has its own finite-difference step) and ``K_f``'s 3 % error, the largest, enters through ``1 / K_f``:
    each to the Jacobian's forward-difference accuracy (1e-7 relative)."""
    omega = 55.0
    B = rigid_B(omega)
    dm = forced(omega, B)
    sf = 2e-4
    dm = ForcedDemod(**{**dm.__dict__, "phasor_cov": {**dm.phasor_cov, "flexure_V": sf**2 * np.eye(2)}})
    c = consts(cov=np.array([[(0.03 * KF) ** 2]]), cov_names=("K_f",))
    red = reduce_demod(dm, c, wind(), sting="none")
    b = dm.phasors["beam_V"]
    gD = np.array([B.imag / (KF * omega), -KB / (KF * F * omega), KB * b.imag / (KF * omega * F**2),
                   KB * b.real / (KF * omega * F**2)])  # K_f, Im beam, Re flex, Im flex
    gM = np.array([B.real / KF, -KB / (KF * F), KB * b.real / (KF * F**2), -KB * b.imag / (KF * F**2)])
    var_in = np.array([(0.03 * KF) ** 2, SIG**2, sf**2, sf**2])
    assert red.stderr["D"] == pytest.approx(math.sqrt(gD**2 @ var_in), rel=2e-6)
    assert red.stderr["M_alpha"] == pytest.approx(math.sqrt(gM**2 @ var_in), rel=2e-6)
    # term parameters that no term acts with: the point-by-point Jacobian, the same errors
    held = reduce_demod(dm, consts(cov=c.cov, cov_names=c.cov_names, params={"generic_c_loss": 0.0}), wind(),
                        sting="none")
    assert held.stderr["D"] == pytest.approx(red.stderr["D"], rel=1e-9) and held.values == red.values


def test_a_term_the_reduction_cannot_correct_is_warned_of_and_the_widening_shown_from_any_ratio_above_one():
    omega = 55.0
    ctx = RunContext(m=0.6, x_cg=0.39, V=V, q=Q, area=AREA, length=CHORD, F_N_alpha=640.0)
    c = consts(terms=("bridge_crosstalk:beam",), stderr_scale=1.5, stderr_scale_source="the bench fit")
    red = reduce_demod(forced(omega, rigid_B(omega)), c, ctx, sting="none")
    assert red.warnings == (scale_warning(1.5, "the bench fit"),
                            "not corrected: bridge_crosstalk:beam: the beam bridge's response to the oscillating "
                            "normal force (F_Nalpha alpha) is not taken out of the record; only the bench constants "
                            "carry it")
    assert red.stderr_scale == (1.5, "the bench fit")
    d = red.to_dict()
    assert d["run_id"] == "" and d["warnings"] == list(red.warnings) and d["notes"] == []
    # a reduction made without degrees of freedom (an older result): none in its dict
    from dataclasses import replace
    assert replace(red, dof={}, ci95={}).to_dict()["D_ftlbs_per_rad"] == {
        "value": red.values["D"], "stderr": red.stderr["D"], "ci95": None, "dof": None}


def test_a_nonlinear_beam_bridge_is_read_at_the_records_mean_load():
    """``V K_b = x + q x^2``: a load ``x_0 + a cos(omega t)`` reads a mean ``x_0 + q (x_0^2 + a^2/2)`` and a
    fundamental ``(1 + 2 q x_0) a``; the reduction takes the mean from the record (reduce_demodulated's
    ``means_V``) and undoes the slope: the vacuum record's ``D = M_alpha = 0`` again."""
    from datetime import datetime, timezone

    omega, q, x0 = 55.0, 2e-3, 6.0
    B = rigid_B(omega, D=0.0, Ma=0.0)
    a = abs(B) * KF * F  # the beam load's amplitude [ft-lb]
    dm = forced(omega, B * (1 + 2 * q * x0))
    means = {"beam_V": (x0 + q * (x0**2 + a**2 / 2)) / KB, "flexure_V": 0.0}
    c = consts(terms=("bridge_nonlinearity:beam",), params={"q_beam_V": q, "zero_beam_V": 0.0})
    h = RunHeader("R-6", "VKF-1B", "forced", "vacuum", datetime(2026, 12, 3, tzinfo=timezone.utc), 1000.0,
                  static_loads_given=True)
    red = reduce_demodulated(h, dm, means, MODEL, c, sting="none")
    assert abs(red.values["D"]) < 1e-9 and abs(red.values["M_alpha"]) < 1e-5
    assert red.notes == () and red.terms == ("bridge_nonlinearity:beam",)


def test_a_stiffness_trend_is_applied_at_the_records_own_time():
    """``generic:stiffness_trend``: the flexure stiffness at a record ``t`` hours after the bench measured it is
    ``M_theta_f + r t``.  A rigid-sting record made with that stiffness reduces to the true ``M_alpha`` when its
    time is given; without the term the whole change ``r t`` is read as aerodynamic stiffness (the closed
    form of the rigid equation, ``B = -omega^2 I_y - M_theta_f - i omega (M_thetadot_f + D) - M_alpha``)."""
    omega, r, hours, t0 = 55.0, -0.3, 26.5, 1.8e9
    B = -omega**2 * I_Y - (MTF + r * hours) - 1j * omega * (MTD + D_TRUE) - MA_TRUE
    c = consts(terms=("generic:stiffness_trend",), params={"generic_dK_dt": r}, cov=np.array([[1e-4]]),
               cov_names=("generic_dK_dt",), t_stiffness_s=t0)
    red = reduce_demod(forced(omega, B), c, wind(), sting="none", t_record_s=t0 + hours * 3600.0)
    assert red.values["M_alpha"] == pytest.approx(MA_TRUE, rel=1e-9)
    assert red.values["D"] == pytest.approx(D_TRUE, rel=1e-9)
    # the trend's own uncertainty reaches M_alpha through t: d M_alpha / d r = -t
    plain = reduce_demod(forced(omega, B), consts(), wind(), sting="none")
    assert plain.values["M_alpha"] == pytest.approx(MA_TRUE + r * hours, rel=1e-9)
    assert red.stderr["M_alpha"] ** 2 == pytest.approx(plain.stderr["M_alpha"] ** 2 + hours**2 * 1e-4, rel=1e-6)
    # no time, no trend: a record without its time is reduced as at the bench's
    untimed = reduce_demod(forced(omega, B), c, wind(), sting="none")
    assert untimed.values["M_alpha"] == pytest.approx(MA_TRUE + r * hours, rel=1e-9)
    assert any("not corrected: generic:stiffness_trend" in w and "the record has none" in w for w in untimed.warnings)
    assert not any("stiffness_trend" in w for w in red.warnings)
