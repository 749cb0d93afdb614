"""Reduction commands and the tables every reducing command prints."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from stingcal.errors import InputDataError, Problem

from .common import DB_HELP, WORKERS_HELP, _store, _workers, app, domain_errors, emit_json, err, out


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
