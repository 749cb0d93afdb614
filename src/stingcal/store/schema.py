"""The store's rows as SQLAlchemy ORM classes, mapped onto the Core tables of :mod:`stingcal.store.tables`.

The tables (columns, keys, indexes) are described once, there; this module adds what the ORM
needs: classes, relationships and the versions' labels.  The life of a calibration or tare version
(draft -> approved -> retired) is an append-only list of :class:`VersionState` events; the version
row itself never changes.
"""

from __future__ import annotations

from sqlalchemy.orm import DeclarativeBase, Mapped, relationship

from . import tables
from .tables import IMMUTABLE_TABLES, UTCDateTime, utcnow, version_label

__all__ = ["Base", "Rig", "BenchSessionRow", "RunRow", "CalibrationVersion", "CalibrationSource", "TareVersion",
           "TareSource", "VersionState", "ReductionRow", "AuditEntry", "DiagnosisRow", "RecordBlob", "ReductionFailure", "CheckResultRow",
           "IMMUTABLE_TABLES", "UTCDateTime", "utcnow"]


class Base(DeclarativeBase):
    metadata = tables.metadata


class Rig(Base):
    """A rig as its rig.json describes it (one row per distinct content)."""

    __table__ = tables.rigs


class BenchSessionRow(Base):
    """A bench session with its raw points in base units."""

    __table__ = tables.bench_sessions
    rig: Mapped[Rig] = relationship()


class RunRow(Base):
    """An oscillation record: its header, the hash of its data and where the file lives."""

    __table__ = tables.runs
    rig: Mapped[Rig] = relationship()


class CalibrationVersion(Base):
    """One immutable set of bench constants with covariance, diagnostics and fit model."""

    __table__ = tables.calibration_versions
    rig: Mapped[Rig] = relationship()

    @property
    def label(self) -> str:
        return version_label("CAL", self.id)


class CalibrationSource(Base):
    __table__ = tables.calibration_sources
    session: Mapped[BenchSessionRow] = relationship()


class TareVersion(Base):
    """One immutable tare: I_y, M_thetadot_f (and J_t) with covariance joint with its calibration."""

    __table__ = tables.tare_versions
    rig: Mapped[Rig] = relationship()
    calibration: Mapped[CalibrationVersion] = relationship()

    @property
    def label(self) -> str:
        return version_label("TARE", self.id)


class TareSource(Base):
    __table__ = tables.tare_sources
    run: Mapped[RunRow] = relationship()


class VersionState(Base):
    """Append-only life events of versions: ``draft``, ``approved``, ``retired``."""

    __table__ = tables.version_states


class ReductionRow(Base):
    """One reduction of one run with the exact versions used (append-only)."""

    __table__ = tables.reductions
    run: Mapped[RunRow] = relationship()
    calibration: Mapped[CalibrationVersion] = relationship()
    tare: Mapped[TareVersion] = relationship()


class AuditEntry(Base):
    """Append-only log of who did what when."""

    __table__ = tables.audit_log


class DiagnosisRow(Base):
    """One stored diagnosis: what the finder found against a calibration and tare (migration 0003)."""

    __table__ = tables.diagnoses
    rig: Mapped[Rig] = relationship()

    @property
    def label(self) -> str:
        return f"DIAG-{self.id:04d}"


class RecordBlob(Base):
    """A raw record's samples, packed and compressed, keyed by its hash (migration 0004)."""

    __table__ = tables.records


class ReductionFailure(Base):
    """A run whose reduction could not be made, with the versions tried and why (migration 0004)."""

    __table__ = tables.reduction_failures
    run: Mapped[RunRow] = relationship()


class CheckResultRow(Base):
    """A check-load session predicted from a calibration version, with its verdict (migration 0006)."""

    __table__ = tables.check_results
    session: Mapped[BenchSessionRow] = relationship()
    calibration: Mapped[CalibrationVersion] = relationship()
    rig: Mapped[Rig] = relationship()
