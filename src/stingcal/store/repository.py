"""Operations on the versioned store: import, fit, approve, look up, reduce, audit.

Every operation is one transaction: it writes everything or nothing.  Inputs are
validated before the first write (a bad file in a campaign leaves the database
exactly as it was).  Versions are never changed in place; approving or retiring
appends a state event, a new fit appends a new version that supersedes the last.
"""

from __future__ import annotations

import getpass
import math
from dataclasses import dataclass, replace
from datetime import datetime
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd
from sqlalchemy import Engine, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from .. import __version__
from ..calibration import DEFAULT_MODELS, CalibrationSet, calibrate
from ..errors import InputDataError, Problem, RecordNotFound, StingcalError
from ..formats import BenchHeader, BenchSession, Campaign, ModelInfo, RunRecord, load_campaign, read_run
from ..hashing import content_hash, record_hash, session_hash, to_plain
from ..reduction import CONSTANT_FIELDS, Constants, Reduction, reduce_record
from ..tare import TareFit, default_sting_source, tare_from_records
from .db import DEFAULT_DB, current_revision, head_revision, make_engine, retry_locked, session_scope, upgrade
from .schema import (AuditEntry, BenchSessionRow, CalibrationSource, CalibrationVersion, ReductionRow, Rig,
                     RunRow, TareSource, TareVersion, VersionState, utcnow)

__all__ = ["Store", "ImportReport", "Lookup"]


@dataclass(frozen=True)
class ImportReport:
    """What an import wrote and what it found already stored (by content hash)."""

    rig_id: str
    sessions_added: tuple[str, ...]
    sessions_skipped: tuple[str, ...]
    runs_added: tuple[str, ...]
    runs_skipped: tuple[str, ...]


@dataclass(frozen=True)
class Lookup:
    """The versions a run is reduced with, and why (``explanation`` lines a person reads)."""

    run_id: str
    calibration: str
    tare: str
    pinned: bool
    explanation: tuple[str, ...]


def _state(session: Session, version: CalibrationVersion | TareVersion) -> str:
    col = VersionState.calibration_pk if isinstance(version, CalibrationVersion) else VersionState.tare_pk
    last = session.execute(select(VersionState.state).where(col == version.id)
                           .order_by(VersionState.id.desc()).limit(1)).scalar()
    return last or "draft"


def _parse_label(label: str) -> tuple[str, int]:
    kind, _, num = label.partition("-")
    if kind not in ("CAL", "TARE") or not num.isdigit():
        raise InputDataError(Problem("version", label, "expected a version label such as CAL-0001 or TARE-0002"))
    return kind, int(num)


class Store:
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
        cur, head = current_revision(self.engine), head_revision()
        if cur != head:
            raise StingcalError(f"database schema is at revision {cur or 'none'}, this stingcal needs {head}: "
                                "run 'stingcal db upgrade' (or 'stingcal init' for a new database)")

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
    def import_campaign(self, folder: str | Path, progress: Callable[[str], None] | None = None) -> ImportReport:
        """Import a campaign folder: rig, bench sessions and runs, skipping what is already stored.

        The whole folder is validated first; nothing is written when any file has a problem.
        """
        camp = load_campaign(folder)
        if camp.rig is None:
            raise InputDataError(Problem(str(Path(folder) / "rig.json"), "", "missing: nothing to import into"))
        hashes = {id(s): session_hash(s) for s in camp.bench}
        rhashes = {id(r): record_hash(r) for r in camp.runs}

        def write(s: Session) -> ImportReport:
            rig = self._rig(s, camp)
            added, skipped, radded, rskipped = [], [], [], []
            for b in camp.bench:
                h = hashes[id(b)]
                if s.execute(select(BenchSessionRow.id).where(BenchSessionRow.content_hash == h)).first():
                    skipped.append(b.header.session_id)
                    continue
                if s.execute(select(BenchSessionRow.id).where(
                        BenchSessionRow.session_id == b.header.session_id)).first():
                    raise InputDataError(Problem(str(b.source), "field session_id",
                                                 f"session {b.header.session_id!r} is already stored with other "
                                                 "content: a changed session needs a new session_id"))
                s.add(BenchSessionRow(session_id=b.header.session_id, rig_pk=rig.id, kind=b.header.kind,
                                      started_at=b.header.started_at, operator=b.header.operator,
                                      notes=b.header.notes, points=_points_json(b.points), content_hash=h,
                                      source_path=str(Path(b.source).resolve()), imported_at=utcnow()))
                self._log(s, "import", "bench_session", b.header.session_id, sha256=h, source=str(b.source))
                added.append(b.header.session_id)
                if progress:
                    progress(b.header.session_id)
            for r in camp.runs:
                h = rhashes[id(r)]
                if s.execute(select(RunRow.id).where(RunRow.record_hash == h)).first():
                    rskipped.append(r.header.run_id)
                    continue
                if s.execute(select(RunRow.id).where(RunRow.run_id == r.header.run_id)).first():
                    raise InputDataError(Problem(str(r.source), "field run_id",
                                                 f"run {r.header.run_id!r} is already stored with another record"))
                hdr = _jsonable(r.header)
                s.add(RunRow(run_id=r.header.run_id, rig_pk=rig.id, technique=r.header.technique,
                             condition=r.header.condition, recorded_at=r.header.recorded_at, header=hdr,
                             n_samples=len(r.t_s), record_hash=h, source_path=str(Path(r.source).resolve()),
                             imported_at=utcnow(), duration_s=float(r.t_s[-1] - r.t_s[0])))
                self._log(s, "import", "run", r.header.run_id, sha256=h, source=str(r.source))
                radded.append(r.header.run_id)
                if progress:
                    progress(r.header.run_id)
                s.flush()
            return ImportReport(camp.rig.rig_id, tuple(added), tuple(skipped), tuple(radded), tuple(rskipped))

        try:
            return self._tx(write)
        except IntegrityError as exc:  # a concurrent import stored the same item first
            raise StingcalError(f"import of {folder} collided with another writer; run it again: {exc.orig}") from exc

    def _rig(self, s: Session, camp: Campaign) -> Rig:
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
        return BenchSession(header=hdr, points=pd.DataFrame(row.points), source=Path(row.source_path))

    @staticmethod
    def _record(row: RunRow) -> RunRecord:
        try:
            rec = read_run(row.source_path)
        except InputDataError as exc:
            raise InputDataError(f"run {row.run_id}: its record file cannot be read any more: {exc}") from exc
        h = record_hash(rec)
        if h != row.record_hash:
            raise InputDataError(Problem(row.source_path, "", f"record changed since import (sha256 {h[:12]}..., "
                                         f"stored {row.record_hash[:12]}...): re-import it under a new run_id"))
        return rec

    @staticmethod
    def _model(rig: Rig, run: RunRow) -> ModelInfo:
        return ModelInfo(**{**rig.model, **run.header.get("model_overrides", {})})

    # ------------------------------------------------------------------ versions
    def _latest(self, s: Session, cls: type, rig: Rig) -> Any:
        return s.execute(select(cls).where(cls.rig_pk == rig.id).order_by(cls.id.desc()).limit(1)).scalar()

    def fit_bench(self, rig_id: str, session_ids: list[str] | None = None, effective_from: datetime | None = None,
                  models: dict | None = None) -> tuple[str, CalibrationSet]:
        """Fit the rig's bench sessions (all, or ``session_ids``) into a new draft calibration version."""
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
            cs = calibrate([self._bench(r) for r in rows], models)
            d = cs.to_dict()
            prev = self._latest(s, CalibrationVersion, rig)
            v = CalibrationVersion(
                rig_pk=rig.id, constants=d["constants"], covariance=d["covariance"],
                diagnostics={"fits": d["fits"], "reciprocity": d["reciprocity"], "warnings": d["warnings"]},
                fit_model={k: [[r, list(t)] for r, t in regs] for k, regs in (models or DEFAULT_MODELS).items()},
                content_hash=content_hash({"values": cs.values, "names": cs.names, "cov": cs.cov}),
                software_version=__version__, created_at=utcnow(),
                effective_from=effective_from or min(r.started_at for r in rows), created_by=self.actor,
                supersedes_pk=prev.id if prev else None)
            self._add_version(s, v, [CalibrationSource(session_pk=r.id) for r in rows], "calibration",
                              sessions=[r.session_id for r in rows], warnings=list(cs.warnings))
            return v.label, cs

        return self._tx(work)

    def fit_tare(self, rig_id: str, calibration: str | None = None, run_ids: list[str] | None = None,
                 sting: str | None = None, effective_from: datetime | None = None) -> tuple[str, TareFit]:
        """Fit a tare from the rig's vacuum and bench runs with a calibration version (default: the newest)."""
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
            recs = [self._record(r) for r in rows]
            if sting is None:
                srcs = {default_sting_source(rig.sting_gage_instrumented, r) for r in recs}
                sting_src = "measured" if srcs == {"measured"} else "calculated"
            else:
                sting_src = sting
            tf = tare_from_records(recs, [self._model(rig, r) for r in rows], self._cal_constants(cal),
                                   plane=rig.plane, sting=sting_src)
            d = tf.to_dict()
            prev = self._latest(s, TareVersion, rig)
            v = TareVersion(
                rig_pk=rig.id, calibration_pk=cal.id,
                values={k: d[k] for k in ("omega_nf_rad_per_s", "I_y_slugft2", "M_thetadot_f_ftlbs_per_rad",
                                          "J_t_slugft2")},
                covariance={"names": list(tf.names), "matrix": tf.cov.tolist()},
                diagnostics={k: d[k] for k in ("one_I_y", "records", "rigid_sting") if k in d},
                sting_source=tf.sting_source,
                content_hash=content_hash({"names": tf.names, "values": tf.values, "cov": tf.cov}),
                software_version=__version__, created_at=utcnow(),
                effective_from=effective_from or min(r.recorded_at for r in rows), created_by=self.actor,
                supersedes_pk=prev.id if prev else None)
            self._add_version(s, v, [TareSource(run_pk=r.id) for r in rows], "tare", calibration=cal.label,
                              runs=[r.run_id for r in rows], one_I_y=d["one_I_y"])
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
    @staticmethod
    def _cal_constants(cal: CalibrationVersion) -> Constants:
        names = tuple(cal.covariance["names"])
        keep = [n for n in names if n in CONSTANT_FIELDS]
        idx = [names.index(n) for n in keep]
        cov = np.array(cal.covariance["matrix"])[np.ix_(idx, idx)]
        vals = {n: cal.constants[n]["value"] for n in keep}
        return Constants(I_y=0.0, **vals, cov=cov, cov_names=tuple(keep))

    def _constants(self, cal: CalibrationVersion, tare: TareVersion) -> Constants:
        c = self._cal_constants(cal)
        if tare.calibration_pk != cal.id:
            raise StingcalError(f"{tare.label} was fitted with CAL-{tare.calibration_pk:04d}, not {cal.label}: "
                                "pin a matching pair or fit a tare with this calibration")
        v = tare.values
        extra = {"J_t": v["J_t_slugft2"]["value"]} if v.get("J_t_slugft2") else {}
        return replace(c, I_y=v["I_y_slugft2"]["value"], M_thetadot_f=v["M_thetadot_f_ftlbs_per_rad"]["value"],
                       **extra, cov=np.array(tare.covariance["matrix"]), cov_names=tuple(tare.covariance["names"]))

    # ------------------------------------------------------------------ lookup
    def lookup(self, run_id: str, calibration: str | None = None, tare: str | None = None) -> Lookup:
        """The calibration and tare versions for a run: pinned, or approved and in effect at its recorded time."""
        def work(s: Session) -> Lookup:
            run = self._run_row(s, run_id)
            return self._lookup(s, run, calibration, tare)

        return self._tx(work)

    def _lookup(self, s: Session, run: RunRow, calibration: str | None, tare: str | None) -> Lookup:
        t = run.recorded_at
        why: list[str] = [f"run {run.run_id} of rig {run.rig.rig_id} was recorded at {t.isoformat()}"]
        if calibration or tare:
            cal = self._version(s, calibration) if calibration else None
            tv = self._version(s, tare) if tare else None
            if tv is not None and cal is None:
                cal = tv.calibration
            if cal is not None and tv is None:
                tv = self._pick(s, TareVersion, run, why, extra=TareVersion.calibration_pk == cal.id)
            why.append(f"pinned: {cal.label} and {tv.label} as asked, whatever their state or effective time")
            return Lookup(run.run_id, cal.label, tv.label, True, tuple(why))
        cal = self._pick(s, CalibrationVersion, run, why)
        tv = self._pick(s, TareVersion, run, why, extra=TareVersion.calibration_pk == cal.id)
        return Lookup(run.run_id, cal.label, tv.label, False, tuple(why))

    def _pick(self, s: Session, cls: type, run: RunRow, why: list[str], extra: Any = None) -> Any:
        kind = "calibration" if cls is CalibrationVersion else "tare"
        q = select(cls).where(cls.rig_pk == run.rig_pk)
        if extra is not None:
            q = q.where(extra)
        rows = s.execute(q.order_by(cls.effective_from, cls.id)).scalars().all()
        chosen = None
        for v in rows:
            st = _state(s, v)
            eff = v.effective_from.isoformat()
            if st != "approved":
                why.append(f"{v.label} not used: it is {st}")
            elif v.effective_from > run.recorded_at:
                why.append(f"{v.label} not used: effective from {eff}, after the run")
            else:
                chosen = v
        if chosen is None:
            hint = " fitted with the chosen calibration" if extra is not None else ""
            raise RecordNotFound(f"no approved {kind} version{hint} in effect for run {run.run_id} at "
                                 f"{run.recorded_at.isoformat()}: " + "; ".join(why[1:]) +
                                 " (fit one and run 'stingcal approve')")
        why.append(f"{chosen.label} chosen: approved, effective from {chosen.effective_from.isoformat()}, "
                   f"the latest {kind} in effect at the run's time")
        return chosen

    # ------------------------------------------------------------------ reduction
    def reduce(self, run_id: str, calibration: str | None = None, tare: str | None = None,
               sting: str | None = None) -> tuple[Reduction, Lookup]:
        """Reduce one run with the versions in effect (or pinned) and store the result."""
        def work(s: Session) -> tuple[Reduction, Lookup]:
            run = self._run_row(s, run_id)
            lk = self._lookup(s, run, calibration, tare)
            cal, tv = self._version(s, lk.calibration), self._version(s, lk.tare)
            rec = self._record(run)
            rig = run.rig
            src = sting or default_sting_source(rig.sting_gage_instrumented, rec)
            red = reduce_record(rec, self._model(rig, run), self._constants(cal, tv), plane=rig.plane, sting=src)
            s.add(ReductionRow(run_pk=run.id, calibration_pk=cal.id, tare_pk=tv.id, sting_source=src,
                               results=_jsonable(red.to_dict()),
                               lookup={"explanation": list(lk.explanation), "pinned": lk.pinned},
                               software_version=__version__, created_at=utcnow(), created_by=self.actor))
            self._log(s, "reduce", "run", run_id, calibration=cal.label, tare=tv.label, sting=src,
                      record_sha256=run.record_hash)
            return red, lk

        return self._tx(work)

    def run_ids(self, rig_id: str | None = None) -> list[str]:
        def work(s: Session) -> list[str]:
            q = select(RunRow.run_id).order_by(RunRow.recorded_at, RunRow.run_id)
            if rig_id:
                q = q.join(Rig).where(Rig.rig_id == rig_id)
            return list(s.execute(q).scalars())

        return self._tx(work)

    # ------------------------------------------------------------------ reading
    def show_run(self, run_id: str) -> dict[str, Any]:
        """A run, its record hash, the versions it would use and why, and its latest stored reduction."""
        def work(s: Session) -> dict[str, Any]:
            run = self._run_row(s, run_id)
            try:
                lk = self._lookup(s, run, None, None)
                lookup = {"calibration": lk.calibration, "tare": lk.tare, "explanation": list(lk.explanation)}
            except RecordNotFound as exc:
                lookup = {"calibration": None, "tare": None, "explanation": [str(exc)]}
            last = s.execute(select(ReductionRow).where(ReductionRow.run_pk == run.id)
                             .order_by(ReductionRow.id.desc()).limit(1)).scalar()
            return {"run_id": run.run_id, "rig_id": run.rig.rig_id, "technique": run.technique,
                    "condition": run.condition, "recorded_at": run.recorded_at.isoformat(),
                    "record_sha256": run.record_hash, "source_path": run.source_path, "duration_s": run.duration_s,
                    "lookup": lookup,
                    "latest_reduction": None if last is None else {
                        "calibration": last.calibration.label, "tare": last.tare.label,
                        "created_at": last.created_at.isoformat(), "results": last.results}}

        return self._tx(work)

    def list_versions(self) -> list[dict[str, Any]]:
        def work(s: Session) -> list[dict[str, Any]]:
            out = []
            for cls in (CalibrationVersion, TareVersion):
                for v in s.execute(select(cls).order_by(cls.id)).scalars():
                    out.append({"version": v.label, "rig_id": v.rig.rig_id, "state": _state(s, v),
                                "effective_from": v.effective_from.isoformat(), "created_at": v.created_at.isoformat(),
                                "created_by": v.created_by, "sha256": v.content_hash,
                                "supersedes": None if v.supersedes_pk is None else
                                f"{'CAL' if cls is CalibrationVersion else 'TARE'}-{v.supersedes_pk:04d}",
                                **({"calibration": v.calibration.label} if cls is TareVersion else {})})
            return out

        return self._tx(work)

    def list_runs(self) -> list[dict[str, Any]]:
        def work(s: Session) -> list[dict[str, Any]]:
            n_red = dict(s.execute(select(ReductionRow.run_pk, func.count()).group_by(ReductionRow.run_pk)).all())
            return [{"run_id": r.run_id, "rig_id": r.rig.rig_id, "technique": r.technique, "condition": r.condition,
                     "recorded_at": r.recorded_at.isoformat(), "duration_s": r.duration_s,
                     "reductions": n_red.get(r.id, 0), "sha256": r.record_hash}
                    for r in s.execute(select(RunRow).order_by(RunRow.recorded_at)).scalars()]

        return self._tx(work)

    def diff(self, a: str, b: str) -> list[dict[str, Any]]:
        """Constants of two calibration (or two tare) versions side by side, the change in standard errors."""
        def work(s: Session) -> list[dict[str, Any]]:
            va, vb = self._version(s, a), self._version(s, b)
            if type(va) is not type(vb):
                raise InputDataError(Problem("diff", f"{a} {b}", "compare two calibrations or two tares"))
            ca = va.constants if isinstance(va, CalibrationVersion) else va.values
            cb = vb.constants if isinstance(vb, CalibrationVersion) else vb.values
            rows = []
            for n in sorted(set(ca) | set(cb)):
                x, y = ca.get(n), cb.get(n)
                if not x or not y:
                    rows.append({"constant": n, a: x and x["value"], b: y and y["value"], "change": None, "sigmas": None})
                    continue
                dv = y["value"] - x["value"]
                se = math.hypot(x["stderr"], y["stderr"])
                rows.append({"constant": n, a: x["value"], b: y["value"], "change": dv,
                             "relative": dv / x["value"] if x["value"] else None,
                             "sigmas": dv / se if se else None})
            return rows

        return self._tx(work)

    def audit_log(self, entity_id: str | None = None) -> list[dict[str, Any]]:
        def work(s: Session) -> list[dict[str, Any]]:
            q = select(AuditEntry).order_by(AuditEntry.id)
            if entity_id:
                q = q.where(AuditEntry.entity_id == entity_id)
            return [{"at": e.at.isoformat(), "actor": e.actor, "action": e.action, "entity": e.entity,
                     "entity_id": e.entity_id, "detail": e.detail} for e in s.execute(q).scalars()]

        return self._tx(work)

    def audit_data(self, run_id: str) -> dict[str, Any]:
        """Everything an audit report of a run needs: the run, the versions and their sources, the reduction."""
        def work(s: Session) -> dict[str, Any]:
            run = self._run_row(s, run_id)
            red = s.execute(select(ReductionRow).where(ReductionRow.run_pk == run.id)
                            .order_by(ReductionRow.id.desc()).limit(1)).scalar()
            if red is None:
                raise RecordNotFound(f"run {run_id} has not been reduced: run 'stingcal reduce {run_id}' first")
            cal, tv = red.calibration, red.tare
            cal_src = s.execute(select(BenchSessionRow).join(CalibrationSource)
                                .where(CalibrationSource.calibration_pk == cal.id)).scalars().all()
            tare_src = s.execute(select(RunRow).join(TareSource).where(TareSource.tare_pk == tv.id)).scalars().all()
            return {
                "run": {"run_id": run.run_id, "rig_id": run.rig.rig_id, "technique": run.technique,
                        "condition": run.condition, "recorded_at": run.recorded_at.isoformat(),
                        "record_sha256": run.record_hash, "source_path": run.source_path, "header": run.header},
                "calibration": {"version": cal.label, "state": _state(s, cal), "effective_from": cal.effective_from.isoformat(),
                                "created_at": cal.created_at.isoformat(), "created_by": cal.created_by,
                                "sha256": cal.content_hash, "software_version": cal.software_version,
                                "constants": cal.constants, "diagnostics": cal.diagnostics, "fit_model": cal.fit_model,
                                "sources": [{"session_id": b.session_id, "kind": b.kind, "sha256": b.content_hash,
                                             "source_path": b.source_path} for b in cal_src]},
                "tare": {"version": tv.label, "state": _state(s, tv), "effective_from": tv.effective_from.isoformat(),
                         "created_at": tv.created_at.isoformat(), "sha256": tv.content_hash,
                         "sting_source": tv.sting_source, "values": tv.values, "diagnostics": tv.diagnostics,
                         "sources": [{"run_id": r.run_id, "sha256": r.record_hash} for r in tare_src]},
                "reduction": {"created_at": red.created_at.isoformat(), "created_by": red.created_by,
                              "software_version": red.software_version, "sting_source": red.sting_source,
                              "results": red.results, "lookup": red.lookup},
                "bench_sessions": [self._bench(b) for b in cal_src],
                "record": self._record(run),
                "rig_model": run.rig.model,
            }

        return self._tx(work)


def _points_json(df: pd.DataFrame) -> dict[str, list]:
    return {c: ([float(x) for x in df[c]] if pd.api.types.is_numeric_dtype(df[c]) else [str(x) for x in df[c]])
            for c in df.columns}


def _jsonable(obj: Any) -> Any:
    """Plain JSON types for JSON columns (non-finite numbers stored as null)."""
    return to_plain(obj, nonfinite="null")
