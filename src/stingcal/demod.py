"""Demodulation of oscillation records into phasors, frequencies and decay rates.

A physical signal is written ``Re(a e^{s (t - t_mid)})`` with complex amplitude
``a`` (volts here; the reduction applies the bridge constants), ``t_mid`` the
mid time of the fitted segment, and ``s = i omega`` (forced) or
``s = lambda + i omega_d`` (free).  Every channel is fitted with a DC offset and a
linear drift, so bridge zeros and slow zero drift do not bias the phasors.

Decimation: records are block-averaged (``k`` samples to one) down to a rate that
stays at least 16 samples a cycle of the oscillation (8 of three times it for free
records, where a sting mode may lie) and at least 125 Hz.  The block
mean of ``e^{s t}`` is ``e^{s t_c} sinh(k s dt/2) / (k sinh(s dt/2))`` about the
block centre ``t_c``: the pole is unchanged and the amplitude gains a known
factor, which is divided out.  White noise becomes white noise of variance
``sigma^2 / k``, so the fits lose no information in the signal band and run on
``k`` times fewer samples.

Forced records: frequency from the FFT peak, then Gauss-Newton on the full sine
model of ``flexure_V``; the start transient is found from windowed amplitudes and
skipped; every channel is fitted by linear least squares at that frequency.  Free
records: starting poles by a matrix pencil on the opening of the record, then
Gauss-Newton on a sum of damped sinusoids (the model mode and, when an F test says
the release excited it above the noise, the sting mode).  Standard errors come
from the residual variance and each fit's Jacobian (white-noise assumption).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.linalg
from scipy.linalg import lapack
from scipy.special import fdtri

from .errors import FitError

__all__ = ["ForcedDemod", "FreeDemod", "demod_forced", "demod_free", "demod_record", "detect_transient",
           "decimation_factor"]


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


# --------------------------------------------------------------------------- forced records
def _refine_frequency(t: np.ndarray, y: np.ndarray, omega: float, iters: int = 6,
                      extra: np.ndarray | None = None) -> tuple[float, float]:
    """Gauss-Newton on ``y = A cos + B sin + C + D t (+ extra columns)`` over ``omega``.

    Each iteration touches the samples once: the cross products of ``[basis, tc cos, tc sin, y]``
    hold the linear fit, the Gauss-Newton matrix (the frequency derivative column is
    ``tc (-A sin + B cos)``, a combination of two of them) and the right-hand side.
    Returns ``(omega, its standard error)``.
    """
    tc = t - 0.5 * (t[0] + t[-1])
    n_x = 4 + (0 if extra is None else extra.shape[1])
    P, Q, Yc = n_x, n_x + 1, n_x + 2
    A = np.empty((len(t), n_x + 3))
    A[:, 2], A[:, 3], A[:, Yc] = 1.0, tc, y
    if extra is not None:
        A[:, 4:n_x] = extra
    G = np.empty((n_x + 1, n_x + 1))
    for _ in range(iters + 1):
        e = _exp_uniform(1j * omega, tc)
        A[:, 0], A[:, 1] = e.real, e.imag
        np.multiply(tc, e.real, out=A[:, P])
        np.multiply(tc, e.imag, out=A[:, Q])
        M = A.T @ A
        XtX, Xty = M[:n_x, :n_x], M[:n_x, Yc]
        c = _spd_solve(XtX, Xty)
        a0, a1 = float(c[0]), float(c[1])
        Xd = a1 * M[:n_x, P] - a0 * M[:n_x, Q]  # X^T d with d = tc (-a0 sin + a1 cos)
        G[:n_x, :n_x], G[:n_x, -1], G[-1, :n_x] = XtX, Xd, Xd
        G[-1, -1] = a1 * a1 * M[P, P] - 2 * a0 * a1 * M[P, Q] + a0 * a0 * M[Q, Q]
        rhs = np.zeros(n_x + 1)  # X^T r = 0 at the linear optimum
        rhs[-1] = (a1 * M[P, Yc] - a0 * M[Q, Yc]) - Xd @ c
        step = _spd_solve(G, rhs)
        if abs(step[-1]) < 1e-10 * omega:
            break
        omega += step[-1]
    rss = max(float(M[Yc, Yc] - c @ Xty), 0.0)  # r^T r = y^T y - c^T X^T y at the linear optimum
    s2 = rss / max(len(y) - n_x - 1, 1)
    return float(omega), float(np.sqrt(s2 * np.linalg.inv(G)[-1, -1]))


def _transient_columns(t: np.ndarray, y: np.ndarray, omega: float, t_start: float) -> np.ndarray | None:
    """Damped-sinusoid columns of the start transient (the free response), or None if none is found.

    The steady sine is fitted on the second half, the residual's dominant lightly damped pole is
    found by a matrix pencil on the opening and refined by Gauss-Newton; its columns (referenced
    to the record's mid time, as every basis here) are returned for the fit.
    """
    half = t >= 0.5 * (t[0] + t[-1])
    X = _sine_basis(t, omega)
    r = y - X @ _ls(X[half], y[half])
    early = r[t < max(t_start, t[0] + 8 * np.pi / omega)]
    if len(early) < 24:
        return None
    cands = [p for p in _pencil_poles(early[:600] - early[:600].mean(), t[1] - t[0], order=6)
             if -0.3 * abs(p) < p.real < 0 and abs(p.imag - omega) > 1e-3 * omega]
    if not cands:
        return None
    p0 = max(cands, key=lambda p: -abs(p.real))  # the slowest-decaying one dominates after t_start
    try:
        with np.errstate(all="ignore"):
            (p,), _, _, _ = _gauss_newton_poles(t, r, [p0])
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not (p.real < 0 and abs(p.real) * 0.5 * (t[-1] - t[0]) < 30):
        return None
    return _damped_basis(t, [p])[:, :2]


def detect_transient(t: np.ndarray, y: np.ndarray, omega: float, tol: float = 0.005) -> float:
    """Start time [s] of the steady part of a forced record.

    Amplitudes are taken over windows of whole cycles (the record demodulated once at
    ``omega``); the steady part starts after the last window whose amplitude is off the
    median of the last third by more than ``tol`` (relative) or 4 standard errors of a
    window's amplitude, whichever is larger.
    """
    dt = t[1] - t[0]
    per = max(int(round(2 * np.pi / omega / dt)), 4)
    n_win = len(t) // per
    if n_win < 6:
        return float(t[0])
    n = n_win * per
    y0 = y[:n] - y[:n].mean()
    z = (y0 * _exp_uniform(-1j * omega, t[:n] - t[0])).reshape(n_win, per)
    amps = 2 * np.abs(z.mean(axis=1))
    ref = np.median(amps[-max(n_win // 3, 2):])
    # noise of a window amplitude from the record's high-frequency residual (first differences)
    sigma = np.std(np.diff(y0)) / np.sqrt(2) if len(y0) > 2 else 0.0
    jitter = np.std(amps[-max(n_win // 3, 2):])
    band = max(tol * ref, 4 * sigma * np.sqrt(2.0 / per), 4 * jitter)
    bad = np.abs(amps - ref) > band
    if not bad.any():
        return float(t[0])
    last_bad = int(np.nonzero(bad)[0][-1])
    if last_bad >= n_win - 3:
        raise FitError("forced record never reaches a steady amplitude: the start transient lasts the whole record")
    return float(t[(last_bad + 1) * per])


def demod_forced(t: np.ndarray, channels: dict[str, np.ndarray], *, skip_transient: bool = True,
                 reference: str = "flexure_V", decimate: bool = True, t_start: float | None = None) -> ForcedDemod:
    """Demodulate a forced record.

    Parameters
    ----------
    t : ndarray [s], evenly spaced
    channels : dict of ndarray [V]; must include ``reference``
    skip_transient : bool
        Detect the start transient on ``reference`` and fit only the steady part.
    decimate : bool
        Block-average before fitting (see the module docstring); off fits every sample.
    t_start : float [s], optional
        Fit from this time instead of detecting the transient (e.g. another demodulation's ``t_start``,
        to fit a twin record over the same span).
    """
    dt = float(t[1] - t[0])
    omega0 = _coarse_peak(t, channels[reference])
    k = decimation_factor(1 / dt, omega0) if decimate else 1
    td, chd = _decimate(t, channels, k)
    y = chd[reference]
    omega, omega_se = _refine_frequency(td, y, omega0)
    if t_start is not None:  # the reported start is the first fitted block's first sample
        t_start = max(float(t_start) + 0.5 * (k - 1) * dt, float(td[0]))
    else:
        t_start = detect_transient(td, y, omega) if skip_transient else float(td[0])
    keep = td >= t_start - 0.5 * k * dt
    ts = td[keep]
    chs = {c: v[keep] for c, v in chd.items()}
    # what is left of the start transient after t_start is modelled, not ignored: it is the free response
    extra = _transient_columns(td, y, omega, t_start) if t_start > td[0] else None
    if extra is not None:
        extra = extra[keep]
    if t_start > td[0] or extra is not None:  # the steady part differs from the whole: refine on it
        omega, omega_se = _refine_frequency(ts, chs[reference], omega, extra=extra)
    X = _sine_basis(ts, omega) if extra is None else np.column_stack([_sine_basis(ts, omega), extra])
    ph, cov, sig = _fit_phasors(ts, chs, X, 1)
    g = _block_gain(1j * omega, k, dt)
    for c in ph:
        ph[c], cov[c] = _rescale(ph[c], cov[c], g)
        sig[c] *= np.sqrt(k)
    return ForcedDemod(omega=omega, omega_se=omega_se, phasors=ph, phasor_cov=cov, noise_V=sig,
                       t_start=max(float(t_start - 0.5 * (k - 1) * dt), float(t[0])), n_samples=int(keep.sum()) * k,
                       decimation=k, t_ref=float(0.5 * (ts[0] + ts[-1])))


# --------------------------------------------------------------------------- free records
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


def _useful_end(t: np.ndarray, y: np.ndarray, period: float, snr: float = 3.0) -> int:
    """End index of the span where a decaying record's windowed RMS stays above ``snr`` times the noise.

    The noise is estimated from first differences (the signal is oversampled), windows are one period.
    """
    w = max(int(round(period / (t[1] - t[0]))), 4)
    n_win = len(y) // w
    if n_win < 20:
        return len(y)
    noise = np.std(np.diff(y)) / np.sqrt(2)
    env = np.sqrt(((y[: n_win * w] - y.mean()).reshape(n_win, w) ** 2).mean(axis=1))
    above = np.nonzero(env > snr * noise)[0]
    last = int(above[-1]) + 1 if len(above) else n_win
    return len(y) if last >= n_win - 1 else max(last, 20) * w


def _settled_start(t: np.ndarray, channels: dict[str, np.ndarray], poles: list[complex], period: float,
                   max_fraction: float = 0.1) -> int:
    """First sample after which every channel's residual, in windows of a quarter model period, stays
    within 3 times its median window RMS (at most ``max_fraction`` of the record is cut)."""
    X = _damped_basis(t, poles)
    Y = np.column_stack(list(channels.values()))
    R = Y - X @ _ls(X, Y)
    w = max(int(round(0.25 * period / (t[1] - t[0]))), 2)
    n_win = len(t) // w
    if n_win < 8:
        return 0
    rms = np.sqrt((R[: n_win * w] ** 2).reshape(n_win, w, -1).mean(axis=1))  # (n_win, channels)
    loud = (rms > 3 * np.median(rms, axis=0)).any(axis=1)
    if not loud.any():
        return 0
    last = int(np.nonzero(loud[: max(int(max_fraction * n_win), 1)])[0].max(initial=-1))
    return (last + 1) * w


def _lightly_damped(poles: np.ndarray, dt: float) -> list[complex]:
    """Oscillatory poles below 0.95 of the Nyquist frequency, decaying or barely growing, and damped
    lightly enough to be a structural mode (``-0.2 |p| < Re p < 0.02 |p|``)."""
    return [complex(p) for p in poles
            if p.imag < 0.95 * np.pi / dt and -0.2 * abs(p) < p.real < 0.02 * abs(p)]


def _unfolded_factor(y: np.ndarray, dt: float, k: int, cand: complex, model: complex) -> int:
    """The block size at which no mode from above the band folds onto the sting-mode candidate ``cand``
    or the model mode (both found at block size ``k``); ``y`` is the full-rate start of the release.

    Block means do not filter a mode above the decimated band out but fold it into it.  Two ways
    that bit: a stiff sting's own mode (849 rad/s) read as 722 rad/s at 250 samples/s, and a sting's
    second mode (1455 rad/s) folded to 0.5 rad/s from its first (116 rad/s), biasing its decay
    rate by 1.5 %.  Every clear peak of the windowed full-rate spectrum (zero-padded 4 x) above 0.8 of
    the decimated Nyquist frequency that folds to within 5 % of either mode's frequency is a mode that
    is, or would bias, the fitted one (the candidate's own aliases all lie there); ``k`` is lowered
    until it lies below 0.8 of the decimated Nyquist frequency.
    """
    n = len(y)
    F = np.abs(np.fft.rfft((y - y.mean()) * _hann(n), 4 * n))
    bin_w = 2 * np.pi / (4 * n * dt)
    nyq = np.pi / (k * dt)
    # a clear peak: 5 x the spectrum's median (the noise) and 1e-3 of its largest (a noise-free record's
    # window sidelobes reach 3e-4)
    floor = max(5 * float(np.median(F)), 1e-3 * float(F.max()))

    def fold(w: float) -> float:
        w = w % (2 * nyq)
        return min(w, 2 * nyq - w)

    culprits = []
    i0 = int(0.8 * nyq / bin_w)
    peaks = i0 + np.nonzero((F[i0:-1] > floor) & (F[i0:-1] >= F[i0 - 1:-2]) & (F[i0:-1] >= F[i0 + 1:]))[0]
    for i in peaks:
        w = i * bin_w
        if any(abs(fold(w) - p.imag) < 0.05 * p.imag for p in (cand, model)):
            culprits.append(w)
    top = max(culprits, default=0.0)
    while k > 1 and top > 0.8 * np.pi / (k * dt):
        k -= 1
    return k


def demod_free(t: np.ndarray, channels: dict[str, np.ndarray], *, reference: str = "flexure_V",
               start_points: int = 300, decimate: bool = True, alpha_sting: float = 1e-3,
               span: tuple[float, float] | None = None, decimation: int | None = None) -> FreeDemod:
    """Demodulate a free-oscillation (release) record.

    The model mode is the pencil pole nearest the spectral peak of ``reference``.  The
    sting mode the release excites is fitted as a second pole when an F test on
    ``reference`` rejects the one-pole model at level ``alpha_sting``; otherwise it is
    reported as not detected.  ``span`` [s] fixes the fitted span (another demodulation's
    ``t_span``, to fit a twin record over the same samples) instead of finding it.
    ``decimation`` fixes the block size (default: from the model frequency, lowered when a
    mode from above the band would fold onto the sting mode).
    """
    dt = float(t[1] - t[0])
    omega_peak = _coarse_peak(t, channels[reference])
    # keep >= 8 samples a cycle up to 3 x the model frequency (where a sting mode that matters lies)
    if decimation is not None:
        k = max(int(decimation), 1)
    else:
        k = decimation_factor(1 / dt, 3 * omega_peak, per_cycle=8.0) if decimate else 1
    td, chd = _decimate(t, channels, k)
    # a decay that has died into the noise carries no information: fit the span where it is above it
    if span is not None:
        sel = (td >= span[0] - 0.25 * k * dt) & (td <= span[1] + 0.25 * k * dt)
        td, chd = td[sel], {c: v[sel] for c, v in chd.items()}
    else:
        end = _useful_end(td, chd[reference], 2 * np.pi / omega_peak)
        td, chd = td[:end], {c: v[:end] for c, v in chd.items()}
    y = chd[reference]
    n = len(td)
    dtd = dt * k
    seg = y[:start_points]
    # lightly damped, decaying, below Nyquist, and not dying out within the record (its basis about the
    # mid time must stay finite): what is left are the model and sting modes
    half = 0.5 * (td[-1] - td[0])
    cands = [p for p in _lightly_damped(_pencil_poles(seg - seg.mean(), dtd, order=8), dtd)
             if abs(p.real) * half < 200]
    if not cands:
        raise FitError("free record: no lightly damped oscillatory mode found in flexure_V")
    model = min(cands, key=lambda p: abs(p.imag - omega_peak))
    others = [p for p in cands if abs(p.imag - model.imag) > 0.2 * model.imag]
    # fast, heavily damped balance modes ring for a few ms after release: fit from where they have died
    i0 = 0 if span is not None else _settled_start(td, chd, [model] + others[:2], period=2 * np.pi / model.imag)
    if i0 > 0:
        td, chd = td[i0:], {c: v[i0:] for c, v in chd.items()}
        y, n = chd[reference], len(td)
    status = "not detected"
    poles: list[complex] | None = None
    if others:
        # the sting-mode candidate is the other pole strongest on the sting channel
        probe = chd.get("sting_V", y)
        cc = _ls(_damped_basis(td, [model] + others), probe)
        amps = [np.hypot(cc[2 + 2 * j], cc[3 + 2 * j]) for j in range(len(others))]
        cand = others[int(np.argmax(amps))]
        if k > 1 and decimation is None:
            k_ok = _unfolded_factor(channels[reference][:start_points], dt, k, cand, model)
            if k_ok < k:
                return demod_free(t, channels, reference=reference, start_points=start_points,
                                  alpha_sting=alpha_sting, span=span, decimation=k_ok)
        try:
            with np.errstate(all="ignore"):
                p2, c2, cov2, sig2 = _gauss_newton_poles(td, y, [model, cand])
            ok = abs(p2[1].imag - p2[0].imag) > 1.0 and p2[1].real < 0
        except (np.linalg.LinAlgError, ValueError):  # a diverging candidate: not the sting mode
            ok = False
        if ok:
            # F test of the nested one-pole model (model pole held) against the two-pole fit
            X1 = _damped_basis(td, [p2[0]])
            r1 = y - X1 @ _ls(X1, y)
            rss1, rss2 = float(r1 @ r1), sig2**2 * (n - 10)
            if rss2 > 0 and ((rss1 - rss2) / 4) / (rss2 / (n - 10)) > fdtri(4, n - 10, 1 - alpha_sting):
                status, poles, cov_p, c_ref = "fitted", p2, cov2, c2
    if poles is None:
        poles, _, cov_p, _ = _gauss_newton_poles(td, y, [model])
    X = _damped_basis(td, poles)
    ph, cov, sig = _fit_phasors(td, chd, X, 2 * len(poles))
    extra: dict[str, float] = {}
    if status == "fitted":
        # the sting mode's size on the reference relative to the model mode's (amplitudes about t_ref,
        # from the two-pole fit's last linear solve)
        a_m = abs(complex(c_ref[0], c_ref[1]) / _block_gain(poles[0], k, dt))
        a_s = abs(complex(c_ref[2], c_ref[3]) / _block_gain(poles[1], k, dt))
        extra["sting_to_model_amplitude"] = float(a_s / a_m) if a_m > 0 else 0.0
    g = _block_gain(poles[0], k, dt)
    for c in ph:
        ph[c], cov[c] = _rescale(ph[c], cov[c], g)
        sig[c] *= np.sqrt(k)
    p = poles[0]
    sting = None if status != "fitted" else (poles[1].real, poles[1].imag)
    return FreeDemod(lam=p.real, omega_d=p.imag, cov_s=np.asarray(cov_p[:2, :2]), phasors=ph, phasor_cov=cov,
                     noise_V=sig, sting_mode=sting, sting_mode_status=status, n_samples=n * k, decimation=k,
                     t_ref=float(0.5 * (td[0] + td[-1])), t_span=(float(td[0]), float(td[-1])),
                     sting_cov=np.asarray(cov_p[2:4, 2:4]) if sting is not None else None, extra=extra)


def demod_record(t: np.ndarray, channels: dict[str, np.ndarray], technique: str) -> ForcedDemod | FreeDemod:
    """:func:`demod_forced` or :func:`demod_free` (with their defaults) by the record's ``technique``."""
    return demod_forced(t, channels) if technique == "forced" else demod_free(t, channels)
