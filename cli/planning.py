"""What to measure next: ``plan bench`` (and ``plan wind``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from stingcal.errors import InputDataError, Problem

from .common import DB_HELP, _store, app, domain_errors, emit_json, err, out
from .tables import print_plan

plan_app = typer.Typer(help="What to measure next: bench points, wind repeats.", no_args_is_help=True,
                       rich_markup_mode=None)
app.add_typer(plan_app, name="plan")


def _parse_limits(limits: list[str]) -> dict[str, float]:
    """``COLUMN=VALUE`` pairs (canonical bench columns, base units)."""
    out_: dict[str, float] = {}
    for item in limits:
        col, sep, val = item.partition("=")
        try:
            out_[col.strip()] = float(val)
        except ValueError:
            sep = ""
        if not sep:
            raise InputDataError(Problem("--limit", repr(item), "expected COLUMN=VALUE in base units, e.g. "
                                         "applied_moment_ftlb=15"))
    return out_


@plan_app.command("bench")
@domain_errors
def plan_bench(rig: str = typer.Option(..., help="the rig in the store"),
               target: str = typer.Option(None, help="a constant (K_b, M_theta_f, dz_dF...) or KEY@RUN "
                                                     "(Cmq_plus_Cmalphadot@R-0008; default: the first wind run's)"),
               points: int = typer.Option(6, "--points", help="how many points to add"),
               criterion: str = typer.Option("A", help="A: the target's variance; D: the determinant of the "
                                                       "information of the regressions it depends on"),
               calibration: str = typer.Option(None, help="plan for this calibration (default: the one in effect)"),
               limits: list[str] = typer.Option([], "--limit", help="COLUMN=VALUE: the largest load to plan at "
                                                "[base units]; beyond the policy's full scale is refused"),
               kinds: list[str] = typer.Option([], "--kind", help="only these session kinds"),
               levels: int = typer.Option(9, help="levels per load in the candidate grid"),
               simulate: bool = typer.Option(False, "--simulate", help="check the plan by simulating it"),
               repeats: int = typer.Option(100, help="--simulate: how many times"),
               seed: int = typer.Option(0, help="--simulate: the noise's seed"),
               out_dir: Path = typer.Option(None, "--out", help="write the planned sessions to fill in here"),
               db: str = typer.Option(None, "--db", help=DB_HELP),
               as_json: bool = typer.Option(False, "--json")) -> None:
    """The bench points that shrink a target's standard error most, as sessions to fill in."""
    # deferred for start-up time: numpy, statsmodels
    from stingcal.plan.campaign import bench_plan, write_templates

    st = _store(db)
    plan, inp = bench_plan(st, rig, target=target, points=points, criterion=criterion, calibration=calibration,
                           limits=_parse_limits(limits), levels=levels, kinds=kinds or None,
                           simulate=repeats if simulate else 0, seed=seed)
    d = plan.to_dict()
    d["calibration"], d["tare"] = inp.calibration, inp.tare
    if out_dir:
        d["sessions_written"] = [str(p) for p in write_templates(plan, inp, out_dir)]
    if as_json:
        emit_json(d)
        return
    print_plan(d)
    for p in d.get("sessions_written", []):
        err.print(f"session to fill in: {p} (readings empty: 'stingcal check' refuses it until they are read)")


@plan_app.command("wind")
@domain_errors
def plan_wind(rig: str = typer.Option(..., help="the rig in the store"),
              target_stderr: float = typer.Option(..., "--target-stderr", help="the standard error wanted on the "
                                                  "mean of each condition [the target's unit, 1/rad for "
                                                  "Cmq_plus_Cmalphadot]"),
              target: str = typer.Option("Cmq_plus_Cmalphadot", help="the reduced number"),
              calibration: str = typer.Option(None, help="pin the calibration (with --tare)"),
              tare: str = typer.Option(None, help="pin the tare (with --calibration)"),
              db: str = typer.Option(None, "--db", help=DB_HELP),
              as_json: bool = typer.Option(False, "--json")) -> None:
    """Repeats per alpha and Mach for a target uncertainty, and what repeats cannot shrink (the versions' share)."""
    # deferred for start-up time: numpy, statsmodels
    from stingcal.plan.campaign import wind_plan

    d = wind_plan(_store(db), rig, target_stderr, target, calibration, tare).to_dict()
    if as_json:
        emit_json(d)
        return
    u = d["unit"]
    t = Table(title=f"repeats for a standard error of {d['target_stderr']:.3g} {u} on {d['target']} "
                    f"(each condition's mean; shares in {u})")
    for c in ("alpha [deg]", "Mach", "runs", "repeats needed", "to add", f"stderr now [{u}]", f"after [{u}]",
              f"bench [{u}]", f"tare [{u}]", f"per run [{u}]"):
        t.add_column(c)
    for p in d["points"]:
        t.add_row(f"{p['alpha_deg']:g}", f"{p['mach']:g}", ", ".join(p["runs"]),
                  "unreachable" if p["repeats_needed"] is None else str(p["repeats_needed"]),
                  "" if p["repeats_to_add"] is None else str(p["repeats_to_add"]), f"{p['stderr_now']:.3g}",
                  f"{p['stderr_after']:.3g}", f"{p['stderr_bench']:.3g}", f"{p['stderr_tare']:.3g}",
                  f"{p['stderr_per_run']:.3g}")
    out.print(t)
    err.print("bench and tare shares are common to every repeat (the versions'): repeats cannot shrink them")
    for n in d["notes"]:
        err.print(f"note: {n}")
