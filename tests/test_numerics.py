"""The finite-difference Jacobian against closed-form derivatives, one column at a time and on arrays; the
Welch-Satterthwaite effective dof against its closed forms."""

import math

import numpy as np
import pytest

from stingcal.numerics import effective_dof, jacobian


def f(x: np.ndarray) -> np.ndarray:
    """Works on a point ``(3,)`` or on columns of points ``(3, k)``."""
    return np.array([x[0] * x[1] ** 2, np.sin(x[2]) + x[0], np.exp(0.1 * x[1]) * x[2]])


def f_prime(x: np.ndarray) -> np.ndarray:
    return np.array([[x[1] ** 2, 2 * x[0] * x[1], 0.0],
                     [1.0, 0.0, np.cos(x[2])],
                     [0.0, 0.1 * np.exp(0.1 * x[1]) * x[2], np.exp(0.1 * x[1])]])


@pytest.mark.parametrize("central", [True, False])
@pytest.mark.parametrize("vectorized", [True, False])
def test_jacobian_matches_the_analytic_derivative(central, vectorized):
    x = np.array([1.3, -0.7, 0.4])
    J = jacobian(f, x, rel=1e-6 if central else 1e-8, central=central, vectorized=vectorized)
    np.testing.assert_allclose(J, f_prime(x), rtol=1e-6, atol=1e-7)


def test_array_evaluation_gives_the_same_columns_and_skips_inactive_ones():
    x = np.array([2.0, 0.5, -1.1])
    active = np.array([True, False, True])
    one = jacobian(f, x, rel=1e-7, central=False, active=active)
    many = jacobian(f, x, rel=1e-7, central=False, active=active, vectorized=True)
    assert np.all(many[:, 1] == 0)
    np.testing.assert_allclose(many, one, rtol=1e-12, atol=0)


def test_effective_dof_is_welch_satterthwaite_over_the_finite_inputs():
    # uncorrelated inputs: the classical formula, term by term
    J = np.array([[1.0, 2.0, 3.0], [0.5, 0.0, -1.0]])
    cov = np.diag([4.0, 9.0, 0.25])
    var = np.diag(J @ cov @ J.T)
    nu = effective_dof(J, cov, np.array([5.0, 8.0, math.inf]), var)
    assert nu[0] == pytest.approx(var[0] ** 2 / ((1 * 4.0) ** 2 / 5 + (4 * 9.0) ** 2 / 8), rel=1e-12)
    assert nu[1] == pytest.approx(var[1] ** 2 / ((0.25 * 4.0) ** 2 / 5), rel=1e-12)
    # no finite input (or one with zero dof): infinite
    assert effective_dof(J, cov, np.array([math.inf, 0.0, math.inf]), var).tolist() == [math.inf, math.inf]
    assert effective_dof(J, cov, np.array([math.inf, math.inf, 3.0]), var)[1] == pytest.approx(
        var[1] ** 2 / ((1.0 * 0.25) ** 2 / 3), rel=1e-12)
    # a part of the variance from exactly known sources (records' noise) raises the dof by (var / u_g^2)^2
    assert effective_dof(J[1:], cov, np.array([5.0, 8.0, 3.0]), 2 * var[1:])[0] == pytest.approx(
        4 * effective_dof(J[1:], cov, np.array([5.0, 8.0, 3.0]), var[1:])[0], rel=1e-12)


def test_effective_dof_of_one_regressions_constants_is_that_regressions_dof_whatever_the_combination():
    # the constants of one least-squares fit share one residual variance: (y - y_true) / se of any linear
    # combination y = J beta is Student t with the fit's dof exactly, cancellations or not; the formula
    # that treats correlated constants as independent sources gave 4.3 for 8 on J1 and 1.0 on J2
    rng = np.random.default_rng(3)
    X = np.column_stack([np.ones(11), np.linspace(-1, 1, 11), np.linspace(-1, 1, 11) ** 2])
    cov = 0.3**2 * np.linalg.inv(X.T @ X)
    nu = np.full(3, 8.0)
    J1 = np.array([[1.0, 1.0, 1.0]])
    sd = np.sqrt(np.diag(cov))
    J2 = np.array([[1.0 / sd[0], 0.0, 1.0 / sd[2] * (1 - 1e-4)]])  # the constant and the curvature, cancelling
    one = [("stiffness:moment",)] * 3
    for Jk in (J1, J2, rng.normal(size=(5, 3))):
        assert effective_dof(Jk, cov, nu, sources=one) == pytest.approx(8.0, rel=1e-12)
    # without the labels the correlated constant and curvature are still one source (the slope, uncorrelated
    # with both in this symmetric design, is counted apart: more dof than 8, never fewer)
    assert effective_dof(J2, cov, nu) == pytest.approx(8.0, rel=1e-12)
    assert effective_dof(J1, cov, nu)[0] > 8.0
    # two such fits, independent of each other: the classical formula over the two fits' shares
    big = np.zeros((6, 6))
    big[:3, :3], big[3:, 3:] = cov, 4 * cov
    Jb = np.array([[1.0, -1.0, 0.5, 2.0, 0.0, 1.0]])
    u1, u2 = (Jb[:, :3] @ cov @ Jb[:, :3].T).item(), (Jb[:, 3:] @ (4 * cov) @ Jb[:, 3:].T).item()
    assert effective_dof(Jb, big, np.array([8.0] * 3 + [20.0] * 3), sources=one + [("beam:beam_V",)] * 3)[0] == pytest.approx(
        (u1 + u2) ** 2 / (u1**2 / 8 + u2**2 / 20), rel=1e-10)


def test_effective_dof_is_never_below_the_fewest_dof_of_an_input_that_contributes():
    # a cancellation between correlated inputs shrinks the output's variance, not how well it is known: the
    # classical formula, applied to correlated inputs, went below every input's dof (0.27 for inputs of
    # 12 to 40 on a sting-damping case's Cmalpha, issue 20), so its t interval was 12.7 standard errors wide
    rng = np.random.default_rng(11)
    for _ in range(200):
        n = int(rng.integers(2, 7))
        A = rng.normal(size=(n, n)) * rng.uniform(0.1, 10, size=n)
        cov = A @ A.T
        nu = rng.uniform(3, 60, size=n)
        J = rng.normal(size=(3, n))
        J[0] = np.linalg.solve(cov, rng.normal(size=n)) * 1e-3  # and some near-cancelling combinations
        got = effective_dof(J, cov, nu)
        assert np.all(got >= nu.min() * (1 - 1e-12))
