"""Channel terms: a time lag on one instrument channel (a bandpass filter's group delay, a slow amplifier).

A lag ``tau`` multiplies the channel's phasor by ``e^{-s tau}`` at the record's own ``s`` (forced
``i omega``, free ``lambda + i omega_d``); the records' model and the reduction undo it by ``e^{s tau}``.
Only the phase between channels matters, so the flexure channel is the reference and a lag is
fitted on the beam or the sting channel.
"""

from __future__ import annotations

import cmath
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from .base import Effect, Parameter, RecordInfo

__all__ = ["DELAY_CHANNELS", "ChannelDelay", "EFFECTS"]

#: channels a lag is fitted on (relative to flexure_V)
DELAY_CHANNELS = ("beam_V", "sting_V")
#: the longest lag a channel's filter or amplifier could have, in sample periods of its record (an
#: anti-alias filter's group delay is a few periods; 20 leaves room for a slow amplifier)
_MAX_LAG_PERIODS = 20.0


@dataclass(frozen=True)
class ChannelDelay(Effect):
    """A lag ``tau_CH`` [s] on channel ``CH`` (positive: the channel lags)."""

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        return (Parameter(f"tau_{where}", "s", f"tau_{where}_s", 1e-4, bound="sample_period_s",
                          bound_factor=_MAX_LAG_PERIODS),)

    def phasors(self, where: str, p: Mapping[str, float], s: complex, ph: dict[str, complex], info: RecordInfo,
                c: Any) -> None:
        if where in ph:
            tau = p[f"tau_{where}"]
            # numbers by cmath (as ever); an array of lags, one per parameter vector, by numpy
            ph[where] = ph[where] * (cmath.exp(s * tau) if np.ndim(tau) == 0 else np.exp(s * np.asarray(tau)))


EFFECTS = [
    ChannelDelay(
        "channel_delay", "channel", "records",
        "A time or phase lag on one instrument channel (a bandpass filter, a slow amplifier). The damping "
        "comes from the small quadrature part of the balance, so a lag of a few samples moves it a lot.",
        "the channel's phasor times e^{s tau} (tau its delay)", "the damping residual grows with frequency "
        "and with the size of that channel's signal; only one channel's phase is off",
        "the channel's phasor times e^{s tau} at the record's own s", where="channel", wheres=DELAY_CHANNELS),
]
