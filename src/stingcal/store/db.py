"""Engines, sessions and schema migrations of the store.

``--db`` takes a file path (SQLite, the embedded default) or a SQLAlchemy URL
(``postgresql+psycopg://...`` for a shared lab database).  SQLite connections run
in WAL mode with a busy timeout and foreign keys on, so several processes can read
and write one file without corrupting it or losing a write; a writer that still
finds the database locked retries its whole transaction.
"""

from __future__ import annotations

import threading
import time
import weakref
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, TypeVar

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.exc import OperationalError, ProgrammingError

import stingcal_migrations

from ..errors import ImmutableRecordError, StingcalError
from .tables import IMMUTABLE_TABLES

if TYPE_CHECKING:
    from alembic.config import Config
    from sqlalchemy.orm import Session

__all__ = ["DEFAULT_DB", "make_engine", "upgrade", "downgrade", "current_revision", "head_revision",
           "session_scope", "migrations_dir", "retry_locked", "check_schema", "HEAD_REVISION", "in_chunks",
           "defer_checkpoint", "checkpoint_in_background", "dispose_engines"]

DEFAULT_DB = "stingcal.sqlite"
from stingcal_migrations import HEAD_REVISION  # noqa: E402  (the newest revision, without loading Alembic)
T = TypeVar("T")


def _url(db: str | Path) -> str:
    s = str(db)
    return s if "://" in s else f"sqlite:///{Path(s).resolve()}"


#: every engine :func:`make_engine` made that is still alive (see :func:`dispose_engines`)
_ENGINES: "weakref.WeakSet[Engine]" = weakref.WeakSet()


def dispose_engines() -> None:
    """Close the pooled connections of every live engine this process made (a program that ends without
    the interpreter's finalization calls it: SQLite then folds its write-ahead log into the file and
    removes it, as it does when a connection is closed)."""
    for engine in list(_ENGINES):
        engine.dispose()


def make_engine(db: str | Path = DEFAULT_DB, busy_timeout_s: float = 30.0) -> Engine:
    """Engine for a path or URL; SQLite gets WAL, ``busy_timeout`` and ``foreign_keys``."""
    engine = _make_engine(_url(db), busy_timeout_s)
    _ENGINES.add(engine)
    return engine


def _make_engine(url: str, busy_timeout_s: float) -> Engine:
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"timeout": busy_timeout_s})

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn, _record) -> None:  # noqa: ANN001
            cur = dbapi_conn.cursor()
            # 16 KiB pages for a new database (ignored for an existing one): a record's samples (~85 kB) span
            # 6 overflow pages, not 21, and a campaign's import writes and checkpoints in 0.55 of the time
            # (4 KiB: 0.81 s of the parent's 1,010-run import; 16 KiB: 0.52 s; the file the same size)
            cur.execute("PRAGMA page_size=16384")
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_s * 1000)}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        @event.listens_for(engine, "checkin")
        def _restore_checkpoint(dbapi_conn, record) -> None:  # noqa: ANN001
            if record.info.pop(_DEFERRED, False):  # see defer_checkpoint
                dbapi_conn.execute(f"PRAGMA wal_autocheckpoint={_AUTOCHECKPOINT_PAGES}")

        # let SQLAlchemy's BEGIN take the write lock up front (no lock upgrades that deadlock)
        @event.listens_for(engine, "connect")
        def _no_autobegin(dbapi_conn, _record) -> None:  # noqa: ANN001
            dbapi_conn.isolation_level = None

        @event.listens_for(engine, "begin")
        def _begin(conn) -> None:  # noqa: ANN001
            # a reader (execution option read_only: the workers reading records) takes no write lock: in
            # WAL mode it neither waits for the writer nor makes the writer wait
            conn.exec_driver_sql("BEGIN" if conn.get_execution_options().get("read_only") else "BEGIN IMMEDIATE")

        return engine
    return create_engine(url, pool_pre_ping=True)


_DEFERRED = "stingcal_deferred_checkpoint"
_AUTOCHECKPOINT_PAGES = 1000  # SQLite's default


def defer_checkpoint(session: Session) -> None:
    """No automatic WAL checkpoint at the commit of ``session``'s transaction (SQLite; nothing elsewhere).

    SQLite copies the write-ahead log into the database file in the commit that takes the log past
    1,000 pages: for an import of a 1,010-run campaign (88 MB of records) that copy is 0.33 s of a
    0.37 s commit, while the importing process waits.  The connection gets its automatic checkpoint
    back when it returns to the pool; :func:`checkpoint_in_background` makes the copy meanwhile.
    Nothing is less safe: a committed transaction is in the log, which SQLite replays on open.
    """
    conn = session.connection()
    if conn.dialect.name == "sqlite":
        conn.exec_driver_sql("PRAGMA wal_autocheckpoint=0")
        conn.connection.info[_DEFERRED] = True


def checkpoint_in_background(engine: Engine) -> threading.Thread | None:
    """Copy SQLite's write-ahead log into the database file on a thread of this process (the copy runs in
    SQLite's C code, without the GIL, beside what the process does next); None for other databases.

    PASSIVE: it takes no lock that makes a reader or a writer wait, and leaves what a reader still needs
    for a later checkpoint.  A failure is harmless (the log stays valid; the next checkpoint copies it).
    The thread is not a daemon: the interpreter lets it finish before the process exits.
    """
    if engine.dialect.name != "sqlite":
        return None

    def run() -> None:
        try:
            raw = engine.raw_connection()
            try:
                raw.driver_connection.execute("PRAGMA wal_checkpoint(PASSIVE)")
            finally:
                raw.close()
        except Exception:  # noqa: BLE001  (a busy or closed store: the next checkpoint does it)
            pass

    t = threading.Thread(target=run, name="stingcal-wal-checkpoint")
    t.start()
    return t


def migrations_dir() -> Path:
    """The Alembic script folder (top-level ``migrations/``, installed as ``stingcal_migrations``)."""
    return Path(stingcal_migrations.__file__).parent


def _config() -> "Config":
    # deferred for start-up time: Alembic
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(migrations_dir()))
    return cfg


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Bring the schema to ``revision`` (a fresh database or an old one)."""
    # deferred for start-up time: Alembic
    from alembic import command

    _migrate(engine, lambda cfg: command.upgrade(cfg, revision))


def downgrade(engine: Engine, revision: str) -> None:
    # deferred for start-up time: Alembic
    from alembic import command

    _migrate(engine, lambda cfg: command.downgrade(cfg, revision))


def _migrate(engine: Engine, step: Any) -> None:
    """Run an Alembic ``step`` in one transaction.  On SQLite the foreign keys are off while it runs (a
    migration that recreates a referenced table must be able to drop it; the pragma is a no-op inside a
    transaction, so it is set on the driver's connection before the transaction opens) and checked after."""
    cfg = _config()
    with engine.connect() as conn:
        sqlite = engine.dialect.name == "sqlite"
        if sqlite:
            conn.connection.dbapi_connection.execute("PRAGMA foreign_keys=OFF")  # type: ignore[union-attr]
        try:
            with conn.begin():
                cfg.attributes["connection"] = conn
                step(cfg)
                if sqlite:
                    broken = conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                    if broken:
                        raise StingcalError(f"the migration left {len(broken)} rows whose foreign keys point nowhere "
                                         f"(first: {tuple(broken[0])}); nothing was changed")
        finally:
            if sqlite:
                conn.connection.dbapi_connection.execute("PRAGMA foreign_keys=ON")  # type: ignore[union-attr]
    _CHECKED.discard(engine)


def current_revision(engine: Engine) -> str | None:
    """The store's schema revision (None for an empty database), read with one query."""
    with engine.connect() as conn:
        try:
            return conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
        except (OperationalError, ProgrammingError):  # no alembic_version table: never migrated
            return None


def head_revision() -> str:
    """The newest revision of the migration scripts (read by Alembic from the script folder)."""
    # deferred for start-up time: Alembic
    from alembic.script import ScriptDirectory

    return ScriptDirectory.from_config(_config()).get_current_head()


# Engines whose schema was found current in this process (the check runs once per engine, not per transaction).
_CHECKED: "weakref.WeakSet[Engine]" = weakref.WeakSet()


def check_schema(engine: Engine) -> None:
    """Raise :class:`~stingcal.errors.StingcalError` unless the store's schema is :data:`HEAD_REVISION`.

    Checked once per engine and process; an upgrade or downgrade through this module clears the mark.
    """
    if engine in _CHECKED:
        return
    cur = current_revision(engine)
    if cur != HEAD_REVISION:
        raise StingcalError(f"database schema is at revision {cur or 'none'}, this stingcal needs {HEAD_REVISION}: "
                            "run 'stingcal db upgrade' (or 'stingcal init' for a new database)")
    _CHECKED.add(engine)


def in_chunks(values: list, size: int = 500) -> Iterator[list]:
    """``values`` in slices of ``size``: an ``IN (...)`` list stays under every backend's parameter limit."""
    for i in range(0, len(values), size):
        yield values[i:i + size]


def _guard_immutable(session: Session, _ctx, _instances) -> None:  # noqa: ANN001
    """Refuse, before SQL is sent, to change or delete a row of an immutable table."""
    for obj in list(session.dirty) + list(session.deleted):
        table = getattr(getattr(obj, "__table__", None), "name", None)
        if table in IMMUTABLE_TABLES and (obj in session.deleted or session.is_modified(obj)):
            what = "delete" if obj in session.deleted else "change"
            label = getattr(obj, "label", None) or getattr(obj, "run_id", None) or getattr(obj, "session_id", None)
            raise ImmutableRecordError(f"cannot {what} {table} row {label or obj.id}: versioned records are "
                                       "immutable; fit or import a new version instead")


@contextmanager
def session_scope(engine: Engine) -> Iterator[Session]:
    """One transaction: commit on success, roll back everything on any error."""
    from sqlalchemy.orm import sessionmaker  # (the ORM: not loaded by the read-only listings)

    session = sessionmaker(bind=engine, expire_on_commit=False)()
    event.listen(session, "before_flush", _guard_immutable)
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def retry_locked(fn: Callable[[], T], attempts: int = 8, wait_s: float = 0.25) -> T:
    """Run a whole transaction again when SQLite reports the database locked past its busy timeout."""
    for i in range(attempts):
        try:
            return fn()
        except OperationalError as exc:
            if "locked" not in str(exc) or i == attempts - 1:
                raise
            time.sleep(wait_s * (i + 1))
    raise AssertionError("unreachable")
