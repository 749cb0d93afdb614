"""The hypotheses a diagnosis left open, and the power of a test between two of them.

A stored diagnosis (:meth:`stingcal.discrepancy.results.Diagnosis.to_dict`) leaves three kinds of
question open in its records scope, each a pair ``(H0, H1)`` of records models (effect tuples):

- ``unresolved``: an effect that fitted significantly but was not stable or did not improve the
  held-out records.  H0: the finding's model without it; H1: with it.  Decided for H1 when a
  diagnosis accepts it as a finding.
- ``channel``: an accepted effect on one channel whose same effect on another channel fitted nearly
  as well (``where["alternatives"]``, RSS within 4 in whitened units:
  :func:`stingcal.discrepancy.records_scope._note_rival_channels`).  H0: the model with the effect on
  the rival channel; H1: on the finding's.  Decided for a channel when a diagnosis accepts it there
  and lists no alternative channel.
- ``near_threshold``: a candidate of the records scope's last (failed) step whose p value was below
  :data:`NEAR_P` but above the step's level.  H0: the final model; H1: with the candidate.

The power of the nested pairs is that of the finder's step F test at its level (``alpha`` split over
the routes, :func:`stingcal.discrepancy.finder._route_level`, then over the step's candidates):
``P(F > F_crit)`` with ``F ~ F'(p, dof, lambda)`` (scipy's ``ncf``), ``lambda`` the noncentrality (the
whitened residual sum of squares the H0 model leaves of noise-free H1 records).  A channel pair is
non-nested with the same parameter count: the RSS difference is ``lambda + 2 sqrt(lambda) Z`` to first
order (``Z`` standard normal), and the channel is decided when it exceeds 4 (the finder's rule), so
``power = Phi((lambda - 4) / (2 sqrt(lambda)))``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import scipy.stats

from ..discrepancy.records_scope import CHANNEL_MARGIN
from ..discrepancy.results import _records_refs

__all__ = ["Hypothesis", "NEAR_P", "CHANNEL_MARGIN", "open_hypotheses", "nested_power", "channel_power",
           "decided", "why_not"]

#: a failed-step candidate with a p value below this is "just below threshold"
NEAR_P = 0.05


@dataclass
class Hypothesis:
    """One open question of a diagnosis: H0 and H1 as records models (effect tuples, the finder's refs).

    ``term`` is the term H1 adds (or, for a channel pair, H1's channel term), ``rival`` H0's channel
    term (channel pairs only); ``level`` the finder's test level for it; ``step_candidates`` how many
    candidates its step had.
    """

    kind: str
    term: str
    h0: tuple[str, ...]
    h1: tuple[str, ...]
    rival: str = ""
    level: float = 0.01
    p_value: float | None = None
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        if self.kind == "channel":
            return f"{self.term} vs {self.rival}"
        return f"{self.term} vs without it"

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "label": self.label, "term": self.term, "rival": self.rival or None,
                "H0": list(self.h0), "H1": list(self.h1), "level": self.level, "p_value": self.p_value,
                "note": self.note}


def _records_finding(f: dict[str, Any]) -> bool:
    return not (f.get("where") or {}).get("sessions") and bool(f.get("model"))


def _step_of(tested: list[dict[str, Any]], term: str) -> tuple[int, int]:
    """(step, number of unrejected candidates in it) of the tested entry of ``term`` with the smallest p."""
    eff, _, ch = term.partition(":")
    mine = [t for t in tested if t.get("effect") == eff and (t.get("channel") or "") == ch and t.get("step")]
    if not mine:
        return 0, 1
    step = min(mine, key=lambda t: t.get("p_value", 1.0))["step"]
    return step, max(sum(1 for t in tested if t.get("step") == step and not t.get("rejected")), 1)


def final_model(diag: dict[str, Any], baseline: tuple[str, ...]) -> tuple[str, ...]:
    """The records scope's final model: its residuals' ``effects`` when given, else the longest model of its
    findings and unresolved findings (each keeps its place in the model), else the baseline's records terms."""
    res = (diag.get("residuals") or {}).get("effects")
    if res:
        return tuple(res)
    models = [tuple(f["model"]) for f in (diag.get("findings") or []) + (diag.get("unresolved") or [])
              if _records_finding(f)]
    return max(models, key=len) if models else _records_refs(set(baseline))


def open_hypotheses(diag: dict[str, Any], route_level: float, baseline: tuple[str, ...] = (),
                    near_p: float = NEAR_P, max_near: int = 3) -> list[Hypothesis]:
    """The records-scope hypothesis pairs a diagnosis (its ``to_dict`` form) left open.

    Parameters
    ----------
    diag : the diagnosis, as stored (``findings``, ``unresolved``, ``candidates_tested``, ``residuals``)
    baseline : the diagnosis's baseline (the records model when it accepted nothing)
    route_level : the finder's level of one route (its ``alpha`` over the routes); each pair's level is
        this over its step's candidates
    near_p, max_near : a failed-step candidate is "near threshold" with p below ``near_p``; at most
        ``max_near`` of them (smallest p first)
    """
    tested = list(diag.get("candidates_tested") or [])
    out: list[Hypothesis] = []
    for f in diag.get("unresolved") or []:
        if not _records_finding(f):
            continue
        model = tuple(f["model"])
        term = f.get("term") or f["effect"]
        _, n = _step_of(tested, term)
        out.append(Hypothesis("unresolved", term, tuple(e for e in model if e != term), model,
                              level=route_level / n, p_value=f.get("p_value"), note=f.get("status", "")))
    for f in diag.get("findings") or []:
        alts = (f.get("where") or {}).get("alternatives") or []
        if not alts or not _records_finding(f):
            continue
        term = f.get("term") or f["effect"]
        eff = term.partition(":")[0]
        model = tuple(f["model"])
        _, n = _step_of(tested, term)
        for a in alts:
            rival = f"{eff}:{a['channel']}"
            out.append(Hypothesis("channel", term, tuple(rival if e == term else e for e in model), model,
                                  rival=rival, level=route_level / n, p_value=f.get("p_value"),
                                  note=f"the rival fits within {a.get('rss_excess', 0.0):.3g} (whitened RSS)"))
    final = final_model(diag, baseline)
    steps = [t["step"] for t in tested if t.get("step") is not None]
    if steps:
        last = max(steps)
        cands = [t for t in tested if t.get("step") == last and not t.get("rejected")]
        have = {h.term for h in out} | set(final)
        near = sorted((t for t in cands if t.get("p_value", 1.0) < near_p), key=lambda t: t["p_value"])
        level = route_level / max(len(cands), 1)
        for t in near:
            term = t["effect"] + (f":{t['channel']}" if t.get("channel") else "")
            if term in have or t["p_value"] < level:
                continue
            out.append(Hypothesis("near_threshold", term, final, final + (term,), level=level,
                                  p_value=t["p_value"], note=f"p = {t['p_value']:.3g} at a level of {level:.3g}"))
            have.add(term)
            if sum(h.kind == "near_threshold" for h in out) >= max_near:
                break
    return out


def nested_power(lam: float, p: int, dof: int, level: float) -> float:
    """P(F > F_crit) of the finder's step F test: ``F ~ F'(p, dof, lam)`` against ``F(p, dof)``'s upper
    ``level`` point.  ``lam = 0`` gives ``level``."""
    p, dof = max(int(p), 1), max(int(dof), 1)
    crit = float(scipy.stats.f.isf(level, p, dof))
    if lam <= 0:
        return float(level)
    return float(scipy.stats.ncf.sf(crit, p, dof, lam))


def channel_power(lam: float, margin: float = CHANNEL_MARGIN) -> float:
    """P(RSS_rival - RSS_true > margin) with the difference ``~ N(lam, 4 lam)`` (first order)."""
    if lam <= 0:
        return 0.0
    return float(scipy.stats.norm.cdf((lam - margin) / (2.0 * math.sqrt(lam))))


def decided(h: Hypothesis, diag: dict[str, Any]) -> str:
    """Which of the pair a diagnosis (``to_dict`` form) decided: ``"H1"``, ``"H0"`` or ``"open"``.

    Nested pairs: ``H1`` when ``h.term`` is an accepted finding, ``open`` when it is unresolved, else
    ``H0``.  Channel pairs: ``H1`` (``H0``) when the finding's (the rival's) channel is accepted with no
    alternative channel listed, else ``open``.
    """
    found = {f.get("term") or f["effect"]: f for f in diag.get("findings") or []}
    if h.kind != "channel":
        if h.term in found:
            return "H1"
        if any((f.get("term") or f["effect"]) == h.term for f in diag.get("unresolved") or []):
            return "open"
        return "H0"
    for term, side in ((h.term, "H1"), (h.rival, "H0")):
        f = found.get(term)
        if f is not None and not (f.get("where") or {}).get("alternatives"):
            return side
    return "open"


def why_not(term: str, diag: dict[str, Any]) -> str:
    """Which of the finder's gates ``term`` stopped at in a diagnosis (``to_dict`` form): ``"accepted"``,
    ``"accepted, channel uncertain"``, ``"unresolved: ..."`` (the leave-one-out check), ``"rejected: ..."`` (the
    sign or size check), ``"lost its step to X"`` (another admissible candidate had the smaller p),
    ``"not significant"`` (the smallest p of its last step, yet not taken: above the step's level) or
    ``"not tested"``."""
    found = {f.get("term") or f["effect"]: f for f in diag.get("findings") or []}
    if term in found:
        return "accepted" + (", channel uncertain" if (found[term].get("where") or {}).get("alternatives") else "")
    for f in diag.get("unresolved") or []:
        if (f.get("term") or f["effect"]) == term:
            return str(f.get("status") or "unresolved")
    tested = list(diag.get("candidates_tested") or [])
    eff, _, ch = term.partition(":")
    mine = [t for t in tested if t.get("effect") == eff and (t.get("channel") or "") == ch and t.get("step")]
    if not mine:
        return "not tested"
    last = max(mine, key=lambda t: t["step"])
    if last.get("rejected"):
        return "rejected: " + str(last["rejected"]).split(":")[0]
    rivals = [t for t in tested if t.get("step") == last["step"] and not t.get("rejected")
              and t.get("p_value", 1.0) < last.get("p_value", 1.0)]
    if rivals:
        best = min(rivals, key=lambda t: t["p_value"])
        return "lost its step to " + best["effect"] + (f":{best['channel']}" if best.get("channel") else "")
    return "not significant"
