"""Free records: the model mode's pole and, when the release excited it, the sting mode's.

Starting poles by a matrix pencil on the opening of the record, then Gauss-Newton on a sum of damped
sinusoids (the model mode and, when an F test says the release excited it above the noise, the sting
mode); the settled start and the useful end of the record are found from its envelope.
"""

from __future__ import annotations

import numpy as np
from scipy.special import fdtri

from ..errors import FitError
from .poles import _damped_basis, _gauss_newton_poles, _pencil_poles
from .results import (FreeDemod, decimation_factor, _block_gain, _coarse_peak, _decimate, _fit_phasors,
                      _hann, _ls, _rescale)

__all__ = ["demod_free"]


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
