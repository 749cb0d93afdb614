"""Reduction commands: a record file with a constants file, a stored run, or every stored run."""

from __future__ import annotations

from dataclasses import replace as dc_replace
from pathlib import Path
from typing import Any

import typer

from stingcal.errors import InputDataError, Problem

from .common import DB_HELP, WORKERS_HELP, _store, _workers, app, domain_errors, emit_json, err
from .tables import _print_failures, _print_reduce_table, _print_warnings, _who


# ---------------------------------------------------------------------------- reduction
def _default_sting(rig: Any, record: Any) -> str:
    # deferred for start-up time: scipy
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
    # deferred for start-up time: rich's progress bars
    from rich.progress import Progress

    failed: list[dict[str, Any]] = []
    skipped = 0
    if target and (Path(target).suffix.lower() in (".csv", ".parquet", ".tdms") or Path(target).is_file()):
        rows = [_reduce_file(Path(target), constants, rig, sting)]
    elif all_runs or target:
        st = _store(db)
        # --all: group by group (rig, test entry), where a run id names one run
        groups = st.run_groups() if all_runs else {(None, None): [target]}
        n = sum(len(ids) for ids in groups.values())
        results = []
        with Progress(console=err, transient=True, disable=n < 2) as prog:
            task = prog.add_task("reducing", total=n)
            for (rig_id, test_id), ids in groups.items():
                results += st.reduce_many(ids, calibration, tare, sting, workers=_workers(workers),
                                          progress=lambda _rid: prog.advance(task), keep_going=all_runs,
                                          force=force or not all_runs, reductions=False, rig_id=rig_id,
                                          test_id=test_id)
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


def _reduce_file(record: Path, constants: Path | None, rig: Path | None, sting: str | None) -> dict[str, Any]:
    # deferred for start-up time: scipy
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
