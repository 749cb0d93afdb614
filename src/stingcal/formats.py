"""Readers and writers for the facility data formats (``shared/docs/formats.md``).

A campaign folder holds ``rig.json``, ``bench/NAME.{csv,json}`` and
``runs/NAME.{csv,json}``.  Readers convert every unit-suffixed column or field to
base units (ft, lb, slug, s, rad, V, Hz) and rename it to stingcal's canonical
name (``z_in`` -> ``z_ft``).  Every problem found is collected as a
:class:`~stingcal.errors.Problem` naming the file, the line or field, and what is
wrong; readers raise :class:`~stingcal.errors.InputDataError` carrying all of them.

Nothing here touches the database; the store imports a :class:`Campaign` only
after it has loaded without a problem.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pandas as pd

from .errors import InputDataError, Problem
from .units import UNITS, canonical_name, from_base, split_name

__all__ = [
    "RIG_FORMAT",
    "BENCH_FORMAT",
    "RUN_FORMAT",
    "BENCH_KINDS",
    "ModelInfo",
    "Rig",
    "BenchHeader",
    "BenchSession",
    "Flow",
    "StaticLoads",
    "RunHeader",
    "RunRecord",
    "Campaign",
    "read_rig",
    "read_bench",
    "read_run",
    "write_rig",
    "write_bench",
    "write_run",
    "check_campaign",
    "load_campaign",
]

RIG_FORMAT = "stingcal-rig/1"
BENCH_FORMAT = "stingcal-bench/1"
RUN_FORMAT = "stingcal-run/1"


# --------------------------------------------------------------------------- schema
@dataclass(frozen=True)
class _Field:
    """How one JSON field or CSV column is read.

    ``kind`` is a physical dimension from :mod:`stingcal.units` (the name then
    carries a unit suffix), or one of ``text``, ``bool``, ``number`` (unitless),
    ``datetime``, ``object`` (with ``sub``).
    """

    kind: str
    required: bool = True
    choices: tuple[str, ...] = ()
    sub: dict[str, "_Field"] | None = None


_UNITLESS = {"text", "bool", "number", "datetime", "object"}

_MODEL_FIELDS = {
    "name": _Field("text", required=False),
    "mass": _Field("mass"),
    "x_cg": _Field("length"),
    "z_cg": _Field("length", required=False),
    "ref_area": _Field("area"),
    "ref_chord": _Field("length"),
    "ref_span": _Field("length"),
}

_RIG_SCHEMA = {
    "format": _Field("text", choices=(RIG_FORMAT,)),
    "rig_id": _Field("text"),
    "description": _Field("text", required=False),
    "plane": _Field("text", choices=("pitch", "yaw")),
    "model": _Field("object", sub=_MODEL_FIELDS),
    "sting_gage_instrumented": _Field("bool"),
}

BENCH_KINDS: dict[str, dict[str, _Field]] = {
    "beam": {
        "applied_moment": _Field("moment"),
        "beam": _Field("voltage"),
        "normal_load": _Field("force", required=False),
    },
    "flexure_angle": {
        "applied_angle": _Field("angle"),
        "flexure": _Field("voltage"),
    },
    "flexure_stiffness": {
        "applied_moment": _Field("moment"),
        "flexure": _Field("voltage"),
        "normal_load": _Field("force"),
        "axial_load": _Field("force"),
    },
    "sting": {
        "pivot_force": _Field("force"),
        "pivot_moment": _Field("moment"),
        "sting": _Field("voltage"),
        "z": _Field("length"),
        "theta_s": _Field("angle"),
    },
}

_BENCH_COMMON = {
    "point": _Field("number"),
    "time": _Field("time", required=False),
    "direction": _Field("text", required=False, choices=("load", "unload")),
}

_BENCH_HEADER_SCHEMA = {
    "format": _Field("text", choices=(BENCH_FORMAT,)),
    "session_id": _Field("text"),
    "rig_id": _Field("text"),
    "kind": _Field("text", choices=tuple(BENCH_KINDS)),
    "started_at": _Field("datetime"),
    "operator": _Field("text", required=False),
    "notes": _Field("text", required=False),
}

_FLOW_FIELDS = {
    "mach": _Field("number"),
    "q": _Field("pressure"),
    "velocity": _Field("velocity"),
    "alpha_m": _Field("angle"),
}
_STATIC_FIELDS = {
    "normal_force": _Field("force", required=False),
    "axial_force": _Field("force", required=False),
    "normal_force_slope": _Field("force_per_angle", required=False),
}
_OVERRIDE_FIELDS = {k: replace(v, required=False) for k, v in _MODEL_FIELDS.items()}
_DAMPER_FIELDS = {"damping": _Field("damping")}

_RUN_HEADER_SCHEMA = {
    "format": _Field("text", choices=(RUN_FORMAT,)),
    "run_id": _Field("text"),
    "rig_id": _Field("text"),
    "technique": _Field("text", choices=("forced", "free")),
    "condition": _Field("text", choices=("vacuum", "wind", "bench")),
    "recorded_at": _Field("datetime"),
    "sample_rate": _Field("frequency"),
    "flow": _Field("object", required=False, sub=_FLOW_FIELDS),
    "static_loads": _Field("object", required=False, sub=_STATIC_FIELDS),
    "model": _Field("object", required=False, sub=_OVERRIDE_FIELDS),
    "damper": _Field("object", required=False, sub=_DAMPER_FIELDS),
    "notes": _Field("text", required=False),
}

_RUN_COLUMNS = {
    "t": _Field("time"),
    "flexure": _Field("voltage"),
    "beam": _Field("voltage", required=False),
    "sting": _Field("voltage", required=False),
}


def _match_key(key: str, schema: dict[str, _Field]) -> tuple[str | None, str | None, float]:
    """Resolve one JSON key or CSV column name against ``schema``.

    Returns ``(quantity, error, factor)``: the schema entry it names (or None),
    an error text when it names nothing acceptable, and the factor to base units.
    """
    spec = schema.get(key)
    if spec is not None and spec.kind in _UNITLESS:
        return key, None, 1.0
    parts = split_name(key)
    if parts is not None:
        quantity, unit = parts
        spec = schema.get(quantity)
        if spec is None or spec.kind in _UNITLESS:
            return None, f"unknown name {key!r}; expected one of {_expected_names(schema)}", 1.0
        if unit.dimension != spec.kind:
            return None, (
                f"{key!r}: unit '_{unit.suffix}' is a {unit.dimension}, but {quantity!r} "
                f"needs a {spec.kind} unit (e.g. {canonical_name(quantity, spec.kind)!r})"
            ), 1.0
        return quantity, None, unit.factor
    # No accepted suffix: a known quantity with a unit we do not accept, or a stray name.
    for quantity, spec in schema.items():
        if spec.kind not in _UNITLESS and key.startswith(quantity + "_"):
            bad = key[len(quantity) + 1:]
            accepted = ", ".join("_" + s for s, u in UNITS.items() if u.dimension == spec.kind)
            return None, (f"{key!r}: unknown unit suffix '_{bad}' for {quantity!r} "
                          f"(accepted for a {spec.kind}: {accepted})"), 1.0
    return None, f"unknown name {key!r}; expected one of {_expected_names(schema)}", 1.0


def _expected_names(schema: dict[str, _Field]) -> str:
    return ", ".join(k if v.kind in _UNITLESS else canonical_name(k, v.kind) for k, v in schema.items())


def _parse_object(obj: Any, schema: dict[str, _Field], file: str, prefix: str,
                  problems: list[Problem]) -> dict[str, Any]:
    """Read a JSON object against ``schema``; values in base units, keys canonical."""
    out: dict[str, Any] = {}
    if not isinstance(obj, dict):
        problems.append(Problem(file, f"field {prefix.rstrip('.') or '<top>'}",
                                f"expected a JSON object, found {type(obj).__name__}"))
        return out
    seen: set[str] = set()
    for key, value in obj.items():
        where = f"field {prefix}{key}"
        quantity, err, factor = _match_key(key, schema)
        if err:
            problems.append(Problem(file, where, err))
            continue
        assert quantity is not None
        if quantity in seen:
            problems.append(Problem(file, where, f"{quantity!r} is given twice (in two units?)"))
            continue
        seen.add(quantity)
        spec = schema[quantity]
        name = quantity if spec.kind in _UNITLESS else canonical_name(quantity, spec.kind)
        parsed = _parse_value(value, spec, factor, file, where, problems, prefix + key + ".")
        if parsed is not _BAD:
            out[name] = parsed
    for quantity, spec in schema.items():
        if spec.required and quantity not in seen:
            shown = quantity if spec.kind in _UNITLESS else canonical_name(quantity, spec.kind)
            problems.append(Problem(file, f"field {prefix}{shown}", "required field is missing"))
    return out


_BAD = object()


def _parse_value(value: Any, spec: _Field, factor: float, file: str, where: str,
                 problems: list[Problem], prefix: str) -> Any:
    kind = spec.kind
    if kind == "object":
        return _parse_object(value, spec.sub or {}, file, prefix, problems)
    if kind == "text":
        if not isinstance(value, str):
            problems.append(Problem(file, where, f"expected text, found {value!r}"))
            return _BAD
        if spec.choices and value not in spec.choices:
            problems.append(Problem(file, where, f"{value!r} is not one of {', '.join(spec.choices)}"))
            return _BAD
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            problems.append(Problem(file, where, f"expected true or false, found {value!r}"))
            return _BAD
        return value
    if kind == "datetime":
        if not isinstance(value, str):
            problems.append(Problem(file, where, f"expected an ISO 8601 time, found {value!r}"))
            return _BAD
        try:
            stamp = datetime.fromisoformat(value)
        except ValueError:
            problems.append(Problem(file, where, f"{value!r} is not an ISO 8601 time"))
            return _BAD
        if stamp.tzinfo is None:
            problems.append(Problem(file, where, f"{value!r} has no time zone (add 'Z' or '+00:00')"))
            return _BAD
        return stamp.astimezone(timezone.utc)
    # numeric: "number" or a physical dimension
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        problems.append(Problem(file, where, f"expected a number, found {value!r}"))
        return _BAD
    if not math.isfinite(value):
        problems.append(Problem(file, where, f"value {value!r} is not finite"))
        return _BAD
    return float(value) * factor


# --------------------------------------------------------------------------- data classes
@dataclass(frozen=True)
class ModelInfo:
    """The model as the model shop measured it.

    Attributes
    ----------
    name : str
    mass_slug : float [slug]   (the paper's W)
    x_cg_ft : float [ft]       centre of gravity, positive forward of the pivot
    ref_area_ft2 : float [ft^2]
    ref_chord_ft : float [ft]  reference length for pitch coefficients
    ref_span_ft : float [ft]   reference length for yaw coefficients
    z_cg_ft : float or None [ft]  cg offset from the sting axis, positive down
    """

    name: str
    mass_slug: float
    x_cg_ft: float
    ref_area_ft2: float
    ref_chord_ft: float
    ref_span_ft: float
    z_cg_ft: float | None = None


@dataclass(frozen=True)
class Rig:
    """Contents of ``rig.json`` (no calibration constants)."""

    rig_id: str
    plane: str
    model: ModelInfo
    sting_gage_instrumented: bool
    description: str = ""


@dataclass(frozen=True)
class BenchHeader:
    """Header of one bench session (``bench/NAME.json``)."""

    session_id: str
    rig_id: str
    kind: str
    started_at: datetime
    operator: str = ""
    notes: str = ""


@dataclass
class BenchSession:
    """A bench session: header plus load points.

    ``points`` has canonical base-unit columns, e.g. for ``kind="sting"``:
    ``point, pivot_force_lb, pivot_moment_ftlb, sting_V, z_ft, theta_s_rad`` and
    optionally ``time_s``, ``direction``.
    """

    header: BenchHeader
    points: pd.DataFrame
    source: Path | None = None


@dataclass(frozen=True)
class Flow:
    """Free-stream conditions of a wind-on run (base units)."""

    mach: float
    q_psf: float
    velocity_fps: float
    alpha_m_rad: float


@dataclass(frozen=True)
class StaticLoads:
    """Static loads during a run; zero when the header gives none.

    normal_force_lb : float [lb]
    axial_force_lb : float [lb]
    normal_force_slope_lb_per_rad : float [lb/rad]  (``F_Nalpha``)
    """

    normal_force_lb: float = 0.0
    axial_force_lb: float = 0.0
    normal_force_slope_lb_per_rad: float = 0.0


@dataclass(frozen=True)
class RunHeader:
    """Header of one oscillation record (``runs/NAME.json``).

    ``static_loads_given`` says whether the header had a ``static_loads`` object
    (the audit reports when loads were taken as zero).  ``model_overrides`` holds
    canonical names (``x_cg_ft``...) that replace ``rig.json``'s model fields.
    """

    run_id: str
    rig_id: str
    technique: str
    condition: str
    recorded_at: datetime
    sample_rate_hz: float
    flow: Flow | None = None
    static_loads: StaticLoads = field(default_factory=StaticLoads)
    static_loads_given: bool = False
    model_overrides: dict[str, float] = field(default_factory=dict)
    damper_ftlbs_per_rad: float | None = None
    notes: str = ""


@dataclass
class RunRecord:
    """An oscillation record: header, time base and bridge outputs.

    ``channels`` maps ``flexure_V``, ``beam_V``, ``sting_V`` to arrays [V].
    """

    header: RunHeader
    t_s: np.ndarray
    channels: dict[str, np.ndarray]
    source: Path | None = None


@dataclass
class Campaign:
    """Everything in one campaign folder, in base units."""

    root: Path
    rig: Rig | None
    bench: list[BenchSession]
    runs: list[RunRecord]

    def model_for(self, run: RunRecord) -> ModelInfo:
        """The rig's model with the run header's overrides applied."""
        if self.rig is None:
            raise InputDataError(Problem(str(run.source), "field rig_id", "campaign has no rig.json"))
        return replace(self.rig.model, **run.header.model_overrides)


# --------------------------------------------------------------------------- JSON helpers
def _load_json(path: Path, problems: list[Problem]) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        problems.append(Problem(str(path), "", f"cannot read: {exc.strerror}"))
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        problems.append(Problem(str(path), f"line {exc.lineno}, column {exc.colno}", f"invalid JSON: {exc.msg}"))
        return None


def _raise_if(problems: list[Problem]) -> None:
    if problems:
        raise InputDataError(problems)


def _rig_from(d: dict[str, Any]) -> Rig:
    m = d["model"]
    model = ModelInfo(name=m.get("name", ""), mass_slug=m["mass_slug"], x_cg_ft=m["x_cg_ft"],
                      ref_area_ft2=m["ref_area_ft2"], ref_chord_ft=m["ref_chord_ft"],
                      ref_span_ft=m["ref_span_ft"], z_cg_ft=m.get("z_cg_ft"))
    return Rig(rig_id=d["rig_id"], plane=d["plane"], model=model,
               sting_gage_instrumented=d["sting_gage_instrumented"], description=d.get("description", ""))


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
    if own:
        _raise_if(probs)
    return _rig_from(d) if len(probs) == start else None


def _header_from_run(d: dict[str, Any]) -> RunHeader:
    flow = None
    if "flow" in d:
        f = d["flow"]
        flow = Flow(mach=f["mach"], q_psf=f["q_psf"], velocity_fps=f["velocity_fps"], alpha_m_rad=f["alpha_m_rad"])
    sl = d.get("static_loads")
    static = StaticLoads(**sl) if sl else StaticLoads()
    return RunHeader(
        run_id=d["run_id"], rig_id=d["rig_id"], technique=d["technique"], condition=d["condition"],
        recorded_at=d["recorded_at"], sample_rate_hz=d["sample_rate_hz"], flow=flow,
        static_loads=static, static_loads_given="static_loads" in d,
        model_overrides=dict(d.get("model", {})),
        damper_ftlbs_per_rad=d.get("damper", {}).get("damping_ftlbs_per_rad"), notes=d.get("notes", ""))


def _check_run_header(d: dict[str, Any], file: str, problems: list[Problem]) -> None:
    cond = d.get("condition")
    if cond == "wind" and "flow" not in d:
        problems.append(Problem(file, "field flow", "a wind run needs a 'flow' object (mach, q, velocity, alpha_m)"))
    if cond in ("vacuum", "bench") and "flow" in d:
        problems.append(Problem(file, "field flow", f"a {cond} run must not have a 'flow' object"))
    if "sample_rate_hz" in d and d["sample_rate_hz"] <= 0:
        problems.append(Problem(file, "field sample_rate_hz", f"must be positive, found {d['sample_rate_hz']}"))


# --------------------------------------------------------------------------- CSV helpers
def _read_table(path: Path, schema: dict[str, _Field], problems: list[Problem]) -> pd.DataFrame | None:
    """Read a CSV against ``schema``: canonical column names, base units, checked values."""
    file = str(path)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            first = fh.readline()
    except OSError as exc:
        problems.append(Problem(file, "", f"cannot read: {exc.strerror}"))
        return None
    if not first.strip():
        problems.append(Problem(file, "line 1", "file is empty: expected a header line of column names"))
        return None
    names = next(csv.reader(io.StringIO(first)))
    names = [n.strip() for n in names]
    if all(_is_number(n) for n in names):
        problems.append(Problem(file, "line 1", "no header line: the first line holds numbers; expected column "
                                f"names ({_expected_names(schema)})"))
        return None
    start = len(problems)
    rename: dict[str, str] = {}
    quantity_of: dict[str, str] = {}
    factors: dict[str, float] = {}
    seen: dict[str, str] = {}
    for name in names:
        quantity, err, factor = _match_key(name, schema)
        if err:
            problems.append(Problem(file, f"line 1, column {name!r}", err))
            continue
        assert quantity is not None
        if quantity in seen:
            problems.append(Problem(file, f"line 1, column {name!r}", f"{quantity!r} already given as {seen[quantity]!r}"))
            continue
        seen[quantity] = name
        quantity_of[name] = quantity
        spec = schema[quantity]
        rename[name] = quantity if spec.kind in _UNITLESS else canonical_name(quantity, spec.kind)
        factors[name] = factor
    for quantity, spec in schema.items():
        if spec.required and quantity not in seen:
            shown = quantity if spec.kind in _UNITLESS else canonical_name(quantity, spec.kind)
            problems.append(Problem(file, "line 1", f"missing column {shown!r}"))
    if len(problems) > start:
        return None
    text_cols = [n for n in names if schema[quantity_of[n]].kind == "text"]
    try:
        df = pd.read_csv(path, skipinitialspace=True, dtype={c: str for c in text_cols},
                         keep_default_na=False, na_values=[], engine="c")
    except pd.errors.ParserError as exc:
        problems.append(Problem(file, "", f"malformed CSV: {exc}".strip()))
        return None
    df.columns = [c.strip() for c in df.columns]
    if len(df) == 0:
        problems.append(Problem(file, "line 2", "no data rows after the header"))
        return None
    for name in names:
        spec = schema[quantity_of[name]]
        col = df[name]
        if spec.kind == "text":
            if spec.choices:
                bad = ~col.isin(spec.choices)
                if bad.any():
                    i = int(np.argmax(bad.to_numpy()))
                    problems.append(Problem(file, f"line {i + 2}, column {name!r}",
                                            f"{col.iloc[i]!r} is not one of {', '.join(spec.choices)}"))
            continue
        values = pd.to_numeric(col, errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.argmax(bad))
            raw = col.iloc[i]
            what = "empty value" if str(raw).strip() == "" else (
                f"{raw!r} is not a finite number" if _is_number(str(raw)) else f"{raw!r} is not a number")
            extra = f" ({int(bad.sum())} bad values in this column)" if bad.sum() > 1 else ""
            problems.append(Problem(file, f"line {i + 2}, column {name!r}", what + extra))
            continue
        df[name] = values * factors[name] if factors[name] != 1.0 else values
    if len(problems) > start:
        return None
    return df.rename(columns=rename)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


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
    df = None
    if kind in BENCH_KINDS:
        df = _read_table(csv_path, {**_BENCH_COMMON, **BENCH_KINDS[kind]}, probs)
    if df is not None and "time_s" in df and (np.diff(df["time_s"].to_numpy()) < 0).any():
        i = int(np.argmax(np.diff(df["time_s"].to_numpy()) < 0)) + 1
        probs.append(Problem(str(csv_path), f"line {i + 2}, column 'time_s'", "read times go backwards"))
    if own:
        _raise_if(probs)
    if len(probs) > start or df is None:
        return None
    header = BenchHeader(session_id=hdr["session_id"], rig_id=hdr["rig_id"], kind=kind,
                         started_at=hdr["started_at"], operator=hdr.get("operator", ""), notes=hdr.get("notes", ""))
    return BenchSession(header=header, points=df, source=csv_path)


def _iso(stamp: datetime) -> str:
    return stamp.astimezone(timezone.utc).isoformat().replace("+00:00", "Z")


def _write_json(path: Path, obj: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")


def _write_table(path: Path, df: pd.DataFrame, units: dict[str, str] | None, float_format: str) -> None:
    """Write canonical base-unit columns, converting those named in ``units`` (canonical -> suffix)."""
    out = pd.DataFrame(index=df.index)
    for col in df.columns:
        target = (units or {}).get(col)
        if target is None:
            out[col] = df[col]
            continue
        parts = split_name(col)
        unit = UNITS[target]
        if parts is None or unit.dimension != UNITS[col[len(parts[0]) + 1:]].dimension:
            raise ValueError(f"cannot write column {col!r} in unit {target!r}")
        out[f"{parts[0]}_{target}"] = from_base(df[col].to_numpy(dtype=float), unit)
    path.parent.mkdir(parents=True, exist_ok=True)
    out.to_csv(path, index=False, float_format=float_format, lineterminator="\n")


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
    csv_path = folder / f"{h.session_id}.csv"
    _write_json(csv_path.with_suffix(".json"), header)
    df = session.points.copy()
    if "point" in df:
        df["point"] = df["point"].astype(int)
    _write_table(csv_path, df, units, float_format)
    return csv_path


# --------------------------------------------------------------------------- runs
def read_run(csv_path: str | Path, problems: list[Problem] | None = None) -> RunRecord | None:
    """Read one oscillation record from ``NAME.csv`` and its header ``NAME.json``.

    Checks that ``t_s`` is increasing and evenly sampled at ``sample_rate_hz``
    (to 1 % of a sample interval) and that a forced run has ``beam_V``.
    """
    csv_path = Path(csv_path)
    own = problems is None
    probs: list[Problem] = [] if own else problems  # type: ignore[assignment]
    start = len(probs)
    json_path = csv_path.with_suffix(".json")
    raw = _load_json(json_path, probs)
    hdr = _parse_object(raw, _RUN_HEADER_SCHEMA, str(json_path), "", probs) if raw is not None else {}
    if raw is not None:
        _check_run_header(hdr, str(json_path), probs)
    df = _read_table(csv_path, _RUN_COLUMNS, probs)
    if df is not None:
        t = df["t_s"].to_numpy()
        dt = np.diff(t)
        if len(t) < 2:
            probs.append(Problem(str(csv_path), "column 't_s'", "a record needs at least two samples"))
        elif (dt <= 0).any():
            i = int(np.argmax(dt <= 0)) + 1
            probs.append(Problem(str(csv_path), f"line {i + 2}, column 't_s'",
                                 f"time does not increase ({t[i - 1]!r} then {t[i]!r})"))
        elif "sample_rate_hz" in hdr and hdr["sample_rate_hz"] > 0:
            expect = 1.0 / hdr["sample_rate_hz"]
            off = np.abs(dt - expect) > 0.01 * expect
            if off.any():
                i = int(np.argmax(off)) + 1
                probs.append(Problem(str(csv_path), f"line {i + 2}, column 't_s'",
                                     f"uneven sampling: step {dt[i - 1]:.6g} s, expected {expect:.6g} s "
                                     f"from sample_rate_hz = {hdr['sample_rate_hz']:g}"))
        if hdr.get("technique") == "forced" and "beam_V" not in df:
            probs.append(Problem(str(csv_path), "line 1", "a forced run needs a 'beam_V' column (the forcing moment)"))
    if own:
        _raise_if(probs)
    if len(probs) > start or df is None:
        return None
    channels = {c: df[c].to_numpy(dtype=float) for c in ("flexure_V", "beam_V", "sting_V") if c in df}
    return RunRecord(header=_header_from_run(hdr), t_s=df["t_s"].to_numpy(dtype=float), channels=channels,
                     source=csv_path)


def write_run(folder: str | Path, record: RunRecord, float_format: str = "%.10g") -> Path:
    """Write ``folder/<run_id>.csv`` and ``.json``; returns the CSV path."""
    folder = Path(folder)
    h = record.header
    header: dict[str, Any] = {"format": RUN_FORMAT, "run_id": h.run_id, "rig_id": h.rig_id,
                              "technique": h.technique, "condition": h.condition,
                              "recorded_at": _iso(h.recorded_at), "sample_rate_hz": h.sample_rate_hz}
    if h.flow is not None:
        header["flow"] = {"mach": h.flow.mach, "q_psf": h.flow.q_psf, "velocity_fps": h.flow.velocity_fps,
                          "alpha_m_deg": math.degrees(h.flow.alpha_m_rad)}
    if h.static_loads_given:
        header["static_loads"] = {"normal_force_lb": h.static_loads.normal_force_lb,
                                  "axial_force_lb": h.static_loads.axial_force_lb,
                                  "normal_force_slope_lb_per_rad": h.static_loads.normal_force_slope_lb_per_rad}
    if h.model_overrides:
        header["model"] = dict(h.model_overrides)
    if h.damper_ftlbs_per_rad is not None:
        header["damper"] = {"damping_ftlbs_per_rad": h.damper_ftlbs_per_rad}
    if h.notes:
        header["notes"] = h.notes
    csv_path = folder / f"{h.run_id}.csv"
    _write_json(csv_path.with_suffix(".json"), header)
    df = pd.DataFrame({"t_s": record.t_s, **record.channels})
    _write_table(csv_path, df, None, float_format)
    return csv_path


def write_rig(path: str | Path, rig: Rig) -> Path:
    """Write ``rig.json``."""
    path = Path(path)
    m = rig.model
    model: dict[str, Any] = {"name": m.name, "mass_slug": m.mass_slug, "x_cg_ft": m.x_cg_ft,
                             "ref_area_ft2": m.ref_area_ft2, "ref_chord_ft": m.ref_chord_ft,
                             "ref_span_ft": m.ref_span_ft}
    if m.z_cg_ft is not None:
        model["z_cg_ft"] = m.z_cg_ft
    _write_json(path, {"format": RIG_FORMAT, "rig_id": rig.rig_id, "description": rig.description,
                       "plane": rig.plane, "model": model,
                       "sting_gage_instrumented": rig.sting_gage_instrumented})
    return path


# --------------------------------------------------------------------------- campaign
def _pairs(folder: Path, problems: list[Problem]) -> Iterable[Path]:
    """CSV files of ``folder`` that have a JSON header; unpaired files become problems."""
    if not folder.is_dir():
        return []
    csvs = {p.stem: p for p in folder.glob("*.csv")}
    jsons = {p.stem: p for p in folder.glob("*.json")}
    for stem in sorted(set(csvs) - set(jsons)):
        problems.append(Problem(str(csvs[stem]), "", f"data file without its header {stem}.json"))
    for stem in sorted(set(jsons) - set(csvs)):
        problems.append(Problem(str(jsons[stem]), "", f"header without its data file {stem}.csv"))
    return [csvs[s] for s in sorted(set(csvs) & set(jsons))]


def _scan(root: Path) -> tuple[Campaign, list[Problem]]:
    problems: list[Problem] = []
    if not root.is_dir():
        problems.append(Problem(str(root), "", "campaign folder does not exist"))
        return Campaign(root, None, [], []), problems
    rig_path = root / "rig.json"
    rig = read_rig(rig_path, problems) if rig_path.exists() else None
    bench = [s for p in _pairs(root / "bench", problems) if (s := read_bench(p, problems)) is not None]
    runs = [r for p in _pairs(root / "runs", problems) if (r := read_run(p, problems)) is not None]
    if not rig_path.exists() and (bench or runs):
        problems.append(Problem(str(rig_path), "", "missing: sessions and runs need the rig they belong to"))
    rig_id = rig.rig_id if rig else None
    for item, hdr_path in [(s.header, s.source) for s in bench] + [(r.header, r.source) for r in runs]:
        if rig_id is not None and item.rig_id != rig_id:
            problems.append(Problem(str(Path(hdr_path).with_suffix(".json")), "field rig_id",
                                    f"rig {item.rig_id!r} is not this campaign's rig ({rig_id!r} in rig.json)"))
    ids: dict[str, Path] = {}
    for item_id, src in [(s.header.session_id, s.source) for s in bench] + [(r.header.run_id, r.source) for r in runs]:
        if item_id in ids:
            problems.append(Problem(str(src), "", f"id {item_id!r} is also used by {ids[item_id]}"))
        ids[item_id] = src  # type: ignore[assignment]
    if rig is None and not rig_path.exists() and not bench and not runs and not problems:
        problems.append(Problem(str(root), "", "no rig.json, bench/ or runs/ found: not a campaign folder"))
    return Campaign(root, rig, bench, runs), problems


def check_campaign(root: str | Path) -> list[Problem]:
    """Every problem in a campaign folder (empty list when clean)."""
    return _scan(Path(root))[1]


def load_campaign(root: str | Path) -> Campaign:
    """Load a campaign folder; raises :class:`InputDataError` listing every problem."""
    campaign, problems = _scan(Path(root))
    _raise_if(problems)
    return campaign
