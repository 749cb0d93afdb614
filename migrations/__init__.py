"""Alembic migrations of the stingcal store (installed as the ``stingcal_migrations`` package)."""
