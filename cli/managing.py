"""Managing a rig's calibrations: what is due (status) and the results as a table (results)."""

from __future__ import annotations

import sys
from datetime import datetime, timezone
from pathlib import Path

import typer

from stingcal.errors import InputDataError, Problem

from .common import DB_HELP, _store, app, domain_errors, emit_json, err
from .tables import _print_status


def _time(value: str | None, option: str) -> datetime | None:
    """An ISO 8601 date or time (UTC when it names no zone)."""
    if value is None:
        return None
    try:
        when = datetime.fromisoformat(value)
    except ValueError:
        raise InputDataError(Problem(option, value, "expected an ISO 8601 date or time, e.g. 2026-06-01 or "
                                     "2026-06-01T08:00:00Z")) from None
    return when if when.tzinfo else when.replace(tzinfo=timezone.utc)


@app.command()
@domain_errors
def status(rig: str = typer.Option(None, "--rig", help="one rig (default: every rig in the store)"),
           at: str = typer.Option(None, "--at", help="the moment to judge at, ISO 8601 (default: now, UTC)"),
           db: str = typer.Option(None, "--db", help=DB_HELP),
           as_json: bool = typer.Option(False, "--json")) -> None:
    """What is due: for each rig, the calibration and tare in effect, their age in days and in wind runs
    reduced with them against the rig's policy (rig.json 'policy'), the last check session's verdict, and
    whether recalibration is due and why.

    In effect: the latest approved version effective by then (else the latest of any state, said so). Due:
    older than recalibrate_after_days, more than recalibrate_after_runs wind runs reduced with it, or the
    last check session against the calibration failed. Without a policy nothing is due by age or count.
    Exit code 0 whether or not something is due (--json's "due" says).
    """
    rows = _store(db).status(rig, _time(at, "--at"))
    if as_json:
        emit_json({"rigs": rows})
        return
    if not rows:
        err.print("no rigs in the store: import a campaign first")
    _print_status(rows)


@app.command()
@domain_errors
def results(rig: str = typer.Option(None, "--rig", help="one rig (default: every rig)"),
            since: str = typer.Option(None, "--since", help="runs recorded at or after this ISO 8601 date or time"),
            fmt: str = typer.Option("csv", "--format", help="csv, parquet or json"),
            out_file: Path = typer.Option(None, "--out", help="file to write (default: stdout; Parquet needs one)"),
            db: str = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """One row per run with its latest reduction, for a plotting tool or a database: rig, test entry, run,
    time, condition, Mach, alpha, each derivative with its standard error, 95 % interval and dof, the sting
    correction, the versions and their states, the warnings.

    Column names end in their unit as the formats sheet writes them (alpha_m_deg, D_ftlbs_per_rad,
    frequency_rad_per_s); a statistic is named QUANTITY_STAT_UNIT (D_stderr_ftlbs_per_rad,
    M_alpha_ci95_lo_ftlb_per_rad). A numeric column without a unit suffix is dimensionless (mach, the
    coefficients Cmq_plus_Cmalphadot and Cmalpha and their _stderr/_ci95_lo/_ci95_hi, every _dof,
    sting_eps_abs, stderr_scale). The units in words: the JSON's "units" map and the Parquet schema's
    "stingcal:units" metadata ("1": dimensionless). Times are ISO 8601 UTC; warnings are joined by " | ".
    """
    # deferred for start-up time: pandas (CSV, Parquet)
    from stingcal.store.results import RESULT_FORMATS, write_results

    if fmt not in RESULT_FORMATS:
        raise typer.BadParameter(f"{fmt!r}: choose one of {', '.join(RESULT_FORMATS)}", param_hint="--format")
    table = _store(db).results_table(rig, _time(since, "--since"))
    if not table["rows"]:
        err.print("no reduced runs" + (f" of rig {rig}" if rig else "") + (f" recorded since {since}" if since else "")
                  + " in the store ('stingcal reduce --all' or 'stingcal process' makes them)")
    text = write_results(table, fmt, out_file)
    if text is not None:
        sys.stdout.write(text)
    if out_file is not None:
        err.print(f"wrote {out_file} ({len(table['rows'])} runs, {len(table['columns'])} columns)")
