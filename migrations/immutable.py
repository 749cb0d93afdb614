"""Database-enforced immutability: triggers that refuse UPDATE and DELETE (shared by the migrations)."""

from alembic import op

_PG_FUNCTION = """
CREATE OR REPLACE FUNCTION stingcal_immutable() RETURNS trigger AS $$
BEGIN
    RAISE EXCEPTION 'stingcal: % on % refused: versioned records are immutable', TG_OP, TG_TABLE_NAME;
END
$$ LANGUAGE plpgsql
"""


def protect(table: str) -> None:
    """Make ``table``'s rows immutable."""
    dialect = op.get_bind().dialect.name
    if dialect == "sqlite":
        for what in ("UPDATE", "DELETE"):
            op.execute(f"CREATE TRIGGER immutable_{what.lower()}_{table} BEFORE {what} ON {table} "
                       f"BEGIN SELECT RAISE(ABORT, 'stingcal: {what} on {table} refused: versioned records "
                       f"are immutable'); END")
    elif dialect == "postgresql":
        op.execute(_PG_FUNCTION)
        op.execute(f"CREATE TRIGGER immutable_{table} BEFORE UPDATE OR DELETE ON {table} "
                   f"FOR EACH ROW EXECUTE FUNCTION stingcal_immutable()")


def unprotect(table: str) -> None:
    """Drop ``table``'s immutability triggers (a migration that must carry data re-protects after)."""
    dialect = op.get_bind().dialect.name
    if dialect == "sqlite":
        for what in ("update", "delete"):
            op.execute(f"DROP TRIGGER IF EXISTS immutable_{what}_{table}")
    elif dialect == "postgresql":
        op.execute(f"DROP TRIGGER IF EXISTS immutable_{table} ON {table}")
