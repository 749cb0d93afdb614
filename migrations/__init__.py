"""Alembic migrations of the stingcal store (installed as the ``stingcal_migrations`` package)."""

#: The newest revision in ``versions/`` (a test checks it against Alembic's script directory), so that
#: the store can check its schema without loading Alembic.
HEAD_REVISION = "0006"
