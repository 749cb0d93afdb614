"""Content hashes of raw inputs and resolved constants (SHA-256 over canonical data in base units).

Canonical form: JSON with sorted keys and compact separators, floats written as the
shortest repr that round-trips (``-0.0`` as ``0.0``), times in UTC ISO 8601; numeric
arrays as their little-endian float64 bytes, in column-name order.  Two files that
hold the same data in different units or column orders hash the same.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from dataclasses import MISSING, fields, is_dataclass
from datetime import datetime, timezone
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

    from .formats import BenchSession, RunRecord

__all__ = ["canonical_json", "content_hash", "session_hash", "record_hash", "record_hash_of", "to_plain", "jsonable"]


def to_plain(obj: Any, nonfinite: str = "raise") -> Any:
    """Plain JSON types from dataclasses, numpy values and datetimes (UTC ISO 8601).

    ``nonfinite``: ``"raise"`` (for hashing: a NaN has no canonical form) or ``"null"`` (for storage).
    ``-0.0`` becomes ``0.0``.
    """
    t = type(obj)
    if t is float:  # the common cases first: a reduction's JSON is thousands of floats and short strings
        if obj != obj or obj in (math.inf, -math.inf):
            if nonfinite == "null":
                return None
            raise ValueError(f"cannot hash a non-finite number ({obj!r})")
        return 0.0 if obj == 0.0 else obj
    if t is str or t is int or t is bool or obj is None:
        return obj
    if t is dict:
        return {str(k): to_plain(v, nonfinite) for k, v in obj.items()}
    if t is list or t is tuple:
        return [to_plain(v, nonfinite) for v in obj]
    if is_dataclass(obj) and not isinstance(obj, type):  # field by field: asdict would deep-copy everything first
        return {f.name: to_plain(getattr(obj, f.name), nonfinite) for f in fields(obj)
                if not (f.metadata.get("omit_default") and _is_default(f, getattr(obj, f.name)))}
    if isinstance(obj, dict):
        return {str(k): to_plain(v, nonfinite) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v, nonfinite) for v in obj]
    np = sys.modules.get("numpy")  # a numpy value exists only once numpy is loaded: no import for it here
    if np is not None:
        if isinstance(obj, np.ndarray):
            return [to_plain(v, nonfinite) for v in obj.tolist()]
        if isinstance(obj, np.bool_):
            return bool(obj)
        if isinstance(obj, np.integer):
            return int(obj)
        if isinstance(obj, np.floating):
            return to_plain(float(obj), nonfinite)
    if isinstance(obj, bool):
        return bool(obj)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return to_plain(float(obj), nonfinite)
    if isinstance(obj, datetime):
        return obj.astimezone(timezone.utc).isoformat().replace("+00:00", "Z")
    return obj


def _is_default(f: Any, value: Any) -> bool:
    """Whether dataclass field ``f`` holds its default (a field marked ``omit_default`` is then left out of
    the plain form, so that a field added later keeps the content hashes made before it)."""
    if f.default is not MISSING:
        return bool(value == f.default)
    if f.default_factory is not MISSING:
        return bool(value == f.default_factory())
    return False


def canonical_json(obj: Any) -> str:
    """Canonical JSON text of ``obj`` (dataclasses, dicts, lists, numbers, datetimes)."""
    return json.dumps(to_plain(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def content_hash(obj: Any, arrays: dict[str, np.ndarray] | None = None) -> str:
    """SHA-256 hex digest of ``obj``'s canonical JSON followed by ``arrays`` (name-sorted float64 LE bytes)."""
    # deferred for start-up time: numpy
    import numpy as np

    h = hashlib.sha256(canonical_json(obj).encode("utf-8"))
    for name in sorted(arrays or {}):
        a = np.ascontiguousarray(np.asarray(arrays[name], dtype="<f8"))
        a = np.where(a == 0.0, 0.0, a)  # -0.0 and 0.0 hash the same
        h.update(name.encode("utf-8"))
        h.update(a.tobytes())
    return h.hexdigest()


def session_hash(session: BenchSession) -> str:
    """Hash of a bench session: header and load points in base units (direction as text)."""
    # deferred for start-up time: numpy
    import numpy as np

    pts = session.columns
    numeric = {c: np.asarray(v, dtype=float) for c, v in pts.items() if c != "direction"}
    extra = {"direction": [str(d) for d in pts["direction"]]} if "direction" in pts else {}
    return content_hash({"header": session.header, **extra}, numeric)


def record_hash(record: RunRecord) -> str:
    """Hash of an oscillation record: header and sampled channels in base units."""
    return record_hash_of(record.header, {"t_s": record.t_s, **record.channels})


def record_hash_of(header: Any, columns: dict[str, np.ndarray]) -> str:
    """:func:`record_hash` from a header (a :class:`~stingcal.formats.RunHeader` or its plain JSON form, as
    the store keeps it) and the record's columns (``t_s`` and the channels)."""
    return content_hash({"header": header}, columns)


def jsonable(obj: Any) -> Any:
    """Plain JSON types for a database JSON column (non-finite numbers stored as null)."""
    return to_plain(obj, nonfinite="null")
