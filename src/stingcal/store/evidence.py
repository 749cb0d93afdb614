"""The evidence the store keeps: campaigns rebuilt from it, exported, verified, backed up.

A store holds every record's samples (revision 0004), so it does not need the campaign folder
any more: :meth:`EvidenceMixin.stored_campaign` rebuilds a :class:`~stingcal.formats.Campaign`
from it (``diagnose --rig``), :meth:`~EvidenceMixin.export` writes the files back, and
:meth:`~EvidenceMixin.verify` checks every hash, like ``git fsck``.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from ..errors import RecordNotFound, StingcalError
from ..formats import Campaign, ModelInfo, RigPolicy
from ..formats import Rig as RigInfo
from ..hashing import content_hash, session_hash
from ..paths import output_path
from .schema import (AuditEntry, BenchSessionRow, CalibrationSource, CalibrationVersion, RecordBlob, ReductionRow, Rig,
                     RunRow, TareSource, TareVersion)
from .identity import RunKey, entry_text, resolve_runs, run_label
from .versions import calibration_constants, calibration_terms, tare_terms

__all__ = ["EvidenceMixin"]


class EvidenceMixin:
    """Methods of :class:`~stingcal.store.repository.Store` that read the stored evidence as a whole."""

    # ------------------------------------------------------------------ a campaign from the store
    def _formats_rig(self, row: Rig, test_id: str = "") -> Any:
        """The stored rig as its ``rig.json`` said, in the campaign of test entry ``test_id``."""
        return RigInfo(rig_id=row.rig_id, plane=row.plane, model=ModelInfo(**row.model),
                       sting_gage_instrumented=row.sting_gage_instrumented, description=row.description,
                       test_id=test_id, policy=None if row.policy is None else RigPolicy(**row.policy))

    def test_entries(self, rig_id: str) -> list[str]:
        """The test entries the rig's stored runs belong to, sorted (``""``: runs of no test entry)."""
        def work(s: Session) -> list[str]:
            rig = self._rig_row(s, rig_id)
            return sorted(s.execute(select(RunRow.test_id).where(RunRow.rig_pk == rig.id).distinct()).scalars())

        return self._tx(work)

    def stored_campaign(self, rig_id: str, test_id: str | None = None) -> Any:
        """The rig's campaign rebuilt from the store alone: rig, bench sessions, the records of one test entry.

        Records come from the store's raw records (checked against their hashes); a run stored before
        revision 0004 is read from its file.  ``root`` is ``store:RIG`` (``store:RIG/TEST`` for a test entry).

        Parameters
        ----------
        test_id : the test entry whose runs it holds (``""``: the runs of none); None: the rig's one test
            entry, refused when its runs belong to several (two test entries' ``R-0001`` are two runs, and a
            campaign holds each run id once)
        """
        def work(s: Session) -> Any:
            rig = self._rig_row(s, rig_id)
            entries = sorted(s.execute(select(RunRow.test_id).where(RunRow.rig_pk == rig.id).distinct()).scalars())
            test = test_id
            if test is None:
                if len(entries) > 1:
                    raise StingcalError(f"rig {rig_id}'s stored runs belong to {len(entries)} test entries ("
                                        + ", ".join(repr(e) for e in entries) + "): say which with --test "
                                        "(--test '' for the runs of no test entry)")
                test = entries[0] if entries else ""
            elif test not in entries:
                raise RecordNotFound(f"rig {rig_id} has no runs of {entry_text(test)} in the store (its test "
                                     "entries: " + (", ".join(repr(e) for e in entries) or "none") + ")")
            bench = [self._bench(r) for r in s.execute(select(BenchSessionRow).where(BenchSessionRow.rig_pk == rig.id)
                                                       .order_by(BenchSessionRow.started_at)).scalars()]
            runs = [self._record(s, r) for r in s.execute(select(RunRow).where(RunRow.rig_pk == rig.id,
                                                                               RunRow.test_id == test)
                                                          .order_by(RunRow.recorded_at, RunRow.run_id)).scalars()]
            root = f"store:{rig_id}" + (f"/{test}" if test else "")
            return Campaign(Path(root), self._formats_rig(rig, test), bench, runs)

        return self._tx(work)

    # ------------------------------------------------------------------ export
    def export(self, folder: str | Path, run_ids: list[str | RunKey] | None = None, rig_id: str | None = None,
               test_id: str | None = None) -> list[Path]:
        """Write campaign folders back from the store: ``folder/RIG/{rig.json, bench/, runs/}``, one folder
        per rig and test entry (``folder/RIG@TEST/``, whose ``rig.json`` names the test entry).

        With ``run_ids`` only those runs (and their rigs' ``rig.json``; ``rig_id``/``test_id`` say which
        run an id names, as :meth:`reduce_many`); else every rig whole.  Values are base-unit float64
        written with 17 significant digits, so a record read back has the same columns, values and hash
        as the one imported, and imports under the same identity.  Returns the data files written.
        """
        # deferred for start-up time: numpy
        from ..formats import write_bench, write_rig, write_run

        folder = Path(folder)

        def work(s: Session) -> list[Path]:
            q = select(RunRow).order_by(RunRow.recorded_at, RunRow.run_id)
            if run_ids is not None:
                pks = [r.id for r in resolve_runs(s.connection(), run_ids, rig_id, test_id)]
                q = q.where(RunRow.id.in_(pks))
            rows = list(s.execute(q).scalars())
            rigs = {r.rig_id: r for r in s.execute(select(Rig)).scalars()}
            # one campaign folder per rig and test entry (a rig without runs: its rig.json and sessions)
            entries = {(r.rig.rig_id, r.test_id) for r in rows}
            if run_ids is None:
                entries |= {(rid, "") for rid, rig in rigs.items() if not any(e[0] == rid for e in entries)}
            written: list[Path] = []
            for rid, test in sorted(entries):
                rig = rigs[rid]
                out = output_path(folder, f"{rid}@{test}" if test else rid)
                write_rig(out / "rig.json", self._formats_rig(rig, test))
                if run_ids is None:
                    for b in s.execute(select(BenchSessionRow).where(BenchSessionRow.rig_pk == rig.id)).scalars():
                        output_path(out / "bench", f"{b.session_id}.csv")
                        written.append(write_bench(out / "bench", self._bench(b), float_format="%.17g"))
                for r in rows:
                    if r.rig_pk == rig.id and r.test_id == test:
                        output_path(out / "runs", f"{r.run_id}.csv")
                        written.append(write_run(out / "runs", self._record(s, r), float_format="%.17g"))
            return written

        return self._tx(work)

    # ------------------------------------------------------------------ verify
    def verify(self, progress: Any = None) -> list[str]:
        """Check every stored hash and every reduction's inputs; returns what is wrong (empty: all good).

        Bench sessions and records are re-hashed from the stored points and samples (a run without a
        stored record, from before revision 0004, from its file); calibration versions, and tare
        versions made by a plain fit, are refitted from their sources and their content hash compared
        (an amended tare, fitted with a diagnosis's held estimates, has its sources checked); each
        reduction's run, versions and logged record hash are checked.
        """
        problems: list[str] = []

        def work(s: Session) -> None:
            for b in s.execute(select(BenchSessionRow)).scalars():
                if session_hash(self._bench(b)) != b.content_hash:
                    problems.append(f"bench session {b.session_id} of rig {b.rig.rig_id}: stored points do not "
                                    "match their hash")
            blobs = set(s.execute(select(RecordBlob.sha256)).scalars())
            for r in s.execute(select(RunRow)).scalars():
                try:
                    self._record(s, r)
                except StingcalError as exc:
                    problems.append(f"run {_name(r)}: {exc}")
                    continue
                if r.record_hash not in blobs:
                    problems.append(f"run {_name(r)}: no raw record in the store (imported before revision 0004): "
                                    f"it lives only in {r.source_path}; import the campaign again to keep it")
                if progress:
                    progress(r.run_id)
            for v in s.execute(select(CalibrationVersion)).scalars():
                problems.extend(self._verify_calibration(s, v))
            for tv in s.execute(select(TareVersion)).scalars():
                problems.extend(self._verify_tare(s, tv))
            reduce_log = {}
            for e in s.execute(select(AuditEntry).where(AuditEntry.action == "reduce")).scalars():
                reduce_log.setdefault(e.entity_id, set()).add((e.detail or {}).get("record_sha256"))
            for red in s.execute(select(ReductionRow)).scalars():
                run, cal, tv = red.run, red.calibration, red.tare
                if tv.calibration_pk != cal.id:
                    problems.append(f"reduction {red.id} of run {_name(run)}: {tv.label} was not fitted with "
                                    f"{cal.label}")
                logged = reduce_log.get(run.run_id, set())
                if run.record_hash not in logged:
                    problems.append(f"reduction {red.id} of run {_name(run)}: the audit log does not name the "
                                    "record it was made from")

        self._tx(work)
        return problems

    def _verify_calibration(self, s: Session, v: CalibrationVersion) -> list[str]:
        # deferred for start-up time: statsmodels
        from ..calibration import calibrate
        rows = s.execute(select(BenchSessionRow).join(CalibrationSource)
                         .where(CalibrationSource.calibration_pk == v.id)
                         .order_by(BenchSessionRow.started_at)).scalars().all()
        if not rows:
            return [f"{v.label}: no source sessions recorded"]
        models = {k: [(r, tuple(t)) for r, t in regs] for k, regs in (v.fit_model or {}).items()} or None
        try:
            cs = calibrate([self._bench(r) for r in rows], models, calibration_terms(v))
        except StingcalError as exc:
            return [f"{v.label}: cannot be refitted from its sessions: {exc}"]
        h = content_hash({"values": cs.values, "names": cs.names, "cov": cs.cov, "terms": list(cs.terms)})
        if h != v.content_hash:
            return [f"{v.label}: refitted from its stored sessions, its content hash differs ({h[:12]}... against "
                    f"{v.content_hash[:12]}...)"]
        stored = {n: e["value"] for n, e in (v.constants or {}).items()}
        refit = {n: e["value"] for n, e in cs.to_dict()["constants"].items()}
        bad = sorted(n for n in refit if stored.get(n) != refit[n])
        return [f"{v.label}: its stored constants differ from the fit they were hashed from: {', '.join(bad)}"] if bad \
            else []

    def _verify_tare(self, s: Session, tv: TareVersion) -> list[str]:
        """A plainly fitted tare is refitted from its source runs and calibration and its hash compared; an
        amended one (fitted with a diagnosis's held estimates) has its sources and calibration checked."""
        # deferred for start-up time: scipy
        from ..tare import tare_from_records
        rows = s.execute(select(RunRow).join(TareSource).where(TareSource.tare_pk == tv.id)
                         .order_by(RunRow.recorded_at)).scalars().all()
        if not rows:
            return [f"{tv.label}: no source runs recorded"]
        if (tv.provenance or {"kind": "fit"}).get("kind", "fit") != "fit":
            return []
        cal = tv.calibration
        try:
            recs = [self._record(s, r) for r in rows]
            tf = tare_from_records(recs, [self._model(cal.rig, r) for r in rows], calibration_constants(cal),
                                   plane=cal.rig.plane, sting=tv.sting_source, terms=tare_terms(tv))
        except StingcalError as exc:
            return [f"{tv.label}: cannot be refitted from its runs: {exc}"]
        h = content_hash({"names": tf.names, "values": tf.values, "cov": tf.cov, "terms": list(tf.terms),
                          "calibration": cal.content_hash})
        if h != tv.content_hash:
            return [f"{tv.label}: refitted from its stored runs, its content hash differs ({h[:12]}... against "
                    f"{tv.content_hash[:12]}...)"]
        d = tf.to_dict()
        bad = sorted(k for k, e in (tv.values or {}).items() if e is not None and (d.get(k) or {}).get("value") != e["value"])
        return [f"{tv.label}: its stored values differ from the fit they were hashed from: {', '.join(bad)}"] if bad \
            else []

    # ------------------------------------------------------------------ backup
    def backup(self, path: str | Path) -> Path:
        """Copy a SQLite store to ``path`` with SQLite's online backup API (consistent while others write).

        A PostgreSQL store is backed up with ``pg_dump`` (see the README); this raises for it.
        """
        path = Path(path)
        if self.engine.dialect.name != "sqlite":
            raise StingcalError("a PostgreSQL store is backed up with pg_dump, e.g. 'pg_dump -Fc -f stingcal.dump "
                                "DBNAME' (restore: 'pg_restore -d NEWDB stingcal.dump'); see the README")
        if path.exists():
            raise StingcalError(f"{path} exists: a backup never overwrites a file")
        path.parent.mkdir(parents=True, exist_ok=True)
        raw = self.engine.raw_connection()
        try:
            dst = sqlite3.connect(str(path))
            try:
                raw.driver_connection.backup(dst)
            finally:
                dst.close()
        finally:
            raw.close()
        return path


def _name(run: RunRow) -> str:
    """A run as verify's messages name it: its id, its test entry, its rig."""
    return f"{run_label(run.run_id, run.test_id)} of rig {run.rig.rig_id}"
