"""SQLAlchemy 2.x models of the versioned store.

Every versioned or raw-input row is immutable: the database refuses UPDATE and
DELETE on them (triggers created by the migrations, on SQLite and PostgreSQL).
The life of a calibration or tare version (draft -> approved -> retired) is an
append-only list of :class:`VersionState` events; the version row itself never
changes.  Times are stored as naive UTC and returned as aware UTC.
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

from sqlalchemy import (JSON, CheckConstraint, DateTime, Float, ForeignKey, Integer, LargeBinary, MetaData, String, Text,
                        TypeDecorator)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

__all__ = ["Base", "Rig", "BenchSessionRow", "RunRow", "CalibrationVersion", "CalibrationSource", "TareVersion",
           "TareSource", "VersionState", "ReductionRow", "AuditEntry", "DiagnosisRow", "RecordBlob", "ReductionFailure", "IMMUTABLE_TABLES", "utcnow"]

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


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


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)


class Rig(Base):
    """A rig as its rig.json describes it (one row per distinct content)."""

    __tablename__ = "rigs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    rig_id: Mapped[str] = mapped_column(String(64), unique=True)
    plane: Mapped[str] = mapped_column(String(8))
    description: Mapped[str] = mapped_column(Text, default="")
    model: Mapped[dict] = mapped_column(JSON)
    sting_gage_instrumented: Mapped[bool]
    content_hash: Mapped[str] = mapped_column(String(64))
    imported_at: Mapped[datetime] = mapped_column(UTCDateTime)


class BenchSessionRow(Base):
    """A bench session with its raw points in base units."""

    __tablename__ = "bench_sessions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[str] = mapped_column(String(64), unique=True)
    rig_pk: Mapped[int] = mapped_column(ForeignKey("rigs.id"))
    kind: Mapped[str] = mapped_column(String(32))
    started_at: Mapped[datetime] = mapped_column(UTCDateTime)
    operator: Mapped[str] = mapped_column(String(64), default="")
    notes: Mapped[str] = mapped_column(Text, default="")
    points: Mapped[dict] = mapped_column(JSON)
    content_hash: Mapped[str] = mapped_column(String(64), unique=True)
    source_path: Mapped[str] = mapped_column(Text)
    imported_at: Mapped[datetime] = mapped_column(UTCDateTime)
    rig: Mapped[Rig] = relationship()


class RunRow(Base):
    """An oscillation record: its header, the hash of its data and where the file lives."""

    __tablename__ = "runs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[str] = mapped_column(String(64), unique=True)
    rig_pk: Mapped[int] = mapped_column(ForeignKey("rigs.id"))
    technique: Mapped[str] = mapped_column(String(16))
    condition: Mapped[str] = mapped_column(String(16))
    recorded_at: Mapped[datetime] = mapped_column(UTCDateTime)
    header: Mapped[dict] = mapped_column(JSON)
    n_samples: Mapped[int]
    record_hash: Mapped[str] = mapped_column(String(64), unique=True)
    source_path: Mapped[str] = mapped_column(Text)
    imported_at: Mapped[datetime] = mapped_column(UTCDateTime)
    duration_s: Mapped[float | None] = mapped_column(Float, nullable=True)  # added by migration 0002
    rig: Mapped[Rig] = relationship()


class CalibrationVersion(Base):
    """One immutable set of bench constants with covariance, diagnostics and fit model."""

    __tablename__ = "calibration_versions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    rig_pk: Mapped[int] = mapped_column(ForeignKey("rigs.id"))
    constants: Mapped[dict] = mapped_column(JSON)
    covariance: Mapped[dict] = mapped_column(JSON)
    diagnostics: Mapped[dict] = mapped_column(JSON)
    fit_model: Mapped[dict] = mapped_column(JSON)
    content_hash: Mapped[str] = mapped_column(String(64))
    software_version: Mapped[str] = mapped_column(String(32))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    effective_from: Mapped[datetime] = mapped_column(UTCDateTime)
    created_by: Mapped[str] = mapped_column(String(64))
    supersedes_pk: Mapped[int | None] = mapped_column(ForeignKey("calibration_versions.id"), nullable=True)
    #: the model terms it includes with their parameters (added by migration 0003; NULL: the defaults)
    terms: Mapped[list | None] = mapped_column(JSON, nullable=True)
    #: what made it: ``{"kind": "fit"}`` or an amendment from a stored diagnosis (migration 0003)
    provenance: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    rig: Mapped[Rig] = relationship()

    @property
    def label(self) -> str:
        return f"CAL-{self.id:04d}"


class CalibrationSource(Base):
    __tablename__ = "calibration_sources"
    calibration_pk: Mapped[int] = mapped_column(ForeignKey("calibration_versions.id"), primary_key=True)
    session_pk: Mapped[int] = mapped_column(ForeignKey("bench_sessions.id"), primary_key=True)
    session: Mapped[BenchSessionRow] = relationship()


class TareVersion(Base):
    """One immutable tare: I_y, M_thetadot_f (and J_t) with covariance joint with its calibration."""

    __tablename__ = "tare_versions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    rig_pk: Mapped[int] = mapped_column(ForeignKey("rigs.id"))
    calibration_pk: Mapped[int] = mapped_column(ForeignKey("calibration_versions.id"))
    values: Mapped[dict] = mapped_column(JSON)
    covariance: Mapped[dict] = mapped_column(JSON)
    diagnostics: Mapped[dict] = mapped_column(JSON)
    sting_source: Mapped[str] = mapped_column(String(16))
    content_hash: Mapped[str] = mapped_column(String(64))
    software_version: Mapped[str] = mapped_column(String(32))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    effective_from: Mapped[datetime] = mapped_column(UTCDateTime)
    created_by: Mapped[str] = mapped_column(String(64))
    supersedes_pk: Mapped[int | None] = mapped_column(ForeignKey("tare_versions.id"), nullable=True)
    terms: Mapped[list | None] = mapped_column(JSON, nullable=True)
    provenance: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    rig: Mapped[Rig] = relationship()
    calibration: Mapped[CalibrationVersion] = relationship()

    @property
    def label(self) -> str:
        return f"TARE-{self.id:04d}"


class TareSource(Base):
    __tablename__ = "tare_sources"
    tare_pk: Mapped[int] = mapped_column(ForeignKey("tare_versions.id"), primary_key=True)
    run_pk: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    run: Mapped[RunRow] = relationship()


class VersionState(Base):
    """Append-only life events of versions: ``draft``, ``approved``, ``retired``."""

    __tablename__ = "version_states"
    __table_args__ = (
        CheckConstraint("(calibration_pk IS NULL) <> (tare_pk IS NULL)", name="one_version"),
        CheckConstraint("state IN ('draft', 'approved', 'retired')", name="state"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    calibration_pk: Mapped[int | None] = mapped_column(ForeignKey("calibration_versions.id"), nullable=True)
    tare_pk: Mapped[int | None] = mapped_column(ForeignKey("tare_versions.id"), nullable=True)
    state: Mapped[str] = mapped_column(String(16))
    at: Mapped[datetime] = mapped_column(UTCDateTime)
    actor: Mapped[str] = mapped_column(String(64))
    reason: Mapped[str] = mapped_column(Text, default="")


class ReductionRow(Base):
    """One reduction of one run with the exact versions used (append-only)."""

    __tablename__ = "reductions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_pk: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    calibration_pk: Mapped[int] = mapped_column(ForeignKey("calibration_versions.id"))
    tare_pk: Mapped[int] = mapped_column(ForeignKey("tare_versions.id"))
    sting_source: Mapped[str] = mapped_column(String(16))
    results: Mapped[dict] = mapped_column(JSON)
    lookup: Mapped[dict] = mapped_column(JSON)
    software_version: Mapped[str] = mapped_column(String(32))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    created_by: Mapped[str] = mapped_column(String(64))
    run: Mapped[RunRow] = relationship()
    calibration: Mapped[CalibrationVersion] = relationship()
    tare: Mapped[TareVersion] = relationship()


class AuditEntry(Base):
    """Append-only log of who did what when."""

    __tablename__ = "audit_log"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    at: Mapped[datetime] = mapped_column(UTCDateTime)
    actor: Mapped[str] = mapped_column(String(64))
    action: Mapped[str] = mapped_column(String(32))
    entity: Mapped[str] = mapped_column(String(32))
    entity_id: Mapped[str] = mapped_column(String(64))
    detail: Mapped[dict] = mapped_column(JSON)


class DiagnosisRow(Base):
    """One stored diagnosis: what the finder found against a calibration and tare (migration 0003).

    ``content_hash`` covers the versions it ran against, its baseline and its result, not the time:
    the same diagnosis of the same data is stored once.
    """

    __tablename__ = "diagnoses"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    rig_pk: Mapped[int] = mapped_column(ForeignKey("rigs.id"))
    calibration_pk: Mapped[int | None] = mapped_column(ForeignKey("calibration_versions.id"), nullable=True)
    tare_pk: Mapped[int | None] = mapped_column(ForeignKey("tare_versions.id"), nullable=True)
    baseline: Mapped[list] = mapped_column(JSON)
    result: Mapped[dict] = mapped_column(JSON)
    content_hash: Mapped[str] = mapped_column(String(64), unique=True)
    software_version: Mapped[str] = mapped_column(String(32))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    created_by: Mapped[str] = mapped_column(String(64))
    rig: Mapped[Rig] = relationship()

    @property
    def label(self) -> str:
        return f"DIAG-{self.id:04d}"


class RecordBlob(Base):
    """A raw record's samples, packed and compressed (:mod:`stingcal.store.blobs`), keyed by its hash
    (migration 0004).  ``raw_bytes``: its float64 size; ``stored_bytes``: what the store holds."""

    __tablename__ = "records"
    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    codec: Mapped[str] = mapped_column(String(32))
    layout: Mapped[list] = mapped_column(JSON)
    data: Mapped[bytes] = mapped_column(LargeBinary)
    raw_bytes: Mapped[int] = mapped_column(Integer)
    stored_bytes: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)


class ReductionFailure(Base):
    """A run whose reduction could not be made, with the versions tried and why (migration 0004)."""

    __tablename__ = "reduction_failures"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_pk: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    calibration_pk: Mapped[int | None] = mapped_column(ForeignKey("calibration_versions.id"), nullable=True)
    tare_pk: Mapped[int | None] = mapped_column(ForeignKey("tare_versions.id"), nullable=True)
    reason: Mapped[str] = mapped_column(Text)
    software_version: Mapped[str] = mapped_column(String(32))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    created_by: Mapped[str] = mapped_column(String(64))
    run: Mapped[RunRow] = relationship()


#: tables whose rows may never be updated or deleted
IMMUTABLE_TABLES = ("rigs", "bench_sessions", "runs", "calibration_versions", "calibration_sources",
                    "tare_versions", "tare_sources", "version_states", "reductions", "audit_log", "diagnoses",
                    "records", "reduction_failures")
