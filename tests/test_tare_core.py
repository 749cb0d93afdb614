"""The tare fit against the equations written out (benchmarks/mutation: ``stingcal.tare``'s fit and equations
were reached only by the campaign tests).  With the sting taken as rigid (``eps = W_r = 0``) each record's
tare equation (physics.md section 4 with ``M_alpha = D = 0``, section 7) is linear in the unknowns:

    e = s^2 I_y - s (M_thetadot_f + C_k) - M_theta_f - B = 0,    B = K_b beam / (K_f flex)

so the fit is a weighted linear least-squares problem that numpy solves here from the equations: each
record's two real equations weighted by their covariance from the demodulation, the calibration's covariance
carried by the derivative of the solution with respect to the constants, the per-record ``I_y`` and the
chi-square of their agreement.  With a moving sting the records come from the sting's equations (eqs. 15-20)
solved by numpy, and the fit must give the inertia the records were made with."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.stats

from stingcal.calibration import CalibrationSet
from stingcal.demod import ForcedDemod, FreeDemod
from stingcal.errors import FitError, InputDataError
from stingcal.quantities import RunContext
from stingcal.reduction import Constants
from stingcal.tare import calibration_constants, combine_constants, fit_tare, tare_campaign, tare_from_records
from stingcal.tare.equations import _Item, default_tare_terms
from conftest import moving_sting_record

KB, KF, F = 1.2, 0.007, 0.5
I_Y, MTF, MTD = 0.32, -938.0, -0.04
SIG = 2e-4
VAC = RunContext(m=0.6, x_cg=0.39)
CAL_NAMES = ("K_b", "K_f", "M_theta_f")
CAL_COV = np.array([[1e-6, 0.0, 0.0], [0.0, 4e-12, 0.0], [0.0, 0.0, 4.0]])
# a deterministic disagreement between the records (V-scale errors of the beam phasor, a few of its SIG)
PERTURB = [complex(3.0, -1.0), complex(-2.0, 2.5), complex(1.5, -2.0), complex(-1.0, 1.0)]


def consts(**kw) -> Constants:
    return Constants(**{**dict(K_b=KB, K_f=KF, M_theta_f=MTF, I_y=0.0, M_thetadot_f=0.0,
                               cov=CAL_COV, cov_names=CAL_NAMES, dof={"M_theta_f": 7.0}), **kw})


def forced_item(run_id, omega, B, damper=None, omega_se=0.0, condition=None, sting=None):
    ph = {"flexure_V": complex(F), "beam_V": B * KF * F / KB}
    cov = {"flexure_V": np.zeros((2, 2)), "beam_V": SIG**2 * np.eye(2)}
    chans = ("flexure_V", "beam_V")
    dm = ForcedDemod(omega=omega, omega_se=omega_se, phasors=ph, phasor_cov=cov, noise_V={}, t_start=0.0,
                     n_samples=4000)
    return _Item(run_id, "forced", condition or ("bench" if damper is not None else "vacuum"), dm, VAC, chans,
                 damper, {})


def free_item(run_id, s, cov_s):
    dm = FreeDemod(lam=s.real, omega_d=s.imag, cov_s=cov_s, phasors={"flexure_V": complex(F)},
                   phasor_cov={"flexure_V": np.zeros((2, 2))}, noise_V={}, sting_mode=None,
                   sting_mode_status="not detected", n_samples=4000)
    return _Item(run_id, "free", "vacuum", dm, VAC, ("flexure_V",), None, {})


def rigid_B(omega, C=0.0, c_loss=0.0):
    return -omega**2 * I_Y - MTF - 1j * omega * (MTD - c_loss / omega + C)


FREE_S = (MTD + 1j * math.sqrt(-4 * I_Y * MTF - MTD**2)) / (2 * I_Y)  # s^2 I_y - s M_thetadot_f - M_theta_f = 0
FREE_COV = np.array([[4e-4, 1e-5], [1e-5, 9e-4]])
OMEGAS = (40.0, 52.0, 66.0)


def rigid_items(c_loss=0.0, perturb=True):
    p = PERTURB if perturb else [0j] * 4
    d = KB / (KF * F) * SIG  # one SIG of the beam phasor in B
    items = [forced_item(f"R-{k + 1}", w, rigid_B(w, c_loss=c_loss) + d * p[k], omega_se=2e-3 if k == 1 else 0.0)
             for k, w in enumerate(OMEGAS)]
    items.append(forced_item("R-5", 52.0, rigid_B(52.0, C=-0.35, c_loss=c_loss) + d * p[3], damper=-0.35))
    return items


def equations(items, K_b=KB, K_f=KF, M_tf=MTF, c_loss=None):
    """Each record's two real equations ``A_k x = b_k`` in ``x = (I_y, M_thetadot_f[, c_loss], C_damper...)``,
    the record's ``s`` and the damping it sees beyond the unknowns'; ``c_loss``: fitted (``"fit"``), held at
    a value, or absent (None)."""
    n_d = sum(it.damper_known is not None for it in items)
    p = 2 + (c_loss == "fit") + n_d
    out, j_d = [], 2 + (c_loss == "fit")
    for it in items:
        dm = it.dm
        if it.technique == "free":
            s, B, om = complex(dm.lam, dm.omega_d), 0j, dm.omega_d
        else:
            s, om = 1j * dm.omega, dm.omega
            B = K_b * dm.phasors["beam_V"] / (K_f * dm.phasors["flexure_V"])
        a = np.zeros(p, complex)
        a[0], a[1] = s**2, -s
        k0, held = M_tf + B, 0.0
        if c_loss == "fit":
            a[2] = s / om  # the loss's damping -c / omega
        elif c_loss is not None:
            held = -c_loss / om
            k0 += s * held
        if it.damper_known is not None:
            a[j_d] = -s
            j_d += 1
        out.append((np.array([a.real, a.imag]), np.array([k0.real, k0.imag]), s, a, held))
    return out


def record_weights(items, eqs, x):
    """Each record's whitening ``inv(chol(S_k))``, ``S_k`` the covariance of ``(Re e, Im e)`` from the
    demodulation covariance at ``x`` (``de/ds = 2 s I_y - the damping the record sees``)."""
    out = []
    for it, (_, _, s, a, held) in zip(items, eqs):
        dm = it.dm
        de_ds = 2 * s * x[0] - (sum(-a[j] / s * x[j] for j in range(1, len(x))) + held)
        if it.technique == "free":
            g = np.array([[de_ds.real, (1j * de_ds).real], [de_ds.imag, (1j * de_ds).imag]])
            S = g @ dm.cov_s @ g.T
        else:
            g_om = np.array([(1j * de_ds).real, (1j * de_ds).imag])
            dB = KB / (KF * dm.phasors["flexure_V"].real)
            S = dm.omega_se**2 * np.outer(g_om, g_om) + dB**2 * dm.phasor_cov["beam_V"]
        out.append(np.linalg.inv(np.linalg.cholesky(S)))
    return out


def wls(eqs, weights, cols=None, x_held=None):
    """The weighted least-squares solution over the unknowns ``cols`` (all: None), the others held at
    ``x_held``; and the normal matrix."""
    A = np.vstack([W @ Ak for W, (Ak, *_) in zip(weights, eqs)])
    b = np.concatenate([W @ bk for W, (_, bk, *_) in zip(weights, eqs)])
    if cols is not None:
        rest = [j for j in range(A.shape[1]) if j not in cols]
        b = b - A[:, rest] @ x_held[rest]
        A = A[:, cols]
    N = A.T @ A
    return np.linalg.solve(N, A.T @ b), N


def closed_form(items, K_b=KB, K_f=KF, M_tf=MTF, c_loss=None, weights=None):
    """The fit's solution, normal matrix and weights (from the unweighted solution, as the fit whitens)."""
    eqs = equations(items, K_b, K_f, M_tf, c_loss)
    if weights is None:
        ident = [np.eye(2)] * len(items)
        weights = record_weights(items, eqs, wls(eqs, ident)[0])
    x, N = wls(eqs, weights)
    return x, N, weights


def per_record_I_y(items, weights, x, K_b=KB, K_f=KF, M_tf=MTF, Mtd=None, c_loss=None):
    """Each record's own ``I_y`` (and its damper's damping) with ``M_thetadot_f`` and the terms held at
    ``x``'s; the standard errors from the record's weight alone."""
    eqs = equations(items, K_b, K_f, M_tf, c_loss)
    xh = np.array(x, dtype=float)
    if Mtd is not None:
        xh[1] = Mtd
    Is, Ise = [], []
    j_d = 2 + (c_loss == "fit")
    for k, it in enumerate(items):
        cols = [0]
        if it.damper_known is not None:
            cols.append(j_d)
            j_d += 1
        z, N = wls([eqs[k]], [weights[k]], cols, xh)
        Is.append(z[0])
        Ise.append(math.sqrt(np.linalg.inv(N)[0, 0]))
    return np.array(Is), np.array(Ise)


def d_closed_form(items, x_fn, base=(KB, KF, MTF), h=1e-6):
    """Central differences of a closed-form solution with respect to the constants at ``base`` (weights held)."""
    cols = []
    for j in range(len(base)):
        up, dn = list(base), list(base)
        step = h * abs(base[j])
        up[j] += step
        dn[j] -= step
        cols.append((x_fn(*up) - x_fn(*dn)) / (2 * step))
    return np.column_stack(cols)


def test_a_rigid_tare_is_the_weighted_solution_of_its_equations_with_the_calibrations_covariance():
    items = rigid_items()
    items.insert(3, free_item("R-4", FREE_S, FREE_COV))
    tf = fit_tare(items, consts(), sting="none", sources=(("R-1", "abc"),))
    x, N, W = closed_form(items)
    Jc = d_closed_form(items, lambda kb, kf, m: closed_form(items, kb, kf, m, weights=W)[0])
    cov_x = np.linalg.inv(N) + Jc @ CAL_COV @ Jc.T
    assert tf.I_y == pytest.approx(x[0], rel=1e-9) and tf.M_thetadot_f == pytest.approx(x[1], rel=1e-7)
    assert abs(tf.I_y / I_Y - 1) < 1e-3  # the perturbations are a few standard errors
    assert tf.I_y_se == pytest.approx(math.sqrt(cov_x[0, 0]), rel=1e-5)
    assert tf.M_thetadot_f_se == pytest.approx(math.sqrt(cov_x[1, 1]), rel=1e-5)
    damper = tf.records[4]
    assert (damper.run_id, damper.condition, damper.damper_known) == ("R-5", "bench", -0.35)
    assert damper.damper_fit == pytest.approx(x[2], rel=1e-8)
    assert damper.damper_se == pytest.approx(math.sqrt(cov_x[2, 2]), rel=1e-5)
    assert all(r.damper_fit is None and r.damper_se is None for r in tf.records[:4])
    # the joint covariance: [K_b, K_f, M_theta_f, I_y, M_thetadot_f]
    assert tf.names == CAL_NAMES + ("I_y", "M_thetadot_f")
    assert tf.values.tolist() == pytest.approx([KB, KF, MTF, x[0], x[1]], rel=1e-7)
    ref = np.zeros((5, 5))
    ref[:3, :3] = CAL_COV
    ref[3:, :3] = Jc[:2] @ CAL_COV
    ref[:3, 3:] = ref[3:, :3].T
    ref[3:, 3:] = cov_x[:2, :2]
    scale = np.sqrt(np.outer(np.diag(ref), np.diag(ref)))
    assert np.abs(tf.cov - ref).max() <= 1e-5 * np.abs(ref).max() and np.all(np.abs(tf.cov - ref) <= 1e-4 * scale)
    # omega_nf with M_theta_f's covariance (they are correlated through the fit)
    om = math.sqrt(-MTF / x[0])
    g = np.array([0, 0, -0.5 * om / MTF, -0.5 * om / x[0], 0])
    assert tf.omega_nf == pytest.approx(om, rel=1e-9)
    assert tf.omega_nf_se == pytest.approx(math.sqrt(g @ ref @ g), rel=1e-5)
    # Welch-Satterthwaite: only M_theta_f (7 dof) is finite
    nu = cov_x[:2, :2].diagonal() ** 2 / ((Jc[:2, 2] ** 2 * 4.0) ** 2 / 7.0)
    assert tf.param_dof["I_y"] == pytest.approx(nu[0], rel=1e-4)
    assert tf.param_dof["M_thetadot_f"] == pytest.approx(nu[1], rel=1e-4)
    assert tf.param_dof["M_theta_f"] == 7.0 and tf.param_dof["K_b"] == math.inf
    assert (tf.sting_source, tf.rigid, tf.terms, tf.sources) == ("none", None, (), (("R-1", "abc"),))
    assert tf.to_dict()["sources"] == [{"run_id": "R-1", "sha256": "abc"}]


def test_each_records_own_I_y_and_their_chi_square_of_one_I_y():
    """Per record, ``M_thetadot_f`` held: ``I_k = -(M_theta_f + Re B_k) / omega_k^2`` (a forced record's real
    equation alone), its error from the record's weight; the chi-square of their agreement with the
    covariance they share through ``K_b``, ``K_f`` and ``M_theta_f``."""
    items = rigid_items()
    tf = fit_tare(items, consts(), sting="none")
    x, N, W = closed_form(items)
    Is, Ise = per_record_I_y(items, W, x)
    for r, I_k, se_k, it in zip(tf.records, Is, Ise, items):
        assert r.I_y == pytest.approx(I_k, rel=1e-10) and r.I_y_se == pytest.approx(se_k, rel=1e-6)
        assert r.eps == 0 and r.s == 1j * it.dm.omega
    # a forced record's real equation alone (the records without omega's error): -(M_theta_f + Re B) / omega^2
    assert Is[0] == pytest.approx(-(MTF + (KB * items[0].dm.phasors["beam_V"] / (KF * F)).real) / 40.0**2, rel=1e-12)
    shared = tf.cov[np.ix_([0, 1, 2, 4], [0, 1, 2, 4])]  # K_b, K_f, M_theta_f, M_thetadot_f (checked above)
    Jr = d_closed_form(items, lambda kb, kf, m, mtd: per_record_I_y(items, W, x, kb, kf, m, mtd)[0],
                       base=(KB, KF, MTF, x[1]))
    S = np.diag(Ise**2) + Jr @ shared @ Jr.T
    Si = np.linalg.inv(S)
    one = np.ones(len(Is))
    dev = Is - (one @ Si @ Is) / (one @ Si @ one)
    chi2 = dev @ Si @ dev
    assert chi2 > 3  # the perturbations are seen
    assert tf.chi2 == pytest.approx(chi2, rel=1e-5) and tf.dof == 3
    assert tf.p_one_I_y == pytest.approx(scipy.stats.chi2.sf(chi2, 3), rel=1e-4)
    assert tf.one_I_y == (tf.p_one_I_y > 0.01)
    d = tf.to_dict()
    assert d["one_I_y"] == {"consistent": tf.one_I_y, "chi2": tf.chi2, "dof": 3, "p_value": tf.p_one_I_y}
    assert d["records"][3] == {"run_id": "R-5", "technique": "forced", "condition": "bench",
                               "frequency_rad_per_s": 52.0, "decay_rate_per_s": 0.0,
                               "I_y_slugft2": {"value": tf.records[3].I_y, "stderr": tf.records[3].I_y_se},
                               "eps_abs": 0.0, "Gamma_deg": 0.0, "damper_known_ftlbs_per_rad": -0.35,
                               "damper_fit_ftlbs_per_rad": {"value": tf.records[3].damper_fit,
                                                            "stderr": tf.records[3].damper_se}}
    assert d["records"][0]["damper_fit_ftlbs_per_rad"] is None and d["records"][0]["damper_known_ftlbs_per_rad"] is None
    assert d["I_y_slugft2"] == {"value": tf.I_y, "stderr": tf.I_y_se}
    assert d["omega_nf_rad_per_s"] == {"value": tf.omega_nf, "stderr": tf.omega_nf_se}
    assert d["M_thetadot_f_ftlbs_per_rad"] == {"value": tf.M_thetadot_f, "stderr": tf.M_thetadot_f_se}
    assert d["J_t_slugft2"] is None and d["terms"] == [] and d["parameters"] == {} and "rigid_sting" not in d
    assert d["sting_source"] == "none" and d["warnings"] == [] and d["notes"] == [] and d["sources"] == []
    # records that agree: chi2 ~ 0 and one I_y
    exact = fit_tare(rigid_items(perturb=False), consts(), sting="none")
    assert exact.chi2 < 1e-12 and exact.one_I_y and exact.p_one_I_y == pytest.approx(1.0)
    assert exact.I_y == pytest.approx(I_Y, rel=1e-10) and exact.M_thetadot_f == pytest.approx(MTD, rel=1e-8)


def test_a_tare_term_is_fitted_with_the_sign_physics_allows_or_held_where_it_was_estimated():
    """``generic:frequency_independent_loss`` adds ``-c / omega`` to every record's damping: with records at
    three frequencies ``c`` is one more column of the linear problem.  A negative ``c`` (a loss that feeds
    energy) is warned of; held at a diagnosis's value it is not fitted, its covariance carried."""
    term = "generic:frequency_independent_loss"
    items = rigid_items(c_loss=-3.0)
    tf = fit_tare(items, consts(), sting="none", terms=(term,))
    x, N, W = closed_form(items, c_loss="fit")
    Jc = d_closed_form(items, lambda kb, kf, m: closed_form(items, kb, kf, m, c_loss="fit", weights=W)[0])
    cov_x = np.linalg.inv(N) + Jc @ CAL_COV @ Jc.T
    assert tf.params["generic_c_loss"] == pytest.approx(x[2], rel=1e-7) and abs(x[2] / -3.0 - 1) < 0.1
    se = math.sqrt(cov_x[2, 2])
    assert tf.params_se["generic_c_loss"] == pytest.approx(se, rel=1e-5)
    assert tf.I_y == pytest.approx(x[0], rel=1e-9) and tf.M_thetadot_f == pytest.approx(x[1], rel=1e-7)
    assert tf.names == CAL_NAMES + ("I_y", "M_thetadot_f", "generic_c_loss") and tf.terms == (term,)
    assert tf.param_dof["generic_c_loss"] == pytest.approx(cov_x[2, 2] ** 2 / ((Jc[2, 2] ** 2 * 4.0) ** 2 / 7),
                                                           rel=1e-4)
    c = tf.params["generic_c_loss"]
    assert tf.warnings == (f"generic_c_loss ({term}) fitted at {c:.3g} +- {se:.2g} ft-lb/rad, a sign physics rules "
                           "out: the records carry physics this tare leaves out (run 'stingcal diagnose')",)
    assert tf.parameters() == {"generic_c_loss": {"value": c, "stderr": tf.params_se["generic_c_loss"],
                                                  "unit": "ft-lb/rad", "term": term}}
    assert tf.to_dict()["parameters"] == tf.parameters() and tf.to_dict()["warnings"] == list(tf.warnings)
    # a positive loss within its errors of the records: no warning
    assert fit_tare(rigid_items(c_loss=3.0), consts(), sting="none", terms=(term,)).warnings == ()
    # held at a value estimated elsewhere, with its variance
    held = fit_tare(items, consts(), sting="none", terms=(term,), given={"generic_c_loss": -2.9},
                    given_cov=np.array([[0.04]]))
    xh, Nh, Wh = closed_form(items, c_loss=-2.9)
    Jh = d_closed_form(items, lambda kb, kf, m, cl: closed_form(items, kb, kf, m, c_loss=cl, weights=Wh)[0],
                       base=(KB, KF, MTF, -2.9))
    cov_h = np.linalg.inv(Nh) + Jh @ np.diag([1e-6, 4e-12, 4.0, 0.04]) @ Jh.T
    assert held.I_y == pytest.approx(xh[0], rel=1e-9) and held.I_y_se == pytest.approx(math.sqrt(cov_h[0, 0]), rel=1e-5)
    assert held.M_thetadot_f_se == pytest.approx(math.sqrt(cov_h[1, 1]), rel=1e-5)
    assert held.params["generic_c_loss"] == -2.9 and held.params_se["generic_c_loss"] == pytest.approx(0.2)
    assert held.given == ("generic_c_loss",) and held.names == CAL_NAMES + ("generic_c_loss", "I_y", "M_thetadot_f")
    assert held.parameters()["generic_c_loss"] == {"value": -2.9, "stderr": pytest.approx(0.2), "unit": "ft-lb/rad",
                                                   "term": term, "given": True}
    # given without a covariance: held exactly
    exact = fit_tare(items, consts(), sting="none", terms=(term,), given={"generic_c_loss": -2.9})
    assert exact.params_se["generic_c_loss"] == 0.0 and exact.I_y == pytest.approx(xh[0], rel=1e-9)
    cov_e = np.linalg.inv(Nh) + Jh[:, :3] @ CAL_COV @ Jh[:, :3].T
    assert exact.I_y_se == pytest.approx(math.sqrt(cov_e[0, 0]), rel=1e-5)


STING = dict(d=0.4, dz_dF=-4.8e-5, dz_dM=-8.0e-5, dtheta_s_dF=8.0e-5, dtheta_s_dM=2.0e-4, m_t=0.05, sting_beta=1.5e-4)


def sting_items(J_t, omegas=OMEGAS):
    """Vacuum records of a rig whose sting moves (tip inertia ``J_t``), from eqs. 15-20 solved by numpy."""
    truth = Constants(K_b=KB, K_f=KF, M_theta_f=MTF, I_y=I_Y, M_thetadot_f=MTD, J_t=J_t, **STING)
    items, eps = [], []
    for k, w in enumerate(omegas):
        W_r, e, B = moving_sting_record(1j * w, truth, VAC, 0.0, 0.0)
        items.append(forced_item(f"R-{k + 1}", w, B))
        eps.append(e)
    return items, eps


def test_a_moving_sting_tare_gives_the_records_inertia_and_the_rigid_fit_beside_it_the_biased_one():
    items, eps = sting_items(0.004)
    c = consts(J_t=0.004, **STING)
    tf = fit_tare(items, c, sting="calculated", terms=())
    assert tf.I_y == pytest.approx(I_Y, rel=1e-9) and tf.M_thetadot_f == pytest.approx(MTD, rel=1e-6)
    assert tf.terms == ("sting_motion",) and tf.sting_source == "calculated" and tf.J_t is None
    for r, e in zip(tf.records, eps):
        assert abs(r.eps - e) < 1e-9 * abs(e) and abs(e) > 0.02
        assert r.I_y == pytest.approx(I_Y, rel=1e-9)
    # the rigid-sting fit of the same records is the rigid equations' solution: the paper's bias
    x_r, *_ = closed_form(items)
    assert tf.rigid.sting_source == "none" and tf.rigid.rigid is None
    assert tf.rigid.I_y == pytest.approx(x_r[0], rel=1e-9) and abs(x_r[0] / I_Y - 1) > 0.02
    assert tf.to_dict()["rigid_sting"] == tf.rigid.to_dict()
    assert tf.to_dict()["records"][0]["Gamma_deg"] == pytest.approx(math.degrees(np.angle(eps[0])))
    assert tf.to_dict()["records"][0]["eps_abs"] == pytest.approx(abs(eps[0]))
    # by default the tip inertia is fitted (records at frequencies 65 % apart) and found
    tj = fit_tare(items, consts(**STING), sting="calculated")
    assert tj.terms == ("sting_motion", "sting_mode") and tj.J_t == pytest.approx(0.004, rel=1e-6)
    assert tj.J_t_se == tj.params_se["J_t"] > 0 and tj.notes == ()
    assert tj.I_y == pytest.approx(I_Y, rel=1e-9) and tj.to_dict()["J_t_slugft2"] == {"value": tj.J_t,
                                                                                     "stderr": tj.J_t_se}
    assert tj.parameters()["J_t"]["term"] == "sting_mode"
    assert default_tare_terms(items, consts(**STING), "calculated") == ("sting_mode",)
    assert default_tare_terms(items, consts(**STING), "none") == ()
    assert default_tare_terms(items[:1] * 3, consts(**STING), "calculated") == ()  # one frequency
    assert default_tare_terms(items[:1], consts(**STING), "calculated") == ()
    # two records, one a damper run: 4 equations for I_y, M_thetadot_f, J_t and the damping
    damper = forced_item("R-9", 66.0, items[2].dm.phasors["beam_V"] * KB / (KF * F), damper=-0.35)
    assert default_tare_terms([items[0], damper], consts(**STING), "calculated") == ()
    assert default_tare_terms([items[0], items[2]], consts(**STING), "calculated") == ("sting_mode",)
    assert default_tare_terms(items, consts(), "calculated") == ()  # a sting the bench found rigid
    # asked to leave it out
    assert fit_tare(items, consts(**STING), sting="calculated", fit_J_t=False).terms == ("sting_motion",)


def test_a_negative_tip_inertia_is_left_out_with_a_note():
    items, _ = sting_items(-0.01)
    tf = fit_tare(items, consts(**STING), sting="calculated")
    assert tf.J_t is None and tf.terms == ("sting_motion",)
    without = fit_tare(items, consts(**STING), sting="calculated", terms=())
    assert tf.sting_source == "calculated" and tf.I_y == without.I_y and tf.I_y_se == without.I_y_se
    forced_fit = fit_tare(items, consts(**STING), sting="calculated", fit_J_t=True)
    J, se = forced_fit.params["J_t"], forced_fit.params_se["J_t"]
    assert J == pytest.approx(-0.01, rel=1e-6) and J < -2 * se
    assert tf.notes == (f"sting_mode left out: the records put J_t at {J:.3g} +- {se:.2g} slug-ft^2, below zero; "
                        "J_t taken as 0",)
    assert forced_fit.warnings[0].startswith(f"J_t (sting_mode) fitted at {J:.3g} +- {se:.2g} slug-ft^2, a sign")


def test_records_that_cannot_carry_a_term_say_which_unknown_they_leave_undetermined():
    items, _ = sting_items(0.004)
    c = consts(**STING)
    with pytest.raises(FitError) as err:  # the same frequency three times: J_t's s^4 is I_y's s^2
        fit_tare([items[0]] * 3, c, sting="calculated", terms=("sting_mode",))
    assert str(err.value) == ("the tare records do not determine J_t (terms sting_mode): record at more "
                              "frequencies, or drop the term")
    tf = fit_tare(items, consts(dtheta_s_dM=1e-12), sting="calculated")  # the default leaves it out, noted
    assert tf.J_t is None and tf.notes[0].startswith("sting_mode left out: the tare records do not determine")


def test_a_tare_needs_records_enough_equations_and_tare_terms():
    with pytest.raises(FitError, match=r"^no vacuum or bench records to fit a tare to$"):
        fit_tare([], consts(), sting="none")
    damper = rigid_items()[3]
    with pytest.raises(FitError) as err:
        fit_tare([damper], consts(), sting="none")
    assert str(err.value) == ("too few records for the tare: 1 records give 2 equations for 3 unknowns (I_y, "
                              "M_thetadot_f, 0 term parameters, 1 damper dampings); add vacuum records at other "
                              "frequencies")
    with pytest.raises(InputDataError, match="bench-regression terms belong to the calibration"):
        fit_tare(rigid_items(), consts(), sting="none", terms=("generic:cubic_spring",))
    # a rigid sting drops what acts through the sting's motion
    tf = fit_tare(rigid_items(), consts(**STING), sting="none", terms=("sting_mode", "bridge_crosstalk:sting_V"))
    assert tf.terms == () and tf.J_t is None and tf.params == {}
    # without a sting bridge in the fit, a term of the sting bridge's reading cannot show
    items, _ = sting_items(0.004)
    tc = fit_tare(items, consts(J_t=0.004, **STING), sting="calculated", terms=("bridge_crosstalk:sting_V",))
    assert tc.terms == ("sting_motion",) and tc.params == {}


def _sim(run_id, technique, condition, omega=0.0, damper=None, sting_V=False, seed=0):
    """A record of the simulator's rigid rig (no sting); a bench damper adds its damping to the flexure's."""
    from datetime import datetime, timezone

    from stingcal.formats import RunHeader
    from stingcal.model import Body, Flexure, RigDynamics
    from stingcal.simulator import Bridges, simulate_record

    dyn = RigDynamics(body=Body(I_y=I_Y, m=0.6, x_cg=0.39),
                      flexure=Flexure(M_theta_f=MTF, M_thetadot_f=MTD + (damper or 0.0)))
    h = RunHeader(run_id, "VKF-1B", technique, condition, datetime(2026, 12, 3, tzinfo=timezone.utc), 1000.0,
                  damper_ftlbs_per_rad=damper)
    rec, _ = simulate_record(dyn, Bridges(K_b=KB, K_f=KF, K_s=8.0), h, duration_s=2.0, omega=omega, steady=True,
                             sting_gage=sting_V, noise_V=1e-3, rng=np.random.default_rng(seed),
                             amplitude_rad=math.radians(1.0 if technique == "forced" else 2.0))
    return rec


MODEL = SimpleNamespace(mass_slug=0.6, x_cg_ft=0.39, ref_area_ft2=1.0, ref_chord_ft=1.0, ref_span_ft=1.0)


def test_a_tare_from_simulated_records_gives_the_simulated_rig():
    from stingcal.hashing import record_hash

    recs = [_sim("R-1", "forced", "vacuum", 45.0, seed=1), _sim("R-2", "forced", "vacuum", 62.0, seed=2),
            _sim("R-3", "forced", "bench", 52.0, damper=-0.35, seed=3), _sim("R-4", "free", "vacuum", seed=4)]
    tf = tare_from_records(recs, [MODEL] * 4, consts(), sting="none")
    assert abs(tf.I_y - I_Y) < 3 * tf.I_y_se and tf.I_y_se < 3e-3 * I_Y  # mostly M_theta_f's 0.2 %
    assert abs(tf.M_thetadot_f - MTD) < 3 * tf.M_thetadot_f_se
    d = tf.records[2]
    assert d.damper_known == -0.35 and abs(d.damper_fit + 0.35) < 3 * d.damper_se
    assert [r.technique for r in tf.records] == ["forced", "forced", "forced", "free"]
    assert [r.condition for r in tf.records] == ["vacuum", "vacuum", "bench", "vacuum"]
    term = "generic:frequency_independent_loss"
    tg = tare_from_records(recs, [MODEL] * 4, consts(), sting="none", terms=(term,), given={"generic_c_loss": 0.0},
                           given_cov=np.array([[0.04]]))
    assert tg.params == {"generic_c_loss": 0.0} and tg.params_se["generic_c_loss"] == pytest.approx(0.2)
    assert tf.sources == tuple((r.header.run_id, record_hash(r)) for r in recs)
    # a bench run whose header gives no damping is fitted as a damper of unknown damping, from 0
    nodamp = _sim("R-3", "forced", "bench", 52.0, seed=3)
    tb = tare_from_records(recs[:2] + [nodamp], [MODEL] * 3, consts(), sting="none")
    assert tb.records[2].damper_known == 0.0 and abs(tb.records[2].damper_fit) < 3 * tb.records[2].damper_se
    with pytest.raises(FitError, match=r"^run R-1 has no sting_V: use sting='calculated' or 'none'$"):
        tare_from_records(recs, [MODEL] * 4, consts())
    wind = _sim("R-9", "forced", "wind", 50.0)
    with pytest.raises(FitError, match=r"^run R-9 is a wind run: a tare uses vacuum and bench runs only$"):
        tare_from_records([wind], [MODEL], consts())


def test_a_tare_campaign_takes_its_vacuum_and_bench_runs_and_the_sting_the_rig_records():
    recs = [_sim("R-1", "forced", "vacuum", 45.0, sting_V=True, seed=1),
            _sim("R-2", "forced", "vacuum", 62.0, sting_V=True, seed=2), _sim("R-9", "forced", "wind", 50.0)]
    rig = SimpleNamespace(sting_gage_instrumented=True, plane="pitch")
    camp = SimpleNamespace(runs=recs, rig=rig, root="c1", model_for=lambda r: MODEL)
    tf = tare_campaign(camp, consts(d=0.4))
    assert tf.sting_source == "measured" and len(tf.records) == 2 and abs(tf.I_y - I_Y) < 3 * tf.I_y_se
    assert tare_campaign(SimpleNamespace(**{**camp.__dict__, "rig": SimpleNamespace(
        sting_gage_instrumented=False, plane="pitch")}), consts()).sting_source == "calculated"
    assert tare_campaign(camp, consts(), sting="none").sting_source == "none"
    with pytest.raises(FitError, match=r"^c1: no vacuum or bench runs to fit a tare to$"):
        tare_campaign(SimpleNamespace(**{**camp.__dict__, "runs": recs[2:]}), consts())
    with pytest.raises(FitError, match=r"^c1: no rig.json$"):
        tare_campaign(SimpleNamespace(**{**camp.__dict__, "rig": None}), consts())


def calset(names=("K_b", "K_f", "M_theta_f", "d"), dof=(12, 9, 7, 5), terms=()):
    values = {"K_b": KB, "K_f": KF, "M_theta_f": MTF, "d": 0.4, "q_beam_V": 2e-3, "zero_beam_V": -0.5}
    cov = np.diag([1e-6, 4e-12, 4.0, 1e-4, 1e-8])[:len(names), :len(names)] + 1e-9 * (1 - np.eye(len(names)))
    return CalibrationSet(names=names, values=np.array([values[n] for n in names]), cov=cov, fits={}, sources=[],
                          reciprocity=None, warnings=(), dof=dof, terms=terms)


def test_the_calibrations_constants_and_the_combined_constants_carry_every_field_and_covariance():
    cs = calset()
    c = calibration_constants(cs)
    assert (c.K_b, c.K_f, c.M_theta_f, c.d, c.I_y) == (KB, KF, MTF, 0.4, 0.0)
    assert c.cov_names == ("K_b", "K_f", "M_theta_f", "d") and np.array_equal(c.cov, cs.cov)
    assert c.dof == {"K_b": 12.0, "K_f": 9.0, "M_theta_f": 7.0, "d": 5.0} and c.terms == () and c.params == {}
    assert calibration_constants(c) is c
    nl = calset(names=("K_b", "K_f", "M_theta_f", "q_beam_V", "zero_beam_V"), dof=(), terms=("bridge_nonlinearity:beam",))
    cn = calibration_constants(nl)
    assert cn.terms == ("bridge_nonlinearity:beam",) and cn.params == {"q_beam_V": 2e-3, "zero_beam_V": -0.5}
    assert cn.cov_names == nl.names and np.array_equal(cn.cov, nl.cov)
    assert calibration_constants(calset(dof=())).dof == {}
    for missing in ("K_b", "K_f", "M_theta_f"):
        with pytest.raises(FitError) as err:
            calibration_constants(calset(names=tuple(n for n in ("K_b", "K_f", "M_theta_f") if n != missing),
                                         dof=()))
        assert str(err.value) == (f"the calibration has no {missing}: a tare needs beam, flexure_angle and "
                                  "flexure_stiffness sessions")
    term = "generic:frequency_independent_loss"
    tf = fit_tare(rigid_items(c_loss=2.0), c, sting="none", terms=(term,))
    both = combine_constants(cs, tf)
    assert (both.I_y, both.M_thetadot_f, both.K_b, both.d) == (tf.I_y, tf.M_thetadot_f, KB, 0.4)
    assert both.terms == (term,) and both.params == {"generic_c_loss": tf.params["generic_c_loss"]}
    assert both.cov_names == tf.names and both.cov is tf.cov
    assert both.dof == {**c.dof, **tf.param_dof} and both.dof["I_y"] == tf.param_dof["I_y"]
    assert both.stderr("I_y") == pytest.approx(tf.I_y_se) and both.stderr("generic_c_loss") == pytest.approx(
        tf.params_se["generic_c_loss"])
    tj = fit_tare(sting_items(0.004)[0], consts(**STING), sting="calculated")
    assert combine_constants(consts(**STING), tj).J_t == tj.J_t and "sting_mode" in combine_constants(
        consts(**STING), tj).terms


def test_a_nonlinear_beam_bridge_is_read_at_each_records_mean_load_in_the_tare():
    """``V K_b = x + q x^2`` about the bridge's zero: a record whose beam reads a mean ``m`` (load units) has its
    load's mean ``x_0`` from ``m = x_0 + q (x_0^2 + a^2/2)`` and its phasor read ``(1 + 2 q x_0)`` too large;
    one record's tare (two equations, two unknowns) is the rigid equations' solution with ``B`` divided by it:
    ``I_y = -(M_theta_f + Re B) / omega^2``, ``M_thetadot_f = -Im B / omega``."""
    from stingcal.demod import demod_record

    rec = _sim("R-1", "forced", "vacuum", 45.0, seed=1)
    q, zero = 2e-3, -0.5
    c = consts(terms=("bridge_nonlinearity:beam",), params={"q_beam_V": q, "zero_beam_V": zero})
    tf = tare_from_records([rec], [MODEL], c, sting="none", terms=())
    dm = demod_record(rec.t_s, rec.channels, "forced")
    m = (float(np.mean(rec.channels["beam_V"])) - zero) * KB
    A = abs(dm.phasors["beam_V"]) * KB  # the reading's amplitude [ft-lb]: a = A / (1 + 2 q x_0)
    x0 = m
    for _ in range(60):  # the fixed point of the two relations, to rounding
        x0 = m - q * (x0**2 + (A / (1 + 2 * q * x0)) ** 2 / 2)
    k = 1 + 2 * q * x0
    assert abs(k - 1) > 2e-3
    B = KB * dm.phasors["beam_V"] / (k * KF * dm.phasors["flexure_V"])
    assert tf.I_y == pytest.approx(-(MTF + B.real) / dm.omega**2, rel=1e-9)
    assert tf.M_thetadot_f == pytest.approx(-B.imag / dm.omega, rel=1e-7)
