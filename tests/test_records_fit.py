"""The records' fit evaluated on a matrix of parameter vectors (issue 21, part 5): every column what the
one-vector evaluation gives, and the two-point Jacobian from it scipy's.  Truth: the scalar code path, a
closed-form Jacobian and scipy's own finite differences."""

import numpy as np
import pytest
from scipy.optimize._numdiff import approx_derivative

from stingcal.concealed import case_spec
from stingcal.discrepancy import records_fit as rf
from stingcal.formats import load_campaign
from stingcal.simulator import simulate_campaign, spec_from_dict

EFFECTS = ("load_dependent_stiffness", "sting_motion:records")


@pytest.fixture(scope="module")
def ungaged(tmp_path_factory):
    """A rig with no sting gage and no sting bench session: its records' items, constants and a parameter
    vector near the fit (the records-only sting's compliance, tip mass and inertia among them)."""
    raw = case_spec(None, 0.0, 5, uncalibrated_sting=True)
    camp = load_campaign(simulate_campaign(spec_from_dict(raw), tmp_path_factory.mktemp("c") / "c", seed=5))
    c = rf._constants(camp, {"load_dependent_stiffness"})
    items = rf._record_items(camp, c)
    lay = rf._layout(EFFECTS, items, rf._prior_of(c).names, True)
    x = rf._start_vector(lay, c, None)
    names = [n for n, _, _ in lay]
    x[names.index("m_t")] = rf._initial_tip_mass(items, c, x, names, EFFECTS)
    return items, c, rf._sting_source(camp, c), x


def test_batch_jacobian_is_the_closed_form_on_a_smooth_function():
    a = np.array([[1.0, -2.0, 0.5], [0.3, 0.0, 4.0]])

    def f(z):  # columns of z are points: f = A z + z0^2 (1, 1) + sin(z2)
        return a @ z + (z[0] ** 2 + np.sin(z[2]))[None] * np.ones((2, 1))

    z = np.array([0.7, -1.3, 2.0])
    exact = a + np.outer(np.ones(2), [2 * z[0], 0.0, np.cos(z[2])])
    J = rf._batch_jacobian(f, z)
    np.testing.assert_allclose(J, exact, atol=3e-7)  # forward differences: O(h) with h = 1.5e-8 max(1, |z|)
    ref = approx_derivative(lambda v: f(v[:, None])[:, 0], z, method="2-point")
    np.testing.assert_allclose(J, ref, rtol=0, atol=1e-12)  # scipy's steps exactly


@pytest.mark.parametrize("rows", [False, True])
def test_every_column_of_a_parameter_matrix_is_its_own_evaluation(ungaged, rows):
    """The tare rows to rounding; the free records' sting-pole rows to the precision of the pole's Newton
    root (its determinant cancels to about 1e-11 of the pole: a few 1e-4 of the pole's standard error)."""
    items, c, src, x = ungaged
    W = [np.eye(2)] * len(items)
    rng = np.random.default_rng(3)
    X = x[:, None] * (1 + 0.05 * rng.standard_normal((len(x), 4)))
    R = rf._residuals(X, items, c, EFFECTS, src, W, sting_rows=rows)
    n_tare = 2 * len(items)
    n_pole = 2 * sum(it.sting_pole is not None for it in items) if rows else 0
    assert n_pole > 0 or not rows
    for j in range(X.shape[1]):
        r = rf._residuals(X[:, j], items, c, EFFECTS, src, W, sting_rows=rows)
        assert r.shape == R[:, j].shape
        np.testing.assert_allclose(R[:n_tare, j], r[:n_tare], rtol=1e-11, atol=1e-9 * np.max(np.abs(r[:n_tare])))
        np.testing.assert_allclose(R[n_tare + n_pole:, j], r[n_tare + n_pole:], rtol=1e-12, atol=1e-12)  # prior
        if rows:
            np.testing.assert_allclose(R[n_tare:n_tare + n_pole, j], r[n_tare:n_tare + n_pole], rtol=0, atol=1e-2)


def test_a_sting_with_no_positive_compliance_gets_the_scalar_penalty(ungaged):
    items, c, src, x = ungaged
    lay = rf._layout(EFFECTS, items, rf._prior_of(c).names, True)
    names = [n for n, _, _ in lay]
    bad = x.copy()
    bad[names.index("sting_G11")] = -abs(bad[names.index("sting_G11")])
    X = np.column_stack([x, bad])
    p, cc, terms, pp = rf._state(X, lay, c, EFFECTS)
    it = next(it for it in items if it.sting_pole is not None)
    out = rf._sting_pole_residual_many(it, cc, p, terms, pp)
    np.testing.assert_array_equal(out[:, 1], [1e3, 1e3])
    p1, cc1, terms1, pp1 = rf._state(bad, lay, c, EFFECTS)
    np.testing.assert_array_equal(rf._sting_pole_residual(it, cc1, p1, terms1, pp1), [1e3, 1e3])
    assert np.all(np.abs(out[:, 0]) < 1e3)


def test_records_evaluated_together_give_each_record_alone_to_the_digit(ungaged):
    """The tare rows of a parameter matrix for every record at once (one array, a record per row) and the
    free records' sting poles stacked in one Newton iteration: each record's rows bit for bit what it gives
    evaluated alone (the same elementwise operations), so the stacking changes no fit."""
    items, c, src, x = ungaged
    rng = np.random.default_rng(11)
    W = [np.eye(2) + 0.1 * rng.standard_normal((2, 2)) for _ in items]
    X = x[:, None] * (1 + 0.05 * rng.standard_normal((len(x), 5)))
    R = rf._residuals(X, items, c, EFFECTS, src, W, with_prior=False, sting_rows=True, emit_sting=False)
    lay = rf._layout(EFFECTS, items, rf._prior_of(c).names, True)
    names = [n for n, _, _ in lay]
    for k, it in enumerate(items):
        keep = [i for i, n in enumerate(names) if not n.startswith("C_") or n == f"C_{it.run_id}"]
        alone = rf._residuals(X[keep], [it], c, EFFECTS, src, [W[k]], with_prior=False, sting_rows=True,
                              emit_sting=False)
        np.testing.assert_array_equal(R[2 * k:2 * k + 2], alone)
    p, cc, terms, pp = rf._state(X, lay, c, EFFECTS)
    free = [it for it in items if it.sting_pole is not None]
    assert len(free) >= 2
    together = rf._sting_poles_many([(it, cc) for it in free], p, terms, pp)
    for it, rows in zip(free, together):
        np.testing.assert_array_equal(rows, rf._sting_pole_residual_many(it, cc, p, terms, pp))


@pytest.fixture(scope="module")
def gaged(tmp_path_factory):
    """A rig with a sting gage (its records carry sting_V) whose sting bench session measured the sting."""
    raw = case_spec(None, 0.0, 6)
    camp = load_campaign(simulate_campaign(spec_from_dict(raw), tmp_path_factory.mktemp("g") / "g", seed=6))
    c = rf._constants(camp, {"load_dependent_stiffness"})
    return rf._record_items(camp, c), c, rf._sting_source(camp, c)


@pytest.mark.parametrize("rig, term", [("ungaged", t) for t in ("unbalance", "gravity_pendulum", "dry_friction",
                                                               "amplitude_damping", "channel_delay:beam_V")]
                         + [("gaged", "channel_delay:sting_V"), ("gaged", "bridge_crosstalk:sting_V")])
def test_terms_acting_on_the_records_take_a_parameter_matrix(request, rig, term):
    """A term whose hooks change the records' evaluation (an unbalance's context, a pendulum's stiffness,
    the describing functions' damping, a lag, crosstalk) evaluated on a matrix of parameter vectors: every
    column what the one-vector evaluation gives (tare rows to rounding, the sting-pole rows to their Newton
    root's precision), the term's parameter away from zero so that each hook acts."""
    items, c, src = request.getfixturevalue(rig)[:3]
    effects = (EFFECTS if rig == "ungaged" else ("load_dependent_stiffness", "sting_motion")) + (term,)
    assert rf.takes_arrays(effects) and rf.acting_terms((term,))
    lay = rf._layout(effects, items, rf._prior_of(c).names, True)
    names = [n for n, _, _ in lay]
    x = rf._start_vector(lay, c, None)
    x[names.index("m_t")] = rf._initial_tip_mass(items, c, x, names, effects)
    own = names.index(rf._own(term)[0][0])
    x[own] = x[own] or rf._typical(names[own])
    W = [np.eye(2)] * len(items)
    rng = np.random.default_rng(5)
    X = x[:, None] * (1 + 0.05 * rng.standard_normal((len(x), 4)))
    R = rf._residuals(X, items, c, effects, src, W, sting_rows=True)
    n_tare, n_pole = 2 * len(items), 2 * sum(it.sting_pole is not None for it in items)
    moved = False
    for j in range(X.shape[1]):
        r = rf._residuals(X[:, j], items, c, effects, src, W, sting_rows=True)
        np.testing.assert_allclose(R[:n_tare, j], r[:n_tare], rtol=1e-11, atol=1e-9 * np.max(np.abs(r[:n_tare])))
        np.testing.assert_allclose(R[n_tare:n_tare + n_pole, j], r[n_tare:n_tare + n_pole], rtol=0, atol=1e-2)
        x0 = X[:, j].copy()
        x0[own] = 0.0
        moved |= not np.allclose(rf._residuals(x0, items, c, effects, src, W, sting_rows=True)[:n_tare], r[:n_tare])
    assert moved  # the term acts: its parameter changes the records' rows


def test_a_bridge_nonlinearity_is_differenced_one_column_at_a_time():
    """Its local slope's fixed point takes numbers: the records' fit must not hand it a parameter matrix."""
    assert not rf.takes_arrays(EFFECTS + ("bridge_nonlinearity:beam",))
    assert not rf.takes_arrays(EFFECTS + ("generic:cubic_spring",))


def test_a_fold_fit_without_restarts_solves_once_from_its_start(ungaged, monkeypatch):
    """``restarts=False`` (the leave-one-out folds, warm-started from the fit to every record): one solve from
    the start, where the same fit with restarts also tries the cold start and four other compliances once
    it stays above 4 per degree of freedom (here: 3 evaluations from a start far from the optimum)."""
    items, c, src, x = ungaged
    W = [np.eye(2)] * len(items)
    lay = rf._layout(EFFECTS, items, rf._prior_of(c).names, False)
    start = {n: v for (n, _, _), v in zip(lay, rf._start_vector(lay, c, None))}
    start["sting_G11"] *= 50.0
    calls = []
    solve = rf.scipy.optimize.least_squares
    monkeypatch.setattr(rf.scipy.optimize, "least_squares", lambda *a, **k: calls.append(1) or solve(*a, **k))
    fit = rf._fit_records(items, c, EFFECTS, src, W, False, start, max_nfev=3, restarts=False)
    assert len(calls) == 1
    assert fit.rss / max(fit.n - fit.k, 1) > 4.0  # the restarts' condition holds: only the flag stops them
    calls.clear()
    rf._fit_records(items, c, EFFECTS, src, W, False, start, max_nfev=3)
    assert len(calls) == 6  # warm, cold and four compliances
