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

from stingcal.errors import InputDataError, Problem, StingcalError

app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_show_locals=False,
                  no_args_is_help=True, help="Calibrate, tare and reduce dynamic-stability rig data.")
out = Console(highlight=False, soft_wrap=True)
if not out.is_terminal or out.width < 160:
    out = Console(highlight=False, soft_wrap=True, width=170)  # wide tables stay readable when piped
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


def _reduce_table(rows: list[dict[str, Any]]) -> Table:
    t = Table(title="reduction (sting-corrected | uncorrected)")
    for col in ("run", "tech", "cond", "sting", "Gamma [deg]", "D [ft-lb-s/rad]", "D uncorr",
                "M_alpha [ft-lb/rad]", "M_alpha uncorr", "Cmq+Cmalphadot", "Cmalpha"):
        t.add_column(col)

    def f(v: Any, fmt: str = ".4g") -> str:
        return "" if v is None else format(v["value"] if isinstance(v, dict) else v, fmt)

    def pm(v: Any) -> str:
        return "" if v is None else f"{v['value']:.4g} +- {v['stderr']:.2g}"

    for r in rows:
        damp = r.get("Cmq_plus_Cmalphadot", r.get("Cnr_minus_Cnbetadot_cos_alpha"))
        stiff = r.get("Cmalpha", r.get("Cnbeta_cos_alpha"))
        t.add_row(r["run_id"], r["technique"], r["condition"], r["sting"]["source"], f(r["sting"]["Gamma_deg"], ".3f"),
                  pm(r["D_ftlbs_per_rad"]), f(r["uncorrected"]["D"]), pm(r["M_alpha_ftlb_per_rad"]),
                  f(r["uncorrected"]["M_alpha"]), pm(damp), pm(stiff))
    return t


def _default_sting(rig: Any, record: Any) -> str:
    return "measured" if rig.sting_gage_instrumented and "sting_V" in record.channels else "calculated"


@app.command()
@domain_errors
def reduce(record: Path = typer.Argument(..., help="oscillation record runs/NAME.csv (header beside it)"),
           constants: Path = typer.Option(..., "--constants", "-c", help="constants JSON (calibration + tare)"),
           rig: Path = typer.Option(None, help="rig.json (default: the record's campaign folder)"),
           sting: str = typer.Option(None, help="sting motion: measured, calculated or none "
                                                "(default: measured when the sting bridge is recorded)"),
           as_json: bool = typer.Option(False, "--json")) -> None:
    """Reduce one record to D, M_alpha and coefficients, with the sting correction and uncertainty."""
    from dataclasses import replace as dc_replace

    from stingcal.formats import read_rig, read_run
    from stingcal.reduction import load_constants, reduce_record

    rec = read_run(record)
    rig_obj = read_rig(rig or record.resolve().parent.parent / "rig.json")
    if rec.header.rig_id != rig_obj.rig_id:
        raise InputDataError(Problem(str(record.with_suffix(".json")), "field rig_id",
                                     f"rig {rec.header.rig_id!r} is not the rig in rig.json ({rig_obj.rig_id!r})"))
    model = dc_replace(rig_obj.model, **rec.header.model_overrides)
    red = reduce_record(rec, model, load_constants(constants), plane=rig_obj.plane,
                        sting=sting or _default_sting(rig_obj, rec))
    d = red.to_dict()
    if as_json:
        emit_json(d)
    else:
        out.print(_reduce_table([d]))
        for n in red.notes:
            err.print(f"note: {n}")


@app.command()
@domain_errors
def demo(campaign: Path = typer.Option(None, help="campaign folder (default: the shipped sample)"),
         as_json: bool = typer.Option(False, "--json")) -> None:
    """The main job on the shipped sample campaign: check it, summarise it, reduce every run.

    Until bench and tare fits exist the constants come from the campaign's
    ``<name>.constants.json`` beside the folder (the simulator's truth).
    """
    from rich.progress import track

    from stingcal.formats import check_campaign, load_campaign
    from stingcal.reduction import load_constants, reduce_record
    from stingcal.reports import campaign_summary

    folder = campaign or default_sample()
    problems = check_campaign(folder)
    if problems:
        for p in problems:
            err.print(str(p), markup=False)
        raise typer.Exit(1)
    err.print(f"{folder}: format check clean")
    camp = load_campaign(folder)
    s = campaign_summary(camp)
    consts_path = folder.parent / f"{folder.name}.constants.json"
    rows = []
    if consts_path.exists() and camp.rig is not None:
        consts = load_constants(consts_path)
        for r in track(camp.runs, description="reducing", console=err, transient=True):
            rows.append(reduce_record(r, camp.model_for(r), consts, plane=camp.rig.plane,
                                      sting=_default_sting(camp.rig, r)).to_dict())
    s["reductions"] = rows
    if as_json:
        emit_json(s)
        return
    _print_summary(s)
    if rows:
        out.print(_reduce_table(rows))
        err.print(f"constants: {consts_path} (simulator truth; bench/tare fits replace it in a later release)")


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
