"""Commands that set up and look after the store: init, db upgrade/current/backup, export, verify, import."""

from __future__ import annotations

from pathlib import Path

import typer

from stingcal.errors import InputDataError, Problem

from .common import (DB_HELP, RIG_HELP, TEST_HELP, WORKERS_HELP, _db_default, _store, _workers, app, domain_errors,
                     emit_json, err, out)

# ============================================================================ the store
db_app = typer.Typer(help="Database schema.", no_args_is_help=True, rich_markup_mode=None)
app.add_typer(db_app, name="db")


@app.command()
@domain_errors
def init(db: str = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """Create a new store (or bring an existing one to the current schema)."""
    rev = _store(db).upgrade()
    err.print(f"store {db or _db_default()} at schema revision {rev}")


@db_app.command("upgrade")
@domain_errors
def db_upgrade(db: str = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """Migrate the schema to the newest revision (fresh or old database)."""
    # deferred for start-up time: SQLAlchemy
    from stingcal.store.db import current_revision

    st = _store(db)
    before = current_revision(st.engine)
    rev = st.upgrade()
    err.print(f"schema {before or 'empty'} -> {rev}")


@db_app.command("current")
@domain_errors
def db_current(db: str = typer.Option(None, "--db", help=DB_HELP), as_json: bool = typer.Option(False, "--json")) -> None:
    """Print the schema revision of the database and the one this stingcal needs."""
    # deferred for start-up time: SQLAlchemy
    from stingcal.store.db import current_revision, head_revision

    d = {"current": current_revision(_store(db).engine), "head": head_revision()}
    emit_json(d) if as_json else out.print(f"current {d['current']}, head {d['head']}")


@db_app.command("backup")
@domain_errors
def db_backup(file: Path = typer.Argument(..., help="the backup file to write (never overwritten)"),
              db: str = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """Copy a SQLite store with SQLite's online backup API (safe while others write).

    A PostgreSQL store is backed up with pg_dump (the README says how); restore a SQLite backup by
    using the file as --db, after 'stingcal verify --db FILE'.
    """
    path = _store(db).backup(file)
    err.print(f"backup written: {path} ({path.stat().st_size / 1e6:.1f} MB); check it with "
              f"'stingcal verify --db {path}'")


@app.command()
@domain_errors
def export(run_ids: list[str] = typer.Argument(None, help="run ids (or --all)"),
           out_dir: Path = typer.Option(..., "--out", help="folder to write campaign folders into (OUT/RIG/...)"),
           all_runs: bool = typer.Option(False, "--all", help="every rig whole: rig.json, bench sessions, runs"),
           db: str = typer.Option(None, "--db", help=DB_HELP), rig: str = typer.Option(None, "--rig", help=RIG_HELP),
           test: str = typer.Option(None, "--test", help=TEST_HELP)) -> None:
    """Write records back from the store: the same columns and values as imported (base units, 17 digits);
    one campaign folder per rig and test entry (OUT/RIG, OUT/RIG@TEST)."""
    if not all_runs and not run_ids:
        raise InputDataError(Problem("export", "arguments", "give run ids or --all"))
    written = _store(db).export(out_dir, None if all_runs else list(run_ids), rig, test)
    err.print(f"{len(written)} file(s) written under {out_dir}")


@app.command()
@domain_errors
def verify(db: str = typer.Option(None, "--db", help=DB_HELP), as_json: bool = typer.Option(False, "--json")) -> None:
    """Check every stored hash and every reduction's inputs, like git fsck; exit 1 naming what is wrong."""
    # deferred for start-up time: rich's progress bars
    from rich.progress import Progress

    st = _store(db)
    with Progress(console=err, transient=True) as prog:
        task = prog.add_task("verifying", total=None)
        problems = st.verify(progress=lambda _rid: prog.advance(task))
    if as_json:
        emit_json({"ok": not problems, "problems": problems})
    else:
        for p in problems:
            out.print(p, markup=False)
        err.print("store verified: every hash matches" if not problems else f"{len(problems)} problem(s)")
    raise typer.Exit(1 if problems else 0)


@app.command("import")
@domain_errors
def import_(campaign: Path = typer.Argument(..., help="campaign folder"),
            db: str = typer.Option(None, "--db", help=DB_HELP), as_json: bool = typer.Option(False, "--json"),
            workers: int = typer.Option(None, "--workers", help=WORKERS_HELP)) -> None:
    """Import a campaign: validated whole first; what is already stored (same content hash) is skipped."""
    # deferred for start-up time: rich's progress bars
    from rich.progress import Progress

    st = _store(db)
    with Progress(console=err, transient=True) as prog:
        task = prog.add_task("importing", total=None)
        rep = st.import_campaign(campaign, progress=lambda label: prog.update(task, description=f"stored {label}"),
                                 workers=_workers(workers))
    d = {"rig_id": rep.rig_id, **({"test_id": rep.test_id} if rep.test_id else {}),
         "sessions_added": rep.sessions_added, "sessions_already_stored": rep.sessions_skipped,
         "runs_added": rep.runs_added, "runs_already_stored": rep.runs_skipped}
    if as_json:
        emit_json(d)
    else:
        for k, v in d.items():
            out.print(f"{k}: {', '.join(v) if isinstance(v, tuple) else v}")
