"""The finder's results (:class:`Finding`, :class:`Diagnosis`), the effects it can name and what a
baseline already covers."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..effects import EFFECTS, effect, split_ref, version_for

#: the effects the finder can name (one definition each, in :mod:`stingcal.effects`)
CATALOGUE = EFFECTS
#: bench-regression effects, in the order a session's candidates are tried
_BENCH_EFFECTS = ("bridge_nonlinearity", "hysteresis", "zero_drift", "bridge_crosstalk", "load_dependent_stiffness")
#: records effects that take no qualifier, in the order a step's candidates are tried
_RECORD_EFFECTS = ("sting_motion", "unbalance", "gravity_pendulum", "dry_friction", "amplitude_damping",
                   "sting_damping", "sting_mode")


def _covered(baseline: set[str], eff: str, where: str = "") -> bool:
    """Whether the baseline already holds ``eff`` (unqualified: on every channel or kind, in any shape) or
    ``eff:where`` (in any shape)."""
    for b in baseline:
        e, q = split_ref(b)
        if e != eff:
            continue
        kind = q.partition("/")[0]
        if not kind or (where and kind == where):
            return True
    return False


def _bench_refs(baseline: set[str]) -> tuple[str, ...]:
    """The baseline's terms that the calibration carries (its bench regressions)."""
    return tuple(sorted(b for b in baseline if version_for(b) == "calibration"))


def _records_refs(baseline: set[str]) -> tuple[str, ...]:
    """The baseline's terms the records' fit models (unqualified channel effects only exclude candidates)."""
    out = []
    for b in sorted(baseline):
        e, (_, where) = effect(b), split_ref(b)
        if e.version_for(where) == "tare" and (not e.where or where):
            out.append(b)
    return tuple(out)


# --------------------------------------------------------------------------- results
@dataclass
class Finding:
    """One accepted (or unresolved) effect with its evidence."""

    effect: str
    where: dict[str, Any]
    explanation: str
    parameters: dict[str, dict[str, Any]]
    statistic: float
    p_value: float
    rms_before: float
    rms_after: float
    held_out: dict[str, float] = field(default_factory=dict)
    bias: dict[str, float] = field(default_factory=dict)
    status: str = "accepted"
    #: the model after this step: the bench regression's terms, or the records fit's effects
    model: tuple[str, ...] = ()
    #: residual degrees of freedom of that fit (what ``rms_after`` is estimated on)
    dof_after: int = 0
    #: the term reference that models it (``channel_delay:beam_V``, ``hysteresis:beam``): what ``--amend`` adds
    term: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"effect": self.effect, "term": self.term, "where": self.where, "explanation": self.explanation,
                "parameters": self.parameters, "statistic": self.statistic, "p_value": self.p_value,
                "rms_before": self.rms_before, "rms_after": self.rms_after, "held_out": self.held_out,
                "bias": self.bias, "status": self.status, "model": list(self.model), "dof_after": self.dof_after}


@dataclass
class Diagnosis:
    """What :func:`diagnose_campaign` found."""

    findings: list[Finding]
    unresolved: list[Finding]
    unexplained: list[dict[str, Any]]
    baseline: tuple[str, ...]
    candidates_tested: list[dict[str, Any]]
    residuals: dict[str, Any] = field(default_factory=dict)
    #: candidates that fitted significantly but failed a prediction or a physical bound: never findings.
    #: Each ``{"effect", "term", "where", "reason", "prediction"?}``
    rejected: list[dict[str, Any]] = field(default_factory=list)
    #: records the finder set aside as signal problems (a forced record that has not settled):
    #: ``{"record", "detail", ...}`` from :func:`stingcal.steady.steady_state`
    signal_problems: list[dict[str, Any]] = field(default_factory=list)
    #: what the rig's history across its versions shows (``{"moved": [...], "explanations": [...], ...}``;
    #: empty when the finder was given none): :func:`stingcal.history.moved_constants`
    history: dict[str, Any] = field(default_factory=dict)

    @property
    def mismatch_found(self) -> bool:
        return bool(self.findings or self.unresolved or self.unexplained)

    def to_dict(self) -> dict[str, Any]:
        return {"mismatch_found": self.mismatch_found, "baseline": list(self.baseline),
                "findings": [f.to_dict() for f in self.findings],
                "unresolved": [f.to_dict() for f in self.unresolved],
                "unexplained": self.unexplained, "candidates_tested": self.candidates_tested,
                "rejected": self.rejected, "signal_problems": self.signal_problems,
                **({"history": self.history} if self.history else {})}
