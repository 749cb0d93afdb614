"""A campaign folder: ``rig.json``, ``bench/NAME.{csv,json}``, ``runs/NAME.{csv|parquet|tdms,json}``.

Readers collect every problem (file, line or field, what is wrong); :func:`load_campaign`
raises :class:`~stingcal.errors.InputDataError` carrying all of them.
"""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import Problem
from .quality import SIGNAL, signal_problems
from .records import RECORD_SUFFIXES, read_run, write_run
from .schema import (_BENCH_COMMON, _BENCH_HEADER_SCHEMA, _RIG_SCHEMA, BENCH_FORMAT, BENCH_KINDS, RIG_FORMAT, _iso,
                     _load_json, _parse_object, _raise_if, _write_json)
from .tables import read_csv_table, write_csv_table
from .types import DEFAULT_CHECK_TOLERANCE_PCT_FS, BenchHeader, BenchSession, Campaign, ModelInfo, Rig, RigPolicy


# --------------------------------------------------------------------------- rig
def _policy_from(p: dict[str, Any] | None, file: str, problems: list[Problem]) -> RigPolicy | None:
    """The rig's policy, each number checked positive (a count whole); None when rig.json has none."""
    if p is None:
        return None
    start = len(problems)
    for key, value in [(k, v) for k, v in p.items() if k != "full_scale"] + \
            [(f"full_scale.{k}", v) for k, v in (p.get("full_scale") or {}).items()]:
        if not value > 0:
            problems.append(Problem(file, f"field policy.{key}", f"must be positive, found {value!r}"))
    runs = p.get("recalibrate_after_runs")
    if runs is not None and runs != int(runs):
        problems.append(Problem(file, "field policy.recalibrate_after_runs", f"must be a whole number, found {runs!r}"))
    if len(problems) > start:
        return None
    return RigPolicy(recalibrate_after_days=p.get("recalibrate_after_days"),
                     recalibrate_after_runs=None if runs is None else int(runs),
                     check_tolerance_pct_fs=p.get("check_tolerance_pct_fs", DEFAULT_CHECK_TOLERANCE_PCT_FS),
                     full_scale=dict(p.get("full_scale") or {}))


def _rig_from(d: dict[str, Any], policy: RigPolicy | None) -> Rig:
    m = d["model"]
    model = ModelInfo(name=m.get("name", ""), mass_slug=m["mass_slug"], x_cg_ft=m["x_cg_ft"],
                      ref_area_ft2=m["ref_area_ft2"], ref_chord_ft=m["ref_chord_ft"],
                      ref_span_ft=m["ref_span_ft"], z_cg_ft=m.get("z_cg_ft"))
    return Rig(rig_id=d["rig_id"], plane=d["plane"], model=model,
               sting_gage_instrumented=d["sting_gage_instrumented"], description=d.get("description", ""),
               test_id=d.get("test_id", ""), policy=policy)


def read_rig(path: str | Path, problems: list[Problem] | None = None) -> Rig | None:
    """Read ``rig.json``.

    Parameters
    ----------
    path : path of the file
    problems : list, optional
        Collect problems here instead of raising; the return is then None on a problem.

    Raises
    ------
    InputDataError
        When ``problems`` is not given and the file has any problem.
    """
    path = Path(path)
    own = problems is None
    probs: list[Problem] = [] if own else problems  # type: ignore[assignment]
    start = len(probs)
    raw = _load_json(path, probs)
    d = _parse_object(raw, _RIG_SCHEMA, str(path), "", probs) if raw is not None else {}
    policy = _policy_from(d.get("policy"), str(path), probs)
    if own:
        _raise_if(probs)
    return _rig_from(d, policy) if len(probs) == start else None


def write_rig(path: str | Path, rig: Rig) -> Path:
    """Write ``rig.json``."""
    path = Path(path)
    m = rig.model
    model: dict[str, Any] = {"name": m.name, "mass_slug": m.mass_slug, "x_cg_ft": m.x_cg_ft,
                             "ref_area_ft2": m.ref_area_ft2, "ref_chord_ft": m.ref_chord_ft,
                             "ref_span_ft": m.ref_span_ft}
    if m.z_cg_ft is not None:
        model["z_cg_ft"] = m.z_cg_ft
    out: dict[str, Any] = {"format": RIG_FORMAT, "rig_id": rig.rig_id}
    if rig.test_id:
        out["test_id"] = rig.test_id
    out.update({"description": rig.description, "plane": rig.plane, "model": model,
                "sting_gage_instrumented": rig.sting_gage_instrumented})
    if rig.policy is not None:
        out["policy"] = _policy_json(rig.policy)
    _write_json(path, out)
    return path


def _policy_json(policy: RigPolicy) -> dict[str, Any]:
    """``rig.json``'s ``policy`` object (full scales written in the base unit of their column)."""
    out: dict[str, Any] = {}
    if policy.recalibrate_after_days is not None:
        out["recalibrate_after_days"] = policy.recalibrate_after_days
    if policy.recalibrate_after_runs is not None:
        out["recalibrate_after_runs"] = policy.recalibrate_after_runs
    out["check_tolerance_pct_fs"] = policy.check_tolerance_pct_fs
    if policy.full_scale:
        out["full_scale"] = dict(policy.full_scale)
    return out


# --------------------------------------------------------------------------- bench
def read_bench(csv_path: str | Path, problems: list[Problem] | None = None) -> BenchSession | None:
    """Read one bench session from ``NAME.csv`` and its header ``NAME.json``.

    Parameters
    ----------
    csv_path : path to ``bench/NAME.csv`` (the header is the ``.json`` beside it)
    problems : list, optional; collect instead of raising

    Returns
    -------
    BenchSession or None (None only when collecting and a problem was found)
    """
    csv_path = Path(csv_path)
    own = problems is None
    probs: list[Problem] = [] if own else problems  # type: ignore[assignment]
    start = len(probs)
    json_path = csv_path.with_suffix(".json")
    raw = _load_json(json_path, probs)
    hdr = _parse_object(raw, _BENCH_HEADER_SCHEMA, str(json_path), "", probs) if raw is not None else {}
    kind = hdr.get("kind")
    cols = None
    if kind in BENCH_KINDS:
        cols = read_csv_table(csv_path, {**_BENCH_COMMON, **BENCH_KINDS[kind]}, probs)
    if cols is not None and "time_s" in cols and (np.diff(cols["time_s"]) < 0).any():
        i = int(np.argmax(np.diff(cols["time_s"]) < 0)) + 1
        probs.append(Problem(str(csv_path), f"line {i + 2}, column 'time_s'", "read times go backwards"))
    if own:
        _raise_if(probs)
    if len(probs) > start or cols is None:
        return None
    header = BenchHeader(session_id=hdr["session_id"], rig_id=hdr["rig_id"], kind=kind,
                         started_at=hdr["started_at"], operator=hdr.get("operator", ""), notes=hdr.get("notes", ""),
                         purpose=hdr.get("purpose", "calibration"))
    return BenchSession(header=header, points=cols, source=csv_path)


def write_bench(folder: str | Path, session: BenchSession, units: dict[str, str] | None = None,
                float_format: str = "%.12g") -> Path:
    """Write ``folder/<session_id>.csv`` and ``.json``; returns the CSV path.

    ``units`` maps canonical column names to the suffix to write them in,
    e.g. ``{"z_ft": "in"}`` (the dial gage reads inches).
    """
    folder = Path(folder)
    h = session.header
    header = {"format": BENCH_FORMAT, "session_id": h.session_id, "rig_id": h.rig_id, "kind": h.kind,
              "started_at": _iso(h.started_at), "operator": h.operator, "notes": h.notes}
    if h.purpose != "calibration":
        header["purpose"] = h.purpose
    csv_path = folder / f"{h.session_id}.csv"
    _write_json(csv_path.with_suffix(".json"), header)
    cols = session.columns
    if "point" in cols:
        cols["point"] = np.asarray(cols["point"]).astype(int)
    write_csv_table(csv_path, cols, units, float_format)
    return csv_path


# --------------------------------------------------------------------------- campaign
def _pairs(folder: Path, problems: list[Problem], suffixes: tuple[str, ...] = (".csv",)) -> list[Path]:
    """Data files of ``folder`` that have a JSON header; unpaired files and doubles become problems."""
    if not folder.is_dir():
        return []
    data: dict[str, list[Path]] = {}
    for p in folder.iterdir():
        if p.suffix.lower() in suffixes and p.is_file():
            data.setdefault(p.stem, []).append(p)
    jsons = {p.stem: p for p in folder.glob("*.json")}
    out = []
    wanted = " or ".join(f"{{stem}}{s}" for s in suffixes)
    for stem in sorted(set(data) | set(jsons)):
        files = sorted(data.get(stem, []), key=lambda p: suffixes.index(p.suffix.lower()))
        if stem not in jsons:
            for f in files:
                problems.append(Problem(str(f), "", f"data file without its header {stem}.json"))
        elif not files:
            problems.append(Problem(str(jsons[stem]), "", f"header without its data file {wanted.format(stem=stem)}"))
        elif len(files) > 1:
            problems.append(Problem(str(jsons[stem]), "", "two data files for one header: "
                                    f"{', '.join(f.name for f in files)} (keep exactly one)"))
        else:
            out.append(files[0])
    return out


def run_files(root: str | Path, problems: list[Problem] | None = None) -> list[Path]:
    """The record data files of a campaign (``runs/NAME.{csv,parquet,tdms}`` with a header), by name."""
    return _pairs(Path(root) / "runs", [] if problems is None else problems, RECORD_SUFFIXES)


def _scan(root: Path) -> tuple[Campaign, list[Problem]]:
    problems: list[Problem] = []
    if not root.is_dir():
        problems.append(Problem(str(root), "", "campaign folder does not exist"))
        return Campaign(root, None, [], []), problems
    rig, bench = read_rig_and_bench(root, problems)
    runs = [r for p in run_files(root, problems) if (r := read_run(p, problems)) is not None]
    for r in runs:
        problems.extend(signal_problems(r.t_s, r.channels, str(r.source)))
    check_members(root, rig, bench, [(r.header, r.source) for r in runs], problems)
    return Campaign(root, rig, bench, runs), problems


def blocking(problems: list[Problem]) -> list[Problem]:
    """The problems that keep a campaign out of the store (format problems; a record with a signal
    problem is imported and its reduction stored as failed)."""
    return [p for p in problems if p.kind != SIGNAL]


def read_rig_and_bench(root: Path, problems: list[Problem]) -> tuple[Rig | None, list[BenchSession]]:
    """``rig.json`` (None when absent or bad) and the bench sessions that read cleanly."""
    rig_path = root / "rig.json"
    rig = read_rig(rig_path, problems) if rig_path.exists() else None
    bench = [s for p in _pairs(root / "bench", problems) if (s := read_bench(p, problems)) is not None]
    return rig, bench


def check_members(root: Path, rig: Rig | None, bench: list[BenchSession], runs: list[tuple[Any, Path]],
                  problems: list[Problem]) -> None:
    """The checks across a campaign's files: one rig, unique ids.  ``runs``: (header, data file) pairs."""
    rig_path = root / "rig.json"
    if not rig_path.exists() and (bench or runs):
        problems.append(Problem(str(rig_path), "", "missing: sessions and runs need the rig they belong to"))
    rig_id = rig.rig_id if rig else None
    for item, hdr_path in [(s.header, s.source) for s in bench] + list(runs):
        if rig_id is not None and item.rig_id != rig_id:
            problems.append(Problem(str(Path(hdr_path).with_suffix(".json")), "field rig_id",
                                    f"rig {item.rig_id!r} is not this campaign's rig ({rig_id!r} in rig.json)"))
    ids: dict[str, Path] = {}
    for item_id, src in [(s.header.session_id, s.source) for s in bench] + [(h.run_id, p) for h, p in runs]:
        if item_id in ids:
            problems.append(Problem(str(src), "", f"id {item_id!r} is also used by {ids[item_id]}"))
        ids[item_id] = src  # type: ignore[assignment]
    if rig is None and not rig_path.exists() and not bench and not runs and not problems:
        problems.append(Problem(str(root), "", "no rig.json, bench/ or runs/ found: not a campaign folder"))


def check_campaign(root: str | Path) -> list[Problem]:
    """Every problem in a campaign folder, format and signal (empty list when clean)."""
    return _scan(Path(root))[1]


def load_campaign(root: str | Path) -> Campaign:
    """Load a campaign folder; raises :class:`InputDataError` listing every format problem (records with
    a signal problem are loaded: see :func:`blocking`)."""
    campaign, problems = _scan(Path(root))
    _raise_if(blocking(problems))
    return campaign


def convert_campaign(root: str | Path, out: str | Path, fmt: str,
                     progress: Callable[[int, int], None] | None = None) -> list[Path]:
    """Copy a campaign to ``out`` with every record written as ``fmt`` (``csv``, ``parquet``, ``tdms``).

    ``rig.json`` and the bench sessions are copied as they are; each record is read,
    checked and written one at a time (the values of a Parquet or TDMS file are the
    float64 values read, exactly).  Nothing is written when the campaign has a problem.

    Returns
    -------
    list of Path : the records' data files written
    """
    root, out = Path(root), Path(out)
    if out.resolve() == root.resolve():
        raise ValueError(f"convert writes a new campaign folder; {out} is the campaign itself")
    _raise_if(blocking(check_campaign(root)))
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} exists and is not empty: convert writes a new campaign folder")
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy2(root / "rig.json", out / "rig.json")
    if (root / "bench").is_dir():
        shutil.copytree(root / "bench", out / "bench")
    paths = run_files(root)
    written = []
    for i, p in enumerate(paths):
        record = read_run(p)
        assert record is not None
        written.append(write_run(out / "runs", replace(record, source=None), float_format="%.17g", fmt=fmt))
        if progress is not None:
            progress(i + 1, len(paths))
    return written

