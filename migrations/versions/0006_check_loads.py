"""Check-load results: each check session predicted from a calibration version, with its verdict.

``check_results`` holds one row per (check session, calibration version): the verdict (``pass``,
``inconsistent`` or ``fail``), the worst point's error and the RMS in % of full scale, every point's
reading, prediction, intervals and error (``result``), and the software version and time.  Checking a
session against a version again adds nothing.  Immutable like the versions it judges: a version
approved over a failing check keeps that check, and the reason, on record.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-17
"""

import sqlalchemy as sa
from alembic import op

from stingcal.store.tables import UTCDateTime

from stingcal_migrations.immutable import protect, unprotect

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "check_results",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("rig_pk", sa.Integer, sa.ForeignKey("rigs.id", name="fk_check_results_rig_pk_rigs"),
                  nullable=False),
        sa.Column("session_pk", sa.Integer,
                  sa.ForeignKey("bench_sessions.id", name="fk_check_results_session_pk_bench_sessions"),
                  nullable=False),
        sa.Column("calibration_pk", sa.Integer,
                  sa.ForeignKey("calibration_versions.id",
                                name="fk_check_results_calibration_pk_calibration_versions"), nullable=False),
        sa.Column("verdict", sa.String(16), nullable=False),
        sa.Column("worst_error_pct_fs", sa.Float, nullable=False),
        sa.Column("rms_pct_fs", sa.Float, nullable=False),
        sa.Column("result", sa.JSON, nullable=False),
        sa.Column("software_version", sa.String(32), nullable=False),
        sa.Column("created_at", UTCDateTime, nullable=False),
        sa.Column("created_by", sa.String(64), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_check_results"),
        sa.UniqueConstraint("session_pk", "calibration_pk", name="uq_check_results_session_pk"),
        sa.CheckConstraint("verdict IN ('pass', 'inconsistent', 'fail')", name="ck_check_results_verdict"),
    )
    op.create_index("ix_check_results_calibration_pk", "check_results", ["calibration_pk"])
    protect("check_results")


def downgrade() -> None:
    unprotect("check_results")
    op.drop_index("ix_check_results_calibration_pk", table_name="check_results")
    op.drop_table("check_results")
