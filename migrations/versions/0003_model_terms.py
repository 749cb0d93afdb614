"""Versions carry their model terms and their provenance; diagnoses are stored.

A calibration or tare version gains ``terms`` (the model terms it includes, each with its fitted
parameters) and ``provenance`` (what made it: a plain fit, or an amendment from a stored diagnosis).
Versions stored before this revision have neither: ``NULL`` reads as "the default terms, a plain fit".
``diagnoses`` holds each diagnosis a version was amended from (immutable like the versions).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16
"""

import sqlalchemy as sa
from alembic import op

from stingcal.store.tables import UTCDateTime

from stingcal_migrations.immutable import protect, unprotect

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

VERSION_TABLES = ("calibration_versions", "tare_versions")


def upgrade() -> None:
    for table in VERSION_TABLES:
        unprotect(table)  # adding a nullable column: existing rows keep every value they had
        with op.batch_alter_table(table) as batch:
            batch.add_column(sa.Column("terms", sa.JSON, nullable=True))
            batch.add_column(sa.Column("provenance", sa.JSON, nullable=True))
        protect(table)
    op.create_table(
        "diagnoses",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("rig_pk", sa.Integer, sa.ForeignKey("rigs.id", name="fk_diagnoses_rig_pk_rigs"), nullable=False),
        sa.Column("calibration_pk", sa.Integer,
                  sa.ForeignKey("calibration_versions.id", name="fk_diagnoses_calibration_pk_calibration_versions"),
                  nullable=True),
        sa.Column("tare_pk", sa.Integer, sa.ForeignKey("tare_versions.id", name="fk_diagnoses_tare_pk_tare_versions"),
                  nullable=True),
        sa.Column("baseline", sa.JSON, nullable=False),
        sa.Column("result", sa.JSON, nullable=False),
        sa.Column("content_hash", sa.String(64), nullable=False),
        sa.Column("software_version", sa.String(32), nullable=False),
        sa.Column("created_at", UTCDateTime, nullable=False),
        sa.Column("created_by", sa.String(64), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_diagnoses"),
        sa.UniqueConstraint("content_hash", name="uq_diagnoses_content_hash"),
    )
    protect("diagnoses")


def downgrade() -> None:
    unprotect("diagnoses")
    op.drop_table("diagnoses")
    for table in VERSION_TABLES:
        unprotect(table)
        with op.batch_alter_table(table) as batch:
            batch.drop_column("provenance")
            batch.drop_column("terms")
        protect(table)
