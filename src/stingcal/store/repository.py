"""Operations on the versioned store: import, fit, approve, look up, reduce, audit.

Every operation is one transaction: it writes everything or nothing.  Inputs are
validated before the first write (a bad file in a campaign leaves the database
exactly as it was).  Versions are never changed in place; approving or retiring
appends a state event, a new fit appends a new version that supersedes the last.
"""

from __future__ import annotations

import getpass
import math
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
from sqlalchemy import Engine, func, insert, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from .. import __version__
from ..errors import InputDataError, Problem, RecordNotFound, StingcalError
from ..formats import BenchHeader, BenchSession, ModelInfo, RunRecord
from ..hashing import content_hash, session_hash, to_plain
from .db import DEFAULT_DB, check_schema, head_revision, make_engine, retry_locked, session_scope, upgrade
from .evidence import EvidenceMixin
from .queries import StoreQueries, state_of
from .blobs import CODEC
from .schema import (AuditEntry, BenchSessionRow, CalibrationSource, CalibrationVersion, DiagnosisRow, RecordBlob,
                     ReductionFailure, ReductionRow, Rig, RunRow, TareSource, TareVersion, VersionState, utcnow)
from .versions import calibration_constants, calibration_terms, constants_of, tare_terms, terms_json

if TYPE_CHECKING:  # the fitting and reduction modules load when a command fits or reduces
    from ..calibration import CalibrationSet
    from ..constants import Constants
    from ..reduction import Reduction
    from ..tare import TareFit

__all__ = ["Store", "ImportReport", "Lookup", "Reduced"]


@dataclass(frozen=True)
class ImportReport:
    """What an import wrote and what it found already stored (by content hash)."""

    rig_id: str
    sessions_added: tuple[str, ...]
    sessions_skipped: tuple[str, ...]
    runs_added: tuple[str, ...]
    runs_skipped: tuple[str, ...]
    #: the campaign's record summaries (:class:`~stingcal.batch.CampaignIndex`), for the work that follows
    index: Any = field(default=None, compare=False, repr=False)
    #: records that read but cannot be reduced (their reductions are stored as failed)
    signal_problems: tuple[Problem, ...] = ()


@dataclass(frozen=True)
class Lookup:
    """The versions a run is reduced with, and why (``explanation`` lines a person reads)."""

    run_id: str
    calibration: str
    tare: str
    pinned: bool
    explanation: tuple[str, ...]
    #: what is known to be incomplete about the version pair (set by a reduction; every run reduced with it carries them)
    version_warnings: tuple[str, ...] = ()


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


def _reason(exc: BaseException) -> str:
    """One line a test engineer can act on (the type is named when it is not one of stingcal's own)."""
    return str(exc) if isinstance(exc, StingcalError) else f"{type(exc).__name__}: {exc}"


_state = state_of


def _parse_label(label: str) -> tuple[str, int]:
    kind, _, num = label.partition("-")
    if kind not in ("CAL", "TARE") or not num.isdigit():
        raise InputDataError(Problem("version", label, "expected a version label such as CAL-0001 or TARE-0002"))
    return kind, int(num)


class Store(StoreQueries, EvidenceMixin):
    """The calibration store at a SQLite path or SQLAlchemy URL.

    Parameters
    ----------
    db : path or URL (default ``stingcal.sqlite`` in the working folder)
    actor : who is acting, for the audit log (default: the login name)
    """

    def __init__(self, db: str | Path = DEFAULT_DB, actor: str | None = None, engine: Engine | None = None):
        self.engine = engine or make_engine(db)
        self.actor = actor or getpass.getuser()

    # ------------------------------------------------------------------ schema
    def upgrade(self) -> str:
        """Create or migrate the schema to the newest revision; returns it."""
        upgrade(self.engine)
        return head_revision()

    def _check_schema(self) -> None:
        check_schema(self.engine)

    def _tx(self, fn: Callable[[Session], Any]) -> Any:
        self._check_schema()

        def attempt() -> Any:
            with session_scope(self.engine) as s:
                return fn(s)

        return retry_locked(attempt)

    def _log(self, s: Session, action: str, entity: str, entity_id: str, **detail: Any) -> None:
        s.add(AuditEntry(at=utcnow(), actor=self.actor, action=action, entity=entity, entity_id=entity_id,
                         detail=_jsonable(detail)))

    # ------------------------------------------------------------------ import
    def import_campaign(self, folder: str | Path, progress: Callable[[str], None] | None = None,
                        workers: int = 1, demodulate: bool = False) -> ImportReport:
        """Import a campaign folder: rig, bench sessions and runs with their raw records, skipping what is
        already stored (by content hash).

        Records are read, checked, hashed and packed in ``workers`` processes and written as they
        come, inside one transaction that is rolled back when any file has a format problem:
        nothing is written then, and memory holds a few records at a time, not the campaign.  A
        record with a signal problem (flat, clipped, too short...) is imported; its reductions will
        be stored as failed.  With ``demodulate`` the report's index carries each record's
        demodulation (``process`` reduces from it without reading the record again).
        """
        from ..batch import CampaignIndex, stream_records
        from ..formats import blocking, check_members, read_rig_and_bench, run_files

        root = Path(folder)
        problems: list[Problem] = []
        if not root.is_dir():
            raise InputDataError(Problem(str(root), "", "campaign folder does not exist"))
        rig, bench = read_rig_and_bench(root, problems)
        paths = run_files(root, problems)
        if rig is None and not blocking(problems):
            problems.append(Problem(str(root / "rig.json"), "", "missing: nothing to import into"))
        if blocking(problems):
            raise InputDataError(blocking(problems))
        hashes = {id(b): session_hash(b) for b in bench}

        def write(s: Session) -> ImportReport:
            probs = list(problems)
            camp = CampaignIndex(root, rig, bench, [])
            rig_row = self._rig(s, camp)
            added, skipped = self._import_bench(s, rig_row, bench, hashes, progress)
            radded: list[str] = []
            rskipped: list[str] = []
            seen: set[str] = set()
            pending: list = []
            for summary, found, packed in stream_records(paths, workers, demodulate, pack=True):
                probs.extend(found)
                if summary is None:
                    continue
                camp.runs.append(summary)
                if blocking(probs):
                    continue  # read on, to report every problem; nothing more is written
                pending.append((summary, packed))
                if len(pending) >= 100:
                    self._import_runs(s, rig_row, pending, seen, radded, rskipped, progress)
                    pending.clear()
            check_members(root, rig, bench, [(r.header, r.source) for r in camp.runs], probs)
            if blocking(probs):
                raise InputDataError(blocking(probs))
            self._import_runs(s, rig_row, pending, seen, radded, rskipped, progress)
            return ImportReport(rig.rig_id, tuple(added), tuple(skipped), tuple(radded), tuple(rskipped), camp,
                                tuple(p for p in probs if p.kind == "signal"))

        try:
            return self._tx(write)
        except IntegrityError as exc:  # a concurrent import stored the same item first
            raise StingcalError(f"import of {folder} collided with another writer; run it again: {exc.orig}") from exc

    def _import_bench(self, s: Session, rig: Rig, bench: list, hashes: dict, progress: Callable | None
                      ) -> tuple[list[str], list[str]]:
        added, skipped = [], []
        for b in bench:
            h = hashes[id(b)]
            if s.execute(select(BenchSessionRow.id).where(BenchSessionRow.content_hash == h)).first():
                skipped.append(b.header.session_id)
                continue
            if s.execute(select(BenchSessionRow.id).where(BenchSessionRow.session_id == b.header.session_id)).first():
                raise InputDataError(Problem(str(b.source), "field session_id",
                                             f"session {b.header.session_id!r} is already stored with other "
                                             "content: a changed session needs a new session_id"))
            s.add(BenchSessionRow(session_id=b.header.session_id, rig_pk=rig.id, kind=b.header.kind,
                                  started_at=b.header.started_at, operator=b.header.operator,
                                  notes=b.header.notes, points=_points_json(b.columns), content_hash=h,
                                  source_path=str(Path(b.source).resolve()), imported_at=utcnow()))
            self._log(s, "import", "bench_session", b.header.session_id, sha256=h, source=str(b.source))
            added.append(b.header.session_id)
            if progress:
                progress(b.header.session_id)
        return added, skipped

    def _import_runs(self, s: Session, rig: Rig, items: list, seen: set[str], radded: list[str],
                     rskipped: list[str], progress: Callable | None) -> None:
        """Insert a chunk of runs with their raw records (multi-row inserts); skip what is stored."""
        if not items:
            return
        hashes = [sm.record_hash for sm, _ in items]
        known_hashes = self._existing_values(s, RunRow.record_hash, hashes) | seen
        known_ids = self._existing_values(s, RunRow.run_id, [sm.header.run_id for sm, _ in items])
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
                raise InputDataError(Problem(str(sm.source), "field run_id",
                                             f"run {rid!r} is already stored with another record"))
            seen.add(h)
            known_hashes.add(h)
            rows.append(dict(run_id=rid, rig_pk=rig.id, technique=sm.header.technique,
                             condition=sm.header.condition, recorded_at=sm.header.recorded_at,
                             header=sm.header_json if sm.header_json is not None else _jsonable(sm.header),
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
    def _existing_values(s: Session, column: Any, values: list[str]) -> set[str]:
        """Which of ``values`` are already stored in ``column`` (one query per 500)."""
        found: set[str] = set()
        for i in range(0, len(values), 500):
            found.update(s.execute(select(column).where(column.in_(values[i:i + 500]))).scalars())
        return found

    def _rig(self, s: Session, camp: Any) -> Rig:
        rig = camp.rig
        h = content_hash(rig)
        row = s.execute(select(Rig).where(Rig.rig_id == rig.rig_id)).scalar_one_or_none()
        if row is not None:
            if row.content_hash != h:
                raise InputDataError(Problem(str(camp.root / "rig.json"), "", f"rig {rig.rig_id!r} is stored with "
                                             "different content: a changed rig needs a new rig_id"))
            return row
        row = Rig(rig_id=rig.rig_id, plane=rig.plane, description=rig.description, model=_jsonable(rig.model),
                  sting_gage_instrumented=rig.sting_gage_instrumented, content_hash=h, imported_at=utcnow())
        s.add(row)
        s.flush()
        self._log(s, "import", "rig", rig.rig_id, sha256=h)
        return row

    # ------------------------------------------------------------------ loading stored inputs
    def _rig_row(self, s: Session, rig_id: str) -> Rig:
        row = s.execute(select(Rig).where(Rig.rig_id == rig_id)).scalar_one_or_none()
        if row is None:
            raise RecordNotFound(f"no rig {rig_id!r} in the store: import its campaign first")
        return row

    def _run_row(self, s: Session, run_id: str) -> RunRow:
        row = s.execute(select(RunRow).where(RunRow.run_id == run_id)).scalar_one_or_none()
        if row is None:
            raise RecordNotFound(f"no run {run_id!r} in the store: import its campaign first")
        return row

    @staticmethod
    def _bench(row: BenchSessionRow) -> BenchSession:
        hdr = BenchHeader(session_id=row.session_id, rig_id=row.rig.rig_id, kind=row.kind, started_at=row.started_at,
                          operator=row.operator, notes=row.notes)
        return BenchSession(header=hdr, points={k: np.asarray(v) if v and not isinstance(v[0], str) else np.asarray(v, dtype=object) for k, v in row.points.items()}, source=Path(row.source_path))

    @staticmethod
    def _record(s: Session, row: RunRow) -> RunRecord:
        """A stored run's record: from the store's raw records (checked against its hash), else its file."""
        from ..batch import load_verified, record_from_store

        blob = s.get(RecordBlob, row.record_hash)
        if blob is not None:
            return record_from_store(row.header, row.record_hash, blob.data, blob.layout, row.source_path, row.run_id)
        return load_verified(row.source_path, row.run_id, row.record_hash)

    @staticmethod
    def _model(rig: Rig, run: RunRow) -> ModelInfo:
        return ModelInfo(**{**rig.model, **run.header.get("model_overrides", {})})

    # ------------------------------------------------------------------ versions
    def _latest(self, s: Session, cls: type, rig: Rig) -> Any:
        return s.execute(select(cls).where(cls.rig_pk == rig.id).order_by(cls.id.desc()).limit(1)).scalar()

    def _existing(self, s: Session, cls: type, rig: Rig, h: str) -> Any:
        """A version of the rig with content hash ``h`` (an amendment made twice is made once)."""
        return s.execute(select(cls).where(cls.rig_pk == rig.id, cls.content_hash == h)
                         .order_by(cls.id).limit(1)).scalar()

    def fit_bench(self, rig_id: str, session_ids: list[str] | None = None, effective_from: datetime | None = None,
                  models: dict | None = None, terms: tuple[str, ...] | None = None,
                  provenance: dict | None = None, supersedes: str | None = None,
                  reuse: bool = False) -> tuple[str, CalibrationSet]:
        """Fit the rig's bench sessions (all, or ``session_ids``) into a new draft calibration version.

        Parameters
        ----------
        terms : the bench terms it includes (default: the calibration's defaults, the load-dependent stiffness)
        provenance : what made it (default ``{"kind": "fit"}``; an amendment names its diagnosis)
        supersedes : the version it supersedes (default: the rig's newest calibration)
        reuse : return an existing version with the same content (constants, covariance, terms) instead of
            storing a second one (amendments: amending twice adds nothing the second time)
        """
        def work(s: Session) -> tuple[str, CalibrationSet]:
            rig = self._rig_row(s, rig_id)
            q = select(BenchSessionRow).where(BenchSessionRow.rig_pk == rig.id)
            if session_ids:
                q = q.where(BenchSessionRow.session_id.in_(session_ids))
            rows = s.execute(q.order_by(BenchSessionRow.started_at)).scalars().all()
            if session_ids and len(rows) != len(set(session_ids)):
                missing = set(session_ids) - {r.session_id for r in rows}
                raise RecordNotFound(f"bench sessions not in the store for rig {rig_id}: {', '.join(sorted(missing))}")
            if not rows:
                raise RecordNotFound(f"no bench sessions stored for rig {rig_id}")
            from ..calibration import calibrate

            cs = calibrate([self._bench(r) for r in rows], models, terms)
            d = cs.to_dict()
            h = content_hash({"values": cs.values, "names": cs.names, "cov": cs.cov, "terms": list(cs.terms)})
            if reuse:
                old = self._existing(s, CalibrationVersion, rig, h)
                if old is not None:
                    return old.label, cs
            prev = self._version(s, supersedes) if supersedes else self._latest(s, CalibrationVersion, rig)
            v = CalibrationVersion(
                rig_pk=rig.id, constants=d["constants"], covariance=d["covariance"],
                diagnostics={"fits": d["fits"], "reciprocity": d["reciprocity"], "warnings": d["warnings"]},
                fit_model={k: [[r, list(t)] for r, t in regs] for k, regs in cs.models.items()},
                terms=_jsonable(d["terms"]), provenance=_jsonable(provenance or {"kind": "fit"}),
                content_hash=h, software_version=__version__, created_at=utcnow(),
                effective_from=effective_from or min(r.started_at for r in rows), created_by=self.actor,
                supersedes_pk=prev.id if prev else None)
            self._add_version(s, v, [CalibrationSource(session_pk=r.id) for r in rows], "calibration",
                              sessions=[r.session_id for r in rows], warnings=list(cs.warnings),
                              terms=list(cs.terms), made_by=(provenance or {}).get("kind", "fit"))
            return v.label, cs

        return self._tx(work)

    def fit_tare(self, rig_id: str, calibration: str | None = None, run_ids: list[str] | None = None,
                 sting: str | None = None, effective_from: datetime | None = None,
                 terms: tuple[str, ...] | None = None, provenance: dict | None = None,
                 supersedes: str | None = None, reuse: bool = False,
                 given: dict[str, float] | None = None, given_cov: Any = None) -> tuple[str, TareFit]:
        """Fit a tare from the rig's vacuum and bench runs with a calibration version (default: the newest).

        ``terms``: the records terms it fits (default: :func:`stingcal.tare.default_tare_terms`);
        ``provenance``, ``supersedes`` and ``reuse`` as :meth:`fit_bench`; ``given``/``given_cov``: term
        parameters held at a diagnosis's estimates (:func:`stingcal.tare.fit_tare`).
        """
        from ..tare import default_sting_source, tare_from_records

        def work(s: Session) -> tuple[str, TareFit]:
            rig = self._rig_row(s, rig_id)
            cal = self._version(s, calibration) if calibration else self._latest(s, CalibrationVersion, rig)
            if cal is None:
                raise RecordNotFound(f"no calibration version for rig {rig_id}: run 'stingcal bench fit' first")
            q = select(RunRow).where(RunRow.rig_pk == rig.id, RunRow.condition.in_(("vacuum", "bench")))
            if run_ids:
                q = q.where(RunRow.run_id.in_(run_ids))
            rows = s.execute(q.order_by(RunRow.recorded_at)).scalars().all()
            if not rows:
                raise RecordNotFound(f"no vacuum or bench runs stored for rig {rig_id}")
            recs = [self._record(s, r) for r in rows]
            if sting is None:
                srcs = {default_sting_source(rig.sting_gage_instrumented, r) for r in recs}
                sting_src = "measured" if srcs == {"measured"} else "calculated"
            else:
                sting_src = sting
            tf = tare_from_records(recs, [self._model(rig, r) for r in rows], calibration_constants(cal),
                                   plane=rig.plane, sting=sting_src, terms=terms, given=given, given_cov=given_cov)
            d = tf.to_dict()
            h = content_hash({"names": tf.names, "values": tf.values, "cov": tf.cov, "terms": list(tf.terms),
                              "calibration": cal.content_hash})
            if reuse:
                old = self._existing(s, TareVersion, rig, h)
                if old is not None and old.calibration_pk == cal.id:
                    return old.label, tf
            prev = self._version(s, supersedes) if supersedes else self._latest(s, TareVersion, rig)
            v = TareVersion(
                rig_pk=rig.id, calibration_pk=cal.id,
                values={k: d[k] for k in ("omega_nf_rad_per_s", "I_y_slugft2", "M_thetadot_f_ftlbs_per_rad",
                                          "J_t_slugft2")},
                covariance={"names": list(tf.names), "matrix": tf.cov.tolist(),
                            "dof": {n: (v if math.isfinite(v) else None) for n, v in tf.param_dof.items()}},
                diagnostics={k: d[k] for k in ("one_I_y", "records", "rigid_sting", "warnings", "notes") if k in d},
                sting_source=tf.sting_source, terms=_jsonable(terms_json(tf.parameters(), tf.terms)),
                provenance=_jsonable(provenance or {"kind": "fit"}),
                content_hash=h, software_version=__version__, created_at=utcnow(),
                effective_from=effective_from or min(r.recorded_at for r in rows), created_by=self.actor,
                supersedes_pk=prev.id if prev else None)
            self._add_version(s, v, [TareSource(run_pk=r.id) for r in rows], "tare", calibration=cal.label,
                              runs=[r.run_id for r in rows], one_I_y=d["one_I_y"], terms=list(tf.terms),
                              made_by=(provenance or {}).get("kind", "fit"))
            return v.label, tf

        return self._tx(work)

    def _add_version(self, s: Session, v: CalibrationVersion | TareVersion, sources: list, kind: str,
                     **detail: Any) -> None:
        """Store a new version with its sources, its first state event (draft) and an audit entry."""
        s.add(v)
        s.flush()
        owner = {"calibration_pk": v.id} if kind == "calibration" else {"tare_pk": v.id}
        for src in sources:
            for key, value in owner.items():
                setattr(src, key, value)
            s.add(src)
        s.add(VersionState(**owner, state="draft", at=utcnow(), actor=self.actor, reason="fitted"))
        self._log(s, "fit", kind, v.label, sha256=v.content_hash, **detail)

    def _version(self, s: Session, label: str) -> CalibrationVersion | TareVersion:
        kind, num = _parse_label(label)
        cls = CalibrationVersion if kind == "CAL" else TareVersion
        row = s.get(cls, num)
        if row is None:
            raise RecordNotFound(f"no version {label} in the store")
        return row

    def _set_state(self, label: str, state: str, reason: str) -> str:
        def work(s: Session) -> str:
            v = self._version(s, label)
            now = _state(s, v)
            allowed = {"approved": ("draft",), "retired": ("draft", "approved")}[state]
            if now not in allowed:
                raise StingcalError(f"{label} is {now}: it cannot become {state}")
            kw = {"calibration_pk": v.id} if isinstance(v, CalibrationVersion) else {"tare_pk": v.id}
            s.add(VersionState(**kw, state=state, at=utcnow(), actor=self.actor, reason=reason))
            self._log(s, state.removesuffix("d") if state == "approved" else "retire", "version", label, reason=reason)
            return state

        return self._tx(work)

    def approve(self, label: str, reason: str = "") -> str:
        """Approve a draft version (appends a state event; the version itself never changes)."""
        return self._set_state(label, "approved", reason)

    def retire(self, label: str, reason: str = "") -> str:
        """Retire a version: lookups stop choosing it."""
        return self._set_state(label, "retired", reason)

    # ------------------------------------------------------------------ constants from versions
    def constants(self, calibration: str, tare: str | None = None) -> Constants:
        """The constants of a calibration version (``I_y`` 0), or of a calibration and tare pair, with terms."""
        def work(s: Session) -> Constants:
            cal = self._version(s, calibration)
            if tare is None:
                return calibration_constants(cal)
            return constants_of(cal, self._version(s, tare))

        return self._tx(work)

    def version_info(self, label: str) -> dict[str, Any]:
        """A version's terms, sources, sting source, effective time and state (what an amendment refits)."""
        def work(s: Session) -> dict[str, Any]:
            v = self._version(s, label)
            out = {"version": v.label, "rig_id": v.rig.rig_id, "state": _state(s, v),
                   "effective_from": v.effective_from, "provenance": v.provenance or {"kind": "fit"}}
            if isinstance(v, CalibrationVersion):
                src = s.execute(select(BenchSessionRow.session_id).join(CalibrationSource)
                                .where(CalibrationSource.calibration_pk == v.id)).scalars().all()
                out.update(terms=calibration_terms(v), sessions=list(src))
            else:
                src = s.execute(select(RunRow.run_id).join(TareSource).where(TareSource.tare_pk == v.id)).scalars().all()
                out.update(terms=tare_terms(v), runs=list(src), sting_source=v.sting_source,
                           calibration=v.calibration.label, one_I_y=v.diagnostics.get("one_I_y"))
            return out

        return self._tx(work)

    # ------------------------------------------------------------------ lookup
    def lookup(self, run_id: str, calibration: str | None = None, tare: str | None = None) -> Lookup:
        """The calibration and tare versions for a run: pinned, or approved and in effect at its recorded time."""
        def work(s: Session) -> Lookup:
            run = self._run_row(s, run_id)
            return self._lookup(s, run, calibration, tare)

        return self._tx(work)

    def _lookup(self, s: Session, run: RunRow, calibration: str | None, tare: str | None,
                cache: dict | None = None) -> Lookup:
        t = run.recorded_at
        why: list[str] = [f"run {run.run_id} of rig {run.rig.rig_id} was recorded at {t.isoformat()}"]
        if calibration or tare:
            cal = self._version(s, calibration) if calibration else None
            tv = self._version(s, tare) if tare else None
            if tv is not None and cal is None:
                cal = tv.calibration
            if cal is not None and tv is None:
                tv = self._pick(s, TareVersion, run, why, cal.id, cache)
            why.append(f"pinned: {cal.label} and {tv.label} as asked, whatever their state or effective time")
            return Lookup(run.run_id, cal.label, tv.label, True, tuple(why))
        cal = self._pick(s, CalibrationVersion, run, why, None, cache)
        tv = self._pick(s, TareVersion, run, why, cal.id, cache)
        return Lookup(run.run_id, cal.label, tv.label, False, tuple(why))

    def _candidates(self, s: Session, cls: type, rig_pk: int, cal_pk: int | None, cache: dict | None) -> list:
        """The rig's versions of one kind (a tare: fitted with ``cal_pk``) by effective time, with their states.

        Versions are immutable and effective-dated: within one transaction the list may be cached."""
        key = (cls.__name__, rig_pk, cal_pk)
        if cache is not None and key in cache:
            return cache[key]
        q = select(cls).where(cls.rig_pk == rig_pk)
        if cal_pk is not None:
            q = q.where(TareVersion.calibration_pk == cal_pk)
        rows = [(v, _state(s, v)) for v in s.execute(q.order_by(cls.effective_from, cls.id)).scalars().all()]
        if cache is not None:
            cache[key] = rows
        return rows

    def _pick(self, s: Session, cls: type, run: RunRow, why: list[str], cal_pk: int | None = None,
              cache: dict | None = None) -> Any:
        kind = "calibration" if cls is CalibrationVersion else "tare"
        chosen = None
        for v, st in self._candidates(s, cls, run.rig_pk, cal_pk, cache):
            eff = v.effective_from.isoformat()
            if st != "approved":
                why.append(f"{v.label} not used: it is {st}")
            elif v.effective_from > run.recorded_at:
                why.append(f"{v.label} not used: effective from {eff}, after the run")
            else:
                chosen = v
        if chosen is None:
            hint = " fitted with the chosen calibration" if cal_pk is not None else ""
            raise RecordNotFound(f"no approved {kind} version{hint} in effect for run {run.run_id} at "
                                 f"{run.recorded_at.isoformat()}: " + "; ".join(why[1:]) +
                                 " (fit one and run 'stingcal approve')")
        why.append(f"{chosen.label} chosen: approved, effective from {chosen.effective_from.isoformat()}, "
                   f"the latest {kind} in effect at the run's time")
        return chosen

    # ------------------------------------------------------------------ reduction
    def reduce(self, run_id: str, calibration: str | None = None, tare: str | None = None,
               sting: str | None = None) -> tuple[Reduction, Lookup]:
        """Reduce one run with the versions in effect (or pinned) and store the result (errors raise)."""
        out = self.reduce_many([run_id], calibration, tare, sting, force=True)[0]
        return out.reduction, out.lookup

    def reduce_many(self, run_ids: list[str], calibration: str | None = None, tare: str | None = None,
                    sting: str | None = None, workers: int = 1, progress: Callable[[str], None] | None = None,
                    batch: int = 100, prepared: dict[str, Any] | None = None, force: bool = True,
                    keep_going: bool = False) -> list[Reduced]:
        """Reduce runs with the versions in effect at each one's time (or pinned ones) and store the results.

        The lookups are made in one transaction (version lists cached: they are immutable and
        effective-dated); records are read (from the store's raw records, else their files) and
        reduced in ``workers`` processes; the results are written by this process, ``batch`` runs
        per transaction, in ``run_ids`` order: a killed run leaves whole batches only.

        Parameters
        ----------
        prepared : run id -> :class:`~stingcal.batch.RecordSummary` with its demodulation, made from
            the very bytes whose hash the store holds (``process``: the import's read); such a run is
            reduced from it without reading its record again
        force : reduce every run; when False, a run whose latest reduction used the same versions
            (hence the same terms), the same sting source and this software version is skipped
            (its stored result is returned): a killed ``reduce --all`` resumes where it stopped
        keep_going : a run that cannot be reduced (no version in effect, a signal problem, a fit that
            fails) is stored as failed with its reason and the others go on; when False the first
            such error is raised (the runs before it stay stored)

        Returns
        -------
        list of :class:`Reduced`, in ``run_ids`` order
        """
        from ..batch import ReduceTask, run_reductions

        def plan(s: Session) -> tuple[list, dict, dict, dict, dict]:
            cache: dict = {}
            rows = self._run_rows(s, run_ids)
            tasks, lookups, constants, pairs, done = [], {}, {}, {}, {}
            latest = {} if force else self._latest_reductions(s, [r.id for r in rows.values()])
            for rid in run_ids:
                run = rows[rid]
                try:
                    lk = self._lookup(s, run, calibration, tare, cache)
                except RecordNotFound as exc:
                    if not keep_going:
                        raise
                    done[rid] = Reduced(rid, None, None, {}, "failed", str(exc), run.id)
                    continue
                pair = (lk.calibration, lk.tare)
                if pair not in pairs:
                    cal, tv = self._version(s, lk.calibration), self._version(s, lk.tare)
                    pairs[pair] = (cal.id, tv.id, self._version_warnings(s, cal, tv))
                    constants[pair] = constants_of(cal, tv)
                lookups[rid] = (lk, run.id)
                old = latest.get(run.id)
                if old is not None and (old.calibration_pk, old.tare_pk) == pairs[pair][:2] and \
                        old.software_version == __version__ and (sting is None or old.sting_source == sting):
                    done[rid] = Reduced(rid, None, replace(lk, version_warnings=tuple(pairs[pair][2])),
                                        old.results, "skipped", "already reduced with these versions", run.id)
                    continue
                rig = run.rig
                pre = (prepared or {}).get(rid)
                use = pre is not None and pre.record_hash == run.record_hash
                tasks.append(ReduceTask(rid, run.source_path, run.record_hash, self._model(rig, run), rig.plane,
                                        pair, sting, rig.sting_gage_instrumented,
                                        pre.header if use and pre.demodulated is not None else None,
                                        pre.demodulated if use else None, run.header,
                                        tuple(pre.signal) if use else ()))
            return tasks, lookups, constants, pairs, done

        tasks, lookups, constants, pairs, done = self._tx(plan)
        results: dict[str, Reduced] = dict(done)
        pending: list[Any] = []

        def flush() -> None:
            if not pending:
                return
            now, items = utcnow(), list(pending)
            reductions, failures, log = [], [], []
            for out in items:
                task = out.task
                lk, run_pk = lookups[task.run_id]
                cal_pk, tare_pk, _ = pairs[task.pair]
                if out.error is None:
                    reductions.append(dict(run_pk=run_pk, calibration_pk=cal_pk, tare_pk=tare_pk,
                                           sting_source=out.sting, results=out.results_json,
                                           lookup={"explanation": list(lk.explanation), "pinned": lk.pinned},
                                           software_version=__version__, created_at=now, created_by=self.actor))
                    log.append(dict(at=now, actor=self.actor, action="reduce", entity="run", entity_id=task.run_id,
                                    detail={"calibration": lk.calibration, "tare": lk.tare, "sting": out.sting,
                                            "record_sha256": task.record_hash}))
                else:
                    failures.append(dict(run_pk=run_pk, calibration_pk=cal_pk, tare_pk=tare_pk,
                                         reason=_reason(out.error), software_version=__version__, created_at=now,
                                         created_by=self.actor))
                    log.append(dict(at=now, actor=self.actor, action="reduce-failed", entity="run",
                                    entity_id=task.run_id, detail={"calibration": lk.calibration, "tare": lk.tare,
                                                                   "reason": _reason(out.error)}))

            def write(s: Session) -> None:  # one transaction per batch: a killed run leaves whole batches only
                if reductions:
                    s.execute(insert(ReductionRow), reductions)
                if failures:
                    s.execute(insert(ReductionFailure), failures)
                s.execute(insert(AuditEntry), log)

            self._tx(write)
            pending.clear()

        warnings = {pair: w for pair, (_, _, w) in pairs.items()}
        db_url = self.engine.url.render_as_string(hide_password=False)
        try:
            for out in run_reductions(tasks, constants, warnings, workers, db_url):
                if out.error is not None and not keep_going:
                    raise out.error
                pending.append(out)
                lk = replace(lookups[out.task.run_id][0], version_warnings=tuple(pairs[out.task.pair][2]))
                rid = out.task.run_id
                results[rid] = (Reduced(rid, out.reduction, lk, out.results_json, "reduced", "", 0)
                                if out.error is None else Reduced(rid, None, lk, {}, "failed", _reason(out.error), 0))
                if len(pending) >= batch:
                    flush()
                if progress:
                    progress(rid)
        finally:
            flush()
        if done and progress:
            for rid in done:
                progress(rid)
        failed_early = [r for r in done.values() if r.status == "failed"]
        if failed_early:
            def write_failed(s: Session) -> None:
                now = utcnow()
                s.execute(insert(ReductionFailure), [dict(run_pk=r.run_pk, calibration_pk=None, tare_pk=None,
                                                          reason=r.reason, software_version=__version__,
                                                          created_at=now, created_by=self.actor)
                                                     for r in failed_early])
                s.execute(insert(AuditEntry), [dict(at=now, actor=self.actor, action="reduce-failed", entity="run",
                                                    entity_id=r.run_id, detail={"reason": r.reason})
                                               for r in failed_early])

            self._tx(write_failed)
        return [results[rid] for rid in run_ids]

    def _latest_reductions(self, s: Session, run_pks: list[int]) -> dict[int, ReductionRow]:
        """Each run's newest stored reduction (one query per 500 runs)."""
        out: dict[int, ReductionRow] = {}
        for i in range(0, len(run_pks), 500):
            chunk = run_pks[i:i + 500]
            newest = (select(ReductionRow.run_pk, func.max(ReductionRow.id).label("id"))
                      .where(ReductionRow.run_pk.in_(chunk)).group_by(ReductionRow.run_pk).subquery())
            for row in s.execute(select(ReductionRow).join(newest, ReductionRow.id == newest.c.id)).scalars():
                out[row.run_pk] = row
        return out

    def _run_rows(self, s: Session, run_ids: list[str]) -> dict[str, RunRow]:
        """Stored runs by id, fetched in chunks; a missing one is :class:`RecordNotFound`."""
        out: dict[str, RunRow] = {}
        ids = list(dict.fromkeys(run_ids))
        for i in range(0, len(ids), 500):
            chunk = ids[i:i + 500]
            for row in s.execute(select(RunRow).where(RunRow.run_id.in_(chunk))).scalars():
                out[row.run_id] = row
        for rid in ids:
            if rid not in out:
                raise RecordNotFound(f"no run {rid!r} in the store: import its campaign first")
        return out

    def _version_warnings(self, s: Session, cal: CalibrationVersion, tv: TareVersion) -> list[str]:
        """What is known to be incomplete about a version pair: a failed one-I_y test, and what the latest
        diagnosis against the pair left (an unexplained residual, findings not applied)."""
        out = []
        one = (tv.diagnostics or {}).get("one_I_y") or {}
        if one and not one.get("consistent", True):
            out.append(f"{tv.label}: its vacuum/bench records are not consistent with one I_y (chi2 = "
                       f"{one.get('chi2', float('nan')):.3g} on {one.get('dof')} dof, p = {one.get('p_value', 0):.2g}): "
                       "the tare model leaves physics out; run 'stingcal diagnose' on the campaign")
        out += [f"{tv.label}: {w}" for w in (tv.diagnostics or {}).get("warnings", [])]
        d = s.execute(select(DiagnosisRow).where(DiagnosisRow.calibration_pk == cal.id, DiagnosisRow.tare_pk == tv.id)
                      .order_by(DiagnosisRow.id.desc()).limit(1)).scalar()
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

    # ------------------------------------------------------------------ diagnoses
    def record_diagnosis(self, rig_id: str, calibration: str | None, tare: str | None, baseline: list[str],
                         result: dict[str, Any]) -> dict[str, Any]:
        """Store a diagnosis made against a version pair; returns ``{"label", "sha256", "created_at", "new"}``.

        The content hash covers the versions, the baseline and the result (not the time): the same
        diagnosis of the same data is stored once and its first label returned.
        """
        def work(s: Session) -> dict[str, Any]:
            rig = self._rig_row(s, rig_id)
            cal = self._version(s, calibration) if calibration else None
            tv = self._version(s, tare) if tare else None
            body = _jsonable({"calibration": cal.content_hash if cal else None, "tare": tv.content_hash if tv else None,
                              "baseline": sorted(baseline), "result": result})
            h = content_hash(body)
            old = s.execute(select(DiagnosisRow).where(DiagnosisRow.content_hash == h)).scalar()
            if old is not None:
                return {"label": old.label, "sha256": h, "created_at": old.created_at.isoformat(), "new": False}
            row = DiagnosisRow(rig_pk=rig.id, calibration_pk=cal.id if cal else None, tare_pk=tv.id if tv else None,
                               baseline=sorted(baseline), result=body["result"], content_hash=h,
                               software_version=__version__, created_at=utcnow(), created_by=self.actor)
            s.add(row)
            s.flush()
            self._log(s, "diagnose", "diagnosis", row.label, sha256=h, calibration=calibration, tare=tare,
                      findings=[f.get("term") or f["effect"] for f in result.get("findings", [])],
                      unexplained=len(result.get("unexplained", [])))
            return {"label": row.label, "sha256": h, "created_at": row.created_at.isoformat(), "new": True}

        return self._tx(work)

    def versions_for_runs(self, run_ids: list[str]) -> dict[tuple[str, str], list[str]]:
        """The (calibration, tare) pair in effect for each run, grouped: ``{(cal, tare): [run ids]}``."""
        def work(s: Session) -> dict[tuple[str, str], list[str]]:
            out: dict[tuple[str, str], list[str]] = {}
            cache: dict = {}
            rows = self._run_rows(s, run_ids)
            for rid in run_ids:
                lk = self._lookup(s, rows[rid], None, None, cache)
                out.setdefault((lk.calibration, lk.tare), []).append(rid)
            return out

        return self._tx(work)

    def run_ids(self, rig_id: str | None = None) -> list[str]:
        def work(s: Session) -> list[str]:
            q = select(RunRow.run_id).order_by(RunRow.recorded_at, RunRow.run_id)
            if rig_id:
                q = q.join(Rig).where(Rig.rig_id == rig_id)
            return list(s.execute(q).scalars())

        return self._tx(work)

def _points_json(columns: dict[str, Any]) -> dict[str, list]:
    return {c: ([float(x) for x in v] if getattr(v, "dtype", None) is not None and v.dtype.kind in "fiub"
                else [str(x) for x in v]) for c, v in columns.items()}


def _jsonable(obj: Any) -> Any:
    """Plain JSON types for JSON columns (non-finite numbers stored as null)."""
    return to_plain(obj, nonfinite="null")
