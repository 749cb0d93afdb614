"""The records' model with terms: one function for the tare, the finder and the reduction.

A record's demodulation gives ``s`` and a phasor per channel.  :func:`evaluate` applies the terms
(each effect's hooks, :mod:`stingcal.effects.base`) in this order: corrections of the channel
phasors (a lag undone, crosstalk removed, a nonlinear bridge's local slope), then the run context
(an undeclared unbalance), the damping the record's motion sees (describing functions) and a
stiffness on ``theta_m``; then it takes ``theta_f``, ``B`` and the sting ratios ``eps`` and
``W_r`` (physics.md sections 4 and 6).  :func:`tare_residual` and :func:`derivatives` finish the
tare equation and the reduction's 2x2 system from it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from ..quantities import RunContext
from ..phasor import phasor_rhs, solve_general, sting_calculated, sting_measured
from . import effect
from .base import RecordInfo, split_ref
from .structural import fitted_amplitude, record_gains

__all__ = ["Evaluated", "evaluate", "mechanics", "tare_residual", "derivatives", "record_info", "needs_gains",
           "acting_terms", "takes_arrays"]

_GAIN_EFFECTS = ("dry_friction", "amplitude_damping")


def needs_gains(refs: tuple[str, ...] | list[str]) -> bool:
    """Whether any term needs the describing-function gains of the record."""
    return any(split_ref(r)[0] in _GAIN_EFFECTS for r in refs)


def acting_terms(refs: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The terms whose hooks change a record's evaluation (``sting_motion`` or ``load_dependent_stiffness``,
    say, act through the constants alone); :func:`evaluate` with none of them takes arrays of values."""
    return tuple(r for r in refs if effect(r).acts_on_records)


def takes_arrays(refs: tuple[str, ...] | list[str]) -> bool:
    """Whether :func:`evaluate` and :func:`mechanics` with these terms take arrays of parameter values (an
    entry per parameter vector): every acting term's hooks do (``Effect.array_hooks``)."""
    return all(effect(r).array_hooks for r in acting_terms(refs))


def record_info(dm: Any, K_f: float, means_V: Mapping[str, float] | None = None, gains: bool = True,
                t_record_s: float | None = None, t_stiffness_s: float | None = None) -> RecordInfo:
    """A record's :class:`RecordInfo` from its demodulation, ``K_f`` [rad/V] and channel means [V]; its
    recorded time and the bench's flexure-stiffness time [POSIX s] (``Constants.t_stiffness_s``) give the
    hours a stiffness trend has run (0 when either is unknown)."""
    relay, square = record_gains(dm, K_f) if gains else ((0.0, 0.0), (0.0, 0.0))
    omega = abs(getattr(dm, "omega", None) or getattr(dm, "omega_d", 0.0) or 0.0)
    amp = fitted_amplitude(dm, K_f)
    hours = (t_record_s - t_stiffness_s) / 3600.0 if t_record_s is not None and t_stiffness_s is not None else 0.0
    return RecordInfo(relay_gains=relay, square_gains=square, means_V=dict(means_V or {}), amplitude_rad=amp,
                      omega_rad_per_s=omega, hours_since_stiffness=hours)


@dataclass(slots=True)
class Evaluated:
    """A record's phasor equation with the terms applied (per unit ``theta_f``).

    ``Mtd`` [ft-lb-s/rad] is the damping the model mode sees (``M_thetadot_f`` plus the terms'
    equivalent damping), ``Mtd_sting`` the damping the sting mode sees, ``K_m`` [ft-lb/rad] the
    stiffness on ``theta_m``; ``ctx`` the run context with the terms applied.
    """

    s: complex
    theta_f: complex
    B: complex
    eps: complex
    W_r: complex
    Mtd: float
    Mtd_sting: float
    K_m: float
    ctx: RunContext
    ph: dict[str, complex]
    #: the constants with the terms' flexure stiffness in ``M_theta_f`` (None: the caller's, unchanged)
    c: Any = None


def mechanics(terms: tuple[str, ...], p: Mapping[str, float], info: RecordInfo, ctx: RunContext
              ) -> tuple[float, float, float, RunContext, float]:
    """What the terms do to a record's mechanics: the damping added for the model mode and for the sting
    mode [ft-lb-s/rad], the stiffness on ``theta_m`` [ft-lb/rad], the run context and the stiffness added
    to ``M_theta_f`` [ft-lb/rad]."""
    dM, dM_s, K_m, dK = 0.0, 0.0, 0.0, 0.0
    for ref in terms:
        eff, where = split_ref(ref)
        e = effect(ref)
        ctx = e.context(where, p, ctx)
        a, b = e.damping(where, p, info)
        dM += a
        dM_s += b
        K_m += e.stiffness_on_theta_m(where, p)
        dK += e.flexure_stiffness(where, p, info)
    return dM, dM_s, K_m, ctx, dK


def _with_flexure_stiffness(c: Any, dK: float) -> Any:
    """The constants with ``dK`` [ft-lb/rad] added to ``M_theta_f`` (a dataclass or the fit's stand-in)."""
    import copy
    import dataclasses

    if dataclasses.is_dataclass(c):
        return dataclasses.replace(c, M_theta_f=c.M_theta_f + dK)
    out = copy.copy(c)
    out.M_theta_f = c.M_theta_f + dK
    return out


def evaluate(s: complex, ph: dict[str, complex], c: Any, ctx: RunContext, terms: tuple[str, ...],
             p: Mapping[str, float], info: RecordInfo | None, sting: str) -> Evaluated:
    """Apply ``terms`` (with parameters ``p``) to a record and take its sting ratios.

    Parameters
    ----------
    s : complex [1/s]          the record's ``i omega`` or ``lambda + i omega_d``
    ph : dict [V]              channel phasors (``beam_V`` only for a forced record)
    c : constants (duck-typed :class:`~stingcal.constants.Constants`)
    terms : term references; ``p`` their parameters by name
    sting : ``"measured"`` (needs ``sting_V`` in ``ph``, else ``calculated`` is used), ``"calculated"``
        or ``"none"`` (rigid sting: ``eps = W_r = 0``)
    """
    dM, dM_s, K_m = 0.0, 0.0, 0.0
    if terms:
        info = info or RecordInfo()
        ph = dict(ph)
        for ref in terms:
            effect(ref).phasors(split_ref(ref)[1], p, s, ph, info, c)
        dM, dM_s, K_m, ctx, dK = mechanics(terms, p, info, ctx)
        if dK:
            c = _with_flexure_stiffness(c, dK)
    Mtd = c.M_thetadot_f + dM
    theta_f = c.K_f * ph["flexure_V"]
    B = c.K_b * ph["beam_V"] / theta_f if "beam_V" in ph else 0j
    if sting == "measured" and "sting_V" in ph:
        eps, W_r = sting_measured(s, B, c.K_s * ph["sting_V"] / theta_f, c, ctx, Mtd)
    elif sting in ("measured", "calculated"):
        eps, W_r = sting_calculated(s, B, c, ctx, Mtd)
    else:
        eps, W_r = 0j, 0j
    return Evaluated(s, theta_f, B, eps, W_r, Mtd, c.M_thetadot_f + dM_s, K_m, ctx, ph, c)


def tare_residual(ev: Evaluated, c: Any, C_k: float = 0.0) -> complex:
    """The tare equation's residual [ft-lb/rad]: ``phasor_rhs - s (1 + eps) C_k`` (0 for a vacuum record
    that the model explains; ``C_k`` a bench damper's damping)."""
    c = ev.c if ev.c is not None else c
    return phasor_rhs(ev.s, ev.eps, ev.W_r, ev.B, c, ev.ctx, ev.Mtd, ev.K_m) - ev.s * (1 + ev.eps) * C_k


def derivatives(ev: Evaluated, c: Any) -> tuple[float, float]:
    """``(D, M_alpha)`` of the record with the terms applied (physics.md section 4)."""
    c = ev.c if ev.c is not None else c
    return solve_general(ev.s, ev.eps, ev.W_r, ev.B, c, ev.ctx, Mtd=ev.Mtd, K_m=ev.K_m)
