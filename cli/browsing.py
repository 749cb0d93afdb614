"""Reading the store: show, list, diff, audit."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from stingcal.errors import InputDataError, Problem

from .common import DB_HELP, RIG_HELP, TEST_HELP, _catalog, _store, app, domain_errors, emit_json, err, out
from .tables import _reduce_table, _run_cell, print_history

# ---------------------------------------------------------------------------- reading the store
show_app = typer.Typer(help="Show one run or version.", no_args_is_help=True, rich_markup_mode=None)
list_app = typer.Typer(help="List stored runs or versions.", no_args_is_help=True, rich_markup_mode=None)
app.add_typer(show_app, name="show")
app.add_typer(list_app, name="list")


@show_app.command("run")
@domain_errors
def show_run(run_id: str, db: str = typer.Option(None, "--db", help=DB_HELP),
             as_json: bool = typer.Option(False, "--json"), rig: str = typer.Option(None, "--rig", help=RIG_HELP),
             test: str = typer.Option(None, "--test", help=TEST_HELP)) -> None:
    """A run, its record hash, the versions it is reduced with and why, and its latest result."""
    d = _catalog(db).show_run(run_id, rig, test)
    if as_json:
        emit_json(d)
        return
    entry = f", test entry {d['test_id']}" if d["test_id"] else ""
    out.print(f"run {d['run_id']} (rig {d['rig_id']}{entry}, {d['technique']} {d['condition']}), recorded "
              f"{d['recorded_at']}")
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
    """Stored runs with how often each was reduced (a run's test entry beside its id, where it has one)."""
    rows = _catalog(db).list_runs()
    if as_json:
        emit_json(rows)
        return
    t = Table(title="runs")
    entries = any(r["test_id"] for r in rows)
    for c in ("run", "rig", *(("test entry",) if entries else ()), "technique", "condition", "recorded (UTC)",
              "duration [s]", "reductions"):
        t.add_column(c)
    for r in rows:
        t.add_row(r["run_id"], r["rig_id"], *((r["test_id"],) if entries else ()), r["technique"], r["condition"],
                  r["recorded_at"], "" if r["duration_s"] is None else f"{r['duration_s']:.3g}", str(r["reductions"]))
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
              "terms", "made by", "approved over a failing check"):
        t.add_column(c)
    for v in rows:
        t.add_row(v["version"], v["rig_id"], v["state"], v["effective_from"], v["created_at"], v["created_by"],
                  v["supersedes"] or "", v.get("calibration", ""),
                  ", ".join(t + (" (generic term, not a named effect)" if t.startswith("generic:") else "")
                            for t in v["terms"]), v["made_by"],
                  (v.get("approval") or {}).get("override") or "")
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
def audit(run_id: str, out_file: Path = typer.Option(None, "--out", help="HTML file (default audit_RUN.html, "
                                                                       "audit_TEST_RUN.html in a test entry)"),
          db: str = typer.Option(None, "--db", help=DB_HELP), as_json: bool = typer.Option(False, "--json"),
          rig: str = typer.Option(None, "--rig", help=RIG_HELP),
          test: str = typer.Option(None, "--test", help=TEST_HELP)) -> None:
    """Write the self-contained HTML audit report of a reduced run (--json: the run's audit log entries)."""
    # deferred for start-up time: scipy
    from stingcal.workflow import audit_name, write_audit

    st = _store(db)
    if as_json:
        emit_json(st.run_log(run_id, rig, test))
        return
    d = st.show_run(run_id, rig, test)
    with err.status("writing the audit report"):
        p = write_audit(st, run_id, out_file or Path(audit_name(d)), rig_id=d["rig_id"], test_id=d["test_id"])
    out.print(str(p))


@app.command()
@domain_errors
def history(names: list[str] = typer.Argument(None, help="constants or term parameters (default: all of them)"),
            rig: str = typer.Option(..., "--rig", help="the rig whose versions to follow"),
            db: str = typer.Option(None, "--db", help=DB_HELP), as_json: bool = typer.Option(False, "--json"),
            html_file: Path = typer.Option(None, "--html", help="also write the control charts to this HTML file")
            ) -> None:
    """Every constant across the rig's calibration and tare versions: the change test between consecutive
    versions and the drift detector over the whole history (check sessions on the same time axis)."""
    # deferred for start-up time: numpy, scipy (the detector)
    from stingcal.history_page import write_history_html
    from stingcal.store.history import history_report

    rep = history_report(_store(db), rig, names or None)
    if html_file:
        err.print(f"history page: {write_history_html(rep, html_file)}")
    if as_json:
        emit_json(rep)
        return
    print_history(rep)
