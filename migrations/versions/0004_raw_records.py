"""The store keeps the raw records, and the reductions that failed.

``records`` holds each record's samples, packed losslessly and compressed
(:mod:`stingcal.store.blobs`), keyed by the record hash the run row already carries: audits,
re-reductions, diagnoses and exports work from the store alone.  Runs imported before this
revision have no row there and are read from their files as before.  ``reduction_failures``
holds each run whose reduction could not be made and why (a record too short, a flat channel...),
so that a campaign is reduced around it and the failure is on record.  Both are immutable.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-16
"""

import sqlalchemy as sa
from alembic import op

from stingcal.store.tables import UTCDateTime

from stingcal_migrations.immutable import protect, unprotect

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "records",
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("codec", sa.String(32), nullable=False),
        sa.Column("layout", sa.JSON, nullable=False),
        sa.Column("data", sa.LargeBinary, nullable=False),
        sa.Column("raw_bytes", sa.Integer, nullable=False),
        sa.Column("stored_bytes", sa.Integer, nullable=False),
        sa.Column("created_at", UTCDateTime, nullable=False),
        sa.PrimaryKeyConstraint("sha256", name="pk_records"),
    )
    protect("records")
    op.create_table(
        "reduction_failures",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("run_pk", sa.Integer, sa.ForeignKey("runs.id", name="fk_reduction_failures_run_pk_runs"),
                  nullable=False),
        sa.Column("calibration_pk", sa.Integer,
                  sa.ForeignKey("calibration_versions.id",
                                name="fk_reduction_failures_calibration_pk_calibration_versions"), nullable=True),
        sa.Column("tare_pk", sa.Integer,
                  sa.ForeignKey("tare_versions.id", name="fk_reduction_failures_tare_pk_tare_versions"), nullable=True),
        sa.Column("reason", sa.Text, nullable=False),
        sa.Column("software_version", sa.String(32), nullable=False),
        sa.Column("created_at", UTCDateTime, nullable=False),
        sa.Column("created_by", sa.String(64), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_reduction_failures"),
    )
    protect("reduction_failures")


def downgrade() -> None:
    for table in ("reduction_failures", "records"):
        unprotect(table)
        op.drop_table(table)
