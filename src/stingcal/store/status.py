"""What is due: each rig's calibration and tare in effect, their age in days and in runs against the
rig's policy, the last check's verdict, and whether recalibration is due (and why).

Definitions (also in ``stingcal status --help``):

- *in effect*: the latest approved version whose effective time is not after the moment asked about
  (the lookup every run uses, :func:`~stingcal.store.catalog.lookup_versions`); when none is approved,
  the latest version of any state effective by then (said so: ``"state"`` is not ``approved``).  A tare in effect is one
  fitted with the calibration in effect.
- *age in days*: from the version's effective time to the moment asked about (default: now).
- *age in runs*: the wind runs recorded by then and reduced with the version (their latest reduction
  used it).  A reduction
  counts the rig's wind runs recorded from the version's effective time up to and including its own
  run: the run that makes the count exceed the policy is the first overdue one.
- *due*: the calibration or the tare older than ``recalibrate_after_days``, or used for more than
  ``recalibrate_after_runs`` runs, or the last check session against the calibration failed.
  Without a policy nothing is due by age or count (a failed check still makes it due).

A reduction made with a version overdue at its run's time carries a warning (:func:`overdue_reasons`:
its table row, its JSON and its audit say so).
"""

from __future__ import annotations

import bisect
from datetime import datetime, timezone
from typing import Any, Callable

from sqlalchemy import Connection, func, select

from ..errors import RecordNotFound
from ..formats import RigPolicy
from . import tables as t
from .catalog import _candidates, version_label

__all__ = ["StatusMixin", "policy_from_json", "overdue_reasons", "overdue_warning", "WindRunClock"]


def policy_from_json(d: dict[str, Any] | None) -> RigPolicy | None:
    """A stored rig policy (``rigs.policy``) back as a :class:`~stingcal.formats.RigPolicy`; None when none."""
    if not d:
        return None
    return RigPolicy(recalibrate_after_days=d.get("recalibrate_after_days"),
                     recalibrate_after_runs=d.get("recalibrate_after_runs"),
                     check_tolerance_pct_fs=float(d.get("check_tolerance_pct_fs", 0.25)),
                     full_scale=dict(d.get("full_scale") or {}))


def overdue_reasons(policy: RigPolicy | None, label: str, age_days: float, runs: int) -> list[str]:
    """Why version ``label`` is overdue under ``policy`` at an age of ``age_days`` [day] and ``runs`` wind runs
    reduced with it (empty: not overdue; always empty without a policy)."""
    if policy is None:
        return []
    out = []
    if policy.recalibrate_after_days is not None and age_days > policy.recalibrate_after_days:
        out.append(f"{label} is {age_days:.0f} days old (the rig's policy: recalibrate after "
                   f"{policy.recalibrate_after_days:g} days)")
    if policy.recalibrate_after_runs is not None and runs > policy.recalibrate_after_runs:
        out.append(f"{label} has reduced {runs} wind runs (the rig's policy: recalibrate after "
                   f"{policy.recalibrate_after_runs} runs)")
    return out


def overdue_warning(reasons: list[str]) -> str | None:
    """The warning a reduction made with an overdue version carries (None when it is not overdue)."""
    if not reasons:
        return None
    return ("overdue calibration at this run's time: " + "; ".join(reasons)
            + ": recalibrate the rig (bench fit and tare), then reduce again")


def _days(a: datetime, b: datetime) -> float:
    return (b - a).total_seconds() / 86400.0


class WindRunClock:
    """The rig's wind runs by time, to count how many a version had reduced by a run's time.

    ``count(since, until)``: the wind runs recorded in ``[since, until]`` (one query per rig, then bisection).
    """

    def __init__(self, c: Connection, rig_pk: int):
        self.times = list(c.execute(select(t.runs.c.recorded_at).where(t.runs.c.rig_pk == rig_pk,
                                                                        t.runs.c.condition == "wind")
                                    .order_by(t.runs.c.recorded_at)).scalars())

    def count(self, since: datetime, until: datetime) -> int:
        return max(0, bisect.bisect_right(self.times, until) - bisect.bisect_left(self.times, since))


def _in_effect(c: Connection, kind: str, rig_pk: int, at: datetime, cal_pk: int | None = None
               ) -> tuple[Any, str] | None:
    """The version of ``kind`` in effect at ``at`` (the latest approved one effective by then), else the latest
    of any state effective by then; None when no version is effective by ``at``."""
    cands = [(v, s) for v, s in _candidates(c, kind, rig_pk, cal_pk, None) if v.effective_from <= at]
    approved = [(v, s) for v, s in cands if s == "approved"]
    if approved:
        return approved[-1]
    return cands[-1] if cands else None


def _runs_reduced(c: Connection, column: Any, pk: int, until: datetime) -> int:
    """The wind runs recorded by ``until`` whose latest reduction used version ``pk`` (``column``: the
    reductions' calibration or tare key)."""
    red = t.reductions
    newest = select(red.c.run_pk, func.max(red.c.id).label("id")).group_by(red.c.run_pk).subquery()
    q = (select(func.count()).select_from(red.join(newest, red.c.id == newest.c.id)
                                          .join(t.runs, t.runs.c.id == red.c.run_pk))
         .where(column == pk, t.runs.c.condition == "wind", t.runs.c.recorded_at <= until))
    return int(c.execute(q).scalar() or 0)


class StatusMixin:
    """:class:`~stingcal.store.repository.Store`'s ``status``."""

    def status(self, rig_id: str | None = None, at: datetime | None = None) -> list[dict[str, Any]]:
        """What is due for each rig (or ``rig_id``) at ``at`` (default: now, UTC); see the module's docstring.

        Returns one dictionary per rig: ``rig_id``, ``at``, ``policy`` (or None), ``calibration`` and ``tare``
        (each ``{"version", "state", "effective_from", "age_days", "runs_reduced"}`` or None), ``last_check``
        (the check-load result of the latest check session against the calibration, or None), ``due``
        (bool), ``reasons`` (why it is due) and ``notes`` (what else a person should know).
        """
        when = at or datetime.now(timezone.utc)
        checks: Callable[[str], list[dict]] | None = getattr(self, "check_results", None)

        def work(c: Connection) -> list[dict[str, Any]]:
            q = select(t.rigs).order_by(t.rigs.c.rig_id)
            if rig_id:
                q = q.where(t.rigs.c.rig_id == rig_id)
            rigs = c.execute(q).all()
            if rig_id and not rigs:
                raise RecordNotFound(f"no rig {rig_id!r} in the store: import its campaign first")
            return [self._rig_status(c, r, when) for r in rigs]

        out = self._read(work)
        for row in out:
            self._add_check(row, checks)
        return out

    def _rig_status(self, c: Connection, rig: Any, when: datetime) -> dict[str, Any]:
        policy = policy_from_json(rig.policy)
        row: dict[str, Any] = {"rig_id": rig.rig_id, "at": when.isoformat(),
                               "policy": None if policy is None else {
                                   "recalibrate_after_days": policy.recalibrate_after_days,
                                   "recalibrate_after_runs": policy.recalibrate_after_runs,
                                   "check_tolerance_pct_fs": policy.check_tolerance_pct_fs},
                               "calibration": None, "tare": None, "last_check": None, "due": False,
                               "reasons": [], "notes": []}
        cal = _in_effect(c, "CAL", rig.id, when)
        if cal is None:
            row["due"] = True
            row["reasons"].append(f"no calibration version in effect at {when.isoformat()}: fit the bench sessions "
                                  "('stingcal bench fit')")
            return row
        tare = _in_effect(c, "TARE", rig.id, when, cal[0].id)
        for key, kind, found, col in (("calibration", "CAL", cal, t.reductions.c.calibration_pk),
                                      ("tare", "TARE", tare, t.reductions.c.tare_pk)):
            if found is None:
                row["due"] = True
                row["reasons"].append(f"no tare version fitted with {version_label('CAL', cal[0].id)}: "
                                      "fit one ('stingcal tare fit')")
                continue
            v, state = found
            label = version_label(kind, v.id)
            age, n = _days(v.effective_from, when), _runs_reduced(c, col, v.id, when)
            row[key] = {"version": label, "state": state, "effective_from": v.effective_from.isoformat(),
                        "age_days": age, "runs_reduced": n}
            if state != "approved":
                row["notes"].append(f"{label} is {state}: no approved {key} is in effect; runs cannot be reduced "
                                    "until one is approved")
            reasons = overdue_reasons(policy, label, age, n)
            row["reasons"] += reasons
        if policy is None:
            row["notes"].append("the rig has no policy (rig.json 'policy'): nothing is due by age or run count")
        row["due"] = bool(row["reasons"])
        return row

    @staticmethod
    def _add_check(row: dict[str, Any], checks: Callable[[str], list[dict]] | None) -> None:
        """The last check session against the calibration in effect (when the store keeps check results)."""
        if checks is None:
            row["notes"].append("last check: none recorded (this store keeps no check-load results)")
            return
        cal = (row.get("calibration") or {}).get("version")
        mine = [r for r in checks(row["rig_id"]) if r.get("version") == cal]
        if not mine:
            row["notes"].append(f"last check: none recorded against {cal}")
            return
        last = max(mine, key=lambda r: (str(r.get("session_started_at") or ""), str(r.get("checked_at") or "")))
        row["last_check"] = dict(last)
        if last.get("verdict") == "fail":
            row["reasons"].append(f"check session {last['session']} against {cal} failed (worst point "
                                  f"{last.get('worst_error_pct_fs', float('nan')):.3g} % of full scale)")
            row["due"] = True
        elif last.get("verdict") == "inconsistent":
            row["notes"].append(f"check session {last['session']} against {cal} is inconsistent: within the "
                                "tolerance, but its errors exceed what the calibration's uncertainty allows")
