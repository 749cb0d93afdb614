"""Check-load sessions against the calibration versions they judge: predicted, stored, and what they mean.

A check session (``bench_sessions.purpose = 'check'``) is checked against the calibration versions of
its rig in effect at its ``started_at`` (:func:`versions_for_check`): the approved one the runs of that
time are reduced with, and the newest draft after it (a calibration awaiting approval, which
``approve`` judges by its checks).  Each version's regression of the session's kind is fitted again
from the version's own stored sessions with its stored model (the fit is deterministic; the stored
coefficients are checked to be reproduced), and :mod:`stingcal.check_loads` predicts the points.  A
result is stored once per (session, version): checking again adds nothing.

What the results mean elsewhere: :func:`failed_checks` (``approve`` refuses a version with one, unless
overridden), :func:`check_warnings` (a check recorded after a version's approval that fails puts a
warning on every reduction with that version of a run from the check's time on; a version approved over
a failing check says so on every reduction made with it).
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import TYPE_CHECKING, Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from .. import __version__
from ..errors import InputDataError, Problem, RecordNotFound, StingcalError
from ..hashing import jsonable
from .catalog import version_state
from .schema import BenchSessionRow, CalibrationSource, CalibrationVersion, CheckResultRow, Rig, VersionState, utcnow
from .tables import OVERRIDE_PREFIX

if TYPE_CHECKING:
    from ..check_loads import CheckModel

__all__ = ["CheckMixin", "versions_for_check", "judged_by", "failed_checks", "describe_failure", "check_warnings", "approval_event", "check_row_json"]

_EARLIEST = datetime(1, 1, 1, tzinfo=timezone.utc)


def approval_event(s: Session, cal: CalibrationVersion) -> VersionState | None:
    """The state event that approved ``cal`` (None while it is a draft)."""
    return s.execute(select(VersionState).where(VersionState.calibration_pk == cal.id,
                                                VersionState.state == "approved")
                     .order_by(VersionState.id).limit(1)).scalar()


def versions_for_check(s: Session, session: BenchSessionRow) -> list[CalibrationVersion]:
    """The calibration versions a check session judges: of its rig, effective at its ``started_at`` and not
    retired, the latest approved one and the newest draft after it (either may be missing)."""
    rows = s.execute(select(CalibrationVersion).where(CalibrationVersion.rig_pk == session.rig_pk,
                                                      CalibrationVersion.effective_from <= session.started_at)
                     .order_by(CalibrationVersion.effective_from, CalibrationVersion.id)).scalars().all()
    c = s.connection()
    states = [(v, version_state(c, "CAL", v.id)) for v in rows]
    approved = [v for v, st in states if st == "approved"]
    chosen = approved[-1] if approved else None
    drafts = [v for v, st in states if st == "draft" and (chosen is None or v.id > chosen.id)]
    return [v for v in (chosen, max(drafts, key=lambda v: v.id) if drafts else None) if v is not None]


def judged_by(s: Session, cal: CalibrationVersion) -> list[BenchSessionRow]:
    """The check sessions ``cal`` answers for at its approval: of its rig, from its effective time until the
    effective time of a later approved calibration (whose own checks those are)."""
    rows = s.execute(select(BenchSessionRow).where(BenchSessionRow.rig_pk == cal.rig_pk,
                                                   BenchSessionRow.purpose == "check",
                                                   BenchSessionRow.started_at >= cal.effective_from)
                     .order_by(BenchSessionRow.started_at, BenchSessionRow.id)).scalars().all()
    c = s.connection()
    later = [v.effective_from for v in s.execute(select(CalibrationVersion).where(
        CalibrationVersion.rig_pk == cal.rig_pk, CalibrationVersion.effective_from > cal.effective_from)).scalars()
        if version_state(c, "CAL", v.id) == "approved"]
    end = min(later, default=None)
    return [r for r in rows if end is None or r.started_at < end]


def failed_checks(s: Session, cal: CalibrationVersion) -> list[CheckResultRow]:
    """The stored check results against ``cal`` whose verdict is ``fail``, by the sessions' time."""
    rows = s.execute(select(CheckResultRow).where(CheckResultRow.calibration_pk == cal.id,
                                                  CheckResultRow.verdict == "fail")).scalars().all()
    return sorted(rows, key=lambda r: (r.session.started_at, r.id))


def _failed_points(row: CheckResultRow) -> list[int]:
    return [p["point"] for p in row.result["points"] if p["verdict"] == "fail"]


def describe_failure(row: CheckResultRow) -> str:
    """``B-0009 (points 3, 5 beyond 0.25 % FS; worst 0.41 % FS at point 3)``."""
    r = row.result
    return (f"{row.session.session_id} (point(s) {', '.join(map(str, _failed_points(row)))} beyond "
            f"{r['tolerance_pct_fs']:g} % FS; worst {r['worst_error_pct_fs']:+.3g} % FS at point {r['worst_point']})")


def check_warnings(s: Session, cal: CalibrationVersion) -> list[tuple[datetime, str]]:
    """``(from, warning)`` of every reason to doubt ``cal`` a check gave: a run recorded at or after ``from``
    and reduced with ``cal`` carries the warning.

    A failed check session recorded in the store after ``cal``'s approval (imported after it: the sessions
    there before were judged by the approval itself): from the session's time.  An approval over a failing
    check (``approve --override``): from the start (every reduction with ``cal``).
    """
    ev = approval_event(s, cal)
    if ev is None:
        return []
    out = []
    if ev.reason.startswith(OVERRIDE_PREFIX):
        out.append((_EARLIEST, f"{cal.label} was approved over a failing check-load session: {ev.reason}"))
    for row in failed_checks(s, cal):
        when = row.session.started_at
        if row.session.imported_at >= ev.at:
            out.append((when, f"check-load session {describe_failure(row)}, recorded {when.isoformat()} after "
                              f"{cal.label}'s approval, fails against it: the constants may no longer hold; "
                              "recalibrate and approve a new version"))
    return out


def check_row_json(row: CheckResultRow) -> dict[str, Any]:
    """A stored check result as the commands show it: the check's own result and where it belongs."""
    return {**row.result, "session": row.session.session_id, "rig": row.rig.rig_id, "version": row.calibration.label,
            "verdict": row.verdict, "checked_at": row.created_at.isoformat(),
            "session_started_at": row.session.started_at.isoformat(),
            "worst_error_pct_fs": row.worst_error_pct_fs, "rms_pct_fs": row.rms_pct_fs,
            "software_version": row.software_version, "checked_by": row.created_by}


def _not_checked(row: BenchSessionRow, cal: CalibrationVersion | None, reason: str) -> dict[str, Any]:
    """A check session that could not be predicted from ``cal`` (or from any version), and why."""
    return {"session": row.session_id, "rig": row.rig.rig_id, "version": None if cal is None else cal.label,
            "verdict": "not checked", "reason": reason, "session_started_at": row.started_at.isoformat(),
            "points": [], "new": False}


class CheckMixin:
    """:class:`~stingcal.store.repository.Store`'s check-load operations."""

    def check_sessions(self, rig_id: str | None = None, session_id: str | None = None,
                       calibration: str | None = None) -> list[dict[str, Any]]:
        """Check the stored check-load sessions (all, a rig's, or one) against the calibration versions in
        effect at each one's time (or the pinned ``calibration``); store what is new.

        Returns
        -------
        list of dict
            One per (session, version), in the sessions' time order: :func:`check_row_json` with ``"new"``
            (False when the same check was stored before: nothing is added); a session no version can
            predict (none in effect, a kind the version has no regression of) has ``"verdict": "not checked"``
            and the ``"reason"`` (nothing stored).
        """
        def work(s: Session) -> list[dict[str, Any]]:
            q = select(BenchSessionRow).where(BenchSessionRow.purpose == "check")
            if rig_id:
                q = q.join(Rig).where(Rig.rig_id == rig_id)
            if session_id:
                q = q.where(BenchSessionRow.session_id == session_id)
            rows = s.execute(q.order_by(BenchSessionRow.started_at, BenchSessionRow.id)).scalars().all()
            if not rows:
                what = f"session {session_id!r}" if session_id else "check-load session"
                raise RecordNotFound(f"no {what} with purpose 'check' in the store" +
                                     (f" for rig {rig_id}" if rig_id else "") +
                                     ": import a campaign whose bench/NAME.json says \"purpose\": \"check\"")
            pinned = self._version(s, calibration) if calibration else None
            if pinned is not None and not isinstance(pinned, CalibrationVersion):
                raise InputDataError(Problem("--version", calibration, "a check is against a calibration (CAL-n)"))
            out, cache = [], {}
            for row in rows:
                versions = [pinned] if pinned is not None else versions_for_check(s, row)
                if not versions:
                    out.append(_not_checked(row, None, "no calibration version of the rig is in effect at its time "
                                                       "(fit one with 'stingcal bench fit')"))
                for cal in versions:
                    try:
                        res, new = self._check_against(s, row, cal, cache)
                    except StingcalError as exc:  # a kind the version has no regression of, no full scale
                        out.append(_not_checked(row, cal, str(exc)))
                        continue
                    out.append({**check_row_json(res), "new": new})
            if session_id and all(o["verdict"] == "not checked" for o in out):
                raise RecordNotFound(f"check session {session_id}: " + "; ".join(o["reason"] for o in out))
            return out

        return self._tx(work)

    def check_results(self, rig_id: str | None = None) -> list[dict[str, Any]]:
        """Every stored check result (a rig's), in the sessions' time order, then the check's.

        Each: ``{"session", "rig", "version", "verdict", "checked_at", "session_started_at",
        "worst_error_pct_fs", "rms_pct_fs", ...}`` (:func:`check_row_json`; times ISO 8601 UTC, errors in % of
        full scale)."""
        def work(s: Session) -> list[dict[str, Any]]:
            q = select(CheckResultRow)
            if rig_id:
                q = q.join(Rig, CheckResultRow.rig_pk == Rig.id).where(Rig.rig_id == rig_id)
            rows = s.execute(q).scalars().all()
            return [check_row_json(r) for r in sorted(rows, key=lambda r: (r.session.started_at, r.created_at, r.id))]

        return self._tx(work)

    # ------------------------------------------------------------------ inside a transaction
    def _check_against(self, s: Session, row: BenchSessionRow, cal: CalibrationVersion, cache: dict
                       ) -> tuple[CheckResultRow, bool]:
        """The stored check of ``row`` against ``cal``, made and stored when there is none."""
        old = s.execute(select(CheckResultRow).where(CheckResultRow.session_pk == row.id,
                                                     CheckResultRow.calibration_pk == cal.id)).scalar()
        if old is not None:
            return old, False
        # deferred for start-up time: numpy, scipy (the check loads)
        from ..check_loads import check_session

        key = (cal.id, row.kind)
        if key not in cache:
            cache[key] = self._check_model(s, cal, row.kind)
        res = check_session(cache[key], self._bench(row).points, row.session_id)
        new = CheckResultRow(rig_pk=row.rig_pk, session_pk=row.id, calibration_pk=cal.id, verdict=res.verdict,
                             worst_error_pct_fs=res.worst.error_pct_fs, rms_pct_fs=res.rms_pct_fs,
                             result=jsonable(res.to_dict()), software_version=__version__, created_at=utcnow(),
                             created_by=self.actor)
        try:
            with s.begin_nested():
                s.add(new)
                s.flush()
        except IntegrityError:  # a concurrent check stored it first: that one stands
            old = s.execute(select(CheckResultRow).where(CheckResultRow.session_pk == row.id,
                                                         CheckResultRow.calibration_pk == cal.id)).scalar_one()
            return old, False
        self._log(s, "check", "session", row.session_id, calibration=cal.label, verdict=res.verdict,
                  worst_error_pct_fs=res.worst.error_pct_fs, rms_pct_fs=res.rms_pct_fs,
                  p_value=res.p_value, failed_points=[p.point for p in res.points if p.verdict == "fail"])
        return new, True

    def _ensure_checks(self, s: Session, cal: CalibrationVersion) -> None:
        """Check ``cal`` against every check session of its rig that judges it (:func:`versions_for_check`) and
        has no stored result yet (a reduction's warnings must not wait for 'stingcal bench check').  A session
        the version cannot predict (a kind it has no regression of) is left to 'stingcal bench check' to report."""
        rows = s.execute(select(BenchSessionRow).where(BenchSessionRow.rig_pk == cal.rig_pk,
                                                       BenchSessionRow.purpose == "check",
                                                       BenchSessionRow.started_at >= cal.effective_from)
                         .order_by(BenchSessionRow.started_at, BenchSessionRow.id)).scalars().all()
        done = set(s.execute(select(CheckResultRow.session_pk).where(CheckResultRow.calibration_pk == cal.id)).scalars())
        cache: dict = {}
        for row in rows:
            if row.id in done or cal not in versions_for_check(s, row):
                continue
            try:
                self._check_against(s, row, cal, cache)
            except StingcalError:
                continue

    def _check_model(self, s: Session, cal: CalibrationVersion, kind: str) -> CheckModel:
        """``cal``'s regression of session ``kind`` as it predicts a check session, fitted again from its stored
        sessions with its stored model; its full scale and tolerance from the rig's policy (else the largest
        load its sessions of that kind applied, the bridge's own range, and 0.25 %)."""
        # deferred for start-up time: numpy, statsmodels
        import numpy as np

        from ..check_loads import CHECK_LOAD, CHECK_RESPONSE, check_model, full_scale_of
        from ..formats.types import DEFAULT_CHECK_TOLERANCE_PCT_FS
        from ..session_fits import fit_kind

        models = {k: [(r, tuple(t)) for r, t in regs] for k, regs in (cal.fit_model or {}).items()}
        response = CHECK_RESPONSE[kind]
        if kind not in models or response not in [r for r, _ in models[kind]]:
            raise StingcalError(f"{cal.label} has no {kind} regression ({response}): a {kind} check session cannot "
                                f"be predicted from it; check it against a calibration with a {kind} session")
        src = s.execute(select(BenchSessionRow).join(CalibrationSource)
                        .where(CalibrationSource.calibration_pk == cal.id)
                        .order_by(BenchSessionRow.started_at)).scalars().all()
        sessions = [self._bench(r) for r in src]
        fit = next(f for f in fit_kind(kind, [b for b in sessions if b.header.kind == kind], models)
                   if f.response == response)
        stored = next((f for f in cal.diagnostics.get("fits", []) if f["kind"] == kind and f["response"] == response),
                      None)
        if stored is not None:
            want = np.array([stored["terms"][t]["value"] for t in fit.terms])
            if not np.allclose(fit.params, want, rtol=1e-8, atol=1e-12 * max(float(np.max(np.abs(want))), 1.0)):
                raise StingcalError(f"{cal.label}: its stored {kind} sessions no longer reproduce its {response} "
                                    "coefficients: the store is inconsistent; run 'stingcal verify'")
        policy = cal.rig.policy or {}
        load = CHECK_LOAD[kind]
        fs = full_scale_of(load, policy.get("full_scale"), [b.points for b in sessions if b.header.kind == kind])
        if not fs > 0:
            raise InputDataError(Problem(f"rig {cal.rig.rig_id}", f"policy.full_scale.{load}",
                                         f"{cal.label}'s sessions applied no {load}: give its full scale in "
                                         "rig.json's policy"))
        return check_model(fit, fs, policy.get("check_tolerance_pct_fs") or DEFAULT_CHECK_TOLERANCE_PCT_FS)

