"""Sessions are numbered per rig and runs per rig and test entry; check-load sessions; a rig's policy.

A facility numbers its bench sessions per rig and its runs per test entry (formats sheet,
"Identifiers across campaigns"): two rigs both have a ``B-0001``, and the next test entry on a rig
starts again at ``R-0001``.  Until this revision a session id and a run id were unique across the
whole store.  Now a session is identified by (rig, session id) and a run by (rig, test entry, run
id): ``runs.test_id`` holds the test entry (empty when the campaign named none, which is every run
stored before).  ``bench_sessions.purpose`` says whether a session is fitted (``calibration``, every
session stored before) or is a check-load session, predicted and never fitted (``check``).
``rigs.policy`` keeps what the laboratory requires of the rig's calibrations (NULL: no policy).

Existing rows keep their values; the new columns take the defaults, so a store made before reads
the same.  The content hashes are unchanged (a default test entry, purpose or policy is not part of
the hashed content).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-17
"""

import sqlalchemy as sa
from alembic import op

from stingcal.errors import StingcalError
from stingcal_migrations.immutable import protect, unprotect

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # the one sanctioned rewrite of rows: new columns with their defaults, identity constraints widened
    for table in ("rigs", "bench_sessions", "runs"):
        unprotect(table)
    with op.batch_alter_table("rigs") as batch:
        batch.add_column(sa.Column("policy", sa.JSON, nullable=True))
    with op.batch_alter_table("bench_sessions") as batch:
        batch.add_column(sa.Column("purpose", sa.String(16), nullable=False, server_default="calibration"))
        batch.drop_constraint("uq_bench_sessions_session_id", type_="unique")
        batch.create_unique_constraint("uq_bench_sessions_rig_pk", ["rig_pk", "session_id"])
        batch.create_check_constraint("purpose", "purpose IN ('calibration', 'check')")
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("test_id", sa.String(64), nullable=False, server_default=""))
        batch.drop_constraint("uq_runs_run_id", type_="unique")
        batch.create_unique_constraint("uq_runs_rig_pk", ["rig_pk", "test_id", "run_id"])
    op.create_index("ix_runs_run_id", "runs", ["run_id"])
    op.create_index("ix_bench_sessions_session_id", "bench_sessions", ["session_id"])
    for table in ("rigs", "bench_sessions", "runs"):
        protect(table)


def _shared_ids() -> list[str]:
    """What keeps the store from store-wide ids: each session id of several rigs and each run id of several
    rigs or test entries, with where it is (at most a few of each)."""
    conn = op.get_bind()
    out = []
    for table, what, col, entry in (("bench_sessions", "session", "session_id", None),
                                    ("runs", "run", "run_id", "test_id")):
        ids = conn.execute(sa.text(f"SELECT {col} FROM {table} GROUP BY {col} HAVING COUNT(*) > 1 ORDER BY {col}")
                           ).scalars().all()
        for value in ids[:5]:
            rows = conn.execute(sa.text(f"SELECT r.rig_id{', t.' + entry if entry else ''} FROM {table} t JOIN rigs r "
                                        f"ON r.id = t.rig_pk WHERE t.{col} = :v ORDER BY r.rig_id"), {"v": value}).all()
            where = ", ".join(f"rig {r[0]}" + (f" test entry {r[1]!r}" if entry and r[1] else "") for r in rows)
            out.append(f"{what} {value} ({where})")
        if len(ids) > 5:
            out.append(f"and {len(ids) - 5} more {what} ids")
    return out


def downgrade() -> None:
    """Back to store-wide ids: refused, with nothing changed, when two rigs or test entries share an id."""
    shared = _shared_ids()
    if shared:
        raise StingcalError("the store cannot go back to revision 0004, whose session and run ids are unique "
                            "across the whole store: " + "; ".join(shared) + ". Nothing was changed; keep the "
                            "store at this revision (or export the rigs and import them into separate stores)")
    for table in ("rigs", "bench_sessions", "runs"):
        unprotect(table)
    op.drop_index("ix_bench_sessions_session_id", table_name="bench_sessions")
    op.drop_index("ix_runs_run_id", table_name="runs")
    with op.batch_alter_table("runs") as batch:
        batch.drop_constraint("uq_runs_rig_pk", type_="unique")
        batch.create_unique_constraint("uq_runs_run_id", ["run_id"])
        batch.drop_column("test_id")
    with op.batch_alter_table("bench_sessions") as batch:
        batch.drop_constraint("purpose", type_="check")
        batch.drop_constraint("uq_bench_sessions_rig_pk", type_="unique")
        batch.create_unique_constraint("uq_bench_sessions_session_id", ["session_id"])
        batch.drop_column("purpose")
    with op.batch_alter_table("rigs") as batch:
        batch.drop_column("policy")
    for table in ("rigs", "bench_sessions", "runs"):
        protect(table)
