"""The ``stingcal`` command line: a thin Typer layer over the library.

stdout carries data only (tables or ``--json``); messages and progress go to
stderr.  Exit codes: 0 success, 1 a domain error (one line naming the file,
field and value), 2 usage.
"""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path
from typing import Any, Callable

import typer
from rich.console import Console
from rich.table import Table

from stingcal.errors import StingcalError

app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_show_locals=False,
                  no_args_is_help=True, help="Calibrate, tare and reduce dynamic-stability rig data.")
out = Console(highlight=False, soft_wrap=True)
err = Console(stderr=True, highlight=False, soft_wrap=True)


def domain_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn library errors into one stderr line and exit code 1."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except StingcalError as exc:
            err.print(f"error: {exc}", markup=False)
            raise typer.Exit(1) from None

    return wrapper


def emit_json(obj: Any) -> None:
    """Write one JSON document to stdout."""
    sys.stdout.write(json.dumps(obj, indent=2, default=str) + "\n")


def default_sample() -> Path:
    """The shipped sample campaign: ./sample_loads/paper_rig, else the source checkout's."""
    here = Path("sample_loads/paper_rig")
    if here.is_dir():
        return here
    return Path(__file__).resolve().parents[1] / "sample_loads" / "paper_rig"


@app.command()
@domain_errors
def simulate(params: Path = typer.Argument(..., help="campaign parameter file (.toml or .json)"),
             out_dir: Path = typer.Argument(..., help="campaign folder to write"),
             seed: int = typer.Option(None, help="random seed (default: the file's 'seed')")) -> None:
    """Write a simulated campaign in the facility format from a parameter file."""
    from stingcal.simulator import load_spec, simulate_campaign

    spec = load_spec(params)
    n = len(spec.bench) + len(spec.runs)
    with err.status(f"simulating {n} sessions and runs") as status:
        simulate_campaign(spec, out_dir, seed=seed, progress=lambda label: status.update(f"wrote {label}"))
    err.print(f"wrote {out_dir} ({len(spec.bench)} bench sessions, {len(spec.runs)} runs)")


@app.command()
def check(folder: Path = typer.Argument(..., help="campaign folder"),
          as_json: bool = typer.Option(False, "--json", help="print problems as JSON")) -> None:
    """Validate a campaign folder against the facility formats; list every problem.

    Exit code 0 when clean, 1 when any problem was found.
    """
    from stingcal.formats import check_campaign

    problems = check_campaign(folder)
    if as_json:
        emit_json([{"file": p.file, "where": p.where, "what": p.what} for p in problems])
    else:
        for p in problems:
            out.print(str(p), markup=False)
        err.print(f"{folder}: {'clean' if not problems else f'{len(problems)} problem(s)'}")
    raise typer.Exit(1 if problems else 0)


@app.command()
@domain_errors
def summary(folder: Path = typer.Argument(..., help="campaign folder"),
            as_json: bool = typer.Option(False, "--json")) -> None:
    """Summarise what a campaign folder holds."""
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


@app.command()
@domain_errors
def demo(campaign: Path = typer.Option(None, help="campaign folder (default: the shipped sample)"),
         as_json: bool = typer.Option(False, "--json")) -> None:
    """The main job on the shipped sample campaign: check it, then summarise and reduce it."""
    from stingcal.formats import check_campaign, load_campaign
    from stingcal.reports import campaign_summary

    folder = campaign or default_sample()
    problems = check_campaign(folder)
    if problems:
        for p in problems:
            err.print(str(p), markup=False)
        raise typer.Exit(1)
    err.print(f"{folder}: format check clean")
    s = campaign_summary(load_campaign(folder))
    if as_json:
        emit_json(s)
    else:
        _print_summary(s)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
