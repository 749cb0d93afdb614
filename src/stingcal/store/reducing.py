"""Looking up the versions in effect for runs and reducing them, in batches and worker processes.

Lookups are effective-dated and versions immutable, so a batch caches the version lists; records
are reduced in workers (:mod:`stingcal.store.workers` over :mod:`stingcal.batch`) and the results
written by this process in multi-row inserts, a batch per transaction.  A run that cannot be reduced is stored as failed with
its reason; a run already reduced with the same versions and software is skipped unless forced.
"""

from __future__ import annotations

import math

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Callable, Sequence

from sqlalchemy import func, insert, select
from sqlalchemy.orm import Session

from .. import __version__
from ..errors import RecordNotFound, StingcalError
from .catalog import Lookup, lookup_versions
from .checks import check_warnings
from .db import in_chunks
from .identity import RunKey, resolve_runs
from .schema import (AuditEntry, CalibrationVersion, DiagnosisRow, ReductionFailure, ReductionRow, RunRow, TareVersion,
                     utcnow)
from .status import WindRunClock, overdue_reasons, overdue_warning, policy_from_json
from .versions import calibration_terms, constants_of, tare_terms

if TYPE_CHECKING:
    from ..reduction import Reduction

__all__ = ["ReductionMixin", "Lookup", "Reduced"]


@dataclass(frozen=True)
class Reduced:
    """One run's outcome in :meth:`Store.reduce_many`.

    ``status``: ``reduced`` (``reduction`` holds it), ``skipped`` (already reduced with the same
    versions and software: ``results`` is the stored one) or ``failed`` (``reason`` says why; stored).
    ``results``: the JSON-ready result (empty when failed).
    """

    run_id: str
    reduction: Reduction | None
    lookup: Lookup | None
    results: dict
    status: str
    reason: str
    run_pk: int = field(default=0, compare=False, repr=False)
    #: the run's test entry ("" when its campaign named none)
    test_id: str = ""


def _reason(exc: BaseException) -> str:
    """One line a test engineer can act on (the type is named when it is not one of stingcal's own)."""
    return str(exc) if isinstance(exc, StingcalError) else f"{type(exc).__name__}: {exc}"


def _identity(run: RunRow) -> dict[str, str]:
    """What the audit log says of a run besides its id and record hash: its rig, and its test entry when it
    has one."""
    return {"record_sha256": run.record_hash, "rig_id": run.rig.rig_id,
            **({"test_id": run.test_id} if run.test_id else {})}


class ReductionMixin:
    """:class:`~stingcal.store.repository.Store`'s lookups and reductions."""

    def lookup(self, run_id: str | RunKey, calibration: str | None = None, tare: str | None = None,
               rig_id: str | None = None, test_id: str | None = None) -> Lookup:
        """The calibration and tare versions for a run: pinned, or approved and in effect at its recorded time.
        ``rig_id``/``test_id`` say which run an id names when it alone is ambiguous (``test_id`` ``""``: the
        run of no test entry)."""
        def work(s: Session) -> Lookup:
            run = self._run_row(s, run_id, rig_id, test_id)
            return self._lookup(s, run, calibration, tare)

        return self._tx(work)

    def _lookup(self, s: Session, run: RunRow, calibration: str | None, tare: str | None,
                cache: dict | None = None) -> Lookup:
        return lookup_versions(s.connection(), run.run_id, run.rig_pk, run.rig.rig_id, run.recorded_at,
                               calibration, tare, cache, run.test_id)

    # ------------------------------------------------------------------ reduction
    def reduce(self, run_id: str | RunKey, calibration: str | None = None, tare: str | None = None,
               sting: str | None = None, rig_id: str | None = None, test_id: str | None = None
               ) -> tuple[Reduction, Lookup]:
        """Reduce one run with the versions in effect (or pinned) and store the result (errors raise);
        ``rig_id``/``test_id`` as :meth:`lookup`."""
        out = self.reduce_many([run_id], calibration, tare, sting, force=True, rig_id=rig_id, test_id=test_id)[0]
        return out.reduction, out.lookup

    def reduce_many(self, run_ids: Sequence[str | RunKey], calibration: str | None = None, tare: str | None = None,
                    sting: str | None = None, workers: int = 1, progress: Callable[[str], None] | None = None,
                    batch: int = 100, prepared: dict[str, Any] | None = None, force: bool = True,
                    keep_going: bool = False, reductions: bool = True, rig_id: str | None = None,
                    test_id: str | None = None) -> list[Reduced]:
        """Reduce runs with the versions in effect at each one's time (or pinned ones) and store the results.

        The lookups are made in one transaction (version lists cached: they are immutable and
        effective-dated); records are read (from the store's raw records, else their files) and
        reduced in ``workers`` processes; the results are written by this process, ``batch`` runs
        per transaction, in ``run_ids`` order: a killed run leaves whole batches only.

        Parameters
        ----------
        run_ids : run ids or :class:`~stingcal.store.identity.RunKey` (an id must name one run: with
            ``rig_id``/``test_id``, or alone when no other rig or test entry has it)
        rig_id, test_id : the rig and test entry of plain run ids (None: any; ``test_id`` ``""``: none)
        prepared : run id -> :class:`~stingcal.store.workers.RecordSummary` with its demodulation, made from
            the very bytes whose hash the store holds (``process``: the import's read); such a run is
            reduced from it without reading its record again
        force : reduce every run; when False, a run whose latest reduction used the same versions
            (hence the same terms), the same sting source and this software version is skipped
            (its stored result is returned): a killed ``reduce --all`` resumes where it stopped
        keep_going : a run that cannot be reduced (no version in effect, a signal problem, a fit that
            fails) is stored as failed with its reason and the others go on; when False the first
            such error is raised (the runs before it stay stored)
        reductions : return each run's :class:`~stingcal.reduction.Reduction`; when False a reduced
            run's ``reduction`` is None and ``results`` (its JSON-ready form) says everything (the
            workers then send back only that: ``process`` and ``reduce --all`` need no more)
        rig_id, test_id : the runs are those of this rig and test entry (``process`` of one campaign, whose
            run numbers may repeat another test entry's)

        A run reduced with a calibration or tare overdue at its time under the rig's policy (formats sheet,
        "Rig policy"; :mod:`stingcal.store.status`) carries a warning saying so.

        Returns
        -------
        list of :class:`Reduced`, in ``run_ids`` order
        """
        # deferred for start-up time: numpy and the readers (opening the store needs neither)
        from .workers import ReduceTask, run_reductions, with_warnings

        extra: dict[int, list[str]] = {}  # run row -> the warnings failed checks put on it

        def plan(s: Session) -> tuple[Any, ...]:
            cache: dict = {}
            rows = self._run_rows(s, run_ids, rig_id, test_id)
            tasks, lookups, constants, pairs, done = [], {}, {}, {}, {}
            clocks: dict[int, WindRunClock] = {}
            holds: dict[tuple[str, str], str] = {}
            checks: dict[tuple[str, str], list] = {}  # (from, warning) of the checks that doubt the calibration
            latest = {} if force else self._latest_reductions(s, [r.id for r in rows])
            for run in rows:
                rid, key = run.run_id, run.id
                if key in lookups or key in done:
                    continue  # named twice
                try:
                    lk = self._lookup(s, run, calibration, tare, cache)
                except RecordNotFound as exc:
                    if not keep_going:
                        raise
                    done[key] = Reduced(rid, None, None, {}, "failed", str(exc), run.id, run.test_id)
                    continue
                pair = (lk.calibration, lk.tare)
                if pair not in pairs:
                    cal, tv = self._version(s, lk.calibration), self._version(s, lk.tare)
                    d = self._latest_diagnosis(s, cal, tv)
                    factor, why, unexplained = self._version_scale(tv, d)
                    pairs[pair] = (cal.id, tv.id, self._version_warnings(cal, tv, d, factor, why))
                    constants[pair] = replace(constants_of(cal, tv), stderr_scale=factor, stderr_scale_source=why)
                    if unexplained:
                        holds[pair] = unexplained
                    self._ensure_checks(s, cal)
                    checks[pair] = check_warnings(s, cal)
                lookups[key] = (lk, run.id)
                doubts = [w for when, w in checks[pair] if run.recorded_at >= when]
                if doubts:
                    extra[key] = doubts
                old = latest.get(run.id)
                if old is not None and (old.calibration_pk, old.tare_pk) == pairs[pair][:2] and \
                        old.software_version == __version__ and (sting is None or old.sting_source == sting) and \
                        set(doubts) <= set(old.results.get("warnings", [])):
                    done[key] = Reduced(rid, None, replace(lk, version_warnings=tuple(pairs[pair][2])),
                                        old.results, "skipped", "already reduced with these versions", run.id,
                                        run.test_id)
                    continue
                rig = run.rig
                own = self._overdue(s, run, pair, clocks)
                pre = (prepared or {}).get(rid)
                use = pre is not None and pre.record_hash == run.record_hash
                tasks.append(ReduceTask(rid, run.source_path, run.record_hash, self._model(rig, run), rig.plane,
                                        pair, sting, rig.sting_gage_instrumented,
                                        pre.header if use and pre.demodulated is not None else None,
                                        pre.demodulated if use else None, run.header,
                                        tuple(pre.signal) if use else (), run.id, run.test_id, own))
            # while a pair's residual stays unexplained, no run's error bar may shrink below its earlier one's
            held_runs = [t.run_pk for t in tasks if t.pair in holds]
            earlier = self._latest_reductions(s, held_runs) if held_runs else {}
            previous = {t.run_pk: (earlier[t.run_pk].results, holds[t.pair]) for t in tasks
                        if t.pair in holds and t.run_pk in earlier}
            idents = {r.id: _identity(r) for r in rows}
            return tasks, lookups, constants, pairs, done, previous, [r.id for r in rows], idents

        tasks, lookups, constants, pairs, done, previous, order, idents = self._tx(plan)
        results: dict[int, Reduced] = dict(done)
        pending: list[Any] = []

        def failed(now: Any, run_pk: int, run_id: str, reason: str, lk: Lookup | None, pks: tuple = (None, None)
                   ) -> tuple[dict, dict]:
            """The failure row and its audit-log row of a run that could not be reduced."""
            detail = {"reason": reason} if lk is None else {"calibration": lk.calibration, "tare": lk.tare,
                                                           "reason": reason}
            detail.update(idents[run_pk])
            return (dict(run_pk=run_pk, calibration_pk=pks[0], tare_pk=pks[1], reason=reason,
                         software_version=__version__, created_at=now, created_by=self.actor),
                    dict(at=now, actor=self.actor, action="reduce-failed", entity="run", entity_id=run_id,
                         detail=detail))

        def write(reductions: list[dict], failures: list[dict], log: list[dict]) -> None:
            def tx(s: Session) -> None:  # one transaction per batch: a killed run leaves whole batches only
                if reductions:
                    s.execute(insert(ReductionRow), reductions)
                if failures:
                    s.execute(insert(ReductionFailure), failures)
                if log:
                    s.execute(insert(AuditEntry), log)

            self._tx(tx)

        def flush() -> None:
            if not pending:
                return
            now, reductions, failures, log = utcnow(), [], [], []
            for out in pending:
                task = out.task
                lk, run_pk = lookups[task.run_pk]
                cal_pk, tare_pk, _ = pairs[task.pair]
                if out.error is None:
                    reductions.append(dict(run_pk=run_pk, calibration_pk=cal_pk, tare_pk=tare_pk,
                                           sting_source=out.sting, results=out.results_json,
                                           lookup={"explanation": list(lk.explanation), "pinned": lk.pinned},
                                           software_version=__version__, created_at=now, created_by=self.actor))
                    log.append(dict(at=now, actor=self.actor, action="reduce", entity="run", entity_id=task.run_id,
                                    detail={"calibration": lk.calibration, "tare": lk.tare, "sting": out.sting,
                                            "record_sha256": task.record_hash, **idents[run_pk]}))
                else:
                    row, entry = failed(now, run_pk, task.run_id, _reason(out.error), lk, (cal_pk, tare_pk))
                    failures.append(row)
                    log.append(entry)
            write(reductions, failures, log)
            pending.clear()

        warnings = {pair: w for pair, (_, _, w) in pairs.items()}
        db_url = self.engine.url.render_as_string(hide_password=False)
        try:
            for out in run_reductions(tasks, constants, warnings, workers, db_url, reductions):
                if out.error is not None and not keep_going:
                    raise out.error
                if out.error is None and out.task.run_pk in previous:
                    # deferred for start-up time: the reduction module loads numpy and scipy
                    from ..reduction import hold_stderr

                    prev, why = previous[out.task.run_pk]
                    out = replace(out, results_json=hold_stderr(out.results_json, prev, f"{why} stays unexplained"))
                if out.error is None and out.task.run_pk in extra:  # a failed check's warning, before the others
                    doubts = extra[out.task.run_pk]
                    out = replace(out, results_json={**out.results_json, "warnings": list(dict.fromkeys(
                        doubts + list(out.results_json.get("warnings", []))))},
                        reduction=None if out.reduction is None else with_warnings(out.reduction, doubts))
                pending.append(out)
                lk = replace(lookups[out.task.run_pk][0], version_warnings=tuple(pairs[out.task.pair][2]))
                rid, pk, test = out.task.run_id, out.task.run_pk, out.task.test_id
                results[pk] = (Reduced(rid, out.reduction, lk, out.results_json, "reduced", "", pk, test)
                               if out.error is None else Reduced(rid, None, lk, {}, "failed", _reason(out.error), pk,
                                                                 test))
                if len(pending) >= batch:
                    flush()
                if progress:
                    progress(rid)
        finally:
            flush()
        if done and progress:
            for r in done.values():
                progress(r.run_id)
        now = utcnow()
        early = [failed(now, r.run_pk, r.run_id, r.reason, None) for r in done.values() if r.status == "failed"]
        if early:  # runs with no version in effect: stored as failed like the others
            write([], [f for f, _ in early], [e for _, e in early])
        return [results[pk] for pk in order]

    def _latest_reductions(self, s: Session, run_pks: list[int]) -> dict[int, ReductionRow]:
        """Each run's newest stored reduction."""
        out: dict[int, ReductionRow] = {}
        for chunk in in_chunks(run_pks):
            newest = (select(ReductionRow.run_pk, func.max(ReductionRow.id).label("id"))
                      .where(ReductionRow.run_pk.in_(chunk)).group_by(ReductionRow.run_pk).subquery())
            for row in s.execute(select(ReductionRow).join(newest, ReductionRow.id == newest.c.id)).scalars():
                out[row.run_pk] = row
        return out

    def _overdue(self, s: Session, run: RunRow, pair: tuple[str, str], clocks: dict[int, WindRunClock]
                 ) -> tuple[str, ...]:
        """The overdue warning of a run reduced with ``pair`` (empty when the rig has no policy or the versions
        were not overdue at the run's time)."""
        policy = policy_from_json(run.rig.policy)
        if policy is None:
            return ()
        if run.rig_pk not in clocks:
            clocks[run.rig_pk] = WindRunClock(s.connection(), run.rig_pk)
        reasons = []
        for label in pair:
            v = self._version(s, label)
            age = (run.recorded_at - v.effective_from).total_seconds() / 86400.0
            reasons += overdue_reasons(policy, label, age, clocks[run.rig_pk].count(v.effective_from, run.recorded_at))
        w = overdue_warning(reasons)
        return () if w is None else (w,)

    def _run_rows(self, s: Session, run_ids: Sequence[str | RunKey], rig_id: str | None = None,
                  test_id: str | None = None) -> list[RunRow]:
        """The stored runs ``run_ids`` name, in their order, fetched in chunks (:func:`resolve_runs`: a
        missing one is :class:`RecordNotFound`, an ambiguous one :class:`AmbiguousRun`)."""
        pks = [r.id for r in resolve_runs(s.connection(), run_ids, rig_id, test_id)]
        got: dict[int, RunRow] = {}
        for chunk in in_chunks(list(dict.fromkeys(pks))):
            got.update((row.id, row) for row in s.execute(select(RunRow).where(RunRow.id.in_(chunk))).scalars())
        return [got[pk] for pk in pks]

    def _latest_diagnosis(self, s: Session, cal: CalibrationVersion, tv: TareVersion) -> DiagnosisRow | None:
        """The latest diagnosis recorded against a version pair, if any."""
        return s.execute(select(DiagnosisRow).where(DiagnosisRow.calibration_pk == cal.id,
                                                    DiagnosisRow.tare_pk == tv.id)
                         .order_by(DiagnosisRow.id.desc()).limit(1)).scalar()

    def _version_warnings(self, cal: CalibrationVersion, tv: TareVersion, d: DiagnosisRow | None,
                          factor: float = 1.0, why: str = "") -> list[str]:
        """What is known to be incomplete about a version pair: a failed one-I_y test, and what the latest
        diagnosis ``d`` against the pair left (an unexplained residual, findings not applied); the Birge ratio
        every run of the pair is widened by (:meth:`_version_scale`), in the reduction's own words."""
        out = []
        if factor > 1.0:
            # deferred for start-up time: the reduction module loads numpy and scipy
            from ..reduction import scale_warning

            out.append(scale_warning(factor, why))
        one = (tv.diagnostics or {}).get("one_I_y") or {}
        if one and not one.get("consistent", True):
            out.append(f"{tv.label}: its vacuum/bench records are not consistent with one I_y (chi2 = "
                       f"{one.get('chi2', float('nan')):.3g} on {one.get('dof')} dof, p = {one.get('p_value', 0):.2g}): "
                       "the tare model leaves physics out; run 'stingcal diagnose' on the campaign")
        out += [f"{tv.label}: {w}" for w in (tv.diagnostics or {}).get("warnings", [])]
        if d is not None:
            have = set(calibration_terms(cal)) | set(tare_terms(tv))
            for u in d.result.get("unexplained", []):
                out.append(f"{d.label} left an unexplained mismatch: {u['where']['detail']}")
            for f in d.result.get("unresolved", []):
                out.append(f"{d.label}: {f['effect']} ({f.get('term') or f['effect']}) not applied: {f['status']}")
            for f in d.result.get("findings", []):
                if f.get("term") and f["term"] not in have:
                    out.append(f"{d.label} found {f['term']}, which these versions do not include "
                               "(stingcal diagnose --amend makes versions that do)")
                elif not f.get("term"):
                    out.append(f"{d.label} found {f['effect']} on {f['where'].get('channel')}, which no version can "
                               "carry: not corrected")
        return out

    def _version_scale(self, tv: TareVersion, d: DiagnosisRow | None) -> tuple[float, str, str]:
        """How much to widen what is reduced with a version pair, and why: the largest Birge ratio
        ``sqrt(chi2 / dof)`` (never below 1) of a consistency test behind it that failed: the tare's one-I_y
        test, or the unexplained records residual the latest diagnosis ``d`` against the pair left.  (A bench
        session's lack of fit needs none: its OLS standard errors already scale with its residual.)
        The third element names that diagnosis's unexplained residual ("" when there is none)."""
        cands = [(1.0, "")]
        one = (tv.diagnostics or {}).get("one_I_y") or {}
        if one and not one.get("consistent", True) and one.get("dof"):
            cands.append((math.sqrt(max(float(one["chi2"]) / float(one["dof"]), 1.0)),
                          f"{tv.label}'s one-I_y test (chi2 = {float(one['chi2']):.3g} on {one['dof']} dof)"))
        unexplained = ""
        for u in (d.result.get("unexplained", []) if d is not None else []):
            if u.get("chi2") and u.get("dof"):
                cands.append((math.sqrt(max(float(u["chi2"]) / float(u["dof"]), 1.0)),
                              f"{d.label}'s unexplained records residual (chi2 = {float(u['chi2']):.3g} on "
                              f"{u['dof']} dof)"))
                unexplained = cands[-1][1]
        factor, why = max(cands, key=lambda c: c[0])
        return factor, why, unexplained

    def versions_for_runs(self, run_ids: Sequence[str | RunKey], rig_id: str | None = None,
                          test_id: str | None = None) -> dict[tuple[str, str], list[str]]:
        """The (calibration, tare) pair in effect for each run, grouped: ``{(cal, tare): [run ids]}``
        (``rig_id``/``test_id``: the rig and test entry of the ids, as :meth:`reduce_many`)."""
        def work(s: Session) -> dict[tuple[str, str], list[str]]:
            out: dict[tuple[str, str], list[str]] = {}
            cache: dict = {}
            for run in self._run_rows(s, run_ids, rig_id, test_id):
                lk = self._lookup(s, run, None, None, cache)
                out.setdefault((lk.calibration, lk.tare), []).append(run.run_id)
            return out

        return self._tx(work)
