"""Is a forced record steady?  The amplitude and phase of its oscillation over the span that is fitted.

A forced record is reduced as a steady-state frequency response (physics.md section 3).  One whose
amplitude or phase still changes through the fitted span (the operator started recording before the
start transient died, a drive that drifted) breaks that assumption; it is a *signal problem* of that
record, to be named and set aside, not a physics term for the finder to explain.

The test: the fitted span is cut into :data:`BLOCKS` blocks of whole cycles; in each the channel is fitted
by ``a cos(omega t) + b sin(omega t) + c`` (least squares, standard errors from the block's own residual);
the blocks' complex amplitudes are compared with their weighted mean by a chi-square on ``2 (B - 1)``
degrees of freedom.  A record is not steady when that chi-square's p value is below ``level``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np
import scipy.stats

from .demod import demod_forced
from .errors import FitError

__all__ = ["BLOCKS", "LEVEL", "SteadyCheck", "steady_state", "forced_record_steadiness", "unsteady_records"]

#: blocks the fitted span is cut into
BLOCKS = 4
#: false-alarm level of the test for one record (a campaign of a hundred steady records flags none in
#: ten on average)
LEVEL = 1e-3


@dataclass(frozen=True)
class SteadyCheck:
    """The steadiness of one forced record's channel over its fitted span.

    Attributes
    ----------
    record : str              run id
    channel : str             the channel tested (the flexure bridge's: it carries the motion)
    steady : bool             False when the amplitude or phase changes beyond the noise
    amplitudes_V : tuple      the blocks' amplitudes [V], in time order
    phases_rad : tuple        the blocks' phases [rad] relative to the first
    amplitude_change : float  last block's amplitude over the first's, less one [1]
    chi2, dof, p_value        the homogeneity test of the blocks' complex amplitudes
    t_start_s, t_end_s        the span tested [s]
    """

    record: str
    channel: str
    steady: bool
    amplitudes_V: tuple[float, ...]
    phases_rad: tuple[float, ...]
    amplitude_change: float
    chi2: float
    dof: int
    p_value: float
    t_start_s: float
    t_end_s: float

    @property
    def detail(self) -> str:
        """What a test engineer reads: how much the record's amplitude and phase moved, and the test."""
        return (f"forced record not steady over the fitted span {self.t_start_s:.3g}-{self.t_end_s:.3g} s: the "
                f"{self.channel} amplitude changes by {100 * self.amplitude_change:+.2f} % and its phase by "
                f"{math.degrees(self.phases_rad[-1]):+.3f} deg from the first to the last of {len(self.amplitudes_V)} "
                f"blocks (chi2 = {self.chi2:.3g} on {self.dof} dof, p = {self.p_value:.2g}); the start transient "
                "had not died (record later, or longer)")

    def to_dict(self) -> dict[str, Any]:
        return {"record": self.record, "channel": self.channel, "steady": self.steady,
                "amplitudes_V": list(self.amplitudes_V), "phases_rad": list(self.phases_rad),
                "amplitude_change": self.amplitude_change, "chi2": self.chi2, "dof": self.dof,
                "p_value": self.p_value, "t_start_s": self.t_start_s, "t_end_s": self.t_end_s,
                "detail": self.detail}


def steady_state(t: np.ndarray, y: np.ndarray, omega: float, t_start: float, *, record: str = "",
                 channel: str = "flexure_V", blocks: int = BLOCKS, level: float = LEVEL) -> SteadyCheck | None:
    """Test whether ``y`` [V] oscillates at ``omega`` [rad/s] with one amplitude and phase from ``t_start`` [s].

    Returns None when the span holds fewer than two cycles a block (nothing to test).
    """
    keep = t >= t_start
    ts, ys = t[keep], y[keep]
    if len(ts) < 8 * blocks or omega <= 0:
        return None
    dt = float(ts[1] - ts[0])
    per = 2 * math.pi / omega / dt  # samples a cycle
    cycles = int(len(ts) / per / blocks)
    if cycles < 2:
        return None
    n_blk = int(round(cycles * per))
    amps, covs = [], []
    for k in range(blocks):
        tb, yb = ts[k * n_blk:(k + 1) * n_blk], ys[k * n_blk:(k + 1) * n_blk]
        tc = tb - tb[0]
        # the common time origin (the span's start) keeps the blocks' phases comparable
        ph = omega * (tb[0] - ts[0])
        X = np.column_stack([np.cos(omega * tc + ph), np.sin(omega * tc + ph), np.ones_like(tc)])
        coef, res, *_ = np.linalg.lstsq(X, yb, rcond=None)
        r = yb - X @ coef
        s2 = float(r @ r) / max(len(yb) - 3, 1)
        cov = np.linalg.inv(X.T @ X)[:2, :2] * s2
        amps.append(coef[:2])
        covs.append(cov)
    A = np.array(amps)
    Wi = [np.linalg.inv(c + np.eye(2) * 1e-300) for c in covs]
    mean = np.linalg.solve(sum(Wi), sum(w @ a for w, a in zip(Wi, A)))
    chi2 = float(sum((a - mean) @ w @ (a - mean) for w, a in zip(Wi, A)))
    dof = 2 * (blocks - 1)
    p = float(scipy.stats.chi2.sf(chi2, dof))
    z = A[:, 0] - 1j * A[:, 1]
    mags = np.abs(z)
    phases = np.angle(z / z[0]) if mags[0] > 0 else np.zeros(blocks)
    return SteadyCheck(record=record, channel=channel, steady=p >= level,
                       amplitudes_V=tuple(float(m) for m in mags), phases_rad=tuple(float(v) for v in phases),
                       amplitude_change=float(mags[-1] / mags[0] - 1) if mags[0] > 0 else math.inf,
                       chi2=chi2, dof=dof, p_value=p, t_start_s=float(ts[0]),
                       t_end_s=float(ts[min(blocks * n_blk, len(ts)) - 1]))


def forced_record_steadiness(record: Any, dm: Any, level: float = LEVEL) -> SteadyCheck | None:
    """:func:`steady_state` of a forced record's flexure channel over the span its demodulation ``dm``
    fitted (a :class:`~stingcal.demod.ForcedDemod`); None for a free record or no flexure channel."""
    if record.header.technique != "forced" or "flexure_V" not in record.channels:
        return None
    return steady_state(record.t_s, record.channels["flexure_V"], dm.omega, dm.t_start,
                        record=record.header.run_id, level=level)


def unsteady_records(runs: Iterable[Any], level: float = LEVEL) -> list[tuple[Any, dict[str, Any]]]:
    """``(record, problem)`` of every forced record in ``runs`` that is not steady over the span its
    demodulation fits (``problem``: :meth:`SteadyCheck.to_dict`), or whose start transient lasts the whole
    record (``{"record", "steady": False, "detail"}``)."""
    out = []
    for r in runs:
        if r.header.technique != "forced":
            continue
        try:
            chk = forced_record_steadiness(r, demod_forced(r.t_s, r.channels), level)
        except FitError as exc:
            out.append((r, {"record": r.header.run_id, "steady": False, "detail": str(exc)}))
            continue
        if chk is not None and not chk.steady:
            out.append((r, chk.to_dict()))
    return out
