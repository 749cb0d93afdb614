"""The ``stingcal`` command line: a thin Typer layer over the library.

stdout carries data only (tables or ``--json``); messages and progress go to
stderr.  Exit codes: 0 success, 1 a domain error (one line naming the file,
field and value), 2 usage.
"""

from __future__ import annotations

import cmath
import functools
import json
import math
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
    from stingcal.tare import default_sting_source

    return default_sting_source(rig.sting_gage_instrumented, record)


bench_app = typer.Typer(help="Bench calibration: known-load sessions to constants.", no_args_is_help=True,
                        rich_markup_mode=None)
tare_app = typer.Typer(help="Vacuum tare: I_y, omega_nf and M_thetadot_f with the sting correction.",
                       no_args_is_help=True, rich_markup_mode=None)
app.add_typer(bench_app, name="bench")
app.add_typer(tare_app, name="tare")


def _calset_table(cs: Any) -> Table:
    t = Table(title="bench constants (95 % interval from the t distribution)")
    for col in ("constant", "value", "stderr", "95 % interval", "unit"):
        t.add_column(col)
    for n, e in cs.estimates.items():
        t.add_row(n, f"{e.value:.7g}", f"{e.stderr:.2g}", f"[{e.ci95[0]:.6g}, {e.ci95[1]:.6g}]", e.unit)
    return t


def _fits_table(cs: Any) -> Table:
    t = Table(title="fits and diagnostics")
    for col in ("kind", "response", "n", "resid sd", "PRESS", "cond", "RESET p", "BP p", "outliers"):
        t.add_column(col)
    for kind, fl in cs.fits.items():
        for f in fl:
            d = f.diagnostics
            t.add_row(kind, f.response, str(f.n), f"{f.resid_std:.3g}", f"{f.press:.3g}", f"{d.condition_number:.3g}",
                      "" if d.reset_p is None else f"{d.reset_p:.3g}", "" if d.bp_p is None else f"{d.bp_p:.3g}",
                      ", ".join(map(str, d.outliers)))
    return t


def _write_bench_plots(cs: Any, plots: Path | None) -> None:
    if plots:
        from stingcal.reports import plot_calibration

        for p in plot_calibration(cs, plots):
            err.print(f"plot: {p}")


def _report_calset(cs: Any) -> None:
    out.print(_calset_table(cs))
    out.print(_fits_table(cs))
    if cs.reciprocity is not None:
        r = cs.reciprocity
        out.print(f"reciprocity dtheta_s/dF + dz/dM = {r.value:.3g} +- {r.stderr:.2g} rad/lb "
                  f"(95 % interval [{r.ci95[0]:.3g}, {r.ci95[1]:.3g}]; 0 expected)")
    for w in cs.warnings:
        err.print(f"warning: {w}")


@bench_app.command("fit")
@domain_errors
def bench_fit(campaign: Path = typer.Argument(..., help="campaign folder"),
              as_json: bool = typer.Option(False, "--json"),
              plots: Path = typer.Option(None, help="folder for PNG plots of each fit with its residuals"),
              out_file: Path = typer.Option(None, "--out", help="write the bench constants (JSON)"),
              add: list[str] = typer.Option([], "--add", help="KIND:TERM to add to that kind's model and test "
                                            "(e.g. beam:unload, beam:applied_moment_ftlb^2, flexure_angle:time_s)")
              ) -> None:
    """Fit every bench session of a campaign (statsmodels OLS) and report constants and diagnostics."""
    from stingcal.calibration import calibrate, compare_extensions, extend_models
    from stingcal.formats import load_campaign

    extra: dict[str, list[str]] = {}
    for item in add:
        kind, _, term = item.partition(":")
        if not term:
            raise InputDataError(Problem("--add", item, "expected KIND:TERM, e.g. beam:unload"))
        extra.setdefault(kind, []).append(term)
    sessions = load_campaign(campaign).bench
    cs = calibrate(sessions, extend_models(extra) if extra else None)
    comparisons = compare_extensions(sessions, extra) if extra else []
    if out_file:
        from stingcal.reduction import write_constants
        from stingcal.tare import calibration_constants

        write_constants(out_file, calibration_constants(cs), note="bench constants; I_y not yet fitted")
        err.print(f"wrote {out_file}")
    _write_bench_plots(cs, plots)
    if as_json:
        emit_json({**cs.to_dict(), "added_terms": comparisons})
        return
    _report_calset(cs)
    for row in comparisons:
        coefs = ", ".join(f"{t} = {v['value']:.4g} +- {v['stderr']:.2g}" for t, v in row["coefficients"].items())
        out.print(f"{row['kind']} {row['response']}: adding {', '.join(row['added'])}: F = {row['F']:.3g}, "
                  f"p = {row['p_value']:.3g} ({coefs})")


@tare_app.command("fit")
@domain_errors
def tare_fit(campaign: Path = typer.Argument(..., help="campaign folder (bench sessions and vacuum/bench runs)"),
             sting: str = typer.Option(None, help="sting motion: measured, calculated or none"),
             as_json: bool = typer.Option(False, "--json"),
             plots: Path = typer.Option(None, help="folder for the tare plot (PNG)"),
             out_file: Path = typer.Option(None, "--out", help="write calibration + tare constants (JSON)")) -> None:
    """Fit the bench sessions, then the tare from the vacuum and damper runs, corrected and rigid side by side."""
    from stingcal.calibration import calibrate
    from stingcal.formats import load_campaign
    from stingcal.tare import combine_constants, tare_campaign

    camp = load_campaign(campaign)
    cs = calibrate(camp.bench)
    with err.status("fitting the tare"):
        tf = tare_campaign(camp, cs, sting)
    if out_file:
        from stingcal.reduction import write_constants

        write_constants(out_file, combine_constants(cs, tf), note=f"bench + tare ({tf.sting_source} sting)")
        err.print(f"wrote {out_file}")
    if plots:
        from stingcal.reports import plot_tare

        err.print(f"plot: {plot_tare(tf, plots / 'tare.png')}")
    if as_json:
        emit_json({"calibration": cs.to_dict(), "tare": tf.to_dict()})
        return
    t = Table(title="vacuum tare (sting-corrected | rigid sting)")
    for col in ("quantity", "corrected", "rigid sting", "unit"):
        t.add_column(col)
    rg = tf.rigid
    rows = [("omega_nf", tf.omega_nf, tf.omega_nf_se, rg.omega_nf if rg else None, "rad/s"),
            ("I_y", tf.I_y, tf.I_y_se, rg.I_y if rg else None, "slug-ft^2"),
            ("M_thetadot_f", tf.M_thetadot_f, tf.M_thetadot_f_se, rg.M_thetadot_f if rg else None, "ft-lb-s/rad")]
    if tf.J_t is not None:
        rows.append(("J_t (sting tip)", tf.J_t, tf.J_t_se, None, "slug-ft^2"))
    for name, v, se, r, unit in rows:
        t.add_row(name, f"{v:.6g} +- {se:.2g}", "" if r is None else f"{r:.6g}", unit)
    out.print(t)
    t = Table(title="records")
    for col in ("run", "technique", "condition", "omega [rad/s]", "I_y corrected", "I_y rigid", "|eps|",
                "Gamma [deg]", "damper known", "damper fitted"):
        t.add_column(col)
    for r, q in zip(tf.records, rg.records if rg else tf.records):
        t.add_row(r.run_id, r.technique, r.condition, f"{abs(r.s.imag):.4g}", f"{r.I_y:.6g} +- {r.I_y_se:.1g}",
                  f"{q.I_y:.6g}", f"{abs(r.eps):.4f}", f"{math.degrees(cmath.phase(r.eps)):.3f}",
                  "" if r.damper_known is None else f"{r.damper_known:.4g}",
                  "" if r.damper_fit is None else f"{r.damper_fit:.4g} +- {r.damper_se:.1g}")
    out.print(t)
    verdict = "consistent with one I_y" if tf.one_I_y else "NOT consistent with one I_y"
    out.print(f"records {verdict} (chi2 = {tf.chi2:.3g} on {tf.dof} dof, p = {tf.p_one_I_y:.3g}); "
              f"rigid sting: p = {rg.p_one_I_y:.3g}" if rg else "")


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
         reports: Path = typer.Option(Path("stingcal-reports"), help="folder for plots"),
         as_json: bool = typer.Option(False, "--json")) -> None:
    """The main job on the shipped sample campaign: check, bench fits, tare, reduce every run.

    Prints the constants and each run's coefficients, sting-corrected beside uncorrected.
    """
    from rich.progress import track

    from stingcal.calibration import calibrate
    from stingcal.formats import check_campaign, load_campaign
    from stingcal.reduction import reduce_record
    from stingcal.reports import campaign_summary, plot_calibration, plot_tare
    from stingcal.tare import combine_constants, tare_campaign

    folder = campaign or default_sample()
    problems = check_campaign(folder)
    if problems:
        for p in problems:
            err.print(str(p), markup=False)
        raise typer.Exit(1)
    err.print(f"{folder}: format check clean")
    camp = load_campaign(folder)
    s = campaign_summary(camp)
    cs = calibrate(camp.bench)
    with err.status("fitting the tare"):
        tf = tare_campaign(camp, cs)
    consts = combine_constants(cs, tf)
    rows = []
    for r in track(camp.runs, description="reducing", console=err, transient=True):
        rows.append(reduce_record(r, camp.model_for(r), consts, plane=camp.rig.plane,
                                  sting=_default_sting(camp.rig, r)).to_dict())
    s.update(calibration=cs.to_dict(), tare=tf.to_dict(), reductions=rows)
    plots = plot_calibration(cs, reports) + [plot_tare(tf, reports / "tare.png")]
    if as_json:
        emit_json(s)
        return
    _print_summary(s)
    _report_calset(cs)
    out.print(f"tare ({tf.sting_source} sting): omega_nf = {tf.omega_nf:.5g} +- {tf.omega_nf_se:.2g} rad/s, "
              f"I_y = {tf.I_y:.6g} +- {tf.I_y_se:.2g} slug-ft^2, M_thetadot_f = {tf.M_thetadot_f:.4g} +- "
              f"{tf.M_thetadot_f_se:.2g} ft-lb-s/rad; rigid-sting omega_nf would be {tf.rigid.omega_nf:.5g} rad/s; "
              f"records {'consistent' if tf.one_I_y else 'NOT consistent'} with one I_y (p = {tf.p_one_I_y:.2g})")
    out.print(_reduce_table(rows))
    err.print(f"plots: {reports}/ ({len(plots)} PNG files)")


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
