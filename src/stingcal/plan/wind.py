"""Wind plans: how many repeats of each condition a campaign needs for a target uncertainty.

A run's reduced number has three shares of variance (:class:`stingcal.plan.target.Target`): the
bench constants', the tare records' (both common to every run reduced with the same versions: a
repeat does not shrink them) and the run's own demodulation noise (independent between repeats).
The mean of ``n`` repeats of one condition (alpha, Mach) has ``var = var_bench + var_tare +
var_run / n``; the repeats needed for a target standard error ``X`` are
``n = ceil(var_run / (X^2 - var_bench - var_tare))``, and none suffice when the constants' share alone
is ``X`` or more (the plan then says what would: bench points, ``stingcal plan bench``; tare records).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from .target import Target

__all__ = ["WindPlan", "plan_wind"]


@dataclass
class WindPlan:
    """Repeats per condition for a target standard error ``target_stderr`` [``unit``]."""

    target: str
    unit: str
    target_stderr: float
    points: list[dict[str, Any]]
    notes: list[str] = field(default_factory=list)

    @property
    def stderr_before(self) -> float:
        return max(p["stderr_now"] for p in self.points)

    @property
    def stderr_after_predicted(self) -> float:
        return max(p["stderr_after"] for p in self.points)

    def to_dict(self) -> dict[str, Any]:
        return {"target": self.target, "unit": self.unit, "target_stderr": self.target_stderr,
                "stderr_before": self.stderr_before, "stderr_after_predicted": self.stderr_after_predicted,
                "points": self.points, "notes": self.notes}


def plan_wind(targets: list[Target], target_stderr: float, key: str = "Cmq_plus_Cmalphadot",
              max_repeats: int = 1000) -> WindPlan:
    """Repeats per (alpha, Mach) of the runs behind ``targets`` (one :func:`~stingcal.plan.target.run_target`
    per wind run) so that each condition's mean has standard error ``target_stderr`` [target unit].

    Each point: ``alpha_deg`` [deg], ``mach``, ``runs``, ``runs_have``, ``repeats_needed`` (None: no number
    of repeats reaches the target), ``repeats_to_add``, ``stderr_now`` (the mean of the runs it has),
    ``stderr_after``, and the shares ``stderr_bench``, ``stderr_tare`` (what repeats cannot shrink) and
    ``stderr_per_run`` (one run's own noise) [target unit].
    """
    if not targets:
        raise ValueError("no wind runs to plan for")
    if not target_stderr > 0:
        raise ValueError(f"target standard error must be positive, found {target_stderr!r}")
    groups: dict[tuple[float, float], list[Target]] = {}
    for t in targets:
        a, m = t.condition or (math.nan, math.nan)
        groups.setdefault((round(math.degrees(a), 3), round(m, 4)), []).append(t)
    pts = []
    x2 = target_stderr**2
    for (alpha, mach), ts in sorted(groups.items()):
        n = len(ts)
        vb = sum(t.var_bench for t in ts) / n
        vt = sum(t.var_tare for t in ts) / n
        vr = sum(t.var_run for t in ts) / n
        common = vb + vt
        now = math.sqrt(common + vr / n)
        need = None if common >= x2 else max(1, math.ceil(vr / (x2 - common) - 1e-12))
        if need is not None and need > max_repeats:
            need = None
        after = now if need is None else math.sqrt(common + vr / max(need, n))
        pts.append({"alpha_deg": alpha, "mach": mach, "runs": [t.run_id for t in ts], "runs_have": n,
                    "repeats_needed": need, "repeats_to_add": None if need is None else max(need - n, 0),
                    "stderr_now": now, "stderr_after": after, "stderr_bench": math.sqrt(vb),
                    "stderr_tare": math.sqrt(vt), "stderr_per_run": math.sqrt(vr), "reachable": need is not None})
    notes = []
    if any(not p["reachable"] for p in pts):
        notes.append("where no number of repeats reaches the target, the versions' share (bench constants and tare "
                     "records) is at or above it: plan bench points ('stingcal plan bench --target "
                     f"{key}@RUN') or more tare records first")
    return WindPlan(key, targets[0].unit, target_stderr, pts, notes)

