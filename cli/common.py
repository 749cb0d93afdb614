"""What every command of the ``stingcal`` command line shares: the Typer app, the consoles (stdout for
data, stderr for messages), the one-line error handling, JSON output and the store handles.

The BLAS thread setting below must run before numpy loads: :mod:`stingcal_cli.main` imports this
module first.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path
from typing import Any, Callable

# The per-record linear algebra works on small matrices, where a BLAS thread pool costs more than it gives and,
# with one worker process per core (--workers), oversubscribes the machine: 1,010 runs reduce in 4.9 s on one
# BLAS thread against 7.5 s on two (benchmarks/README.md).  Set before numpy loads; the environment may override.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import typer  # noqa: E402
from rich.console import Console  # noqa: E402

from stingcal.batch import default_workers  # noqa: E402
from stingcal.errors import InputDataError, Problem, StingcalError  # noqa: E402

app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_show_locals=False,
                  no_args_is_help=True, help="Calibrate, tare and reduce dynamic-stability rig data.")
out = Console(highlight=False, soft_wrap=True, markup=False)  # "[s]", "[deg]" are units, not styles
if not out.is_terminal or out.width < 220:
    out = Console(highlight=False, soft_wrap=True, width=220, markup=False)  # wide tables stay readable piped
err = Console(stderr=True, highlight=False, soft_wrap=True, markup=False)

DB_HELP = "SQLite file or SQLAlchemy URL (default: $STINGCAL_DB or stingcal.sqlite)"
RIG_HELP = "the run's rig, where its id alone names runs of several rigs"
TEST_HELP = ("the run's test entry (rig.json's test_id), where its id alone names runs of several; "
             "--test '' is the runs of no test entry")


def _db_default() -> str:
    return os.environ.get("STINGCAL_DB", "stingcal.sqlite")


#: set by the --debug option: show a traceback instead of the one-line message
DEBUG = {"on": os.environ.get("STINGCAL_DEBUG") == "1"}


def domain_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn library errors into one stderr line and exit code 1; any other error into one line naming
    it (exit 2) unless --debug asks for the traceback.  No traceback reaches a user by default."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort, typer.BadParameter, KeyboardInterrupt):
            raise
        except StingcalError as exc:
            if DEBUG["on"]:
                raise
            err.print(f"error: {exc}", markup=False)
            raise typer.Exit(1) from None
        except Exception as exc:  # noqa: BLE001  (a bug or an input nobody foresaw: say so, keep the trace for --debug)
            if DEBUG["on"]:
                raise
            err.print(f"internal error: {type(exc).__name__}: {exc} (this is a stingcal bug or an input it does "
                      "not foresee; run again with --debug for the traceback and report it)", markup=False)
            raise typer.Exit(2) from None

    return wrapper


@app.callback()
def _options(debug: bool = typer.Option(False, "--debug", help="show the Python traceback of an error")) -> None:
    """Calibrate, tare and reduce dynamic-stability rig data."""
    DEBUG["on"] = DEBUG["on"] or debug


#: a JSON document with a list longer than this is written compactly (the C encoder; indenting 1,000 runs costs 0.3 s)
COMPACT_JSON_ITEMS = 50


def emit_json(obj: Any) -> None:
    """Write one JSON document to stdout (indented, or compact when it holds a campaign's worth of runs)."""
    long = isinstance(obj, list) and len(obj) > COMPACT_JSON_ITEMS or (
        isinstance(obj, dict) and any(isinstance(v, list) and len(v) > COMPACT_JSON_ITEMS for v in obj.values()))
    sys.stdout.write(json.dumps(obj, indent=None if long else 2, default=str) + "\n")


def default_sample() -> Path:
    """The shipped sample campaign: ./sample_loads/paper_rig, else the source checkout's."""
    here = Path("sample_loads/paper_rig")
    if here.is_dir():
        return here
    return Path(__file__).resolve().parents[1] / "sample_loads" / "paper_rig"


def default_history() -> Path:
    """The shipped year-long history: ./sample_loads/history_year, else the source checkout's."""
    here = Path("sample_loads/history_year")
    if here.is_dir():
        return here
    return Path(__file__).resolve().parents[1] / "sample_loads" / "history_year"


WORKERS_HELP = "processes that read and reduce records (default: the machine's cores; 1: this process only)"


def _workers(workers: int | None) -> int:
    if workers is not None and workers < 1:
        raise InputDataError(Problem("command line", "--workers", f"must be at least 1, found {workers}"))
    return default_workers() if workers is None else workers


def _store(db: str | None):
    # deferred for start-up time: SQLAlchemy
    from stingcal.store.repository import Store

    return Store(db or _db_default())


def _catalog(db: str | None):
    """The store for a command that only lists or compares (no ORM loaded: see stingcal.store.catalog)."""
    # deferred for start-up time: SQLAlchemy
    from stingcal.store.catalog import Catalog

    return Catalog(db or _db_default())

