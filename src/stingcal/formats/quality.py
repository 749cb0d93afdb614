"""Whether a record that reads cleanly can be reduced: absurd, flat, clipped or too-short channels.

These are problems of the signal, not of the file: ``stingcal check`` reports them beside
the format problems, ``import`` keeps such a record (it is evidence), and its reduction is
stored as failed with the same words instead of stopping the campaign.
"""

from __future__ import annotations

import numpy as np

from ..errors import Problem

__all__ = ["SIGNAL", "MAX_ABS_V", "MIN_SAMPLES", "MIN_CYCLES", "signal_problems"]

#: ``Problem.kind`` of a signal problem
SIGNAL = "signal"
#: a bridge output beyond this is not a reading [V]
MAX_ABS_V = 1.0e3
#: fewer samples than this cannot be demodulated
MIN_SAMPLES = 64
#: the flexure signal must hold at least this many cycles (counted by its crossings of the mean)
MIN_CYCLES = 3.0
#: a channel is clipped when at least this share of its samples sit at its extreme (and 5 or more, 3 in a row)
CLIP_SHARE = 0.01


def _clipped(y: np.ndarray) -> tuple[str, int, float] | None:
    for which, level in (("maximum", float(np.max(y))), ("minimum", float(np.min(y)))):
        at = y == level
        n = int(at.sum())
        if n >= max(5, CLIP_SHARE * len(y)):
            run = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], at.astype(np.int8), [0]]))))[::2]
            if run.size and int(run.max()) >= 3:
                return which, n, level
    return None


def signal_problems(t_s: np.ndarray, channels: dict[str, np.ndarray], file: str) -> list[Problem]:
    """Signal problems of one record (empty when it can be reduced)."""
    out: list[Problem] = []

    def say(where: str, what: str) -> None:
        out.append(Problem(file, where, what, kind=SIGNAL))

    n = len(t_s)
    if n < MIN_SAMPLES:
        say("column 't_s'", f"too short to demodulate: {n} samples (at least {MIN_SAMPLES})")
        return out
    for ch, y in channels.items():
        big = np.abs(y) > MAX_ABS_V
        if big.any():
            i = int(np.argmax(big))
            say(f"row {i + 1}, column {ch!r}", f"absurd sample {float(y[i])!r} V (|value| > {MAX_ABS_V:g} V is not a "
                f"bridge reading; {int(big.sum())} such samples)")
            continue
        if float(np.ptp(y)) == 0.0:
            say(f"column {ch!r}", f"flat: every sample is {float(y[0])!r} V (a dead or disconnected channel)")
            continue
        clip = _clipped(y)
        if clip is not None:
            which, k, level = clip
            say(f"column {ch!r}", f"clipped: {k} samples ({100 * k / n:.1f} %) sit at its {which} {level!r} V, "
                "several in a row (ADC saturation?): the waveform is distorted")
    y = channels.get("flexure_V")
    if y is not None and not any(p.where.endswith("'flexure_V'") for p in out):
        s = np.signbit(y - np.mean(y))
        cycles = int(np.count_nonzero(s[1:] != s[:-1])) / 2.0
        if cycles < MIN_CYCLES:
            say("column 'flexure_V'", f"too short to demodulate: about {cycles:g} cycles of the flexure signal in "
                f"{float(t_s[-1] - t_s[0]):.4g} s (at least {MIN_CYCLES:g})")
    return out
