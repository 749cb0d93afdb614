"""Generic terms: physics the catalogue does not name, modelled once the finder has proposed it.

When the finder leaves a residual unexplained, its proposal is a term of a generic library
(:mod:`stingcal.unexplained`).  The physical ones can be applied like a catalogue term: the tare fits
their parameters jointly with ``I_y``, ``M_thetadot_f`` and the calibration constants, and the
reduction applies them to every record.  They are carried as ``generic:NAME`` and always shown as
"generic term, not a named effect": the data asked for them, no one has said what they are.

Each term is a describing function of a moment of the flexure, at the record's flexure amplitude
``A`` [rad] and frequency ``omega`` [rad/s] (:class:`~stingcal.effects.base.RecordInfo`):

* ``generic:cubic_spring``: a spring moment ``-k3 theta_f^3`` (``k3 > 0`` hardening) adds ``-0.75 k3 A^2``
  to ``M_theta_f``;
* ``generic:frequency_independent_loss``: a loss per cycle independent of frequency (hysteretic
  damping ``eta |M_theta_f|``) adds ``-c / omega`` to ``M_thetadot_f`` (``c > 0`` dissipates);
* ``generic:stiffness_trend``: a flexure stiffness that changes steadily with time adds ``r t`` to
  ``M_theta_f``, ``t`` [h] from the bench's flexure-stiffness session to the record
  (:attr:`~stingcal.effects.base.RecordInfo.hours_since_stiffness`): the bench measured the stiffness at
  ``t = 0``, so the bench regression carries the trend's zero and needs no term of its own, and every
  record, vacuum or wind, is corrected at its own time.

The names are the proposals' (:data:`PROPOSAL_TERMS`), so a proposal maps to its term one to one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from .base import Effect, Parameter, RecordInfo

__all__ = ["GENERIC_TERMS", "PROPOSAL_TERMS", "GenericTerm", "EFFECTS"]

#: name -> (its parameter, what it is)
GENERIC_TERMS: dict[str, tuple[Parameter, str]] = {
    "cubic_spring": (Parameter("generic_k3", "ft-lb/rad^3", "generic_k3_ftlb_per_rad3", 100.0),
                     "a flexure spring moment -k3 theta_f^3 (hardening for k3 > 0)"),
    "frequency_independent_loss": (Parameter("generic_c_loss", "ft-lb/rad", "generic_c_loss_ftlb_per_rad", 1.0,
                                             sign=1),
                                   "a loss per cycle independent of frequency: damping -c / omega"),
    "stiffness_trend": (Parameter("generic_dK_dt", "ft-lb/rad per hour", "generic_dK_dt_ftlb_per_rad_per_h", 0.1),
                        "a flexure stiffness changing steadily with time: M_theta_f + r t, t [h] since the bench "
                        "measured it"),
}
#: the finder's proposal (a library term's name) -> the generic term that models it
PROPOSAL_TERMS = {"stiffness k3 theta^3 (hardening spring)": "cubic_spring",
                  "damping c / omega (frequency-independent loss)": "frequency_independent_loss",
                  "stiffness trend with time of day": "stiffness_trend"}


#: the term whose clock starts when the bench measured the flexure stiffness (``Constants.t_stiffness_s``)
STIFFNESS_TREND = "generic:stiffness_trend"
#: why it cannot be fitted or applied without that time
NO_STIFFNESS_TIME = ("generic:stiffness_trend is counted from the time the bench measured the flexure stiffness, "
                     "and this calibration has none (no flexure_stiffness session with a start time, or a version "
                     "stored before the time was kept)")


#: generic terms whose proposal is applied only where the unexplained residual follows a covariate of the
#: records: its signature's rank correlation with it significant (p < 0.05) and the strongest of them, and the
#: residual of the term's kind (a stiffness in phase with theta_f, :data:`MUST_BE`).  A trend
#: in time that the records' own times do not show rests on the offset between the bench and the records alone,
#: which any stiffness the bench and the records see differently gives (a spring's amplitude dependence, say);
#: applied, it would extrapolate that offset to every later run as a drift
MUST_FOLLOW = {"stiffness_trend": "time of day"}
MUST_BE = {"stiffness_trend": "stiffness-like"}


def not_followed(name: str, signature: dict[str, Any] | None) -> str | None:
    """Why the proposal of generic term ``name`` is not applied (its :data:`MUST_FOLLOW` covariate is not
    what the residual follows), or None when it is (or the term asks for no covariate)."""
    need = MUST_FOLLOW.get(name)
    if need is None:
        return None
    part = (signature or {}).get("part") or ""
    if name in MUST_BE and part and not part.startswith(MUST_BE[name]):
        return f"generic:{name} models a {MUST_BE[name]} residual; this one is {part}"
    deps = sorted((signature or {}).get("depends_on") or [], key=lambda d: d["p_value"])
    mine = next((d for d in deps if d["on"] == need), None)
    if mine is None or mine["p_value"] >= 0.05:
        return (f"generic:{name} is applied only when the records' residual follows {need} (p < 0.05); "
                + ("it was not tested" if mine is None else f"Spearman p = {mine['p_value']:.2g}"))
    if deps[0]["on"] != need:
        return (f"generic:{name} is applied only when the records' residual follows {need} more than anything "
                f"else; it follows {deps[0]['on']} (p = {deps[0]['p_value']:.2g}) more")
    return None


#: generic terms the bench sees too, with the session kind and regression term that carry them: a spring
#: moment bends the flexure-stiffness session (``M = -M_theta_f theta_f + k3 theta_f^3``, ``theta_f = K_f V``),
#: so the calibration carries it and its ``k3 = b3 / K_f^3`` (the records read it from there)
BENCH_FORMS = {"cubic_spring": ("flexure_stiffness", "flexure_V^3")}


@dataclass(frozen=True)
class GenericTerm(Effect):
    """``generic:NAME``: a term of the generic library applied like a catalogue term: a calibration term when
    the bench sees it (:data:`BENCH_FORMS`), else a tare term."""

    array_hooks = False  # a flexure stiffness the evaluation branches on (records.evaluate: ``if dK``)

    def version_for(self, where: str = "") -> str:
        return "calibration" if where in BENCH_FORMS else "tare"

    def bench_terms(self, kind: str, columns: Any, where: str = "") -> tuple[str, ...]:
        form = BENCH_FORMS.get(where)
        if form is None or kind != form[0] or (columns is not None and "flexure_V" not in columns):
            return ()
        return (form[1],)

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        if where in BENCH_FORMS:
            from .bridges import bench_parameter

            kind, term = BENCH_FORMS[where]
            return (bench_parameter(kind, term), GENERIC_TERMS[where][0])
        return (GENERIC_TERMS[where][0],) if where in GENERIC_TERMS else ()

    def record_parameters(self, where: str = "") -> tuple[Parameter, ...]:
        return (GENERIC_TERMS[where][0],) if where in GENERIC_TERMS else ()

    def flexure_stiffness(self, where: str, p: Mapping[str, float], info: RecordInfo) -> float:
        if where == "cubic_spring":
            return -0.75 * p["generic_k3"] * info.amplitude_rad ** 2
        if where == "stiffness_trend":
            return p["generic_dK_dt"] * info.hours_since_stiffness
        return 0.0

    def damping(self, where: str, p: Mapping[str, float], info: RecordInfo) -> tuple[float, float]:
        if where == "frequency_independent_loss" and info.omega_rad_per_s > 0:
            d = -p["generic_c_loss"] / info.omega_rad_per_s
            return d, d
        return 0.0, 0.0


EFFECTS = [
    GenericTerm(
        "generic", "generic", "records",
        "A generic term, not a named effect: a moment of the flexure the finder's generic library proposed "
        "for a residual no catalogue effect explains, applied once accepted (--accept-proposals or --with "
        "generic:NAME). It models what the data showed; what causes it is not known.",
        "a describing-function stiffness or damping of the flexure per record (cubic spring: -0.75 k3 A^2; "
        "frequency-independent loss: -c / omega; stiffness trend: r t, t the hours since the bench measured "
        "M_theta_f)",
        "the finder's proposal for an unexplained residual (harmonic orders, amplitude or frequency dependence)",
        "the tare fits its parameter jointly with the constants; the reduction applies it to every record",
        where="generic term", wheres=tuple(GENERIC_TERMS)),
]
