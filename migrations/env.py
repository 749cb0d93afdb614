"""Alembic environment for the stingcal store.

Runs from ``stingcal.store.db.upgrade`` (which hands over a connection in
``config.attributes["connection"]``) or from the ``alembic`` command with
``sqlalchemy.url`` set.  SQLite uses batch mode (tables are recreated to alter
them) with foreign keys off during the migration.
"""

from __future__ import annotations

from alembic import context
from sqlalchemy import create_engine, text

from stingcal.store.tables import metadata

config = context.config
target_metadata = metadata


def _run(connection) -> None:
    sqlite = connection.dialect.name == "sqlite"
    if sqlite:
        connection.execute(text("PRAGMA foreign_keys=OFF"))
    context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=sqlite,
                      transaction_per_migration=False)
    with context.begin_transaction():
        context.run_migrations()
    if sqlite:
        connection.execute(text("PRAGMA foreign_keys=ON"))


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    engine = create_engine(config.get_main_option("sqlalchemy.url"))
    with engine.connect() as conn:
        _run(conn)
        conn.commit()


if context.is_offline_mode():
    context.configure(url=config.get_main_option("sqlalchemy.url"), target_metadata=target_metadata,
                      literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()
else:
    run_migrations_online()
