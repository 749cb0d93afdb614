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

Modules: ``results`` (the two results; decimation, bases and the linear phasor fit both share),
``poles`` (damped sinusoids: matrix pencil, Gauss-Newton), ``forced`` (:func:`demod_forced`), ``free``
(:func:`demod_free`).
"""

from __future__ import annotations

import numpy as np

from .forced import demod_forced, detect_transient
from .free import demod_free
from .results import ForcedDemod, FreeDemod, decimation_factor

__all__ = ["ForcedDemod", "FreeDemod", "demod_forced", "demod_free", "demod_record", "detect_transient",
           "decimation_factor"]


def demod_record(t: np.ndarray, channels: dict[str, np.ndarray], technique: str) -> ForcedDemod | FreeDemod:
    """:func:`demod_forced` or :func:`demod_free` (with their defaults) by the record's ``technique``."""
    return demod_forced(t, channels) if technique == "forced" else demod_free(t, channels)
