"""Runs carry their duration: a data-carrying migration, filled from each run's sample count and rate.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14
"""

import sqlalchemy as sa
from alembic import op

from stingcal_migrations.immutable import protect, unprotect

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    unprotect("runs")  # the one sanctioned rewrite of existing rows: filling a derived column
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("duration_s", sa.Float, nullable=True))
    conn = op.get_bind()
    runs = sa.table("runs", sa.column("id", sa.Integer), sa.column("n_samples", sa.Integer),
                    sa.column("header", sa.JSON), sa.column("duration_s", sa.Float))
    for row in conn.execute(sa.select(runs.c.id, runs.c.n_samples, runs.c.header)).all():
        fs = float(row.header["sample_rate_hz"])
        conn.execute(runs.update().where(runs.c.id == row.id).values(duration_s=(row.n_samples - 1) / fs))
    protect("runs")


def downgrade() -> None:
    unprotect("runs")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("duration_s")
    protect("runs")
