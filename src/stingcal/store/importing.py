"""Importing a campaign into the store: rig, bench sessions, runs and their raw records.

One transaction: records are read, checked, hashed and packed in worker processes and written as
they come (a few at a time in memory); any format problem rolls everything back.  What is already
stored (by content hash) is skipped; a run stored before the store kept records gets its record.

Imports may run at once into one store.  On SQLite they take turns (each transaction holds the
write lock); on PostgreSQL two imports that store the same row (a rig both campaigns describe, a
session or record both hold) meet at its unique key: the second waits for the first to commit and
is refused.  Its transaction is then rolled back whole, so it is simply made again, and this time
finds the row stored (:data:`IMPORT_ATTEMPTS`); what still clashes after that is reported with the
identity that clashed.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from sqlalchemy import insert, select
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session

from ..errors import InputDataError, Problem, StingcalError
from ..hashing import content_hash, jsonable, session_hash
from .db import checkpoint_in_background, defer_checkpoint, in_chunks
from .schema import AuditEntry, BenchSessionRow, RecordBlob, Rig, RunRow, utcnow

__all__ = ["ImportMixin", "ImportReport", "IMPORT_ATTEMPTS"]

#: how often an import whose transaction met another writer's row at a unique key is made (see the module)
IMPORT_ATTEMPTS = 4

@dataclass(frozen=True)
class ImportReport:
    """What an import wrote and what it found already stored (by content hash)."""

    rig_id: str
    sessions_added: tuple[str, ...]
    sessions_skipped: tuple[str, ...]
    runs_added: tuple[str, ...]
    runs_skipped: tuple[str, ...]
    #: the campaign's record summaries (:class:`~stingcal.store.workers.CampaignIndex`), for the work that follows
    index: Any = field(default=None, compare=False, repr=False)
    #: records that read but cannot be reduced (their reductions are stored as failed)
    signal_problems: tuple[Problem, ...] = ()
    #: with ``fit_bench``: the calibration version fitted (or reused) in the import's transaction and its fit;
    #: None when it was not made there (no records to read meanwhile, or the fit failed: fit it on its own)
    calibration: tuple[str, Any] | None = field(default=None, compare=False, repr=False)
    #: the campaign's test entry (rig.json's ``test_id``; "" when it names none): its runs' identity is
    #: (rig, test entry, run id)
    test_id: str = ""
    #: how many times its transaction was made (more than 1: it met another writer's row and was made again)
    attempts: int = field(default=1, compare=False)


class ImportMixin:
    """:class:`~stingcal.store.repository.Store`'s import."""

    def import_campaign(self, folder: str | Path, progress: Callable[[str], None] | None = None,
                        workers: int = 1, demodulate: bool = False, fit_bench: bool = False) -> ImportReport:
        """Import a campaign folder: rig, bench sessions and runs with their raw records, skipping what is
        already stored (by content hash).

        Records are read, checked, hashed and packed in ``workers`` processes and written as they
        come, inside one transaction that is rolled back when any file has a format problem:
        nothing is written then, and memory holds a few records at a time, not the campaign.  A
        record with a signal problem (flat, clipped, too short...) is imported; its reductions will
        be stored as failed.  With ``demodulate`` the report's index carries each record's
        demodulation (``process`` reduces from it without reading the record again).  With
        ``fit_bench`` the campaign's bench sessions are fitted into a calibration version (one of the
        same content is reused) in this transaction while the workers read the records: the fit
        costs ``process`` only the share of the machine it takes from them; a fit that fails is
        left out (savepoint) and the report's ``calibration`` is None.
        """
        # deferred for start-up time: numpy and the formats' readers, which opening the store does not need
        from ..formats import blocking, check_members, read_rig_and_bench, run_files
        from .workers import CampaignIndex, stream_records

        root = Path(folder)
        problems: list[Problem] = []
        if not root.is_dir():
            raise InputDataError(Problem(str(root), "", "campaign folder does not exist"))
        rig, bench = read_rig_and_bench(root, problems)
        paths = run_files(root, problems)
        if rig is None and not blocking(problems):
            problems.append(Problem(str(root / "rig.json"), "", "missing: nothing to import into"))
        hashes = {id(b): session_hash(b) for b in bench}

        def write(s: Session) -> ImportReport:
            probs = list(problems)
            camp = CampaignIndex(root, rig, bench, [])
            # a problem already found: nothing is written, but the records are read on, so that the error
            # names every problem of the campaign at once (as 'stingcal check' does)
            rig_row = None if blocking(probs) else self._rig(s, camp)
            if rig_row is not None:
                defer_checkpoint(s)  # the records' log is copied into the file after the commit, on a thread
            added, skipped = ([], []) if rig_row is None else self._import_bench(s, rig_row, bench, hashes, progress)
            radded: list[str] = []
            rskipped: list[str] = []
            seen: set[str] = set()
            pending: list = []
            fitted = None
            fitted_ids = [b.header.session_id for b in bench if b.header.purpose != "check"]
            for i, (summary, found, packed) in enumerate(stream_records(paths, workers, demodulate, pack=True)):
                if i == 0 and fit_bench and rig_row is not None and fitted_ids and not blocking(probs):
                    fitted = self._fit_bench_meanwhile(s, rig.rig_id, fitted_ids)
                probs.extend(found)
                if summary is None:
                    continue
                camp.runs.append(summary)
                if blocking(probs):
                    continue  # read on, to report every problem; nothing more is written
                pending.append((summary, packed))
                if len(pending) >= 100:
                    self._import_runs(s, rig_row, rig.test_id, pending, seen, radded, rskipped, progress)
                    pending.clear()
            check_members(root, rig, bench, [(r.header, r.source) for r in camp.runs], probs)
            if blocking(probs):
                raise InputDataError(blocking(probs))
            self._import_runs(s, rig_row, rig.test_id, pending, seen, radded, rskipped, progress)
            return ImportReport(rig.rig_id, tuple(added), tuple(skipped), tuple(radded), tuple(rskipped), camp,
                                tuple(p for p in probs if p.kind == "signal"), fitted, rig.test_id)

        for attempt in range(IMPORT_ATTEMPTS):
            try:
                report = replace(self._tx(write), attempts=attempt + 1)
                break
            except (IntegrityError, OperationalError) as exc:  # a concurrent import stored one of its rows first
                if isinstance(exc, OperationalError) and "deadlock" not in str(exc):
                    raise  # (two imports that each wait for the other's row: PostgreSQL ends one, made again here)
                if attempt == IMPORT_ATTEMPTS - 1:
                    raise StingcalError(_clash(folder, rig, exc)) from exc
                time.sleep(random.uniform(0.05, 0.25) * (attempt + 1))  # (apart, should a third writer be there)
        checkpoint_in_background(self.engine)
        return report

    def _fit_bench_meanwhile(self, s: Session, rig_id: str, session_ids: list[str]) -> tuple[str, Any] | None:
        """The bench fit of ``process``, in the import's transaction while the workers read records (the
        pool has its tasks: the first record is back).  A fit that fails is rolled back to a savepoint and
        left for :meth:`fit_bench` to make again and report."""
        try:
            with s.begin_nested():
                return self._fit_bench_in(s, rig_id, session_ids, None, None, None, None, None, True)
        except Exception:  # noqa: BLE001  (fit_bench, after the import, raises it again with its message)
            return None

    def _import_bench(self, s: Session, rig: Rig, bench: list, hashes: dict, progress: Callable | None
                      ) -> tuple[list[str], list[str]]:
        added, skipped = [], []
        for b in bench:
            h = hashes[id(b)]
            if s.execute(select(BenchSessionRow.id).where(BenchSessionRow.content_hash == h)).first():
                skipped.append(b.header.session_id)
                continue
            other = s.execute(select(BenchSessionRow.source_path).where(
                BenchSessionRow.rig_pk == rig.id, BenchSessionRow.session_id == b.header.session_id)).scalar()
            if other is not None:
                raise InputDataError(Problem(str(b.source), "field session_id",
                                             f"session {b.header.session_id!r} of rig {rig.rig_id!r} is already "
                                             f"stored with other content (imported from {other}): a changed "
                                             "session needs a new session_id"))
            s.add(BenchSessionRow(session_id=b.header.session_id, rig_pk=rig.id, kind=b.header.kind,
                                  started_at=b.header.started_at, operator=b.header.operator,
                                  notes=b.header.notes, points=_points_json(b.columns), content_hash=h,
                                  source_path=str(Path(b.source).resolve()), imported_at=utcnow(),
                                  purpose=b.header.purpose))
            self._log(s, "import", "bench_session", b.header.session_id, sha256=h, source=str(b.source))
            added.append(b.header.session_id)
            if progress:
                progress(b.header.session_id)
        return added, skipped

    def _import_runs(self, s: Session, rig: Rig, test_id: str, items: list, seen: set[str], radded: list[str],
                     rskipped: list[str], progress: Callable | None) -> None:
        """Insert a chunk of runs of ``rig``'s test entry ``test_id`` with their raw records (multi-row
        inserts); skip what is stored.  A run is identified by (rig, test entry, run id)."""
        from .blobs import CODEC  # (numpy: loaded by the import, not by every command that opens the store)

        if not items:
            return
        hashes = [sm.record_hash for sm, _ in items]
        known_hashes = self._existing_values(s, RunRow.record_hash, hashes) | seen
        known_ids = self._existing_values(s, RunRow.run_id, [sm.header.run_id for sm, _ in items],
                                          RunRow.rig_pk == rig.id, RunRow.test_id == test_id)
        have_blobs = self._existing_values(s, RecordBlob.sha256, hashes)
        now, rows, log, blobs = utcnow(), [], [], []
        for sm, packed in items:
            h, rid = sm.record_hash, sm.header.run_id
            if packed is not None and h not in have_blobs:  # also fills in a run stored before records were kept
                blobs.append(dict(sha256=h, codec=CODEC, layout=packed.layout, data=packed.data,
                                  raw_bytes=packed.raw_bytes, stored_bytes=len(packed.data), created_at=now))
                have_blobs.add(h)
            if h in known_hashes:  # stored before, or twice in this campaign under two ids
                rskipped.append(rid)
                continue
            if rid in known_ids:
                entry = f"test entry {test_id!r}" if test_id else "no test entry (rig.json names no test_id)"
                raise InputDataError(Problem(str(sm.source), "field run_id",
                                             f"run {rid!r} of rig {rig.rig_id!r}, {entry}, is already stored "
                                             "with another record: a changed record needs a new run_id, and "
                                             "another test entry a test_id in rig.json"))
            seen.add(h)
            known_hashes.add(h)
            rows.append(dict(run_id=rid, rig_pk=rig.id, test_id=test_id, technique=sm.header.technique,
                             condition=sm.header.condition, recorded_at=sm.header.recorded_at,
                             header=sm.header_json,
                             n_samples=sm.n_samples, record_hash=h,
                             source_path=str(Path(sm.source).resolve()), imported_at=now, duration_s=sm.duration_s))
            log.append(dict(at=now, actor=self.actor, action="import", entity="run", entity_id=rid,
                            detail={"sha256": h, "source": str(sm.source), "stored_bytes":
                                    len(packed.data) if packed is not None else None}))
            radded.append(rid)
            if progress:
                progress(rid)
        if blobs:
            s.execute(insert(RecordBlob), blobs)
        if rows:
            s.execute(insert(RunRow), rows)
            s.execute(insert(AuditEntry), log)

    @staticmethod
    def _existing_values(s: Session, column: Any, values: list[str], *where: Any) -> set[str]:
        """Which of ``values`` are already stored in ``column`` (of the rows ``where`` selects)."""
        found: set[str] = set()
        for chunk in in_chunks(values):
            found.update(s.execute(select(column).where(column.in_(chunk), *where)).scalars())
        return found

    def _rig(self, s: Session, camp: Any) -> Rig:
        rig = replace(camp.rig, test_id="")  # the test entry is the campaign's, not the rig's
        h = content_hash(rig)
        row = s.execute(select(Rig).where(Rig.rig_id == rig.rig_id)).scalar_one_or_none()
        if row is not None:
            if row.content_hash != h:
                raise InputDataError(Problem(str(camp.root / "rig.json"), "", f"rig {rig.rig_id!r} is stored with "
                                             "different content: a changed rig needs a new rig_id"))
            return row
        row = Rig(rig_id=rig.rig_id, plane=rig.plane, description=rig.description, model=jsonable(rig.model),
                  sting_gage_instrumented=rig.sting_gage_instrumented, content_hash=h, imported_at=utcnow(),
                  policy=None if rig.policy is None else jsonable(rig.policy))
        s.add(row)
        s.flush()
        self._log(s, "import", "rig", rig.rig_id, sha256=h)
        return row


def _points_json(columns: dict[str, Any]) -> dict[str, list]:
    return {c: ([float(x) for x in v] if getattr(v, "dtype", None) is not None and v.dtype.kind in "fiub"
                else [str(x) for x in v]) for c, v in columns.items()}


#: a unique key of the store (its constraint name, or SQLite's ``table.column``) and what it identifies
_IDENTITIES = (
    (("uq_runs_rig_pk", "runs.rig_pk"), "run identity (rig, test entry, run id)"),
    (("uq_runs_record_hash", "runs.record_hash"), "record content (a run's record hash)"),
    (("uq_bench_sessions_rig_pk", "bench_sessions.rig_pk"), "bench session identity (rig, session id)"),
    (("uq_bench_sessions_content_hash", "bench_sessions.content_hash"), "bench session content (its hash)"),
    (("uq_rigs_rig_id", "rigs.rig_id"), "rig identity (rig id)"),
    (("pk_records", "records.sha256"), "raw record (its hash)"),
)


def _clash(folder: str | Path, rig: Any, exc: IntegrityError | OperationalError) -> str:
    """What an import that kept meeting another writer's rows says: the identity that clashed and with what."""
    said = " ".join(str(exc.orig).split())
    what = next((name for keys, name in _IDENTITIES if any(k in said for k in keys)), "row")
    entry = f"test entry {rig.test_id!r}" if rig is not None and rig.test_id else "no test entry"
    who = f"rig {rig.rig_id!r}, {entry}" if rig is not None else "its rig"
    return (f"import of {folder} ({who}) met another writer's row with the same {what} in each of its "
            f"{IMPORT_ATTEMPTS} attempts; nothing of it was stored.  Another import is storing the same "
            f"identity: when it has finished, import again (what it stored is skipped, what differs is refused "
            f"with the file to fix).  The database said: {said}")
