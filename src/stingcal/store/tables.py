"""The store's tables, in SQLAlchemy Core: the one description of its columns, keys and indexes.

The ORM classes of :mod:`stingcal.store.schema` are mapped onto these tables (SQLAlchemy's
"declarative with imperative table"); the commands that only read (``list``, ``show version``,
``diff``: :mod:`stingcal.store.catalog`) query them without loading the ORM.  The migrations build
exactly this schema (a test compares them with Alembic).

Every versioned or raw-input row is immutable: the database refuses UPDATE and DELETE on them
(triggers created by the migrations, on SQLite and PostgreSQL).  Times are stored as naive UTC and
returned as aware UTC (:class:`UTCDateTime`).
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

from sqlalchemy import (JSON, Boolean, CheckConstraint, Column, DateTime, Float, ForeignKey, Index, Integer,
                        LargeBinary, MetaData, String, Table, Text, TypeDecorator, UniqueConstraint)

from ..errors import InputDataError, Problem

__all__ = ["metadata", "UTCDateTime", "utcnow", "IMMUTABLE_TABLES", "rigs", "bench_sessions", "runs",
           "calibration_versions", "calibration_sources", "tare_versions", "tare_sources", "version_states",
           "reductions", "audit_log", "diagnoses", "records", "reduction_failures", "check_results", "OVERRIDE_PREFIX", "version_label", "parse_label"]

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

metadata = MetaData(naming_convention=NAMING)


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


class UTCDateTime(TypeDecorator):
    """Aware UTC datetimes, stored naive UTC (SQLite has no time zones)."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}: stingcal stores UTC-aware times only")
        return value.astimezone(timezone.utc).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        return None if value is None else value.replace(tzinfo=timezone.utc)


def _pk() -> Column:
    return Column("id", Integer, primary_key=True)


def _req(name: str, type_: Any, *args: Any, **kw: Any) -> Column:
    """A column that must hold a value."""
    return Column(name, type_, *args, nullable=False, **kw)


def _opt(name: str, type_: Any, *args: Any) -> Column:
    """A column that may be NULL."""
    return Column(name, type_, *args, nullable=True)


#: a rig as its rig.json describes it (one row per distinct content)
rigs = Table(
    "rigs", metadata, _pk(),
    _req("rig_id", String(64), unique=True), _req("plane", String(8)), _req("description", Text, default=""),
    _req("model", JSON), _req("sting_gage_instrumented", Boolean), _req("content_hash", String(64)),
    _req("imported_at", UTCDateTime),
    _opt("policy", JSON))  # what the laboratory requires of its calibrations (migration 0005; NULL: none)

#: a bench session with its raw points in base units; identified by (rig, session id) (migration 0005)
bench_sessions = Table(
    "bench_sessions", metadata, _pk(),
    _req("session_id", String(64), index=True), _req("rig_pk", Integer, ForeignKey("rigs.id")),
    _req("kind", String(32)), _req("started_at", UTCDateTime), _req("operator", String(64), default=""),
    _req("notes", Text, default=""), _req("points", JSON), _req("content_hash", String(64), unique=True),
    _req("source_path", Text), _req("imported_at", UTCDateTime),
    #: ``calibration`` (fitted) or ``check`` (a check-load session, predicted, never fitted) (migration 0005)
    _req("purpose", String(16), default="calibration", server_default="calibration"),
    UniqueConstraint("rig_pk", "session_id"),
    CheckConstraint("purpose IN ('calibration', 'check')", name="purpose"))

#: an oscillation record: its header, the hash of its data and where the file lives; identified by
#: (rig, test entry, run id) (migration 0005; the test entry is empty when the campaign named none)
runs = Table(
    "runs", metadata, _pk(),
    _req("run_id", String(64), index=True), _req("rig_pk", Integer, ForeignKey("rigs.id")),
    _req("technique", String(16)), _req("condition", String(16)), _req("recorded_at", UTCDateTime),
    _req("header", JSON), _req("n_samples", Integer), _req("record_hash", String(64), unique=True),
    _req("source_path", Text), _req("imported_at", UTCDateTime),
    _opt("duration_s", Float),  # added by migration 0002
    _req("test_id", String(64), default="", server_default=""),  # migration 0005
    UniqueConstraint("rig_pk", "test_id", "run_id"),
    Index("ix_runs_rig_pk_recorded_at", "rig_pk", "recorded_at"))


def _version_columns(own: str) -> list[Column]:
    """What a calibration and a tare version row both hold (``own``: the table, for ``supersedes_pk``)."""
    return [_req("content_hash", String(64)), _req("software_version", String(32)),
            _req("created_at", UTCDateTime), _req("effective_from", UTCDateTime), _req("created_by", String(64)),
            _opt("supersedes_pk", Integer, ForeignKey(f"{own}.id")),
            #: the model terms it includes with their parameters (migration 0003; NULL: the defaults)
            _opt("terms", JSON),
            #: what made it: ``{"kind": "fit"}`` or an amendment from a stored diagnosis (migration 0003)
            _opt("provenance", JSON)]


#: one immutable set of bench constants with covariance, diagnostics and fit model
#: a version's label is its kind and its row id: ``CAL-0001``, ``TARE-0002`` (one format, for every reader)
def version_label(kind: str, pk: int | None) -> str | None:
    """The label of calibration (``kind`` ``CAL``) or tare (``TARE``) version ``pk``."""
    return None if pk is None else f"{kind}-{pk:04d}"


def parse_label(label: str) -> tuple[str, int]:
    """``("CAL" | "TARE", number)`` of a version label such as ``CAL-0001``."""
    kind, _, num = label.partition("-")
    if kind not in ("CAL", "TARE") or not num.isdigit():
        raise InputDataError(Problem("version", label, "expected a version label such as CAL-0001 or TARE-0002"))
    return kind, int(num)


calibration_versions = Table(
    "calibration_versions", metadata, _pk(),
    _req("rig_pk", Integer, ForeignKey("rigs.id")), _req("constants", JSON), _req("covariance", JSON),
    _req("diagnostics", JSON), _req("fit_model", JSON), *_version_columns("calibration_versions"))

calibration_sources = Table(
    "calibration_sources", metadata,
    Column("calibration_pk", Integer, ForeignKey("calibration_versions.id"), primary_key=True),
    Column("session_pk", Integer, ForeignKey("bench_sessions.id"), primary_key=True))

#: one immutable tare: I_y, M_thetadot_f (and J_t) with covariance joint with its calibration
tare_versions = Table(
    "tare_versions", metadata, _pk(),
    _req("rig_pk", Integer, ForeignKey("rigs.id")),
    _req("calibration_pk", Integer, ForeignKey("calibration_versions.id")),
    _req("values", JSON), _req("covariance", JSON), _req("diagnostics", JSON), _req("sting_source", String(16)),
    *_version_columns("tare_versions"))

tare_sources = Table(
    "tare_sources", metadata,
    Column("tare_pk", Integer, ForeignKey("tare_versions.id"), primary_key=True),
    Column("run_pk", Integer, ForeignKey("runs.id"), primary_key=True))

#: how the reason of an approval over a failing check-load session begins (``approve --override``)
OVERRIDE_PREFIX = "override: "

#: append-only life events of versions: ``draft``, ``approved``, ``retired``
version_states = Table(
    "version_states", metadata, _pk(),
    _opt("calibration_pk", Integer, ForeignKey("calibration_versions.id")),
    _opt("tare_pk", Integer, ForeignKey("tare_versions.id")),
    _req("state", String(16)), _req("at", UTCDateTime), _req("actor", String(64)), _req("reason", Text, default=""),
    CheckConstraint("(calibration_pk IS NULL) <> (tare_pk IS NULL)", name="one_version"),
    CheckConstraint("state IN ('draft', 'approved', 'retired')", name="state"),
    Index("ix_version_states_calibration_pk", "calibration_pk"), Index("ix_version_states_tare_pk", "tare_pk"))

#: one reduction of one run with the exact versions used (append-only)
reductions = Table(
    "reductions", metadata, _pk(),
    _req("run_pk", Integer, ForeignKey("runs.id")),
    _req("calibration_pk", Integer, ForeignKey("calibration_versions.id")),
    _req("tare_pk", Integer, ForeignKey("tare_versions.id")),
    _req("sting_source", String(16)), _req("results", JSON), _req("lookup", JSON),
    _req("software_version", String(32)), _req("created_at", UTCDateTime), _req("created_by", String(64)))

#: append-only log of who did what when
audit_log = Table(
    "audit_log", metadata, _pk(),
    _req("at", UTCDateTime), _req("actor", String(64)), _req("action", String(32)), _req("entity", String(32)),
    _req("entity_id", String(64)), _req("detail", JSON))

#: one stored diagnosis against a calibration and tare (migration 0003); its hash covers the versions,
#: the baseline and the result, not the time
diagnoses = Table(
    "diagnoses", metadata, _pk(),
    _req("rig_pk", Integer, ForeignKey("rigs.id")),
    _opt("calibration_pk", Integer, ForeignKey("calibration_versions.id")),
    _opt("tare_pk", Integer, ForeignKey("tare_versions.id")),
    _req("baseline", JSON), _req("result", JSON), _req("content_hash", String(64), unique=True),
    _req("software_version", String(32)), _req("created_at", UTCDateTime), _req("created_by", String(64)))

#: a raw record's samples, packed and compressed (:mod:`stingcal.store.blobs`), keyed by its hash
#: (migration 0004); ``raw_bytes``: its float64 size, ``stored_bytes``: what the store holds
records = Table(
    "records", metadata,
    Column("sha256", String(64), primary_key=True), _req("codec", String(32)), _req("layout", JSON),
    _req("data", LargeBinary), _req("raw_bytes", Integer), _req("stored_bytes", Integer),
    _req("created_at", UTCDateTime))

#: a run whose reduction could not be made, with the versions tried and why (migration 0004)
reduction_failures = Table(
    "reduction_failures", metadata, _pk(),
    _req("run_pk", Integer, ForeignKey("runs.id")),
    _opt("calibration_pk", Integer, ForeignKey("calibration_versions.id")),
    _opt("tare_pk", Integer, ForeignKey("tare_versions.id")),
    _req("reason", Text), _req("software_version", String(32)), _req("created_at", UTCDateTime),
    _req("created_by", String(64)))

#: a check-load session predicted from a calibration version (migration 0006): the session's verdict, its
#: worst point and RMS [% of full scale], and every point (``result``: :meth:`stingcal.check_loads.SessionCheck.to_dict`);
#: one row per session and version (checking again adds nothing)
check_results = Table(
    "check_results", metadata, _pk(),
    _req("rig_pk", Integer, ForeignKey("rigs.id")),
    _req("session_pk", Integer, ForeignKey("bench_sessions.id")),
    _req("calibration_pk", Integer, ForeignKey("calibration_versions.id")),
    _req("verdict", String(16)), _req("worst_error_pct_fs", Float), _req("rms_pct_fs", Float),
    _req("result", JSON), _req("software_version", String(32)), _req("created_at", UTCDateTime),
    _req("created_by", String(64)),
    UniqueConstraint("session_pk", "calibration_pk"),
    CheckConstraint("verdict IN ('pass', 'inconsistent', 'fail')", name="verdict"),
    Index("ix_check_results_calibration_pk", "calibration_pk"))

#: tables whose rows may never be updated or deleted
IMMUTABLE_TABLES = ("rigs", "bench_sessions", "runs", "calibration_versions", "calibration_sources",
                    "tare_versions", "tare_sources", "version_states", "reductions", "audit_log", "diagnoses",
                    "records", "reduction_failures", "check_results")
