"""Field schemas of the facility formats and the parsers of header values (``shared/docs/formats.md``).

A schema maps each quantity to a :class:`_Field` (its kind: a physical dimension such as
``length`` or one of the unit-less kinds).  ``_parse_object`` checks a JSON object against a
schema and converts every unit-suffixed key to base units; problems are collected, never raised.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from ..errors import InputDataError, Problem
from ..paths import SAFE_ID_RULE, is_safe_id
from ..units import UNITS, canonical_name, split_name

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


_UNITLESS = {"text", "id", "bool", "number", "datetime", "object"}

_MODEL_FIELDS = {
    "name": _Field("text", required=False),
    "mass": _Field("mass"),
    "x_cg": _Field("length"),
    "z_cg": _Field("length", required=False),
    "ref_area": _Field("area"),
    "ref_chord": _Field("length"),
    "ref_span": _Field("length"),
}

#: the loads a bench column applies (the check-load full scales are keyed by them, formats sheet "Rig policy")
FULL_SCALE_FIELDS = {
    "applied_moment": _Field("moment", required=False),
    "applied_angle": _Field("angle", required=False),
    "normal_load": _Field("force", required=False),
    "axial_load": _Field("force", required=False),
    "pivot_force": _Field("force", required=False),
    "pivot_moment": _Field("moment", required=False),
}

_POLICY_FIELDS = {
    "recalibrate_after_days": _Field("number", required=False),
    "recalibrate_after_runs": _Field("number", required=False),
    "check_tolerance_pct_fs": _Field("number", required=False),
    "full_scale": _Field("object", required=False, sub=FULL_SCALE_FIELDS),
}

_RIG_SCHEMA = {
    "format": _Field("text", choices=(RIG_FORMAT,)),
    "rig_id": _Field("id"),
    "test_id": _Field("id", required=False),
    "description": _Field("text", required=False),
    "plane": _Field("text", choices=("pitch", "yaw")),
    "model": _Field("object", sub=_MODEL_FIELDS),
    "sting_gage_instrumented": _Field("bool"),
    "policy": _Field("object", required=False, sub=_POLICY_FIELDS),
}

#: a bench session's ``purpose`` (formats sheet, "Check-load sessions"); absent means ``calibration``
BENCH_PURPOSES = ("calibration", "check")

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
    "session_id": _Field("id"),
    "rig_id": _Field("id"),
    "kind": _Field("text", choices=tuple(BENCH_KINDS)),
    "started_at": _Field("datetime"),
    "operator": _Field("text", required=False),
    "notes": _Field("text", required=False),
    "purpose": _Field("text", required=False, choices=BENCH_PURPOSES),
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
    "run_id": _Field("id"),
    "rig_id": _Field("id"),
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
    if kind == "id":
        if not is_safe_id(value):
            problems.append(Problem(file, where, f"{value!r} is not a safe id: use {SAFE_ID_RULE}"))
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



# --------------------------------------------------------------------------- JSON helpers
def _load_json(path: Path, problems: list[Problem]) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        problems.append(Problem(str(path), "", f"cannot read: {exc.strerror}"))
        return None
    except UnicodeDecodeError as exc:
        problems.append(Problem(str(path), f"byte {exc.start}", f"not UTF-8 text ({exc.reason}): expected a JSON header"))
        return None
    try:
        value = json.loads(text)
        if value is None:  # None is this function's "could not read"; a JSON null is a problem of its own
            problems.append(Problem(str(path), "", "expected a JSON object, found null"))
        return value
    except json.JSONDecodeError as exc:
        problems.append(Problem(str(path), f"line {exc.lineno}, column {exc.colno}", f"invalid JSON: {exc.msg}"))
        return None


def _raise_if(problems: list[Problem]) -> None:
    if problems:
        raise InputDataError(problems)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _iso(stamp: datetime) -> str:
    return stamp.astimezone(timezone.utc).isoformat().replace("+00:00", "Z")


def _write_json(path: Path, obj: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")
