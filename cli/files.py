"""Commands on campaign folders, no store: simulate, check, convert, summary."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from stingcal.errors import InputDataError, Problem

from .common import app, domain_errors, emit_json, err, out


# ============================================================================ campaign files
@app.command()
@domain_errors
def simulate(params: Path = typer.Argument(..., help="campaign or history parameter file (.toml or .json)"),
             out_dir: Path = typer.Argument(..., help="campaign folder to write (a history: the folder of its "
                                            "campaign folders)"),
             seed: int = typer.Option(None, help="random seed (default: the file's 'seed')")) -> None:
    """Write a simulated campaign in the facility format from a parameter file.

    A history spec (a file with [[campaigns]], e.g. sample_loads/history_year.toml) writes one campaign
    folder per calibration campaign or test entry under OUT_DIR, named so that they sort in time order
    (import or process them in that order), and OUT_DIR/truth.json: the true constants at every session
    and run, and each run's true derivatives.
    """
    # deferred for start-up time: pandas
    from stingcal.simulator.history import simulate_file

    with err.status("simulating") as status:
        done = simulate_file(params, out_dir, seed=seed, progress=lambda label: status.update(f"wrote {label}"))
    what = (f"{len(done['folders'])} campaign folders and truth.json, " if done["kind"] == "history" else "")
    err.print(f"wrote {out_dir} ({what}{done['sessions']} bench sessions, {done['runs']} runs)")


@app.command()
@domain_errors
def check(folder: Path = typer.Argument(..., help="campaign folder"),
          as_json: bool = typer.Option(False, "--json", help="print problems as JSON"),
          steady: bool = typer.Option(False, "--steady", help="also demodulate every forced record and name those "
                                      "whose amplitude or phase still changes over the fitted span (slower)")
          ) -> None:
    """Validate a campaign folder against the facility formats; list every problem.

    Exit code 0 when clean, 1 when any problem was found.
    """
    # deferred for start-up time: numpy
    from stingcal.formats import check_campaign

    problems = check_campaign(folder)
    if steady and not problems:
        # deferred for start-up time: scipy (the demodulation)
        from stingcal.errors import Problem
        from stingcal.formats import load_campaign
        from stingcal.steady import unsteady_records

        problems = [Problem(str(r.source), "record", prob["detail"], kind="steady")
                    for r, prob in unsteady_records(load_campaign(folder).runs)]
    if as_json:
        emit_json([{"file": p.file, "where": p.where, "what": p.what, "kind": p.kind} for p in problems])
    else:
        for p in problems:
            out.print({"signal": "signal: ", "steady": "not steady: "}.get(p.kind, "") + str(p), markup=False)
        n_sig = sum(p.kind == "signal" for p in problems)
        n_unsteady = sum(p.kind == "steady" for p in problems)
        err.print(f"{folder}: " + ("clean" if not problems else f"{len(problems)} problem(s)" + (
            f"; {n_sig} signal problem(s): those records are imported and their reductions stored as failed"
            if n_sig else "") + (
            f"; {n_unsteady} forced record(s) not steady: they are reduced, with the problem among each one's "
            "warnings, and the finder sets them aside" if n_unsteady else "")))
    raise typer.Exit(1 if problems else 0)


@app.command()
@domain_errors
def convert(folder: Path = typer.Argument(..., help="campaign folder"),
            to: str = typer.Option(..., "--to", help="record format to write: parquet, tdms or csv"),
            out_dir: Path = typer.Option(None, "--out", help="new campaign folder (default: FOLDER-FORMAT beside it)"),
            ) -> None:
    """Write a copy of a campaign with every record in another format (the values kept exactly).

    rig.json and the bench sessions are copied as they are; headers stay the same except that a TDMS
    record's header gains its "channels" map.  The campaign is checked first; nothing is written on a problem.
    """
    # deferred for start-up time: numpy
    from rich.progress import Progress

    from stingcal.formats import convert_campaign

    fmt = to.lower()
    if fmt not in ("parquet", "tdms", "csv"):
        raise InputDataError(Problem("command line", "--to", f"{to!r} is not one of parquet, tdms, csv"))
    target = out_dir or folder.with_name(f"{folder.name}-{fmt}")
    with Progress(console=err, transient=True) as prog:
        task = prog.add_task(f"writing {fmt}", total=None)
        try:
            written = convert_campaign(folder, target, fmt,
                                       progress=lambda i, n: prog.update(task, completed=i, total=n))
        except (FileExistsError, ValueError) as exc:
            raise InputDataError(Problem(str(target), "--out", str(exc))) from None
    out.print(f"{len(written)} records written as {fmt} in {target}/runs (rig.json and bench/ copied)")


@app.command()
@domain_errors
def summary(folder: Path = typer.Argument(..., help="campaign folder"),
            as_json: bool = typer.Option(False, "--json")) -> None:
    """Summarise what a campaign folder holds."""
    # deferred for start-up time: numpy
    from stingcal.formats import load_campaign
    from stingcal.reports import campaign_summary

    s = campaign_summary(load_campaign(folder))
    if as_json:
        emit_json(s)
        return
    _print_summary(s)


def _print_summary(s: dict[str, Any]) -> None:
    rig = s["rig"]
    if rig:
        out.print(f"rig {rig['rig_id']} ({rig['plane']}), model {rig['model']}: m = {rig['mass_slug']:.4g} slug, "
                  f"W x_cg = {rig['unbalance_slugft']:.4g} slug-ft, sting gage: {rig['sting_gage_instrumented']}")
    t = Table(title="bench sessions")
    for c in ("session", "kind", "points", "started"):
        t.add_column(c)
    for b in s["bench"]:
        t.add_row(b["session_id"], b["kind"], str(b["points"]), b["started_at"])
    out.print(t)
    t = Table(title="oscillation records")
    for c in ("run", "technique", "condition", "samples", "duration [s]", "Mach", "alpha_m [deg]"):
        t.add_column(c)
    for r in s["runs"]:
        t.add_row(r["run_id"], r["technique"], r["condition"], str(r["samples"]), f"{r['duration_s']:.3g}",
                  "" if r["mach"] is None else f"{r['mach']:g}",
                  "" if r["alpha_m_deg"] is None else f"{r['alpha_m_deg']:.3g}")
    out.print(t)
