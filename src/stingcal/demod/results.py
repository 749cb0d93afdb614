"""What a demodulation returns, and the least-squares pieces both kinds of record share.

:class:`ForcedDemod` and :class:`FreeDemod`; decimation by block averaging with its known gain
(:func:`decimation_factor`), the sine and damped-exponential bases, the coarse spectral peak and the
linear fit of every channel's phasor at given poles.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.linalg import lapack

__all__ = ["ForcedDemod", "FreeDemod", "decimation_factor"]


@dataclass(frozen=True)
class ForcedDemod:
    """Result of :func:`demod_forced`.

    Attributes
    ----------
    omega : float [rad/s]            forcing frequency
    omega_se : float [rad/s]         its standard error
    phasors : dict[str, complex] [V]  complex amplitude per channel about the fitted segment's mid time
        (ratios between channels do not depend on the time origin)
    phasor_cov : dict[str, ndarray]  2x2 covariance of ``(Re a, Im a)`` [V^2] per channel
    noise_V : dict[str, float] [V]   residual standard deviation per channel, at the full sample rate
    t_start : float [s]              start of the steady part that was fitted
    n_samples : int                  samples fitted (full rate)
    decimation : int                 block-averaging factor used
    t_ref : float [s]                time the phasors refer to (the fitted segment's mid time)
    """

    omega: float
    omega_se: float
    phasors: dict[str, complex]
    phasor_cov: dict[str, np.ndarray]
    noise_V: dict[str, float]
    t_start: float
    n_samples: int
    decimation: int = 1
    t_ref: float = 0.0


@dataclass(frozen=True)
class FreeDemod:
    """Result of :func:`demod_free`.

    Attributes
    ----------
    lam : float [1/s]          decay rate ``lambda`` of the model mode (negative when decaying)
    omega_d : float [rad/s]    damped frequency of the model mode
    cov_s : ndarray            2x2 covariance of ``(lambda, omega_d)``
    phasors, phasor_cov, noise_V : as :class:`ForcedDemod`, for the model mode
    sting_mode : tuple or None ``(lambda_s, omega_s)`` [1/s, rad/s] when fitted (``sting_cov`` its 2x2 covariance)
    sting_mode_status : str    ``"fitted"`` or ``"not detected"``
    """

    lam: float
    omega_d: float
    cov_s: np.ndarray
    phasors: dict[str, complex]
    phasor_cov: dict[str, np.ndarray]
    noise_V: dict[str, float]
    sting_mode: tuple[float, float] | None
    sting_mode_status: str
    n_samples: int
    decimation: int = 1
    t_ref: float = 0.0
    t_span: tuple[float, float] = (0.0, 0.0)
    sting_cov: np.ndarray | None = None
    extra: dict[str, float] = field(default_factory=dict)


# --------------------------------------------------------------------------- shared helpers
def _spd_solve(G: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve ``G x = b`` for symmetric positive definite ``G`` (LAPACK ``dposv`` called directly: the
    matrices here are at most 12 x 12, where the checking wrappers cost ten times the solve)."""
    _, x, info = lapack.dposv(G, b)
    if info != 0:
        raise np.linalg.LinAlgError(f"normal equations not positive definite (LAPACK dposv info={info})")
    return x


def _ls(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Least squares by Cholesky on the normal equations (the bases here are centred and well conditioned)."""
    return _spd_solve(X.T @ X, X.T @ Y)


def decimation_factor(fs_hz: float, omega_max: float, min_rate_hz: float = 125.0, per_cycle: float = 16.0) -> int:
    """Block size ``k`` so that ``fs/k`` stays >= ``min_rate_hz`` and >= ``per_cycle`` samples per cycle."""
    need = max(min_rate_hz, per_cycle * omega_max / (2 * np.pi))
    return max(1, int(fs_hz // need))


def _decimate(t: np.ndarray, channels: dict[str, np.ndarray], k: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Block means of ``k`` samples (a trailing partial block is dropped)."""
    if k == 1:
        return t, channels
    n = (len(t) // k) * k
    w = np.full(k, 1.0 / k)  # a matrix-vector product: ten times faster than mean(axis=1) on short rows
    return t[:n].reshape(-1, k) @ w, {c: v[:n].reshape(-1, k) @ w for c, v in channels.items()}


def _block_gain(s: complex, k: int, dt: float) -> complex:
    """Gain of a ``k``-sample block mean on ``e^{s t}`` about the block centre."""
    if k == 1:
        return 1.0 + 0j
    x = s * dt / 2
    return complex(np.sinh(k * x) / (k * np.sinh(x)))


def _rescale(a: complex, cov: np.ndarray, g: complex) -> tuple[complex, np.ndarray]:
    """``a / g`` and the covariance of its real and imaginary parts."""
    h = 1 / g
    M = np.array([[h.real, -h.imag], [h.imag, h.real]])
    return a * h, M @ cov @ M.T


def _exp_uniform(p: complex, t: np.ndarray) -> np.ndarray:
    """``exp(p t)`` on evenly spaced ``t`` as an outer product of two short exponentials.

    ``t_k = t_0 + (a B + b) dt`` gives ``e^{p t_k} = e^{p (t_0 + a B dt)} e^{p b dt}``: about
    ``2 sqrt(n)`` complex exponentials instead of ``n`` (5x faster, relative error ~1e-12).
    """
    n = len(t)
    if n < 64:
        return np.exp(p * t)
    dt = (t[-1] - t[0]) / (n - 1)
    B = int(np.sqrt(n)) + 1
    inner = np.exp(p * dt * np.arange(B))
    outer = np.exp(p * (t[0] + dt * B * np.arange((n + B - 1) // B)))
    return (outer[:, None] * inner[None, :]).ravel()[:n]


def _sine_basis(t: np.ndarray, omega: float) -> np.ndarray:
    """``[cos, sin, 1, t]`` about the segment's mid time, where phase and frequency errors decorrelate."""
    tc = t - 0.5 * (t[0] + t[-1])
    e = _exp_uniform(1j * omega, tc)
    X = np.empty((len(t), 4))
    X[:, 0], X[:, 1], X[:, 2], X[:, 3] = e.real, e.imag, 1.0, tc
    return X


def _coarse_peak(t: np.ndarray, y: np.ndarray, rate_hz: float = 250.0) -> float:
    """Spectral peak [rad/s] of a record block-averaged to about ``rate_hz`` (cheap, anti-aliased; the
    rigs oscillate at 2 to 20 Hz, far below its Nyquist frequency)."""
    k = max(1, int((1.0 / (t[1] - t[0])) // rate_hz))
    tb, yb = _decimate(t, {"y": y}, k)
    return _fft_peak(tb, yb["y"])


@lru_cache(maxsize=16)
def _hann(n: int) -> np.ndarray:
    """Hann window of ``n`` points (cached: a campaign's records share a few lengths)."""
    w = np.hanning(n)
    w.flags.writeable = False
    return w


def _fft_peak(t: np.ndarray, y: np.ndarray) -> float:
    """Frequency [rad/s] of the largest spectral peak, refined by parabolic interpolation."""
    n = len(y)
    spec = np.abs(np.fft.rfft((y - y.mean()) * _hann(n)))
    k = int(np.argmax(spec[1:])) + 1
    if 1 <= k < len(spec) - 1:
        a, b, c = np.log(spec[k - 1:k + 2] + 1e-300)
        k = k + 0.5 * (a - c) / (a - 2 * b + c)
    return 2 * np.pi * k / (n * (t[1] - t[0]))


def _fit_phasors(t: np.ndarray, channels: dict[str, np.ndarray], X: np.ndarray, n_nonlinear: int
                 ) -> tuple[dict[str, complex], dict[str, np.ndarray], dict[str, float]]:
    """Fit every channel on basis ``X``; its first two columns carry the phasor.

    ``Re(a e^{s t}) = Re(a) Re(e^{st}) - Im(a) Im(e^{st})``: column 0 gives ``Re a``, column 1 ``-Im a``.
    ``n_nonlinear`` parameters estimated on the reference channel are charged to the degrees of freedom.
    """
    Y = np.column_stack(list(channels.values()))
    XtX = X.T @ X
    C = _spd_solve(XtX, X.T @ Y)
    R = Y - X @ C
    rss = np.einsum("ij,ij->j", R, R).tolist()
    dof = max(len(t) - X.shape[1] - n_nonlinear, 1)
    V = np.linalg.inv(XtX)[:2, :2]
    V = np.array([[V[0, 0], -V[0, 1]], [-V[1, 0], V[1, 1]]])  # (Re a, Im a) = (C0, -C1)
    ph, cov, sig = {}, {}, {}
    for j, name in enumerate(channels):
        s2 = rss[j] / dof
        ph[name] = complex(C[0, j], -C[1, j])
        cov[name] = s2 * V
        sig[name] = float(np.sqrt(s2))
    return ph, cov, sig
