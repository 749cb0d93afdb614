"""The finite-difference Jacobian against closed-form derivatives, one column at a time and on arrays."""

import numpy as np
import pytest

from stingcal.numerics import jacobian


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
