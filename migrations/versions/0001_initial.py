"""Initial schema: rigs, bench sessions, runs, calibration and tare versions, states, reductions, audit log.

Revision ID: 0001
Revises:
Create Date: 2026-12-14
"""

import sqlalchemy as sa
from alembic import op

from stingcal.store.tables import UTCDateTime

from stingcal_migrations.immutable import protect, unprotect

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

TABLES = ("rigs", "bench_sessions", "runs", "calibration_versions", "calibration_sources", "tare_versions",
          "tare_sources", "version_states", "reductions", "audit_log")


def upgrade() -> None:
    op.create_table(
        "rigs",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("rig_id", sa.String(64), nullable=False),
        sa.Column("plane", sa.String(8), nullable=False),
        sa.Column("description", sa.Text, nullable=False),
        sa.Column("model", sa.JSON, nullable=False),
        sa.Column("sting_gage_instrumented", sa.Boolean, nullable=False),
        sa.Column("content_hash", sa.String(64), nullable=False),
        sa.Column("imported_at", UTCDateTime, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_rigs"),
        sa.UniqueConstraint("rig_id", name="uq_rigs_rig_id"),
    )
    op.create_table(
        "bench_sessions",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("session_id", sa.String(64), nullable=False),
        sa.Column("rig_pk", sa.Integer, sa.ForeignKey("rigs.id", name="fk_bench_sessions_rig_pk_rigs"), nullable=False),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("started_at", UTCDateTime, nullable=False),
        sa.Column("operator", sa.String(64), nullable=False),
        sa.Column("notes", sa.Text, nullable=False),
        sa.Column("points", sa.JSON, nullable=False),
        sa.Column("content_hash", sa.String(64), nullable=False),
        sa.Column("source_path", sa.Text, nullable=False),
        sa.Column("imported_at", UTCDateTime, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_bench_sessions"),
        sa.UniqueConstraint("session_id", name="uq_bench_sessions_session_id"),
        sa.UniqueConstraint("content_hash", name="uq_bench_sessions_content_hash"),
    )
    op.create_table(
        "runs",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("run_id", sa.String(64), nullable=False),
        sa.Column("rig_pk", sa.Integer, sa.ForeignKey("rigs.id", name="fk_runs_rig_pk_rigs"), nullable=False),
        sa.Column("technique", sa.String(16), nullable=False),
        sa.Column("condition", sa.String(16), nullable=False),
        sa.Column("recorded_at", UTCDateTime, nullable=False),
        sa.Column("header", sa.JSON, nullable=False),
        sa.Column("n_samples", sa.Integer, nullable=False),
        sa.Column("record_hash", sa.String(64), nullable=False),
        sa.Column("source_path", sa.Text, nullable=False),
        sa.Column("imported_at", UTCDateTime, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_runs"),
        sa.UniqueConstraint("run_id", name="uq_runs_run_id"),
        sa.UniqueConstraint("record_hash", name="uq_runs_record_hash"),
    )
    op.create_table(
        "calibration_versions",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("rig_pk", sa.Integer, sa.ForeignKey("rigs.id", name="fk_calibration_versions_rig_pk_rigs"),
                  nullable=False),
        sa.Column("constants", sa.JSON, nullable=False),
        sa.Column("covariance", sa.JSON, nullable=False),
        sa.Column("diagnostics", sa.JSON, nullable=False),
        sa.Column("fit_model", sa.JSON, nullable=False),
        sa.Column("content_hash", sa.String(64), nullable=False),
        sa.Column("software_version", sa.String(32), nullable=False),
        sa.Column("created_at", UTCDateTime, nullable=False),
        sa.Column("effective_from", UTCDateTime, nullable=False),
        sa.Column("created_by", sa.String(64), nullable=False),
        sa.Column("supersedes_pk", sa.Integer,
                  sa.ForeignKey("calibration_versions.id", name="fk_calibration_versions_supersedes_pk_calibration_versions"),
                  nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_calibration_versions"),
    )
    op.create_table(
        "calibration_sources",
        sa.Column("calibration_pk", sa.Integer,
                  sa.ForeignKey("calibration_versions.id", name="fk_calibration_sources_calibration_pk_calibration_versions"),
                  nullable=False),
        sa.Column("session_pk", sa.Integer,
                  sa.ForeignKey("bench_sessions.id", name="fk_calibration_sources_session_pk_bench_sessions"),
                  nullable=False),
        sa.PrimaryKeyConstraint("calibration_pk", "session_pk", name="pk_calibration_sources"),
    )
    op.create_table(
        "tare_versions",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("rig_pk", sa.Integer, sa.ForeignKey("rigs.id", name="fk_tare_versions_rig_pk_rigs"), nullable=False),
        sa.Column("calibration_pk", sa.Integer,
                  sa.ForeignKey("calibration_versions.id", name="fk_tare_versions_calibration_pk_calibration_versions"),
                  nullable=False),
        sa.Column("values", sa.JSON, nullable=False),
        sa.Column("covariance", sa.JSON, nullable=False),
        sa.Column("diagnostics", sa.JSON, nullable=False),
        sa.Column("sting_source", sa.String(16), nullable=False),
        sa.Column("content_hash", sa.String(64), nullable=False),
        sa.Column("software_version", sa.String(32), nullable=False),
        sa.Column("created_at", UTCDateTime, nullable=False),
        sa.Column("effective_from", UTCDateTime, nullable=False),
        sa.Column("created_by", sa.String(64), nullable=False),
        sa.Column("supersedes_pk", sa.Integer,
                  sa.ForeignKey("tare_versions.id", name="fk_tare_versions_supersedes_pk_tare_versions"), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_tare_versions"),
    )
    op.create_table(
        "tare_sources",
        sa.Column("tare_pk", sa.Integer, sa.ForeignKey("tare_versions.id", name="fk_tare_sources_tare_pk_tare_versions"),
                  nullable=False),
        sa.Column("run_pk", sa.Integer, sa.ForeignKey("runs.id", name="fk_tare_sources_run_pk_runs"), nullable=False),
        sa.PrimaryKeyConstraint("tare_pk", "run_pk", name="pk_tare_sources"),
    )
    op.create_table(
        "version_states",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("calibration_pk", sa.Integer,
                  sa.ForeignKey("calibration_versions.id", name="fk_version_states_calibration_pk_calibration_versions"),
                  nullable=True),
        sa.Column("tare_pk", sa.Integer, sa.ForeignKey("tare_versions.id", name="fk_version_states_tare_pk_tare_versions"),
                  nullable=True),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("at", UTCDateTime, nullable=False),
        sa.Column("actor", sa.String(64), nullable=False),
        sa.Column("reason", sa.Text, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_version_states"),
        sa.CheckConstraint("(calibration_pk IS NULL) <> (tare_pk IS NULL)", name="ck_version_states_one_version"),
        sa.CheckConstraint("state IN ('draft', 'approved', 'retired')", name="ck_version_states_state"),
    )
    op.create_table(
        "reductions",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("run_pk", sa.Integer, sa.ForeignKey("runs.id", name="fk_reductions_run_pk_runs"), nullable=False),
        sa.Column("calibration_pk", sa.Integer,
                  sa.ForeignKey("calibration_versions.id", name="fk_reductions_calibration_pk_calibration_versions"),
                  nullable=False),
        sa.Column("tare_pk", sa.Integer, sa.ForeignKey("tare_versions.id", name="fk_reductions_tare_pk_tare_versions"),
                  nullable=False),
        sa.Column("sting_source", sa.String(16), nullable=False),
        sa.Column("results", sa.JSON, nullable=False),
        sa.Column("lookup", sa.JSON, nullable=False),
        sa.Column("software_version", sa.String(32), nullable=False),
        sa.Column("created_at", UTCDateTime, nullable=False),
        sa.Column("created_by", sa.String(64), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_reductions"),
    )
    op.create_table(
        "audit_log",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("at", UTCDateTime, nullable=False),
        sa.Column("actor", sa.String(64), nullable=False),
        sa.Column("action", sa.String(32), nullable=False),
        sa.Column("entity", sa.String(32), nullable=False),
        sa.Column("entity_id", sa.String(64), nullable=False),
        sa.Column("detail", sa.JSON, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_audit_log"),
    )
    op.create_index("ix_runs_rig_pk_recorded_at", "runs", ["rig_pk", "recorded_at"])
    op.create_index("ix_version_states_calibration_pk", "version_states", ["calibration_pk"])
    op.create_index("ix_version_states_tare_pk", "version_states", ["tare_pk"])
    for t in TABLES:
        protect(t)


def downgrade() -> None:
    for t in TABLES:
        unprotect(t)
    for t in reversed(TABLES):
        op.drop_table(t)
