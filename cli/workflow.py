"""The whole workflow: process and demo."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from .common import (DB_HELP, WORKERS_HELP, _store, _workers, app, default_history, default_sample, domain_errors,
                     emit_json, err, out)
from .tables import _amended_table, _print_failures, _print_reduce_table, _print_status, _print_warnings, print_history, print_plan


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
            accept_proposals: bool = typer.Option(False, "--accept-proposals", help="with --amend: also apply the "
                                                  "generic terms proposed for what the diagnosis left unexplained "
                                                  "(generic term, not a named effect)"),
            workers: int = typer.Option(None, "--workers", help=WORKERS_HELP),
            audits: str = typer.Option("flagged", "--audits", help="per-run HTML audits: all, flagged (runs whose "
                                       "result carries a warning of its own) or none; campaign.html is always "
                                       "written"),
            override: str = typer.Option(None, "--override", help="REASON: approve the campaign's calibration "
                                         "although a check session fails against it (recorded in the approval "
                                         "and shown on every reduction with it); without it, it is refused")
            ) -> None:
    """The whole workflow for one campaign: import, bench fit, tare fit, approve, reduce every run, reports."""
    st = _store(db)
    st.upgrade()
    if accept_proposals and not amend:
        raise typer.BadParameter("--accept-proposals needs --amend", param_hint="--accept-proposals")
    result = _process(st, campaign, reports, amend, alpha, _workers(workers), audits, accept_proposals, override)
    if as_json:
        emit_json(result)
    else:
        _print_process(result)
    _print_failures(result.get("failures", []))
    if result.get("failures"):
        raise typer.Exit(1)


def _process(st: Any, campaign: Path, reports: Path | None, amend: bool = False, alpha: float = 0.01,
             workers: int = 1, audits: str = "flagged", accept_proposals: bool = False,
             override: str | None = None) -> dict[str, Any]:
    # deferred for start-up time: scipy
    from rich.progress import Progress

    from stingcal.formats import run_files
    from stingcal.workflow import MAX_AMEND_ROUNDS, process_campaign

    n = len(run_files(campaign))  # names only: the records are read once, by the import
    with Progress(console=err, transient=True) as prog:
        n_audits = n if audits == "all" else 0
        task = prog.add_task("importing", total=4 + 2 * n + n_audits + ((2 * MAX_AMEND_ROUNDS + n) if amend else 0))
        step = lambda label: prog.update(task, advance=1, description=label)  # noqa: E731
        return process_campaign(st, campaign, reports, amend=amend, alpha=alpha, workers=workers, audits=audits,
                                progress=step, on_record=step, accept_proposals=accept_proposals,
                                override=override)


def _print_process(r: dict[str, Any], truth: dict[str, dict[str, float]] | None = None) -> None:
    cal, tare = r["calibration"], r["tare"]
    if cal is None and tare is None:
        out.print(f"{r['campaign']}: no bench sessions or vacuum runs to fit; its runs were reduced with the "
                  "versions in effect at their times (the 'versions' of each row)")
    if cal is not None:
        _print_calibration(cal)
    if tare is not None:
        _print_tare(tare)
    _print_reduce_table(r["runs"])
    if "amendments" in r:
        for d in r["diagnoses"]:
            what = ", ".join(a["term"] for a in d["amendments"]) or "nothing new"
            out.print(f"{d['diagnosis']} against {d['against']['calibration']} + {d['against']['tare']}: {what}"
                      + (f" -> {d['calibration']} + {d['tare']}" if d["amendments"] else "")
                      + (f"; {len(d['unexplained'])} unexplained" if d["unexplained"] else ""))
            for n in d.get("not_applied") or []:
                out.print(f"  not applied: {n.get('term') or n['effect']}: {n['why']}")
        out.print(_amended_table(r["runs"], truth))
    _print_warnings(r["runs"])
    if r.get("reports"):
        n_aud = len(r["reports"]) - 1
        err.print(f"reports: {Path(r['reports'][0]).parent}/ (campaign.html and {n_aud} audit page"
                  f"{'' if n_aud == 1 else 's'} audit_RUN.html; 'stingcal audit RUN' writes any other)")


def _print_calibration(cal: dict[str, Any]) -> None:
    t = Table(title=f"calibration {cal['version']}")
    for c in ("constant", "value", "stderr"):
        t.add_column(c)
    for k, v in cal["constants"].items():
        t.add_row(k, f"{v['value']:.7g}", f"{v['stderr']:.2g}")
    out.print(t)


def _print_tare(tare: dict[str, Any]) -> None:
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


@app.command()
@domain_errors
def demo(campaign: Path = typer.Option(None, help="campaign folder (default: the shipped sample)"),
         db: Path = typer.Option(Path("stingcal-demo.sqlite"), "--db", help="the demo's own SQLite file (recreated)"),
         reports: Path = typer.Option(Path("stingcal-reports"), help="folder for the HTML reports"),
         as_json: bool = typer.Option(False, "--json")) -> None:
    """The main job on the shipped sample campaign: 'process --amend' into a fresh local SQLite store, then the
    first-pass and amended numbers beside the sample's truth; then the shipped year of another rig
    (sample_loads/history_year: three calibrations, five test entries) processed campaign by campaign into
    the same store, its wind runs beside their truth, 'status' and the constants' history."""
    # deferred for start-up time: pandas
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
    from stingcal.workflow import demo_plan

    plan = demo_plan(st, result["import"]["rig_id"])
    history = _history(st, default_history(), reports / "history") if campaign is None else None
    if as_json:
        emit_json({**result, **({"truth": truth} if truth else {}), "plan": plan,
                   **({"history": history} if history else {})})
        return
    _print_process(result, truth)
    err.print("what to measure next ('stingcal plan bench'; --simulate checks a plan by doing it):")
    print_plan(plan)
    if truth:
        err.print(f"truth: {spec_file} (the simulator's parameters; sample_loads/README.md lists them)")
    if history:
        _print_history(history)
    err.print(f"store: {db}; open {reports}/campaign.html, or an audit such as {reports}/audit_R-0008.html")


def _history(st: Any, root: Path, reports: Path) -> dict[str, Any] | None:
    """The demo's second part: a year of one rig, each campaign processed in time order, then its status and
    (where the library has it) its constants' history."""
    # deferred for start-up time: scipy
    from rich.progress import Progress

    from stingcal.simulator.history import history_folders
    from stingcal.workflow import process_history

    if not root.is_dir():
        err.print(f"{root}: not found; the year-long history is left out")
        return None
    folders = history_folders(root)
    truth = json.loads((root / "truth.json").read_text(encoding="utf-8"))
    with Progress(console=err, transient=True) as prog:
        task = prog.add_task("history", total=None)
        done = process_history(st, folders, reports, workers=_workers(None),
                               progress=lambda label: prog.update(task, advance=1, description=label))
    rig_id = truth["rig_id"]
    out_h: dict[str, Any] = {"folder": str(root), "rig_id": rig_id, "truth": str(root / "truth.json"),
                             "campaigns": [{k: v for k, v in c.items() if k != "result"} for c in done],
                             "runs": [dict(r, campaign=c["campaign"]) for c in done for r in c["result"]["runs"]],
                             "status": st.status(rig_id)}
    # the constants' history across versions, with the check sessions on its time axis (stingcal history)
    from stingcal.history_page import write_history_html
    from stingcal.store.history import history_report

    report = history_report(st, rig_id)
    page = reports / "history.html"
    page.parent.mkdir(parents=True, exist_ok=True)
    write_history_html(report, page)
    out_h.update(history=report, history_html=str(page))
    return out_h


def _print_history(h: dict[str, Any]) -> None:
    truth = json.loads(Path(h["truth"]).read_text(encoding="utf-8"))
    true = {(c["test_id"], r["run_id"]): r["derivatives"] for c in truth["campaigns"] for r in c["runs"]}
    entry = lambda r: r.get("test_id", "")  # noqa: E731  (a run of no test entry carries none)
    out.print(f"a year of rig {h['rig_id']} ({h['folder']}): each campaign in time order")
    for c in h["campaigns"]:
        made = " + ".join(v for v in (c["calibration"], c["tare"]) if v) or "no new version"
        out.print(f"  {c['campaign']}: {made}; {c['runs']} runs reduced"
                  + (f", {c['warned']} with warnings" if c["warned"] else "")
                  + (f", {len(c['failures'])} failed" if c["failures"] else ""), markup=False)
    t = Table(title=f"rig {h['rig_id']}: wind runs beside their truth ({h['truth']})")
    for col in ("test entry", "run", "recorded (UTC)", "versions", "Cmq+Cmalphadot [1]", "truth [1]",
                "- truth [se]", "Cmalpha [1]", "truth [1]", "- truth [se]", "warnings"):
        t.add_column(col)
    for r in h["runs"]:
        if r["condition"] != "wind":
            continue
        tv = true.get((entry(r), r["run_id"]), {})
        cells = [entry(r), r["run_id"], r["recorded_at"], r["versions"]]
        for key in ("Cmq_plus_Cmalphadot", "Cmalpha"):
            v, x = r.get(key), tv.get(key)
            cells += [f"{v['value']:.5g} +- {v['stderr']:.2g}" if v else "", "" if x is None else f"{x:.4g}",
                      f"{(v['value'] - x) / v['stderr']:.1f}" if v and x is not None and v["stderr"] else ""]
        cells.append(str(len(r.get("warnings", []))))
        t.add_row(*cells)
    out.print(t)
    _print_warnings([dict(r, run_id=f"{entry(r) or r['campaign']}/{r['run_id']}") for r in h["runs"]])
    _print_status(h["status"])
    print_history(h["history"], moved_only=True)
    out.print(f"history of {h['rig_id']}'s constants (every constant's control chart): {h['history_html']}")
