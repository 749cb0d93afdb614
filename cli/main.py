"""The ``stingcal`` command line: a thin Typer layer over the library.

stdout carries data only (tables or ``--json``); messages and progress go to
stderr.  Exit codes: 0 success, 1 a domain error (one line naming the file,
field and value), 2 usage.  ``--db`` takes a SQLite path or a SQLAlchemy URL
(default ``stingcal.sqlite`` in the working folder, or ``$STINGCAL_DB``).
"""

from __future__ import annotations

import cmath
import functools
import json
import math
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
from rich.table import Table  # noqa: E402

from stingcal.errors import InputDataError, Problem, StingcalError  # noqa: E402

app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_show_locals=False,
                  no_args_is_help=True, help="Calibrate, tare and reduce dynamic-stability rig data.")
out = Console(highlight=False, soft_wrap=True)
if not out.is_terminal or out.width < 220:
    out = Console(highlight=False, soft_wrap=True, width=220)  # wide tables stay readable when piped
err = Console(stderr=True, highlight=False, soft_wrap=True)

DB_HELP = "SQLite file or SQLAlchemy URL (default: $STINGCAL_DB or stingcal.sqlite)"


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


WORKERS_HELP = "processes that read and reduce records (default: the machine's cores; 1: this process only)"


def _workers(workers: int | None) -> int:
    from stingcal.batch import default_workers

    if workers is not None and workers < 1:
        raise InputDataError(Problem("command line", "--workers", f"must be at least 1, found {workers}"))
    return default_workers() if workers is None else workers


def _store(db: str | None):
    from stingcal.store.repository import Store

    return Store(db or _db_default())


def _catalog(db: str | None):
    """The store for a command that only lists or compares (no ORM loaded: see stingcal.store.catalog)."""
    from stingcal.store.catalog import Catalog

    return Catalog(db or _db_default())


# ============================================================================ campaign files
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
@domain_errors
def check(folder: Path = typer.Argument(..., help="campaign folder"),
          as_json: bool = typer.Option(False, "--json", help="print problems as JSON")) -> None:
    """Validate a campaign folder against the facility formats; list every problem.

    Exit code 0 when clean, 1 when any problem was found.
    """
    from stingcal.formats import check_campaign

    problems = check_campaign(folder)
    if as_json:
        emit_json([{"file": p.file, "where": p.where, "what": p.what, "kind": p.kind} for p in problems])
    else:
        for p in problems:
            out.print(("signal: " if p.kind == "signal" else "") + str(p), markup=False)
        n_sig = sum(p.kind == "signal" for p in problems)
        err.print(f"{folder}: " + ("clean" if not problems else f"{len(problems)} problem(s)" + (
            f"; {n_sig} signal problem(s): those records are imported and their reductions stored as failed"
            if n_sig else "")))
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
    from stingcal.store.db import current_revision

    st = _store(db)
    before = current_revision(st.engine)
    rev = st.upgrade()
    err.print(f"schema {before or 'empty'} -> {rev}")


@db_app.command("current")
@domain_errors
def db_current(db: str = typer.Option(None, "--db", help=DB_HELP), as_json: bool = typer.Option(False, "--json")) -> None:
    """Print the schema revision of the database and the one this stingcal needs."""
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
           db: str = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """Write records back from the store: the same columns and values as imported (base units, 17 digits)."""
    if not all_runs and not run_ids:
        raise InputDataError(Problem("export", "arguments", "give run ids or --all"))
    written = _store(db).export(out_dir, None if all_runs else list(run_ids))
    err.print(f"{len(written)} file(s) written under {out_dir}")


@app.command()
@domain_errors
def verify(db: str = typer.Option(None, "--db", help=DB_HELP), as_json: bool = typer.Option(False, "--json")) -> None:
    """Check every stored hash and every reduction's inputs, like git fsck; exit 1 naming what is wrong."""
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
    from rich.progress import Progress

    st = _store(db)
    with Progress(console=err, transient=True) as prog:
        task = prog.add_task("importing", total=None)
        rep = st.import_campaign(campaign, progress=lambda label: prog.update(task, description=f"stored {label}"),
                                 workers=_workers(workers))
    d = {"rig_id": rep.rig_id, "sessions_added": rep.sessions_added, "sessions_already_stored": rep.sessions_skipped,
         "runs_added": rep.runs_added, "runs_already_stored": rep.runs_skipped}
    if as_json:
        emit_json(d)
    else:
        for k, v in d.items():
            out.print(f"{k}: {', '.join(v) if isinstance(v, tuple) else v}")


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
    from stingcal.calibration import calibrate
    from stingcal.effects import DEFAULT_CALIBRATION_TERMS, parse_terms
    from stingcal.formats import load_campaign
    from stingcal.tare import combine_constants, tare_campaign

    terms = parse_terms(with_terms) if with_terms else None
    label = None
    if rig:
        with err.status("fitting the tare"):
            label, tf = _store(db).fit_tare(rig, calibration, runs or None, sting, terms=terms)
        err.print(f"stored tare {label} (draft): approve it with 'stingcal approve {label}'")
    elif campaign:
        camp = load_campaign(campaign)
        cs = calibrate(camp.bench, terms=DEFAULT_CALIBRATION_TERMS + parse_terms(cal_terms) if cal_terms else None)
        with err.status("fitting the tare"):
            tf = tare_campaign(camp, cs, sting, terms=terms)
        if out_file:
            from stingcal.reduction import write_constants

            write_constants(out_file, combine_constants(cs, tf), note=f"bench + tare ({tf.sting_source} sting)")
            err.print(f"wrote {out_file}")
    else:
        raise InputDataError(Problem("tare fit", "arguments", "give a CAMPAIGN folder or --rig RIG_ID"))
    if plots:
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
    for col in ("run", "technique", "condition", "omega [rad/s]", "I_y corrected", "I_y rigid", "|eps|",
                "Gamma [deg]", "damper known", "damper fitted"):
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


@app.command()
@domain_errors
def approve(version: str = typer.Argument(..., help="CAL-nnnn or TARE-nnnn"),
            reason: str = typer.Option("", help="why (goes to the audit log)"),
            db: str = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """Approve a draft calibration or tare version (the version itself never changes)."""
    _store(db).approve(version, reason)
    err.print(f"{version} approved")


@app.command()
@domain_errors
def retire(version: str = typer.Argument(..., help="CAL-nnnn or TARE-nnnn"),
           reason: str = typer.Option("", help="why (goes to the audit log)"),
           db: str = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """Retire a version: lookups stop choosing it."""
    _store(db).retire(version, reason)
    err.print(f"{version} retired")


# ---------------------------------------------------------------------------- reduction
def _reduce_table(rows: list[dict[str, Any]]) -> Table:
    t = Table(title="reduction (sting-corrected | uncorrected); model: terms applied, ! = warnings below")
    for col in ("run", "tech", "cond", "sting", "Gamma [deg]", "D [ft-lb-s/rad]", "D uncorr",
                "M_alpha [ft-lb/rad]", "M_alpha uncorr", "Cmq+Cmalphadot", "uncorr", "Cmalpha", "uncorr", "model"):
        t.add_column(col)

    def f(v: Any, fmt: str = ".4g") -> str:
        return "" if v is None else format(v["value"] if isinstance(v, dict) else v, fmt)

    def pm(v: Any) -> str:
        return "" if v is None else f"{v['value']:.4g} +- {v['stderr']:.2g}"

    for r in rows:
        dk = "Cmq_plus_Cmalphadot" if "Cmq_plus_Cmalphadot" in r else "Cnr_minus_Cnbetadot_cos_alpha"
        sk = "Cmalpha" if "Cmalpha" in r else "Cnbeta_cos_alpha"
        u = r["uncorrected"]
        n_warn = len(r.get("warnings", []))
        model = f"{len(r.get('terms', []))} terms" + (f" !{n_warn}" if n_warn else "")
        t.add_row(r["run_id"], r["technique"], r["condition"], r["sting"]["source"], f(r["sting"]["Gamma_deg"], ".3f"),
                  pm(r["D_ftlbs_per_rad"]), f(u["D"]), pm(r["M_alpha_ftlb_per_rad"]), f(u["M_alpha"]),
                  pm(r[dk]), f(u.get(dk)), pm(r[sk]), f(u.get(sk)), model)
    return t


#: above this many runs the reduction table is printed as plain fixed-width text (rich's layout costs ms a row)
PLAIN_TABLE_ROWS = 60


def _print_reduce_table(rows: list[dict[str, Any]]) -> None:
    """The reduction table: a rich table for a few runs, plain aligned text for a campaign."""
    if len(rows) <= PLAIN_TABLE_ROWS:
        out.print(_reduce_table(rows))
        return
    head = (f"{'run':<12} {'tech':<6} {'cond':<6} {'sting':<10} {'Gamma[deg]':>10} {'D[ft-lb-s/rad]':>22} "
            f"{'damping coef':>22} {'stiffness coef':>22} {'model':>10}")
    lines = ["reduction (sting-corrected, value +- stderr); model: terms applied, ! = warnings below", head]
    for r in rows:
        dk = "Cmq_plus_Cmalphadot" if "Cmq_plus_Cmalphadot" in r else "Cnr_minus_Cnbetadot_cos_alpha"
        sk = "Cmalpha" if "Cmalpha" in r else "Cnbeta_cos_alpha"
        n_warn = len(r.get("warnings", []))
        model = f"{len(r.get('terms', []))} terms" + (f" !{n_warn}" if n_warn else "")

        def pm(v: Any) -> str:
            return "" if v is None else f"{v['value']:.5g} +- {v['stderr']:.2g}"

        lines.append(f"{r['run_id']:<12} {r['technique']:<6} {r['condition']:<6} {r['sting']['source']:<10} "
                     f"{r['sting']['Gamma_deg']:>10.3f} {pm(r['D_ftlbs_per_rad']):>22} {pm(r.get(dk)):>22} "
                     f"{pm(r.get(sk)):>22} {model:>10}")
    sys.stdout.write("\n".join(lines) + "\n")


def _who(runs: list[str]) -> str:
    """The runs a message concerns: all of them when few, else how many and a sample."""
    return ", ".join(runs) if len(runs) <= 12 else f"{len(runs)} runs: {', '.join(runs[:3])} ... {runs[-1]}"


def _print_warnings(rows: list[dict[str, Any]]) -> None:
    """Each run's warnings, once per distinct text with the runs that carry it (stderr)."""
    seen: dict[str, list[str]] = {}
    for r in rows:
        for w in r.get("warnings", []):
            seen.setdefault(w, []).append(r["run_id"])
    for w, runs in seen.items():
        err.print(f"warning ({_who(runs)}): {w}", markup=False)


def _amended_table(rows: list[dict[str, Any]], truth: dict[str, dict[str, float]] | None = None) -> Table:
    """First pass (unamended) beside amended, with each one's distance from the truth when it is known."""
    t = Table(title="first pass (unamended) | amended" + (" | truth (sample_loads/README.md)" if truth else ""))
    cols = ["run", "cond", "quantity", "unamended", "amended", "change [amended se]"]
    if truth:
        cols += ["truth", "unamended - truth [se]", "amended - truth [se]"]
    for c in cols:
        t.add_column(c)
    for r in rows:
        un = r.get("unamended") or {}
        for key in ("D_ftlbs_per_rad", "M_alpha_ftlb_per_rad", "Cmq_plus_Cmalphadot", "Cmalpha",
                    "Cnr_minus_Cnbetadot_cos_alpha", "Cnbeta_cos_alpha"):
            a, b = un.get(key), r.get(key)
            if not a or not b:
                continue
            cells = [r["run_id"], r["condition"], key, f"{a['value']:.5g} +- {a['stderr']:.2g}",
                     f"{b['value']:.5g} +- {b['stderr']:.2g}",
                     f"{(b['value'] - a['value']) / b['stderr']:.1f}" if b["stderr"] else ""]
            if truth:
                tv = truth.get(r["run_id"], {}).get(key)
                cells += ["" if tv is None else f"{tv:.5g}",
                          "" if tv is None or not a["stderr"] else f"{(a['value'] - tv) / a['stderr']:.1f}",
                          "" if tv is None or not b["stderr"] else f"{(b['value'] - tv) / b['stderr']:.1f}"]
            t.add_row(*cells)
    return t


def _default_sting(rig: Any, record: Any) -> str:
    from stingcal.tare import default_sting_source

    return default_sting_source(rig.sting_gage_instrumented, record)


@app.command()
@domain_errors
def reduce(target: str = typer.Argument(None, help="a run id in the store, or a record file runs/NAME.csv"),
           all_runs: bool = typer.Option(False, "--all", help="reduce every stored run"),
           constants: Path = typer.Option(None, "--constants", "-c", help="file mode: constants JSON"),
           rig: Path = typer.Option(None, help="file mode: rig.json (default: the record's campaign folder)"),
           calibration: str = typer.Option(None, help="pin a calibration version"),
           tare: str = typer.Option(None, help="pin a tare version"),
           sting: str = typer.Option(None, help="sting motion: measured, calculated or none "
                                                "(default: measured when the sting bridge is recorded)"),
           db: str = typer.Option(None, "--db", help=DB_HELP),
           workers: int = typer.Option(None, "--workers", help=WORKERS_HELP),
           force: bool = typer.Option(False, "--force", help="with --all: reduce again runs already reduced with "
                                      "the same versions and software version (default: skip them, so a killed "
                                      "run resumes)"),
           as_json: bool = typer.Option(False, "--json")) -> None:
    """Reduce runs to D, M_alpha and coefficients, with the sting correction and uncertainty.

    A run id is reduced with the versions in effect at its recorded time (or pinned ones) and the result
    stored; a record file is reduced with constants from a file and nothing is stored.
    """
    from rich.progress import Progress

    failed: list[dict[str, Any]] = []
    skipped = 0
    if target and (Path(target).suffix.lower() in (".csv", ".parquet", ".tdms") or Path(target).is_file()):
        rows = [_reduce_file(Path(target), constants, rig, sting)]
    elif all_runs or target:
        st = _store(db)
        ids = st.run_ids() if all_runs else [target]
        with Progress(console=err, transient=True, disable=len(ids) < 2) as prog:
            task = prog.add_task("reducing", total=len(ids))
            results = st.reduce_many(ids, calibration, tare, sting, workers=_workers(workers),
                                     progress=lambda _rid: prog.advance(task), keep_going=all_runs,
                                     force=force or not all_runs, reductions=False)
        rows = [{**o.results, "calibration_version": o.lookup.calibration, "tare_version": o.lookup.tare,
                 "lookup": list(o.lookup.explanation), "status": o.status} for o in results if o.status != "failed"]
        failed = [{"run_id": o.run_id, "status": "failed", "reason": o.reason} for o in results if o.status == "failed"]
        skipped = sum(o.status == "skipped" for o in results)
    else:
        raise InputDataError(Problem("reduce", "arguments", "give a RUN_ID, a record file or --all"))
    if as_json:
        emit_json(rows[0] if target and not all_runs else rows + failed)
    else:
        _print_reduce_table(rows)
        notes: dict[str, list[str]] = {}
        for r in rows:
            for n in r.get("notes", []):
                notes.setdefault(n, []).append(r["run_id"])
        for n, runs in notes.items():
            err.print(f"note ({_who(runs)}): {n}", markup=False)
        _print_warnings(rows)
    if skipped:
        err.print(f"{skipped} run(s) already reduced with the same versions and software: not reduced again "
                  "(--force reduces them again)")
    _print_failures(failed)
    if failed:
        raise typer.Exit(1)


def _print_failures(failed: list[dict[str, Any]]) -> None:
    """The runs that could not be reduced (stored as failed), one line each, and how many (stderr)."""
    for f in failed:
        err.print(f"FAILED {f['run_id']}: {f['reason']}", markup=False)
    if failed:
        err.print(f"{len(failed)} run(s) could not be reduced (stored as failed with the reason); the others were "
                  "reduced", markup=False)


def _reduce_file(record: Path, constants: Path | None, rig: Path | None, sting: str | None) -> dict[str, Any]:
    from dataclasses import replace as dc_replace

    from stingcal.formats import read_rig, read_run
    from stingcal.reduction import load_constants, reduce_record

    if constants is None:
        raise InputDataError(Problem("reduce", "--constants", "a record file needs --constants FILE"))
    rec = read_run(record)
    rig_obj = read_rig(rig or record.resolve().parent.parent / "rig.json")
    if rec.header.rig_id != rig_obj.rig_id:
        raise InputDataError(Problem(str(record.with_suffix(".json")), "field rig_id",
                                     f"rig {rec.header.rig_id!r} is not the rig in rig.json ({rig_obj.rig_id!r})"))
    model = dc_replace(rig_obj.model, **rec.header.model_overrides)
    return reduce_record(rec, model, load_constants(constants), plane=rig_obj.plane,
                         sting=sting or _default_sting(rig_obj, rec)).to_dict()


# ---------------------------------------------------------------------------- reading the store
show_app = typer.Typer(help="Show one run or version.", no_args_is_help=True, rich_markup_mode=None)
list_app = typer.Typer(help="List stored runs or versions.", no_args_is_help=True, rich_markup_mode=None)
app.add_typer(show_app, name="show")
app.add_typer(list_app, name="list")


@show_app.command("run")
@domain_errors
def show_run(run_id: str, db: str = typer.Option(None, "--db", help=DB_HELP),
             as_json: bool = typer.Option(False, "--json")) -> None:
    """A run, its record hash, the versions it is reduced with and why, and its latest result."""
    d = _catalog(db).show_run(run_id)
    if as_json:
        emit_json(d)
        return
    out.print(f"run {d['run_id']} (rig {d['rig_id']}, {d['technique']} {d['condition']}), recorded {d['recorded_at']}")
    out.print(f"record {d['source_path']}, sha256 {d['record_sha256']}")
    out.print(f"versions: {d['lookup']['calibration']} + {d['lookup']['tare']}")
    for line in d["lookup"]["explanation"]:
        out.print(f"  - {line}")
    if d["latest_reduction"]:
        r = d["latest_reduction"]
        out.print(f"latest reduction {r['created_at']} with {r['calibration']} + {r['tare']}")
        out.print(_reduce_table([r["results"]]))


@show_app.command("version")
@domain_errors
def show_version(version: str, db: str = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """One version's row of the version list (JSON)."""
    rows = [v for v in _catalog(db).list_versions() if v["version"] == version]
    if not rows:
        raise InputDataError(Problem("show version", version, "no such version"))
    emit_json(rows[0])


@list_app.command("runs")
@domain_errors
def list_runs(db: str = typer.Option(None, "--db", help=DB_HELP), as_json: bool = typer.Option(False, "--json")) -> None:
    """Stored runs with how often each was reduced."""
    rows = _catalog(db).list_runs()
    if as_json:
        emit_json(rows)
        return
    t = Table(title="runs")
    for c in ("run", "rig", "technique", "condition", "recorded (UTC)", "duration [s]", "reductions"):
        t.add_column(c)
    for r in rows:
        t.add_row(r["run_id"], r["rig_id"], r["technique"], r["condition"], r["recorded_at"],
                  f"{r['duration_s']:.3g}", str(r["reductions"]))
    out.print(t)


@list_app.command("versions")
@domain_errors
def list_versions(db: str = typer.Option(None, "--db", help=DB_HELP),
                  as_json: bool = typer.Option(False, "--json")) -> None:
    """Calibration and tare versions with their state and effective time."""
    rows = _catalog(db).list_versions()
    if as_json:
        emit_json(rows)
        return
    t = Table(title="versions")
    for c in ("version", "rig", "state", "effective from (UTC)", "created", "by", "supersedes", "calibration",
              "terms", "made by"):
        t.add_column(c)
    for v in rows:
        t.add_row(v["version"], v["rig_id"], v["state"], v["effective_from"], v["created_at"], v["created_by"],
                  v["supersedes"] or "", v.get("calibration", ""), ", ".join(v["terms"]), v["made_by"])
    out.print(t)


@app.command()
@domain_errors
def diff(a: str, b: str, db: str = typer.Option(None, "--db", help=DB_HELP),
         as_json: bool = typer.Option(False, "--json")) -> None:
    """Two versions side by side: constants (change, relative, in standard errors) and terms added, removed
    or changed."""
    d = _catalog(db).diff(a, b)
    if as_json:
        emit_json(d)
        return
    t = Table(title=f"{a} -> {b}: constants")
    for c in ("constant", a, b, "change", "relative", "sigmas"):
        t.add_column(c)
    for r in d["constants"]:
        t.add_row(r["constant"], *["" if r.get(k) is None else f"{r[k]:.6g}" for k in (a, b, "change", "relative",
                                                                                        "sigmas")])
    out.print(t)
    t = Table(title=f"{a} -> {b}: model terms")
    for c in ("term", "change", "parameters"):
        t.add_column(c)
    for r in d["terms"]:
        if r["change"] in ("added", "removed"):
            pars = "; ".join(f"{n} = {p['value']:.4g} +- {p.get('stderr', 0):.2g} {p.get('unit', '')}"
                             for n, p in (r["parameters"] or {}).items())
        else:
            pars = "; ".join(f"{n}: {p[a]:.4g} -> {p[b]:.4g}" + (f" ({p['sigmas']:.1f} se)" if p.get("sigmas") else "")
                             for n, p in r["parameters"].items() if p[a] is not None and p[b] is not None)
        t.add_row(r["term"], r["change"], pars)
    out.print(t)
    for label, prov in d["made_by"].items():
        if prov.get("diagnosis"):
            out.print(f"{label}: amended from {prov['diagnosis']['label']} (sha256 {prov['diagnosis']['sha256'][:12]}..., "
                      f"{prov['diagnosis']['created_at']}), superseding {prov.get('supersedes')}")


@app.command()
@domain_errors
def audit(run_id: str, out_file: Path = typer.Option(None, "--out", help="HTML file (default audit_RUN.html)"),
          db: str = typer.Option(None, "--db", help=DB_HELP), as_json: bool = typer.Option(False, "--json")) -> None:
    """Write the self-contained HTML audit report of a reduced run (--json: the audit log entries)."""
    from stingcal.workflow import write_audit

    st = _store(db)
    if as_json:
        emit_json(st.audit_log(run_id))
        return
    with err.status("writing the audit report"):
        p = write_audit(st, run_id, out_file or Path(f"audit_{run_id}.html"))
    out.print(str(p))


# ---------------------------------------------------------------------------- missing physics
@app.command()
@domain_errors
def diagnose(campaign: Path = typer.Argument(None, help="campaign folder (not needed with --catalogue)"),
             baseline: str = typer.Option("", help="comma-separated catalogue effects assumed present "
                                                   "(default: none), e.g. sting_motion,load_dependent_stiffness"),
             alpha: float = typer.Option(0.01, help="campaign-wide false-alarm level: chance that clean data gives any finding or mismatch"),
             plots: Path = typer.Option(None, help="folder for PNG plots of the residuals before and after"),
             as_json: bool = typer.Option(False, "--json"),
             catalogue: bool = typer.Option(False, "--catalogue", help="list the catalogue and exit"),
             db: str = typer.Option(None, "--db", help="diagnose against the versions in effect for the campaign's "
                                    "runs in this store (their terms are the baseline) and store the diagnosis"),
             amend: bool = typer.Option(False, "--amend", help="with --db: make draft versions that include each "
                                        "accepted finding, superseding the ones diagnosed against"),
             calibration: str = typer.Option(None, help="with --db: the calibration version to diagnose against"),
             tare: str = typer.Option(None, help="with --db: the tare version to diagnose against"),
             rig: str = typer.Option(None, "--rig", help="with --db: diagnose the rig's campaign as the store holds "
                                     "it (no campaign folder needed)")) -> None:
    """Find the physics a campaign's model leaves out: locate, name, model, refit, show the improvement."""
    from stingcal.discrepancy import CATALOGUE, diagnose_campaign
    from stingcal.formats import load_campaign

    if catalogue:
        rows = [{"effect": h.id, "scope": h.scope, "family": h.family, "qualifier": h.where,
                 "qualifiers": list(h.wheres), "explanation": h.explanation, "terms": h.terms,
                 "signature": h.signature, "correction": h.correction} for h in CATALOGUE.values()]
        if as_json:
            emit_json(rows)
        else:
            for r in rows:
                q = f" ({r['effect']}:{'|'.join(r['qualifiers'])})" if r["qualifiers"] else ""
                out.print(f"{r['effect']}{q} [{r['family']}, {r['scope']}]: {r['explanation']}\n  adds: {r['terms']}\n  "
                          f"signature: {r['signature']}\n  the reduction: {r['correction']}")
        return
    if rig and not db:
        raise typer.BadParameter("--rig needs --db: the campaign is read from that store", param_hint="--rig")
    if campaign is None and not rig:
        raise typer.BadParameter("give a campaign folder, or --rig with --db (or --catalogue to list the effects)",
                                 param_hint="CAMPAIGN")
    if amend and not db:
        raise typer.BadParameter("--amend needs --db: the versions to amend live in a store", param_hint="--amend")
    if db and baseline:
        raise typer.BadParameter("with --db the baseline is the terms of the versions in effect; drop --baseline",
                                 param_hint="--baseline")
    camp = _store(db).stored_campaign(rig) if rig else load_campaign(campaign)
    base = tuple(b.strip() for b in baseline.split(",") if b.strip())
    res = None
    with err.status("diagnosing"):
        if db:
            from stingcal.amend import amend as amend_versions

            res = amend_versions(_store(db), camp, alpha, calibration, tare, approve=False) if amend else None
            if res is None:
                res = _diagnose_only(_store(db), camp, alpha, calibration, tare)
            d = res.diagnosis
            base = tuple(d.baseline)
        else:
            d = diagnose_campaign(camp, base, alpha)
    if plots:
        from stingcal.reports import plot_diagnosis

        for p in plot_diagnosis(d, camp, plots):
            err.print(f"plot: {p}")
    if as_json:
        emit_json({**d.to_dict(), **({"store": res.to_dict()} if res is not None else {})})
        return
    if res is not None:
        err.print(f"{res.record['label']} ({'stored' if res.record['new'] else 'already stored'}, sha256 "
                  f"{res.record['sha256'][:12]}...) against {res.against[0]} + {res.against[1]}")
        for a in res.amendments:
            pars = "; ".join(f"{k} = {v['value']:.4g} +- {v['stderr']:.2g} {v.get('unit', '')}"
                             for k, v in a.parameters.items())
            err.print(f"amended: {a.term} ({pars}) -> {a.calibration} + {a.tare} (draft: approve both to use them)")
        if amend and not res.amendments:
            err.print("nothing to amend: the versions already include every accepted finding")
    if not d.mismatch_found:
        out.print(f"no mismatch beyond the noise: the model (baseline: {', '.join(base) or 'none'}) explains "
                  "the campaign")
    t = Table(title="findings, in the order accepted")
    for col in ("effect", "where", "channel", "parameters", "F", "p", "RMS before", "RMS after", "status"):
        t.add_column(col)
    for f in d.findings + d.unresolved:
        where = ", ".join(f.where["sessions"] + f.where["records"])
        pars = "; ".join(f"{k} = {v['value']:.4g} +- {v['stderr']:.2g} {v['unit']}" for k, v in f.parameters.items())
        chan = f.where["channel"] + "".join(f" (or {a['channel']}?)" for a in f.where.get("alternatives", []))
        t.add_row(f.effect, where, chan, pars, f"{f.statistic:.3g}", f"{f.p_value:.2g}",
                  f"{f.rms_before:.3g}", f"{f.rms_after:.3g}", f.status)
    if d.findings or d.unresolved:
        out.print(t)
    for f in d.findings:
        out.print(f"{f.effect}: {f.where['detail']}. {f.explanation}")
        for k, v in f.bias.items():
            out.print(f"    omitting it: {k} = {v:.4g}")
    for u in d.unexplained:
        out.print(f"UNEXPLAINED: {u['where']['detail']} ({u['detail']})")
        sig = u.get("signature")
        if sig:
            dep = [f"{x['on']} (rho {x['spearman_rho']:+.2f}, p {x['p_value']:.2g})" for x in sig.get("depends_on", [])
                   if x["p_value"] < 0.05]
            harm = "; ".join(f"{ch} {', '.join(h)}" for ch, h in (sig.get("harmonics") or {}).items() if h)
            out.print(f"    signature: {sig.get('part', '')}" + (f"; depends on {', '.join(dep)}" if dep else "")
                      + (f"; harmonics: {harm}" if harm else ""))
        prop = u.get("proposal")
        if prop:
            pars = "; ".join(f"{k} = {v['value']:.4g} +- {v['stderr']:.2g} {v['unit']}"
                             for k, v in list(prop["parameters"].items())[:4])
            more = len(prop["parameters"]) - 4
            out.print(f"    best generic term (not a catalogue effect): {prop['term']}: {pars}"
                      + (f" (+{more} more)" if more > 0 else "")
                      + f"; residual RMS {prop['rms_before']:.3g} -> {prop['rms_after']:.3g}")
    if d.residuals:
        r = d.residuals
        out.print(f"records: residual RMS {r['rms_start']:.4g} -> {r['rms_end']:.4g} ({r['units']})")


def _diagnose_only(st: Any, camp: Any, alpha: float, calibration: str | None, tare: str | None) -> Any:
    """Diagnose against the versions in effect and store the diagnosis, amending nothing."""
    from stingcal.amend import AmendResult, versions_in_effect
    from stingcal.discrepancy import diagnose_campaign
    from stingcal.effects import canonical_terms

    cal, tv = versions_in_effect(st, camp, calibration, tare)
    baseline = canonical_terms(tuple(st.version_info(cal)["terms"]) + tuple(st.version_info(tv)["terms"]))
    d = diagnose_campaign(camp, baseline, alpha, constants=st.constants(cal))
    rec = st.record_diagnosis(camp.rig.rig_id, cal, tv, list(baseline), d.to_dict())
    return AmendResult(diagnosis=d, record=rec, against=(cal, tv), calibration=cal, tare=tv)


# ---------------------------------------------------------------------------- whole workflow
@app.command()
@domain_errors
def process(campaign: Path = typer.Argument(..., help="campaign folder"),
            db: str = typer.Option(None, "--db", help=DB_HELP),
            reports: Path = typer.Option(Path("stingcal-reports"), help="folder for the HTML reports"),
            as_json: bool = typer.Option(False, "--json"),
            amend: bool = typer.Option(False, "--amend", help="close the loop: diagnose against the versions, "
                                       "amend and approve them with each accepted finding, reduce again; "
                                       "repeat while a new finding is accepted (at most three rounds)"),
            alpha: float = typer.Option(0.01, help="with --amend: the diagnoses' campaign-wide false-alarm level"),
            workers: int = typer.Option(None, "--workers", help=WORKERS_HELP),
            audits: str = typer.Option("flagged", "--audits", help="per-run HTML audits: all, flagged (runs whose "
                                       "result carries a warning of its own) or none; campaign.html is always "
                                       "written")
            ) -> None:
    """The whole workflow for one campaign: import, bench fit, tare fit, approve, reduce every run, reports."""
    st = _store(db)
    st.upgrade()
    result = _process(st, campaign, reports, amend, alpha, _workers(workers), audits)
    if as_json:
        emit_json(result)
    else:
        _print_process(result)
    _print_failures(result.get("failures", []))
    if result.get("failures"):
        raise typer.Exit(1)


def _process(st: Any, campaign: Path, reports: Path | None, amend: bool = False, alpha: float = 0.01,
             workers: int = 1, audits: str = "flagged") -> dict[str, Any]:
    from rich.progress import Progress

    from stingcal.formats import run_files
    from stingcal.workflow import MAX_AMEND_ROUNDS, process_campaign

    n = len(run_files(campaign))  # names only: the records are read once, by the import
    with Progress(console=err, transient=True) as prog:
        n_audits = n if audits == "all" else 0
        task = prog.add_task("importing", total=4 + 2 * n + n_audits + ((2 * MAX_AMEND_ROUNDS + n) if amend else 0))
        step = lambda label: prog.update(task, advance=1, description=label)  # noqa: E731
        return process_campaign(st, campaign, reports, amend=amend, alpha=alpha, workers=workers, audits=audits,
                                progress=step, on_record=step)


def _print_process(r: dict[str, Any], truth: dict[str, dict[str, float]] | None = None) -> None:
    cal, tare = r["calibration"], r["tare"]
    t = Table(title=f"calibration {cal['version']}")
    for c in ("constant", "value", "stderr"):
        t.add_column(c)
    for k, v in cal["constants"].items():
        t.add_row(k, f"{v['value']:.7g}", f"{v['stderr']:.2g}")
    out.print(t)
    out.print(f"tare {tare['version']} ({tare['sting_source']} sting): omega_nf = "
              f"{tare['omega_nf_rad_per_s']['value']:.5g} +- {tare['omega_nf_rad_per_s']['stderr']:.2g} rad/s "
              f"(rigid sting: {tare['rigid_sting_omega_nf_rad_per_s']:.5g}), I_y = {tare['I_y_slugft2']['value']:.6g} "
              f"+- {tare['I_y_slugft2']['stderr']:.2g} slug-ft^2, M_thetadot_f = "
              f"{tare['M_thetadot_f_ftlbs_per_rad']['value']:.4g} ft-lb-s/rad; records "
              f"{'consistent' if tare['one_I_y']['consistent'] else 'NOT consistent'} with one I_y "
              f"(p = {tare['one_I_y']['p_value']:.2g})")
    if tare.get("parameters"):
        out.print("  tare terms: " + "; ".join(f"{n} = {p['value']:.4g} +- {p['stderr']:.2g} {p['unit']} ({p['term']})"
                                              for n, p in tare["parameters"].items()))
    _print_reduce_table(r["runs"])
    if "amendments" in r:
        for d in r["diagnoses"]:
            what = ", ".join(a["term"] for a in d["amendments"]) or "nothing new"
            out.print(f"{d['diagnosis']} against {d['against']['calibration']} + {d['against']['tare']}: {what}"
                      + (f" -> {d['calibration']} + {d['tare']}" if d["amendments"] else "")
                      + (f"; {len(d['unexplained'])} unexplained" if d["unexplained"] else ""))
        out.print(_amended_table(r["runs"], truth))
    _print_warnings(r["runs"])
    if r.get("reports"):
        n_aud = len(r["reports"]) - 1
        err.print(f"reports: {Path(r['reports'][0]).parent}/ (campaign.html and {n_aud} audit page"
                  f"{'' if n_aud == 1 else 's'} audit_RUN.html; 'stingcal audit RUN' writes any other)")


@app.command()
@domain_errors
def demo(campaign: Path = typer.Option(None, help="campaign folder (default: the shipped sample)"),
         db: Path = typer.Option(Path("stingcal-demo.sqlite"), "--db", help="the demo's own SQLite file (recreated)"),
         reports: Path = typer.Option(Path("stingcal-reports"), help="folder for the HTML reports"),
         as_json: bool = typer.Option(False, "--json")) -> None:
    """The main job on the shipped sample campaign: 'process --amend' into a fresh local SQLite store, then the
    first-pass and amended numbers beside the sample's truth."""
    from stingcal.formats import check_campaign
    from stingcal.simulator import load_spec, run_truth
    from stingcal.store.repository import Store

    folder = campaign or default_sample()
    problems = check_campaign(folder)
    if problems:
        for p in problems:
            err.print(str(p), markup=False)
        raise typer.Exit(1)
    err.print(f"{folder}: format check clean")
    for suffix in ("", "-wal", "-shm"):
        Path(f"{db}{suffix}").unlink(missing_ok=True)
    st = Store(db)
    st.upgrade()
    result = _process(st, folder, reports, amend=True, audits="all", workers=_workers(None))
    spec_file = Path(folder).with_suffix(".toml")
    truth = run_truth(load_spec(spec_file)) if spec_file.is_file() else None
    if as_json:
        emit_json({**result, **({"truth": truth} if truth else {})})
        return
    _print_process(result, truth)
    if truth:
        err.print(f"truth: {spec_file} (the simulator's parameters; sample_loads/README.md lists them)")
    err.print(f"store: {db}; open {reports}/campaign.html, or an audit such as {reports}/audit_R-0008.html")


def main() -> None:
    """Console-script entry point.

    A finished command ends the process with :func:`os._exit` once its output is flushed, its threads have
    finished, the ``atexit`` handlers have run and the stores' connections are closed: what that skips,
    the interpreter's teardown of every loaded module, only frees memory, and after a campaign's work
    (statsmodels, scipy, pandas and pyarrow loaded) it costs 0.4-0.6 s (benchmarks/README.md).  An
    uncaught exception (``--debug``) takes the ordinary way out, with its traceback.
    """
    try:
        app()
    except SystemExit as exc:
        _finish(exc.code)
    _finish(0)


def _finish(code: int | str | None) -> None:
    import atexit
    import threading

    if isinstance(code, str):
        err.print(code, markup=False)
        code = 1
    for t in threading.enumerate():  # what the interpreter would wait for (the store's log copy)
        if t is not threading.main_thread() and not t.daemon:
            t.join()
    atexit._run_exitfuncs()
    if "stingcal.store.db" in sys.modules:
        sys.modules["stingcal.store.db"].dispose_engines()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (stingcal ... | head): nothing more to say there
            code = code or 0
    os._exit(int(code or 0))


if __name__ == "__main__":
    main()
