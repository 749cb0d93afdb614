"""Damped sinusoids: poles by a matrix pencil, their basis, and Gauss-Newton on the poles.

Used by free records (the model and sting modes) and by forced records (the start transient is a
free response).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from scipy.linalg import lapack

from .results import _spd_solve, _ls, _exp_uniform

__all__: list[str] = []


def _pencil_poles(y: np.ndarray, dt: float, order: int) -> np.ndarray:
    """Continuous-time poles of ``y`` by the matrix-pencil method (upper half plane)."""
    n = len(y)
    L = min(n // 3, 6 * order)  # pencil parameter: enough for the order; Gauss-Newton refines after
    H = scipy.linalg.hankel(y[: n - L], y[n - L - 1:])
    # signal subspace: the leading right singular vectors of H, as eigenvectors of H^T H (4x faster than an
    # SVD here; the squared condition number is harmless for the few leading vectors at working SNR)
    m = H.shape[1]
    # LAPACK dsyevr for the leading `order` eigenvectors (what scipy.linalg.eigh(subset_by_index) calls)
    _, V, _, _, info = lapack.dsyevr(H.T @ H, compute_v=1, range="I", il=m - order + 1, iu=m)
    if info != 0:
        raise np.linalg.LinAlgError(f"matrix pencil: LAPACK dsyevr info={info}")
    V = V[:, :order]
    z = np.linalg.eigvals(np.linalg.lstsq(V[:-1], V[1:], rcond=None)[0])
    s = np.log(z.astype(complex)) / dt
    return s[s.imag > 0]


def _damped_columns(tm: np.ndarray, poles: list[complex]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per pole: ``e^{sigma t} cos``, ``e^{sigma t} sin`` (about mid time ``tm``)."""
    cs, ss = [], []
    for p in poles:
        e = _exp_uniform(complex(p), tm)
        cs.append(e.real)
        ss.append(e.imag)
    return cs, ss


def _damped_basis(t: np.ndarray, poles: list[complex]) -> np.ndarray:
    """Damped cosines/sines of each pole about the record's mid time, then ``[1, t]``."""
    tm = t - 0.5 * (t[0] + t[-1])
    return _damped_matrix(tm, *_damped_columns(tm, poles))


def _damped_matrix(tm: np.ndarray, cs: list[np.ndarray], ss: list[np.ndarray]) -> np.ndarray:
    """``[c_1, s_1, c_2, s_2, ..., 1, tm]`` as one array (filled in place: no intermediate copies)."""
    X = np.empty((len(tm), 2 * len(cs) + 2))
    for j, (c, s) in enumerate(zip(cs, ss)):
        X[:, 2 * j], X[:, 2 * j + 1] = c, s
    X[:, -2], X[:, -1] = 1.0, tm
    return X


def _gauss_newton_poles(t: np.ndarray, y: np.ndarray, poles: list[complex], iters: int = 12
                        ) -> tuple[list[complex], np.ndarray, np.ndarray, float]:
    """Refine poles of ``y = sum Re(a_k e^{p_k t}) + C + D t``; returns poles, coefs, pole covariance, sigma."""
    tm = t - 0.5 * (t[0] + t[-1])
    for it in range(iters + 1):
        cs, ss = _damped_columns(tm, poles)
        X = _damped_matrix(tm, cs, ss)
        c = _ls(X, y)
        nlin = X.shape[1]
        Jm = np.empty((len(t), nlin + 2 * len(poles)))
        Jm[:, :nlin] = X
        for j in range(len(poles)):
            A, B = c[2 * j], c[2 * j + 1]
            Jm[:, nlin + 2 * j] = tm * (A * cs[j] + B * ss[j])
            Jm[:, nlin + 2 * j + 1] = tm * (-A * ss[j] + B * cs[j])
        r = y - X @ c
        G = Jm.T @ Jm
        step = _spd_solve(G, Jm.T @ r)
        dp = step[X.shape[1]:]
        if not np.all(np.isfinite(dp)):
            raise np.linalg.LinAlgError("Gauss-Newton diverged")
        if np.max(np.abs(dp)) < 1e-7 * max(abs(p) for p in poles) or it == iters:
            break
        poles = [complex(p.real + dp[2 * j], p.imag + dp[2 * j + 1]) for j, p in enumerate(poles)]
    s2 = float(r @ r) / max(len(y) - Jm.shape[1], 1)
    return poles, c, s2 * np.linalg.inv(G)[nlin:, nlin:], float(np.sqrt(s2))
