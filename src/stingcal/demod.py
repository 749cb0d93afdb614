"""Demodulation of oscillation records into phasors, frequencies and decay rates.

A physical signal is written ``Re(a e^{s t})`` with complex amplitude ``a`` (volts
here; the reduction applies the bridge constants) and ``s = i omega`` (forced) or
``s = lambda + i omega_d`` (free).  Every channel is fitted with a DC offset and a
linear drift, so bridge zeros and slow zero drift do not bias the phasors.

Forced records: the frequency is estimated on ``flexure_V`` (FFT peak, then
Gauss-Newton on the full sine model), the start transient is detected from the
per-cycle amplitude history and skipped, and every channel is fitted by linear
least squares at that frequency.  Free records: poles from a matrix pencil, then
Gauss-Newton on a sum of damped sinusoids (the model mode and, when the release
excited it above the noise, the sting mode).  Standard errors come from the
residual variance and the Jacobian of each fit (white-noise assumption).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from scipy.stats import f as f_dist

from .errors import FitError

__all__ = ["ForcedDemod", "FreeDemod", "demod_forced", "demod_free", "detect_transient"]


@dataclass(frozen=True)
class ForcedDemod:
    """Result of :func:`demod_forced`.

    Attributes
    ----------
    omega : float [rad/s]            forcing frequency
    omega_se : float [rad/s]         its standard error
    phasors : dict[str, complex] [V]  complex amplitude per channel, ``signal = Re(a e^{i omega (t - t_mid)})``
        about the fitted segment's mid time ``t_mid`` (ratios between channels do not depend on it)
    phasor_cov : dict[str, ndarray]  2x2 covariance of ``(Re a, Im a)`` [V^2] per channel
    noise_V : dict[str, float] [V]   residual standard deviation per channel
    t_start : float [s]              start of the steady part that was fitted
    n_samples : int
    """

    omega: float
    omega_se: float
    phasors: dict[str, complex]
    phasor_cov: dict[str, np.ndarray]
    noise_V: dict[str, float]
    t_start: float
    n_samples: int


@dataclass(frozen=True)
class FreeDemod:
    """Result of :func:`demod_free`.

    Attributes
    ----------
    lam : float [1/s]          decay rate ``lambda`` of the model mode (negative when decaying)
    omega_d : float [rad/s]    damped frequency of the model mode
    cov_s : ndarray            2x2 covariance of ``(lambda, omega_d)``
    phasors, phasor_cov, noise_V : as :class:`ForcedDemod`, for the model mode
    sting_mode : tuple or None ``(lambda_s, omega_s)`` [1/s, rad/s] when fitted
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
    extra: dict[str, float] = field(default_factory=dict)


def _ls(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Least squares by Cholesky on the normal equations: the bases here are centred and well conditioned,
    and this is several times faster than an SVD-based solver on long records."""
    G = X.T @ X
    return scipy.linalg.cho_solve(scipy.linalg.cho_factor(G), X.T @ Y)


def _sine_basis(t: np.ndarray, omega: float) -> np.ndarray:
    """``[cos, sin, 1, t]`` about the segment's mid time, where phase and frequency errors decorrelate."""
    tc = t - 0.5 * (t[0] + t[-1])
    return np.column_stack([np.cos(omega * tc), np.sin(omega * tc), np.ones_like(t), tc])


def _fft_peak(t: np.ndarray, y: np.ndarray) -> float:
    """Frequency [rad/s] of the largest spectral peak, refined by parabolic interpolation."""
    n = len(y)
    spec = np.abs(np.fft.rfft((y - y.mean()) * np.hanning(n)))
    k = int(np.argmax(spec[1:])) + 1
    if 1 <= k < len(spec) - 1:
        a, b, c = np.log(spec[k - 1:k + 2] + 1e-300)
        k = k + 0.5 * (a - c) / (a - 2 * b + c)
    return 2 * np.pi * k / (n * (t[1] - t[0]))


def _refine_frequency(t: np.ndarray, y: np.ndarray, omega: float, iters: int = 4) -> tuple[float, float, float]:
    """Gauss-Newton on ``y = A cos + B sin + C + D t``; returns (omega, se, residual sigma)."""
    tc = t - 0.5 * (t[0] + t[-1])
    for _ in range(iters):
        X = _sine_basis(t, omega)
        c = _ls(X, y)
        A, B = c[0], c[1]
        dom = tc * (-A * np.sin(omega * tc) + B * np.cos(omega * tc))
        J = np.column_stack([X, dom])
        step = _ls(J, y - X @ c)
        omega += step[4]
        if abs(step[4]) < 1e-12 * omega:
            break
    X = _sine_basis(t, omega)
    c = _ls(X, y)
    r = y - X @ c
    J = np.column_stack([X, tc * (-c[0] * np.sin(omega * tc) + c[1] * np.cos(omega * tc))])
    dof = max(len(y) - 5, 1)
    s2 = float(r @ r) / dof
    cov = s2 * np.linalg.inv(J.T @ J)
    return float(omega), float(np.sqrt(cov[4, 4])), float(np.sqrt(s2))


def detect_transient(t: np.ndarray, y: np.ndarray, omega: float, tol: float = 0.005) -> float:
    """Start time [s] of the steady part of a forced record.

    Per-cycle amplitudes are fitted at ``omega``; the steady part starts at the first
    cycle after which every amplitude stays within ``tol`` (relative) of the median of
    the last third, or within 4 noise standard errors, whichever is larger.
    """
    dt = t[1] - t[0]
    per = max(int(round(2 * np.pi / omega / dt)), 4)
    n_cyc = len(t) // per
    if n_cyc < 6:
        return float(t[0])
    amps = np.empty(n_cyc)
    resid = np.empty(n_cyc)
    for k in range(n_cyc):
        sl = slice(k * per, (k + 1) * per)
        X = _sine_basis(t[sl], omega)
        c = _ls(X, y[sl])
        amps[k] = np.hypot(c[0], c[1])
        r = y[sl] - X @ c
        resid[k] = np.sqrt(r @ r / max(per - 4, 1))
    ref = np.median(amps[-max(n_cyc // 3, 2):])
    band = max(tol * ref, 4 * np.median(resid) * np.sqrt(2.0 / per))
    bad = np.abs(amps - ref) > band
    if not bad.any():
        return float(t[0])
    last_bad = int(np.nonzero(bad)[0][-1])
    if last_bad >= n_cyc - 3:
        raise FitError("forced record never reaches a steady amplitude: the start transient lasts the whole record")
    return float(t[(last_bad + 1) * per])


def _linear_phasors(t: np.ndarray, channels: dict[str, np.ndarray], X: np.ndarray, cols: int
                    ) -> tuple[dict[str, complex], dict[str, np.ndarray], dict[str, float]]:
    """Fit every channel on basis ``X`` (first two columns the phasor's real/imag parts)."""
    Y = np.column_stack(list(channels.values()))
    C = _ls(X, Y)
    R = Y - X @ C
    dof = max(len(t) - X.shape[1], 1)
    XtX_inv = np.linalg.inv(X.T @ X)
    ph, cov, sig = {}, {}, {}
    for j, name in enumerate(channels):
        s2 = float(R[:, j] @ R[:, j]) / dof
        # Re(a e^{st}) = Re(a) Re(e^{st}) - Im(a) Im(e^{st}): column 0 -> Re a, column 1 -> -Im a
        ph[name] = complex(C[0, j], -C[1, j])
        T = np.diag([1.0, -1.0])
        cov[name] = T @ (s2 * XtX_inv[:2, :2]) @ T
        sig[name] = float(np.sqrt(s2))
    del cols
    return ph, cov, sig


def demod_forced(t: np.ndarray, channels: dict[str, np.ndarray], *, skip_transient: bool = True,
                 reference: str = "flexure_V") -> ForcedDemod:
    """Demodulate a forced record.

    Parameters
    ----------
    t : ndarray [s]
    channels : dict of ndarray [V]; must include ``reference``
    skip_transient : bool
        Detect the start transient on ``reference`` and fit only the steady part.
    """
    y = channels[reference]
    omega0 = _fft_peak(t, y)
    omega, _, _ = _refine_frequency(t, y, omega0)
    t_start = detect_transient(t, y, omega) if skip_transient else float(t[0])
    keep = t >= t_start
    ts = t[keep]
    chs = {k: v[keep] for k, v in channels.items()}
    omega, omega_se, _ = _refine_frequency(ts, chs[reference], omega)
    ph, cov, sig = _linear_phasors(ts, chs, _sine_basis(ts, omega), 2)
    return ForcedDemod(omega=omega, omega_se=omega_se, phasors=ph, phasor_cov=cov, noise_V=sig,
                       t_start=t_start, n_samples=int(keep.sum()))


# --------------------------------------------------------------------------- free records
def _pencil_poles(y: np.ndarray, dt: float, order: int) -> np.ndarray:
    """Continuous-time poles of ``y`` by the matrix-pencil method (upper half plane)."""
    n = len(y)
    L = n // 3
    H = scipy.linalg.hankel(y[: n - L], y[n - L - 1:])
    U, S, Vh = np.linalg.svd(H, full_matrices=False)
    V = Vh[:order].conj().T
    V1, V2 = V[:-1], V[1:]
    z = np.linalg.eigvals(np.linalg.pinv(V1) @ V2)
    s = np.log(z.astype(complex)) / dt
    return s[s.imag > 0]


def _damped_basis(t: np.ndarray, poles: list[complex]) -> np.ndarray:
    """Damped cosines/sines of each pole about the record's mid time, then ``[1, t]``."""
    t = t - 0.5 * (t[0] + t[-1])
    cols = []
    for p in poles:
        e = np.exp(p.real * t)
        cols += [e * np.cos(p.imag * t), e * np.sin(p.imag * t)]
    tc = t - t.mean()
    return np.column_stack(cols + [np.ones_like(t), tc])


def _gauss_newton_poles(t: np.ndarray, y: np.ndarray, poles: list[complex], iters: int = 12
                        ) -> tuple[list[complex], np.ndarray, np.ndarray, float]:
    """Refine poles of ``y = sum Re(a_k e^{p_k t}) + C + D t``; returns poles, coefs, pole covariance, sigma."""
    tm = t - 0.5 * (t[0] + t[-1])
    for _ in range(iters):
        X = _damped_basis(t, poles)
        c = _ls(X, y)
        J = [X]
        for k, p in enumerate(poles):
            A, B = c[2 * k], c[2 * k + 1]
            e = np.exp(p.real * tm)
            co, si = np.cos(p.imag * tm), np.sin(p.imag * tm)
            J.append(np.column_stack([tm * e * (A * co + B * si), tm * e * (-A * si + B * co)]))
        Jm = np.column_stack(J)
        step = _ls(Jm, y - X @ c)
        dp = step[X.shape[1]:]
        poles = [complex(p.real + dp[2 * k], p.imag + dp[2 * k + 1]) for k, p in enumerate(poles)]
        if np.max(np.abs(dp)) < 1e-10 * max(abs(p) for p in poles):
            break
    X = _damped_basis(t, poles)
    c = _ls(X, y)
    r = y - X @ c
    J = [X]
    for k, p in enumerate(poles):
        A, B = c[2 * k], c[2 * k + 1]
        e = np.exp(p.real * tm)
        co, si = np.cos(p.imag * tm), np.sin(p.imag * tm)
        J.append(np.column_stack([tm * e * (A * co + B * si), tm * e * (-A * si + B * co)]))
    Jm = np.column_stack(J)
    dof = max(len(y) - Jm.shape[1], 1)
    s2 = float(r @ r) / dof
    cov = s2 * np.linalg.inv(Jm.T @ Jm)
    nlin = X.shape[1]
    return poles, c, cov[nlin:, nlin:], float(np.sqrt(s2))


def demod_free(t: np.ndarray, channels: dict[str, np.ndarray], *, reference: str = "flexure_V",
               start_points: int = 600, start_rate_hz: float = 250.0) -> FreeDemod:
    """Demodulate a free-oscillation (release) record.

    The model mode is the pole of largest amplitude on ``reference``; a second pole
    (the sting mode the release excites) is fitted when it lowers the residual of
    ``reference`` or of ``sting_V`` significantly (an F test at 0.1 %), else it is
    reported as not detected.
    """
    y = channels[reference]
    n = len(t)
    dt = t[1] - t[0]
    # starting poles from the opening of the record, decimated no lower than start_rate_hz
    step = max(1, int(1.0 / (dt * start_rate_hz)))
    seg = y[: start_points * step : step]
    omega_peak = _fft_peak(t, y)
    cands = _pencil_poles(seg - np.mean(seg), dt * step, order=8)
    cands = [p for p in cands if abs(p.imag) < np.pi / (dt * step) * 0.95 and p.real < 5.0]
    if not cands:
        raise FitError("free record: no oscillatory mode found in flexure_V")
    model = min(cands, key=lambda p: abs(p.imag - omega_peak))
    probe = channels.get("sting_V", y)
    others = [p for p in cands if abs(p.imag - model.imag) > 0.2 * model.imag]
    poles1, c1, cov1, sig1 = _gauss_newton_poles(t, y, [model])
    status, sting_pole = "not detected", None
    # lightly damped candidates only (zeta < 0.3): heavily damped pencil poles are noise or aliases
    others = [p for p in others if -p.real < 0.3 * abs(p)]
    if others:
        # try the other poles, strongest on the sting channel first; keep the first that is significant
        X = _damped_basis(t, [poles1[0]] + others)
        cc, *_ = np.linalg.lstsq(X, probe, rcond=None)
        amps = [np.hypot(cc[2 + 2 * k], cc[3 + 2 * k]) for k in range(len(others))]
        rss1 = sig1**2 * (n - 6)
        for k in np.argsort(amps)[::-1]:
            try:
                poles2, c2, cov2, sig2 = _gauss_newton_poles(t, y, [poles1[0], others[k]])
            except (np.linalg.LinAlgError, ValueError):  # a diverging candidate: not the sting mode
                continue
            if not (all(np.isfinite([p.real for p in poles2])) and abs(poles2[1].imag - poles2[0].imag) > 1.0):
                continue
            rss2 = sig2**2 * (n - 10)
            F = ((rss1 - rss2) / 4) / (rss2 / (n - 10)) if rss2 > 0 else np.inf
            if F > f_dist.isf(1e-3, 4, n - 10):
                status, sting_pole = "fitted", poles2[1]
                poles1, cov1 = [poles2[0]], cov2
                break
    poles = poles1 + ([sting_pole] if sting_pole is not None else [])
    X = _damped_basis(t, poles)
    ph, cov, sig = _linear_phasors(t, channels, X, 2 * len(poles))
    p = poles[0]
    return FreeDemod(lam=p.real, omega_d=p.imag, cov_s=np.asarray(cov1[:2, :2]), phasors=ph, phasor_cov=cov,
                     noise_V=sig, sting_mode=None if sting_pole is None else (sting_pole.real, sting_pole.imag),
                     sting_mode_status=status, n_samples=n)
