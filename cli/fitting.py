"""Versions: bench and tare fits (folder or store), check-load sessions against them, approve, retire."""

from __future__ import annotations

import cmath
import math
from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from stingcal.errors import InputDataError, Problem

from .common import DB_HELP, TEST_HELP, _store, app, domain_errors, emit_json, err, out

# ---------------------------------------------------------------------------- bench and tare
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
    for col in ("kind", "response", "n", "resid sd [response's unit]", "PRESS [response's unit^2]", "cond",
                "RESET p", "BP p", "outliers"):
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
        # deferred for start-up time: matplotlib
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


def _parse_add(add: list[str]) -> dict[str, list[str]]:
    extra: dict[str, list[str]] = {}
    for item in add:
        kind, _, term = item.partition(":")
        if not term:
            raise InputDataError(Problem("--add", item, "expected KIND:TERM, e.g. beam:unload"))
        extra.setdefault(kind, []).append(term)
    return extra


@bench_app.command("fit")
@domain_errors
def bench_fit(campaign: Path = typer.Argument(None, help="campaign folder (folder mode: nothing is stored)"),
              rig: str = typer.Option(None, help="store mode: fit this rig's stored sessions into a new version"),
              sessions: list[str] = typer.Option([], "--session", help="store mode: only these session ids"),
              db: str = typer.Option(None, "--db", help=DB_HELP),
              as_json: bool = typer.Option(False, "--json"),
              plots: Path = typer.Option(None, help="folder for PNG plots of each fit with its residuals"),
              out_file: Path = typer.Option(None, "--out", help="folder mode: write the bench constants (JSON)"),
              add: list[str] = typer.Option([], "--add", help="KIND:TERM to add to that kind's model and test "
                                            "(e.g. beam:unload, beam:applied_moment_ftlb^2, flexure_angle:time_s)"),
              with_terms: list[str] = typer.Option([], "--with", help="catalogue terms the calibration includes, "
                                                   "comma-separated (e.g. hysteresis:beam,bridge_nonlinearity:sting); "
                                                   "the load-dependent stiffness is always in; see diagnose --catalogue")
              ) -> None:
    """Fit bench sessions (statsmodels OLS): constants, uncertainty, diagnostics.

    Folder mode (CAMPAIGN given) fits a campaign's sessions and stores nothing; store mode (--rig) fits the
    stored sessions of a rig into a new draft calibration version.
    """
    # deferred for start-up time: statsmodels
    from stingcal.calibration import calibrate, compare_extensions, extend_models
    from stingcal.effects import DEFAULT_CALIBRATION_TERMS, parse_terms
    from stingcal.formats import load_campaign

    extra = _parse_add(add)
    models = extend_models(extra) if extra else None
    terms = DEFAULT_CALIBRATION_TERMS + parse_terms(with_terms) if with_terms else None
    if terms is not None and models is not None:
        raise InputDataError(Problem("bench fit", "--add and --with", "use one: --with for catalogue terms, "
                                     "--add to test a regression term against the default model"))
    label = None
    if rig:
        label, cs = _store(db).fit_bench(rig, sessions or None, models=models, terms=terms)
        err.print(f"stored calibration {label} (draft): approve it with 'stingcal approve {label}'")
        comparisons: list[dict] = []
    elif campaign:
        bench = load_campaign(campaign).bench
        cs = calibrate(bench, models, terms)
        comparisons = compare_extensions(bench, extra) if extra else []
    else:
        raise InputDataError(Problem("bench fit", "arguments", "give a CAMPAIGN folder or --rig RIG_ID"))
    if out_file:
        # deferred for start-up time: scipy
        from stingcal.reduction import write_constants
        from stingcal.tare import calibration_constants

        write_constants(out_file, calibration_constants(cs), note="bench constants; I_y not yet fitted")
        err.print(f"wrote {out_file}")
    _write_bench_plots(cs, plots)
    if as_json:
        emit_json({**({"version": label} if label else {}), **cs.to_dict(), "added_terms": comparisons})
        return
    _report_calset(cs)
    for row in comparisons:
        coefs = ", ".join(f"{t} = {v['value']:.4g} +- {v['stderr']:.2g}" for t, v in row["coefficients"].items())
        out.print(f"{row['kind']} {row['response']}: adding {', '.join(row['added'])}: F = {row['F']:.3g}, "
                  f"p = {row['p_value']:.3g} ({coefs})")


@tare_app.command("fit")
@domain_errors
def tare_fit(campaign: Path = typer.Argument(None, help="campaign folder (folder mode: nothing is stored)"),
             rig: str = typer.Option(None, help="store mode: fit this rig's stored vacuum/bench runs"),
             calibration: str = typer.Option(None, help="store mode: calibration version (default: the newest)"),
             runs: list[str] = typer.Option([], "--run", help="store mode: only these run ids"),
             test: str = typer.Option(None, "--test", help="store mode: only the runs of this test entry "
                                      "(rig.json's test_id; '' for the runs of none)"),
             sting: str = typer.Option(None, help="sting motion: measured, calculated or none"),
             db: str = typer.Option(None, "--db", help=DB_HELP),
             as_json: bool = typer.Option(False, "--json"),
             plots: Path = typer.Option(None, help="folder for the tare plot (PNG)"),
             out_file: Path = typer.Option(None, "--out", help="folder mode: write calibration + tare constants"),
             with_terms: list[str] = typer.Option([], "--with", help="records terms the tare fits, comma-separated "
                                                  "(e.g. sting_damping,channel_delay:beam_V); default: the tip "
                                                  "inertia sting_mode where the records can carry it"),
             cal_terms: list[str] = typer.Option([], "--cal-with", help="folder mode: bench terms of the "
                                                 "calibration the tare is fitted with")) -> None:
    """Fit the tare from vacuum and damper runs, sting-corrected and rigid side by side."""
    # deferred for start-up time: statsmodels
    from stingcal.calibration import calibrate
    from stingcal.effects import DEFAULT_CALIBRATION_TERMS, parse_terms
    from stingcal.formats import load_campaign
    from stingcal.tare import combine_constants, tare_campaign

    terms = parse_terms(with_terms) if with_terms else None
    label = None
    if rig:
        with err.status("fitting the tare"):
            label, tf = _store(db).fit_tare(rig, calibration, runs or None, sting, terms=terms, test_id=test)
        err.print(f"stored tare {label} (draft): approve it with 'stingcal approve {label}'")
    elif campaign:
        camp = load_campaign(campaign)
        cs = calibrate(camp.bench, terms=DEFAULT_CALIBRATION_TERMS + parse_terms(cal_terms) if cal_terms else None)
        with err.status("fitting the tare"):
            tf = tare_campaign(camp, cs, sting, terms=terms)
        if out_file:
            # deferred for start-up time: scipy
            from stingcal.reduction import write_constants

            write_constants(out_file, combine_constants(cs, tf), note=f"bench + tare ({tf.sting_source} sting)")
            err.print(f"wrote {out_file}")
    else:
        raise InputDataError(Problem("tare fit", "arguments", "give a CAMPAIGN folder or --rig RIG_ID"))
    if plots:
        # deferred for start-up time: matplotlib
        from stingcal.reports import plot_tare

        err.print(f"plot: {plot_tare(tf, plots / 'tare.png')}")
    if as_json:
        emit_json({**({"version": label} if label else {}), "tare": tf.to_dict()})
        return
    _tare_tables(tf)


def _tare_tables(tf: Any) -> None:
    t = Table(title="vacuum tare (sting-corrected | rigid sting)")
    for col in ("quantity", "corrected", "rigid sting", "unit"):
        t.add_column(col)
    rg = tf.rigid
    rows = [("omega_nf", tf.omega_nf, tf.omega_nf_se, rg.omega_nf if rg else None, "rad/s"),
            ("I_y", tf.I_y, tf.I_y_se, rg.I_y if rg else None, "slug-ft^2"),
            ("M_thetadot_f", tf.M_thetadot_f, tf.M_thetadot_f_se, rg.M_thetadot_f if rg else None, "ft-lb-s/rad")]
    for name, p in tf.parameters().items():
        rows.append((f"{name} ({p['term']})", p["value"], p["stderr"], None, p["unit"]))
    for name, v, se, r, unit in rows:
        t.add_row(name, f"{v:.6g} +- {se:.2g}", "" if r is None else f"{r:.6g}", unit)
    out.print(t)
    t = Table(title="records")
    for col in ("run", "technique", "condition", "omega [rad/s]", "I_y corrected [slug-ft^2]",
                "I_y rigid [slug-ft^2]", "|eps| [1]", "Gamma [deg]", "damper known [ft-lb-s/rad]",
                "damper fitted [ft-lb-s/rad]"):
        t.add_column(col)
    for r, q in zip(tf.records, rg.records if rg else tf.records):
        t.add_row(r.run_id, r.technique, r.condition, f"{abs(r.s.imag):.4g}", f"{r.I_y:.6g} +- {r.I_y_se:.1g}",
                  f"{q.I_y:.6g}", f"{abs(r.eps):.4f}", f"{math.degrees(cmath.phase(r.eps)):.3f}",
                  "" if r.damper_known is None else f"{r.damper_known:.4g}",
                  "" if r.damper_fit is None else f"{r.damper_fit:.4g} +- {r.damper_se:.1g}")
    out.print(t)
    for w in tf.warnings:
        err.print(f"warning: {w}", markup=False)
    for n in tf.notes:
        err.print(f"note: {n}", markup=False)
    verdict = "consistent with one I_y" if tf.one_I_y else "NOT consistent with one I_y"
    out.print(f"records {verdict} (chi2 = {tf.chi2:.3g} on {tf.dof} dof, p = {tf.p_one_I_y:.3g})"
              + (f"; rigid sting: p = {rg.p_one_I_y:.3g}" if rg else ""))


def _check_table(c: dict[str, Any]) -> Table:
    r, ld = c["response_unit"], c["load_unit"]
    rs, ls = c["response"].rsplit("_", 1)[-1], c["load"].rsplit("_", 1)[-1]
    t = Table(title=f"check session {c['session']} ({c['kind']}, recorded {c['session_started_at']}) against "
                    f"{c['version']}: {c['verdict'].upper()}")
    for col in ("point", f"{c['load']} [{ld}]", f"reading {c['response']} [{r}]", f"prediction [{r}]",
                f"95 % interval [{r}]", f"99.7 % interval [{r}]", "z [se]", f"error as load [{ld}]",
                "error [% FS]", "verdict"):
        t.add_column(col)  # (the consoles print without markup: the units' brackets are text)
    for p in c["points"]:
        lo, hi = p[f"pi95_{rs}"]
        wlo, whi = p[f"pi997_{rs}"]
        t.add_row(str(p["point"]), f"{p[f'applied_{ls}']:.6g}", f"{p[f'reading_{rs}']:.7g}",
                  f"{p[f'prediction_{rs}']:.7g}", f"[{lo:.7g}, {hi:.7g}]", f"[{wlo:.7g}, {whi:.7g}]", f"{p['z']:+.2f}",
                  f"{p[f'error_load_{ls}']:+.3g}", f"{p['error_pct_fs']:+.3f}", p["verdict"])
    return t


@bench_app.command("check")
@domain_errors
def bench_check(rig: str = typer.Option(None, help="only this rig's check-load sessions"),
                session: str = typer.Option(None, "--session", help="only this check-load session"),
                version: str = typer.Option(None, "--version", help="check against this calibration (CAL-n) "
                                            "instead of the ones in effect at each session's time"),
                db: str = typer.Option(None, "--db", "--store", help=DB_HELP),
                as_json: bool = typer.Option(False, "--json")) -> None:
    """Predict every check-load point from the calibration in effect at its session's time and judge it.

    Each stored check session (bench/NAME.json "purpose": "check") is checked against the latest approved
    calibration in effect at its time and the newest draft after it; each point's reading against its
    prediction with the 95 % and 99.7 % prediction intervals (the version's covariance and its fit's
    reading noise), the error as the load it stands for and in % of full scale. A point fails beyond the
    rig's tolerance (0.25 % FS without a policy); a session fails when a point fails, and is inconsistent
    when its errors together fail a test at 1 %. The results are stored (checking again adds nothing).
    Exit code 1 when a session fails or is inconsistent.

    --json: {"sessions": [{"session", "rig", "version", "verdict", "kind", "worst_point", "worst_error_pct_fs",
    "rms_pct_fs", "tolerance_pct_fs", "joint_test", "points": [{"point", "verdict", "error_pct_fs", "z",
    "reading_V", "prediction_V", "pi95_V", "pi997_V", "error_load_ftlb", ...}]}]} (each number key ends in its
    unit, the reading's or the load's; "verdict": "not checked" with a "reason" when no version can predict it).
    """
    results = _store(db).check_sessions(rig, session, version)
    if as_json:
        emit_json({"sessions": results})
    else:
        for c in results:
            if c["verdict"] == "not checked":
                err.print(f"note: check session {c['session']} not checked"
                          + (f" against {c['version']}" if c["version"] else "") + f": {c['reason']}", markup=False)
                continue
            out.print(_check_table(c))
            jt = c["joint_test"]
            out.print(f"{c['session']} against {c['version']}: {c['verdict']}; worst point {c['worst_point']} "
                      f"({c['worst_error_pct_fs']:+.3g} % FS), RMS {c['rms_pct_fs']:.3g} % FS, tolerance "
                      f"{c['tolerance_pct_fs']:g} % FS of {c[f'full_scale_' + c['load'].rsplit('_', 1)[-1]]:.6g} "
                      f"{c['load_unit']}; whole session e'C^-1e/n = {jt['statistic']:.3g} on {jt['distribution']}, "
                      f"p = {jt['p_value']:.3g}" + ("" if c["new"] else " (stored before)"))
            for n in c.get("notes", []):
                err.print(f"note ({c['session']}): {n}", markup=False)
    if any(c["verdict"] in ("fail", "inconsistent") for c in results):
        raise typer.Exit(1)


@app.command()
@domain_errors
def approve(version: str = typer.Argument(..., help="CAL-nnnn or TARE-nnnn"),
            reason: str = typer.Option("", help="why (goes to the audit log)"),
            override: str = typer.Option(None, "--override", help="approve a calibration that fails a check-load "
                                         "session anyway, and say why (recorded with the approval and shown "
                                         "wherever the version is)"),
            db: str = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """Approve a draft calibration or tare version (the version itself never changes).

    A calibration is first checked against the check-load sessions from its effective time on: one that
    fails is refused, naming the sessions and points, unless --override "REASON".
    """
    st = _store(db)
    st.approve(version, reason, override)
    for c in st.check_results():
        if c["version"] == version and c["verdict"] != "pass":
            err.print(f"note: check-load session {c['session']} is {c['verdict']} against {version} (worst "
                      f"{c['worst_error_pct_fs']:+.3g} % FS at point {c['worst_point']}, whole-session p = "
                      f"{c['joint_test']['p_value']:.3g})", markup=False)
    err.print(f"{version} approved")


@app.command()
@domain_errors
def retire(version: str = typer.Argument(..., help="CAL-nnnn or TARE-nnnn"),
           reason: str = typer.Option("", help="why (goes to the audit log)"),
           db: str = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """Retire a version: lookups stop choosing it."""
    _store(db).retire(version, reason)
    err.print(f"{version} retired")
