"""What the store holds, listed and compared without the ORM: ``list versions``, ``list runs``, ``show
version``, ``show run`` and ``diff``, and the effective-dated lookup of the versions a run is reduced
with (:func:`lookup_versions`: the reductions use it too).

These commands compute nothing; they should answer as fast as a process can start.  They read the Core
tables of :mod:`stingcal.store.tables` through one read-only connection, so neither the ORM nor the
store's write paths are loaded (about 0.1 s of a 0.5 s command).  :class:`~stingcal.store.repository.Store`
is a :class:`Catalog`: the same methods answer the library's callers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Callable

from sqlalchemy import Connection, Engine, Row, func, select

from ..errors import InputDataError, Problem, RecordNotFound
from . import tables as t
from .tables import parse_label, version_label  # noqa: F401  (re-exported: the label format lives with the tables)
from .db import DEFAULT_DB, check_schema, make_engine
from .identity import RunKey, resolve_runs, run_label
from .versions import version_terms

__all__ = ["Catalog", "Lookup", "lookup_versions", "parse_label", "version_label", "version_state", "approvals"]


_TABLES = {"CAL": t.calibration_versions, "TARE": t.tare_versions}
_STATE_COLUMN = {"CAL": t.version_states.c.calibration_pk, "TARE": t.version_states.c.tare_pk}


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


def _states(c: Connection, kind: str, pk: int | None = None) -> dict[int, str]:
    """Each version's current state (or version ``pk``'s): its last state event; a version with none has
    no entry (it is ``draft``)."""
    col = _STATE_COLUMN[kind]
    rows = c.execute(select(col, t.version_states.c.state).where(col.is_not(None) if pk is None else col == pk)
                     .order_by(t.version_states.c.id))
    return {v: state for v, state in rows}


def approvals(c: Connection, kind: str, pk: int | None = None) -> dict[int, dict[str, Any]]:
    """Each approved version's approval (or version ``pk``'s): ``{"at", "by", "reason", "override"}``, the
    override's reason when it was approved over a failing check-load session (else None)."""
    col = _STATE_COLUMN[kind]
    vs = t.version_states
    q = select(col, vs.c.at, vs.c.actor, vs.c.reason).where(vs.c.state == "approved").order_by(vs.c.id)
    out: dict[int, dict[str, Any]] = {}
    for v, at, actor, reason in c.execute(q.where(col.is_not(None) if pk is None else col == pk)):
        out.setdefault(v, {"at": at.isoformat(), "by": actor, "reason": reason,
                           "override": reason.removeprefix(t.OVERRIDE_PREFIX)
                           if reason.startswith(t.OVERRIDE_PREFIX) else None})
    return out


def version_state(c: Connection, kind: str, pk: int) -> str:
    """The current state of version ``pk`` of ``kind`` (``CAL`` or ``TARE``): its last state event, ``draft``
    when it has none."""
    return _states(c, kind, pk).get(pk, "draft")


def _version_row(c: Connection, label: str) -> tuple[str, Row]:
    kind, num = parse_label(label)
    table = _TABLES[kind]
    row = c.execute(select(table).where(table.c.id == num)).first()
    if row is None:
        raise RecordNotFound(f"no version {label} in the store")
    return kind, row


def _candidates(c: Connection, kind: str, rig_pk: int, cal_pk: int | None, cache: dict | None
                ) -> list[tuple[Row, str]]:
    """The rig's versions of one kind (a tare: fitted with ``cal_pk``) by effective time, with their states.

    Versions are immutable and effective-dated: within one transaction the list may be cached."""
    key = (kind, rig_pk, cal_pk)
    if cache is not None and key in cache:
        return cache[key]
    table = _TABLES[kind]
    q = select(table).where(table.c.rig_pk == rig_pk)
    if cal_pk is not None:
        q = q.where(table.c.calibration_pk == cal_pk)
    states = _states(c, kind)
    rows = [(v, states.get(v.id, "draft")) for v in c.execute(q.order_by(table.c.effective_from, table.c.id))]
    if cache is not None:
        cache[key] = rows
    return rows


def _pick(c: Connection, kind: str, run_id: str, rig_pk: int, recorded_at: datetime, why: list[str],
          cal_pk: int | None = None, cache: dict | None = None) -> Row:
    name = "calibration" if kind == "CAL" else "tare"
    chosen = None
    for v, st in _candidates(c, kind, rig_pk, cal_pk, cache):
        label = version_label(kind, v.id)
        if st != "approved":
            why.append(f"{label} not used: it is {st}")
        elif v.effective_from > recorded_at:
            why.append(f"{label} not used: effective from {v.effective_from.isoformat()}, after the run")
        else:
            chosen = v
    if chosen is None:
        hint = " fitted with the chosen calibration" if cal_pk is not None else ""
        raise RecordNotFound(f"no approved {name} version{hint} in effect for run {run_id} at "
                             f"{recorded_at.isoformat()}: " + "; ".join(why[1:]) +
                             " (fit one and run 'stingcal approve')")
    why.append(f"{version_label(kind, chosen.id)} chosen: approved, effective from "
               f"{chosen.effective_from.isoformat()}, the latest {name} in effect at the run's time")
    return chosen


def lookup_versions(c: Connection, run_id: str, rig_pk: int, rig_id: str, recorded_at: datetime,
                    calibration: str | None = None, tare: str | None = None, cache: dict | None = None,
                    test_id: str = "") -> Lookup:
    """The calibration and tare versions for a run: pinned (``calibration``/``tare`` labels), or the latest
    approved ones in effect at its recorded time, with the reasons for each version used or passed over.

    ``cache``: a dict kept across the lookups of one transaction (the version lists are immutable);
    ``test_id``: the run's test entry, for the explanation."""
    label = run_label(run_id, test_id)
    why: list[str] = [f"run {label} of rig {rig_id} was recorded at {recorded_at.isoformat()}"]
    if calibration or tare:
        cal = _version_row(c, calibration) if calibration else None
        tv = _version_row(c, tare) if tare else None
        if tv is not None and cal is None:
            cal = ("CAL", c.execute(select(t.calibration_versions)
                                    .where(t.calibration_versions.c.id == tv[1].calibration_pk)).first())
        if cal is not None and tv is None:
            tv = ("TARE", _pick(c, "TARE", label, rig_pk, recorded_at, why, cal[1].id, cache))
        cal_label, tare_label = version_label(cal[0], cal[1].id), version_label(tv[0], tv[1].id)
        why.append(f"pinned: {cal_label} and {tare_label} as asked, whatever their state or effective time")
        return Lookup(run_id, cal_label, tare_label, True, tuple(why))
    cal_row = _pick(c, "CAL", label, rig_pk, recorded_at, why, None, cache)
    tv_row = _pick(c, "TARE", label, rig_pk, recorded_at, why, cal_row.id, cache)
    return Lookup(run_id, version_label("CAL", cal_row.id), version_label("TARE", tv_row.id), False, tuple(why))


def _runs_with_rig() -> Any:
    """Runs with their rig's id as ``rig_name``."""
    return select(t.runs, t.rigs.c.rig_id.label("rig_name")).join(t.rigs, t.runs.c.rig_pk == t.rigs.c.id)


class Catalog:
    """The store's read-only listings at a SQLite path or SQLAlchemy URL (or on ``engine``)."""

    def __init__(self, db: str | Path = DEFAULT_DB, engine: Engine | None = None):
        self.engine = engine or make_engine(db)

    def _read(self, fn: Callable[[Connection], Any]) -> Any:
        check_schema(self.engine)
        with self.engine.connect().execution_options(read_only=True) as c:
            try:
                return fn(c)
            finally:
                c.rollback()

    def list_versions(self) -> list[dict[str, Any]]:
        """Every calibration and tare version: state, effective time, terms, what made it."""
        def work(c: Connection) -> list[dict[str, Any]]:
            rig_ids = dict(c.execute(select(t.rigs.c.id, t.rigs.c.rig_id)).all())
            out = []
            for kind, table in _TABLES.items():
                states, approved = _states(c, kind), approvals(c, kind)
                for v in c.execute(select(table).order_by(table.c.id)):
                    prov = v.provenance or {"kind": "fit"}
                    out.append({"version": version_label(kind, v.id), "rig_id": rig_ids[v.rig_pk],
                                "state": states.get(v.id, "draft"), "approval": approved.get(v.id),
                                "effective_from": v.effective_from.isoformat(), "created_at": v.created_at.isoformat(),
                                "created_by": v.created_by, "sha256": v.content_hash,
                                "supersedes": version_label(kind, v.supersedes_pk),
                                "terms": [term["term"] for term in version_terms(v)],
                                "made_by": prov.get("kind", "fit") + (f" from {prov['diagnosis']['label']}"
                                                                      if prov.get("diagnosis") else ""),
                                **({"calibration": version_label("CAL", v.calibration_pk)} if kind == "TARE" else {})})
            return out

        return self._read(work)

    def list_runs(self) -> list[dict[str, Any]]:
        """Every stored run, by its time, with how often it was reduced."""
        def work(c: Connection) -> list[dict[str, Any]]:
            red = t.reductions
            n_red = dict(c.execute(select(red.c.run_pk, func.count()).group_by(red.c.run_pk)).all())
            return [{"run_id": r.run_id, "rig_id": r.rig_name, "test_id": r.test_id, "technique": r.technique,
                     "condition": r.condition,
                     "recorded_at": r.recorded_at.isoformat(), "duration_s": r.duration_s,
                     "reductions": n_red.get(r.id, 0), "sha256": r.record_hash}
                    for r in c.execute(_runs_with_rig().order_by(t.runs.c.recorded_at, t.runs.c.id))]

        return self._read(work)

    def show_run(self, run_id: str | RunKey, rig_id: str | None = None, test_id: str | None = None
                 ) -> dict[str, Any]:
        """A run, its record hash, the versions it would use and why, and its latest stored reduction.

        ``rig_id``/``test_id`` say which run the id names when it alone is ambiguous (``test_id`` ``""``:
        the run of no test entry); :func:`~stingcal.store.identity.resolve_runs` raises otherwise."""
        def work(c: Connection) -> dict[str, Any]:
            run = resolve_runs(c, [run_id], rig_id, test_id)[0]
            try:
                lk = lookup_versions(c, run.run_id, run.rig_pk, run.rig_name, run.recorded_at, test_id=run.test_id)
                lookup = {"calibration": lk.calibration, "tare": lk.tare, "explanation": list(lk.explanation)}
            except RecordNotFound as exc:
                lookup = {"calibration": None, "tare": None, "explanation": [str(exc)]}
            red = t.reductions
            last = c.execute(select(red).where(red.c.run_pk == run.id).order_by(red.c.id.desc()).limit(1)).first()
            return {"run_id": run.run_id, "rig_id": run.rig_name, "test_id": run.test_id,
                    "technique": run.technique, "condition": run.condition, "recorded_at": run.recorded_at.isoformat(),
                    "record_sha256": run.record_hash, "source_path": run.source_path, "duration_s": run.duration_s,
                    "lookup": lookup,
                    "latest_reduction": None if last is None else {
                        "calibration": version_label("CAL", last.calibration_pk),
                        "tare": version_label("TARE", last.tare_pk),
                        "created_at": last.created_at.isoformat(), "results": last.results}}

        return self._read(work)

    def run_keys(self, rig_id: str | None = None, test_id: str | None = None) -> list[RunKey]:
        """Every stored run's identity (of one rig, one test entry), by recorded time: what ``reduce --all``
        hands :meth:`~stingcal.store.repository.Store.reduce_many` (ids alone may name several runs)."""
        def work(c: Connection) -> list[RunKey]:
            q = _runs_with_rig().order_by(t.runs.c.recorded_at, t.runs.c.run_id, t.runs.c.id)
            if rig_id is not None:
                q = q.where(t.rigs.c.rig_id == rig_id)
            if test_id is not None:
                q = q.where(t.runs.c.test_id == test_id)
            return [RunKey(r.run_id, r.rig_name, r.test_id) for r in c.execute(q)]

        return self._read(work)

    def diff(self, a: str, b: str) -> dict[str, Any]:
        """Two calibration (or two tare) versions side by side: each constant's change (relative and in
        standard errors), the terms added, removed or changed, and what made each version."""
        def work(c: Connection) -> dict[str, Any]:
            (ka, va), (kb, vb) = _version_row(c, a), _version_row(c, b)
            if ka != kb:
                raise InputDataError(Problem("diff", f"{a} {b}", "compare two calibrations or two tares"))
            ca, cb = (va.constants, vb.constants) if ka == "CAL" else (va.values, vb.values)
            return {"constants": _constant_changes(ca, cb, a, b),
                    "terms": _term_changes(version_terms(va), version_terms(vb), a, b),
                    "made_by": {a: va.provenance or {"kind": "fit"}, b: vb.provenance or {"kind": "fit"}}}

        return self._read(work)


def _constant_changes(ca: dict, cb: dict, a: str, b: str) -> list[dict[str, Any]]:
    rows = []
    for n in sorted(set(ca) | set(cb)):
        x, y = ca.get(n), cb.get(n)
        if not isinstance(x, dict) or not isinstance(y, dict):
            rows.append({"constant": n, a: x and x["value"] if isinstance(x, dict) else None,
                         b: y and y["value"] if isinstance(y, dict) else None, "change": None,
                         "relative": None, "sigmas": None})
            continue
        dv = y["value"] - x["value"]
        se = math.hypot(x["stderr"], y["stderr"])
        rows.append({"constant": n, a: x["value"], b: y["value"], "change": dv,
                     "relative": dv / x["value"] if x["value"] else None, "sigmas": dv / se if se else None})
    return rows


def _term_changes(terms_a: list[dict], terms_b: list[dict], a: str, b: str) -> list[dict[str, Any]]:
    ta = {term["term"]: term["parameters"] for term in terms_a}
    tb = {term["term"]: term["parameters"] for term in terms_b}
    out = []
    for ref in sorted(set(ta) | set(tb)):
        if ref not in ta or ref not in tb:
            out.append({"term": ref, "change": "added" if ref in tb else "removed",
                        "parameters": tb.get(ref) or ta.get(ref)})
            continue
        pars = {}
        for n in sorted(set(ta[ref]) | set(tb[ref])):
            x, y = ta[ref].get(n), tb[ref].get(n)
            if x and y:
                se = math.hypot(x.get("stderr", 0.0), y.get("stderr", 0.0))
                pars[n] = {a: x["value"], b: y["value"], "sigmas": (y["value"] - x["value"]) / se if se else None}
            else:
                pars[n] = {a: x and x["value"], b: y and y["value"], "sigmas": None}
        changed = any(p[a] != p[b] for p in pars.values())
        out.append({"term": ref, "change": "changed" if changed else "same", "parameters": pars})
    return out
