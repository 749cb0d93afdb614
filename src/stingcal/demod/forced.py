"""Forced records: the frequency, the start transient, and every channel's phasor at that frequency.

Frequency from the FFT peak, then Gauss-Newton on the full sine model of ``flexure_V``; the start
transient is found from windowed amplitudes and skipped; every channel is fitted by linear least
squares at that frequency (its DC offset and linear drift with it).
"""

from __future__ import annotations

import numpy as np

from ..errors import FitError
from .poles import _damped_basis, _gauss_newton_poles, _pencil_poles
from .results import (ForcedDemod, decimation_factor, _block_gain, _coarse_peak, _decimate, _exp_uniform,
                      _fit_phasors, _ls, _rescale, _sine_basis, _spd_solve)

__all__ = ["demod_forced", "detect_transient"]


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
