"""What a model term is made of: its parameters and the hooks through which it enters each model.

An :class:`Effect` is one piece of physics (physics.md section 8) with one definition:

* its **parameters** (:class:`Parameter`: name, unit, file key, typical size, physical sign);
* how it enters the **bench regressions** (:meth:`Effect.bench_terms`: extra named terms of
  :data:`stingcal.calibration.TERMS` for a session kind);
* how it enters the **records' model**, the tare equation and the reduction alike
  (:mod:`stingcal.effects.records` calls the hooks :meth:`Effect.phasors`, :meth:`Effect.context`,
  :meth:`Effect.damping` and :meth:`Effect.stiffness_on_theta_m`); a parameter that is a field of
  :class:`stingcal.constants.Constants` (``sting_beta``, ``J_t``) needs no hook: the sting equations read it;
* which version carries it (:meth:`Effect.version_for`) and what the reduction does about it
  (``correction``, and :meth:`Effect.uncorrected` for what it cannot do in a given record).

A *term reference* is the effect's id, or ``id:where`` for an effect that acts on one channel
(``channel_delay:beam_V``) or one session kind (``hysteresis:beam``).
"""

from __future__ import annotations

import functools
import math

from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

__all__ = ["Parameter", "RigLimits", "SIGN_SIGMAS", "inadmissible", "RecordInfo", "Effect", "split_ref"]


@dataclass(frozen=True)
class Parameter:
    """One parameter of a term.

    Attributes
    ----------
    name : str       name in fits and in :attr:`Constants.params` (``tau_beam_V``)
    unit : str       base unit (``s``)
    file_key : str   unit-suffixed name at the I/O boundary (``tau_beam_V_s``)
    typical : float  typical size: the fits run in units of it
    sign : int       +1 when physics allows only values >= 0 (friction, damping, inertia); 0 either sign
    fields : tuple   the constants' fields it sets, as ``(field, factor)``
    start : float    a fit's starting value
    """

    name: str
    unit: str
    file_key: str
    typical: float
    sign: int = 0
    #: the fields of :class:`~stingcal.constants.Constants` it sets, each ``(field, factor)``: field = factor *
    #: value (a compliance with reciprocity sets two); empty: the field of its own name, if there is one
    fields: tuple[tuple[str, float], ...] = ()
    #: where a fit starts it (a compliance cannot start at zero: the sting would not move)
    start: float = 0.0
    #: the rig limit its magnitude must stay below (:class:`RigLimits` field name; "" none)
    bound: str = ""
    #: the multiple of that limit allowed
    bound_factor: float = 1.0


@dataclass(frozen=True)
class RigLimits:
    """What the rig allows a term's parameters to be (physics.md section 8.1, "Sizes are physical").

    Attributes
    ----------
    model_length_ft : float [ft]
        The model's length scale (three reference lengths): an unbalance shift beyond it is no shift of a
        centre of gravity inside the model.
    drive_moment_ftlb : float [ft-lb]
        The smallest driving (or, for free records, restoring) moment amplitude of the records: a friction
        moment larger than it stops the motion, and no describing function holds.
    sample_period_s : float [s]
        The records' longest sample period: a channel's filter lags it by a few periods at most.
    pendulum_stiffness_ftlb_per_rad : float [ft-lb/rad]
        ``m g`` times one reference length: the largest gravity-pendulum stiffness ``m g z_cg`` the model
        could have.
    """

    model_length_ft: float = math.inf
    drive_moment_ftlb: float = math.inf
    sample_period_s: float = math.inf
    #: ``m g`` times one reference length [ft-lb/rad]: a centre of gravity off the sting axis by more than a
    #: reference length (the model's size across it) is not a pendulum of this model
    pendulum_stiffness_ftlb_per_rad: float = math.inf


#: standard errors by which a fitted parameter may stray to the sign physics rules out (or beyond its rig
#: limit) before its term is inadmissible
SIGN_SIGMAS = 2.0


def inadmissible(params: tuple[Parameter, ...], values: Mapping[str, float], stderrs: Mapping[str, float],
                 limits: RigLimits, sign_sigmas: float = SIGN_SIGMAS) -> list[str]:
    """Why a fitted term is not physical, one reason per parameter (empty: admissible).

    A parameter is rejected when its standard error is infinite or undefined (the data do not determine
    it), when it has the sign physics rules out by more than ``sign_sigmas`` standard errors, or when its
    magnitude is beyond the rig limit it is bounded by (:attr:`Parameter.bound`).
    """
    out = []
    for prm in params:
        if prm.name not in values:
            continue
        v, se = float(values[prm.name]), float(stderrs.get(prm.name, 0.0))
        if not math.isfinite(v) or not math.isfinite(se):
            out.append(f"{prm.name} = {v:.4g} +- {se:.3g} {prm.unit}: not determined by the data "
                       "(an infinite or undefined standard error)")
            continue
        if prm.sign and prm.sign * v < -sign_sigmas * se:
            out.append(f"{prm.name} = {v:.4g} +- {se:.3g} {prm.unit}: fitted with the non-physical sign")
            continue
        if prm.bound:
            lim = getattr(limits, prm.bound) * prm.bound_factor
            if math.isfinite(lim) and abs(v) - sign_sigmas * se > lim:
                out.append(f"{prm.name} = {v:.4g} +- {se:.3g} {prm.unit}: beyond the rig's limit {lim:.4g} "
                           f"{prm.unit} ({prm.bound.replace('_', ' ')}"
                           + (f" x {prm.bound_factor:g}" if prm.bound_factor != 1 else "") + ")")
    return out


@dataclass(frozen=True)
class RecordInfo:
    """Per-record inputs of the terms that are not in the demodulation vector.

    Attributes
    ----------
    relay_gains : (float, float) [1/(rad/s)]
        Dry friction's equivalent viscous damping per unit ``M_c`` on the record's model and sting
        modes (the dual-input describing function at the record's amplitudes).
    square_gains : (float, float) [ft-lb-s/rad per ft-lb-s^2/rad^2]
        The same for velocity-squared damping per unit ``c_2``.
    means_V : mapping [V]
        Mean reading of each channel (a nonlinear bridge's local slope depends on it).
    amplitude_rad : float [rad], omega_rad_per_s : float [rad/s]
        The flexure amplitude ``|K_f a_flexure|`` and ``omega`` (forced) or ``omega_d`` (free).
    hours_since_stiffness : float [h]
        The record's time less the time the bench measured ``M_theta_f`` (a stiffness trend's clock).
    """

    relay_gains: tuple[float, float] = (0.0, 0.0)
    square_gains: tuple[float, float] = (0.0, 0.0)
    means_V: Mapping[str, float] = field(default_factory=dict)
    #: the flexure's amplitude [rad] and the record's frequency [rad/s] (a generic term's describing function)
    amplitude_rad: float = 0.0
    omega_rad_per_s: float = 0.0
    #: hours from the bench's flexure-stiffness session to the record [h] (0 when either time is unknown)
    hours_since_stiffness: float = 0.0


@functools.lru_cache(maxsize=4096)
def split_ref(ref: str) -> tuple[str, str]:
    """``"channel_delay:beam_V"`` -> ``("channel_delay", "beam_V")``; ``"sting_damping"`` -> ``(.., "")``;
    a shape follows ``/``: ``"hysteresis:beam/loop"`` -> ``("hysteresis", "beam/loop")``,
    ``"zero_drift/warmup3"`` -> ``("zero_drift", "/warmup3")``."""
    i_colon, i_slash = ref.find(":"), ref.find("/")
    if i_slash >= 0 and (i_colon < 0 or i_slash < i_colon):
        return ref[:i_slash], ref[i_slash:]
    eff, _, where = ref.partition(":")
    return eff, where


@dataclass(frozen=True)
class Effect:
    """One catalogue effect (subclasses override the hooks that apply to them).

    Attributes
    ----------
    id : str            identifier used verbatim in the output
    family : str        ``bridges``, ``structural``, ``sting`` or ``channel`` (its module)
    scope : str         where the finder looks for it: ``bench``, ``records`` or ``both``
    explanation : str   what it is, why rigs have it, what it does to the derivatives
    terms : str         the model term(s) it adds
    signature : str     what in the residuals points to it
    correction : str    how the reduction corrects for it
    where : str         ``""`` (no qualifier), ``"channel"`` or ``"kind"``: what ``id:where`` names
    wheres : tuple      the qualifiers it accepts
    needs_sting : bool  only meaningful when the sting moves (``sting_motion`` in the model)
    bench_detail : str  what a bench candidate of it tests (the finder's wording)
    """

    id: str
    family: str
    scope: str
    explanation: str
    terms: str
    signature: str
    correction: str
    where: str = ""
    wheres: tuple[str, ...] = ()
    needs_sting: bool = False
    #: what a bench candidate of it tests, e.g. ``"curvature in {primary}"`` (``{primary}``: the kind's load)
    bench_detail: str = ""

    def requires_sting(self, where: str = "") -> bool:
        """Whether ``id:where`` means anything only when the sting moves (``sting_motion`` in the model)."""
        return self.needs_sting

    # ------------------------------------------------------------------ parameters
    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        """The parameters of ``id:where`` that the records' model fits (bench terms: none here)."""
        return ()

    def version_for(self, where: str = "") -> str:
        """``"calibration"`` (a bench regression term) or ``"tare"`` (a records term) for ``id:where``."""
        return "tare"

    def record_parameters(self, where: str = "") -> tuple[Parameter, ...]:
        """The parameters the records' model reads: a tare term's own; a bench term's local data (none
        unless it overrides this)."""
        return self.parameters(where) if self.version_for(where) == "tare" else ()

    def check_where(self, where: str) -> str | None:
        """A message when ``where`` is not a qualifier this effect accepts, else None."""
        if self.where and where not in self.wheres:
            return (f"term {self.id!r} needs a {self.where} ({self.id}:{'|'.join(self.wheres)}), "
                    f"found {where or 'none'!r}")
        if not self.where and where:
            return f"term {self.id!r} takes no qualifier, found {self.id}:{where}"
        return None

    # ------------------------------------------------------------------ bench regressions
    def bench_terms(self, kind: str, columns: Any, where: str = "") -> tuple[str, ...]:
        """Extra regression terms for a session of ``kind`` with ``columns``; () when it does not apply."""
        return ()

    # ------------------------------------------------------------------ records' model (tare and reduction)
    def phasors(self, where: str, p: Mapping[str, float], s: complex, ph: dict[str, complex], info: RecordInfo,
                c: Any) -> None:
        """Correct the channel phasors [V] in place (a lag undone, crosstalk removed, a local slope)."""

    def context(self, where: str, p: Mapping[str, float], ctx: Any) -> Any:
        """The run context with the term applied (an undeclared ``x_cg`` offset)."""
        return ctx

    def damping(self, where: str, p: Mapping[str, float], info: RecordInfo) -> tuple[float, float]:
        """Equivalent viscous damping [ft-lb-s/rad] added to ``M_thetadot_f`` for the model and sting modes."""
        return 0.0, 0.0

    def stiffness_on_theta_m(self, where: str, p: Mapping[str, float]) -> float:
        """Stiffness ``K_m`` [ft-lb/rad] on ``theta_m`` (``+K_m (1 + eps)`` in the moment equation)."""
        return 0.0

    def flexure_stiffness(self, where: str, p: Mapping[str, float], info: RecordInfo) -> float:
        """Stiffness [ft-lb/rad] added to ``M_theta_f`` for the record (a describing function of the flexure)."""
        return 0.0

    def uncorrected(self, where: str, ctx: Any) -> str | None:
        """What the reduction of a record with context ``ctx`` does not correct for (None: all of it)."""
        return None

    #: whether the records' hooks take arrays of parameter values (an entry per parameter vector, for the
    #: fit's Jacobian in one evaluation) as well as numbers; an effect whose hooks need numbers says False
    array_hooks: ClassVar[bool] = True

    @property
    def acts_on_records(self) -> bool:
        """Whether the effect overrides a hook of the records' evaluation (phasors, context, damping,
        stiffness on ``theta_m``); one that does not leaves the phasor equations as they are."""
        return any(getattr(type(self), h) is not getattr(Effect, h)
                   for h in ("phasors", "context", "damping", "stiffness_on_theta_m", "flexure_stiffness"))

    @property
    def records_term(self) -> bool:
        """Whether the term has parameters or hooks in the records' model (else it is bench-only)."""
        return self.scope in ("records", "both")
