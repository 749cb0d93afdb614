"""Operations on the versioned store: fit, approve, constants, diagnoses (with the mixins: import, reduce).

Every operation is one transaction: it writes everything or nothing.  Inputs are
validated before the first write (a bad file in a campaign leaves the database
exactly as it was).  Versions are never changed in place; approving or retiring
appends a state event, a new fit appends a new version that supersedes the last.
"""

from __future__ import annotations

import getpass
import math
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from .. import __version__
from ..errors import InputDataError, Problem, RecordNotFound, StingcalError
from ..formats import BenchHeader, BenchSession, ModelInfo, RigPolicy, RunRecord
from ..hashing import content_hash, jsonable
from .db import (DEFAULT_DB, HEAD_REVISION, check_schema, current_revision, make_engine, retry_locked,
                 session_scope, upgrade)
from .catalog import Catalog, parse_label
from .checks import CheckMixin, describe_failure, failed_checks, judged_by
from .evidence import EvidenceMixin
from .history import HistoryMixin
from .identity import RunKey, entry_text, resolve_runs
from .importing import ImportMixin, ImportReport
from .reducing import Lookup, Reduced, ReductionMixin
from .queries import StoreQueries, state_of
from .results import ResultsMixin
from .status import StatusMixin
from .schema import (AuditEntry, BenchSessionRow, CalibrationSource, CalibrationVersion, DiagnosisRow, RecordBlob,
                     Rig, RunRow, TareSource, TareVersion, VersionState, utcnow)
from .tables import OVERRIDE_PREFIX
from .versions import calibration_constants, calibration_terms, constants_of, tare_terms, terms_json

if TYPE_CHECKING:  # the fitting and reduction modules (and numpy) load when a command fits or reduces
    import numpy as np

    from ..calibration import CalibrationSet
    from ..constants import Constants
    from ..tare import TareFit

__all__ = ["Store", "ImportReport", "Lookup", "Reduced"]


_state = state_of


class Store(Catalog, ImportMixin, ReductionMixin, StoreQueries, EvidenceMixin, CheckMixin, StatusMixin, ResultsMixin,
            HistoryMixin):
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
        """Create or migrate the schema to the newest revision; returns it.  A store already there is left
        alone without loading Alembic (0.12 s of every ``process`` on an existing store)."""
        if current_revision(self.engine) != HEAD_REVISION:
            upgrade(self.engine)
        return HEAD_REVISION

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
                         detail=jsonable(detail)))

    # ------------------------------------------------------------------ loading stored inputs
    def _rig_row(self, s: Session, rig_id: str) -> Rig:
        row = s.execute(select(Rig).where(Rig.rig_id == rig_id)).scalar_one_or_none()
        if row is None:
            raise RecordNotFound(f"no rig {rig_id!r} in the store: import its campaign first")
        return row

    def _run_row(self, s: Session, run: str | RunKey, rig_id: str | None = None, test_id: str | None = None
                 ) -> RunRow:
        """The stored run ``run`` names (an id, with ``rig_id``/``test_id`` where it alone is ambiguous):
        :func:`~stingcal.store.identity.resolve_runs`."""
        return s.get(RunRow, resolve_runs(s.connection(), [run], rig_id, test_id)[0].id)

    @staticmethod
    def _bench(row: BenchSessionRow) -> BenchSession:
        hdr = BenchHeader(session_id=row.session_id, rig_id=row.rig.rig_id, kind=row.kind, started_at=row.started_at,
                          operator=row.operator, notes=row.notes, purpose=row.purpose)
        return BenchSession(header=hdr, points=_points_arrays(row.points), source=Path(row.source_path))

    @staticmethod
    def _record(s: Session, row: RunRow) -> RunRecord:
        """A stored run's record: from the store's raw records (checked against its hash), else its file."""
        # deferred for start-up time: numpy and the readers (opening the store needs neither)
        from .workers import stored_record

        blob = s.get(RecordBlob, row.record_hash)
        return stored_record(None if blob is None else (blob.data, blob.layout), row.header, row.record_hash,
                             row.source_path, row.run_id)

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
        return self._tx(lambda s: self._fit_bench_in(s, rig_id, session_ids, effective_from, models, terms,
                                                     provenance, supersedes, reuse))

    def _fit_bench_in(self, s: Session, rig_id: str, session_ids: list[str] | None, effective_from: datetime | None,
                      models: dict | None, terms: tuple[str, ...] | None, provenance: dict | None,
                      supersedes: str | None, reuse: bool) -> tuple[str, CalibrationSet]:
        """:meth:`fit_bench` inside the transaction ``s`` (the import's, when ``process`` fits the bench
        while the records are read)."""
        rig = self._rig_row(s, rig_id)
        rows = self._session_rows(s, rig, session_ids or None)
        checks = [r.session_id for r in rows if r.purpose == "check"]
        if session_ids and checks:
            raise InputDataError(Problem(f"store:{rig_id}", "sessions", f"{', '.join(checks)}: check-load "
                                         "sessions are predicted from a calibration, never fitted into one "
                                         "(stingcal bench check); leave them out"))
        rows = [r for r in rows if r.purpose != "check"]
        if session_ids and len(rows) != len(set(session_ids)):
            missing = set(session_ids) - {r.session_id for r in rows}
            raise RecordNotFound(f"bench sessions not in the store for rig {rig_id}: {', '.join(sorted(missing))}")
        if not rows:
            raise RecordNotFound(f"no bench sessions stored for rig {rig_id}")
        # deferred for start-up time: statsmodels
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
            diagnostics={"fits": d["fits"], "reciprocity": d["reciprocity"], "warnings": d["warnings"],
                         "t_stiffness_s": cs.t_stiffness_s},
            fit_model={k: [[r, list(t)] for r, t in regs] for k, regs in cs.models.items()},
            terms=jsonable(d["terms"]), provenance=jsonable(provenance or {"kind": "fit"}),
            content_hash=h, software_version=__version__, created_at=utcnow(),
            effective_from=effective_from or min(r.started_at for r in rows), created_by=self.actor,
            supersedes_pk=prev.id if prev else None)
        self._add_version(s, v, [CalibrationSource(session_pk=r.id) for r in rows], "calibration",
                          sessions=[r.session_id for r in rows], warnings=list(cs.warnings),
                          terms=list(cs.terms), made_by=(provenance or {}).get("kind", "fit"))
        return v.label, cs

    def fit_tare(self, rig_id: str, calibration: str | None = None, run_ids: list[str | RunKey] | None = None,
                 sting: str | None = None, effective_from: datetime | None = None,
                 terms: tuple[str, ...] | None = None, provenance: dict | None = None,
                 supersedes: str | None = None, reuse: bool = False,
                 given: dict[str, float] | None = None, given_cov: Any = None,
                 test_id: str | None = None) -> tuple[str, TareFit]:
        """Fit a tare from the rig's vacuum and bench runs with a calibration version (default: the newest).

        ``run_ids``: only these runs (ids of the rig, or :class:`~stingcal.store.identity.RunKey`); ``test_id``:
        only the runs of that test entry (``""``: of none; None: of any, where an id names one run).

        ``terms``: the records terms it fits (default: :func:`stingcal.tare.default_tare_terms`);
        ``provenance``, ``supersedes`` and ``reuse`` as :meth:`fit_bench`; ``given``/``given_cov``: term
        parameters held at a diagnosis's estimates (:func:`stingcal.tare.fit_tare`); ``test_id``: the runs are
        those of this test entry (run numbers may repeat across test entries).
        """
        # deferred for start-up time: scipy
        from ..tare import default_sting_source, tare_from_records

        def work(s: Session) -> tuple[str, TareFit]:
            rig = self._rig_row(s, rig_id)
            cal = self._version(s, calibration) if calibration else self._latest(s, CalibrationVersion, rig)
            if cal is None:
                raise RecordNotFound(f"no calibration version for rig {rig_id}: run 'stingcal bench fit' first")
            q = select(RunRow).where(RunRow.rig_pk == rig.id, RunRow.condition.in_(("vacuum", "bench")))
            if test_id is not None:
                q = q.where(RunRow.test_id == test_id)
            if run_ids:
                pks = [r.id for r in resolve_runs(s.connection(), run_ids, rig_id, test_id)]
                q = q.where(RunRow.id.in_(pks))
            rows = s.execute(q.order_by(RunRow.recorded_at, RunRow.id)).scalars().all()
            if not rows:
                where = "" if test_id is None else f", {entry_text(test_id)}"
                raise RecordNotFound(f"no vacuum or bench runs stored for rig {rig_id}{where}")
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
                sting_source=tf.sting_source, terms=jsonable(terms_json(tf.parameters(), tf.terms)),
                provenance=jsonable(provenance or {"kind": "fit"}),
                content_hash=h, software_version=__version__, created_at=utcnow(),
                effective_from=effective_from or min(r.recorded_at for r in rows), created_by=self.actor,
                supersedes_pk=prev.id if prev else None)
            self._add_version(s, v, [TareSource(run_pk=r.id) for r in rows], "tare", calibration=cal.label,
                              runs=[r.run_id for r in rows], one_I_y=d["one_I_y"], terms=list(tf.terms),
                              **({"test_ids": sorted({r.test_id for r in rows})}
                                 if any(r.test_id for r in rows) else {}),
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
        kind, num = parse_label(label)
        cls = CalibrationVersion if kind == "CAL" else TareVersion
        row = s.get(cls, num)
        if row is None:
            raise RecordNotFound(f"no version {label} in the store")
        return row

    def _set_state(self, label: str, state: str, reason: str, override: str | None = None) -> str:
        def work(s: Session) -> str:
            v = self._version(s, label)
            now = _state(s, v)
            allowed = {"approved": ("draft",), "retired": ("draft", "approved")}[state]
            if now not in allowed:
                raise StingcalError(f"{label} is {now}: it cannot become {state}")
            why, detail = reason, {}
            if state == "approved" and isinstance(v, CalibrationVersion):
                why, detail = self._judge_by_checks(s, v, reason, override)
            kw = {"calibration_pk": v.id} if isinstance(v, CalibrationVersion) else {"tare_pk": v.id}
            s.add(VersionState(**kw, state=state, at=utcnow(), actor=self.actor, reason=why))
            self._log(s, state.removesuffix("d") if state == "approved" else "retire", "version", label, reason=why,
                      **detail)
            return state

        return self._tx(work)

    def _check_for_approval(self, label: str) -> None:
        """Check calibration ``label`` against every check session it is to answer for and store the results
        (in a transaction of their own: a check is a fact whether or not the approval goes through)."""
        def work(s: Session) -> None:
            v = self._version(s, label)
            if not isinstance(v, CalibrationVersion) or _state(s, v) != "draft":
                return
            cache: dict = {}
            for row in judged_by(s, v):
                try:
                    self._check_against(s, row, v, cache)
                except StingcalError:  # a session it cannot predict ('stingcal bench check' says why) judges nothing
                    continue

        self._tx(work)

    def _judge_by_checks(self, s: Session, v: CalibrationVersion, reason: str, override: str | None
                         ) -> tuple[str, dict[str, Any]]:
        """Refuse ``v`` when a stored check against it fails, unless ``override`` says why; the approval's reason
        and its audit detail."""
        failed = failed_checks(s, v)
        if not failed:
            return (override or reason), {}
        named = "; ".join(describe_failure(r) for r in failed)
        if not override:
            raise StingcalError(f"{v.label} fails its check-load session(s) {named}: it is not approved. Recalibrate, "
                                f"or approve it anyway with --override \"REASON\" (recorded with the approval)")
        return (f"{OVERRIDE_PREFIX}{override} (approved over failing check-load session(s) {named})"
                + (f"; {reason}" if reason else ""),
                {"override": override, "failed_checks": [r.session.session_id for r in failed]})

    def approve(self, label: str, reason: str = "", override: str | None = None) -> str:
        """Approve a draft version (appends a state event; the version itself never changes).

        A calibration is first checked against the check-load sessions it answers for (those from its
        effective time until a later approved calibration's; the results are stored): one that fails is
        refused, naming the sessions and points, unless ``override`` gives the reason to approve it anyway,
        which the state event records (its reason begins ``override: ``) and every reduction with it shows.
        """
        self._check_for_approval(label)
        return self._set_state(label, "approved", reason, override)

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
                src = s.execute(select(RunRow.run_id, RunRow.test_id).join(TareSource)
                                .where(TareSource.tare_pk == v.id).order_by(RunRow.id)).all()
                out.update(terms=tare_terms(v), runs=[r for r, _ in src],
                           run_keys=[RunKey(r, v.rig.rig_id, test) for r, test in src], sting_source=v.sting_source,
                           calibration=v.calibration.label, one_I_y=v.diagnostics.get("one_I_y"))
            return out

        return self._tx(work)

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
            body = jsonable({"calibration": cal.content_hash if cal else None, "tare": tv.content_hash if tv else None,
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

    # ------------------------------------------------------------------ what a plan reads (stingcal.plan)
    def bench_sessions(self, rig_id: str, session_ids: list[str] | None = None) -> list[BenchSession]:
        """The rig's stored bench sessions (all, or ``session_ids``), by their start time."""
        return self._tx(lambda s: [self._bench(r) for r in self._session_rows(s, self._rig_row(s, rig_id),
                                                                              session_ids)])

    @staticmethod
    def _session_rows(s: Session, rig: Rig, session_ids: list[str] | None) -> list[BenchSessionRow]:
        """The rig's stored bench sessions (all, or those of ``session_ids``), by their start time."""
        q = select(BenchSessionRow).where(BenchSessionRow.rig_pk == rig.id)
        if session_ids is not None:
            q = q.where(BenchSessionRow.session_id.in_(session_ids))
        return list(s.execute(q.order_by(BenchSessionRow.started_at)).scalars())

    def rig_policy(self, rig_id: str) -> RigPolicy | None:
        """The rig's :class:`~stingcal.formats.RigPolicy` as its rig.json gave it (None: no policy)."""
        def work(s: Session) -> RigPolicy | None:
            p = self._rig_row(s, rig_id).policy
            return None if p is None else RigPolicy(**p)

        return self._tx(work)

    def run_record(self, run_id: str, rig_id: str | None = None, test_id: str | None = None
                   ) -> tuple[RunRecord, ModelInfo, str, bool]:
        """A stored run's record, its model, the rig's plane and whether its sting bridge is instrumented
        (``rig_id``/``test_id`` where the id alone is ambiguous)."""
        def work(s: Session) -> tuple[RunRecord, ModelInfo, str, bool]:
            row = self._run_row(s, run_id, rig_id, test_id)
            return self._record(s, row), self._model(row.rig, row), row.rig.plane, row.rig.sting_gage_instrumented

        return self._tx(work)

    def run_ids(self, rig_id: str | None = None, test_id: str | None = None) -> list[str]:
        """The stored runs' ids (of one rig, one test entry), by recorded time.  Two rigs or test entries may
        share an id: :meth:`run_keys` gives each run's identity."""
        def work(s: Session) -> list[str]:
            q = select(RunRow.run_id).order_by(RunRow.recorded_at, RunRow.run_id)
            if rig_id:
                q = q.join(Rig).where(Rig.rig_id == rig_id)
            if test_id is not None:
                q = q.where(RunRow.test_id == test_id)
            return list(s.execute(q).scalars())

        return self._tx(work)


def _points_arrays(points: dict[str, list]) -> dict[str, np.ndarray]:
    """A stored session's points as arrays (the inverse of the import's ``_points_json``): numbers as float64,
    the ``direction`` texts as objects."""
    # deferred for start-up time: numpy
    import numpy as np

    return {k: np.asarray(v) if v and not isinstance(v[0], str) else np.asarray(v, dtype=object)
            for k, v in points.items()}
