"""Tables of numbers in the facility formats: CSV (bench sessions and records) and columnar arrays.

:func:`read_csv_table` reads a CSV against a schema and returns canonical base-unit columns
as numpy arrays.  The fast path is pyarrow's CSV reader with every column's type fixed by
the schema; when it cannot read a file, or a value is not a finite number, the file is read
again by pandas' C parser, whose pass finds and words every problem (the messages do not
depend on which reader ran).  :func:`columns_from_arrays` applies the same name, unit and
value checks to columns that came from a binary file (Parquet, TDMS).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import Problem
from ..units import UNITS, canonical_name, from_base, split_name
from .schema import _UNITLESS, _expected_names, _Field, _is_number, _match_key

Columns = dict[str, np.ndarray]


class _Header:
    """How each raw column name maps onto a schema: canonical name and factor to base units."""

    def __init__(self, names: list[str], schema: dict[str, _Field], file: str, where: Callable[[str], str],
                 problems: list[Problem]) -> None:
        self.names = names
        self.schema = schema
        self.rename: dict[str, str] = {}
        self.quantity_of: dict[str, str] = {}
        self.factors: dict[str, float] = {}
        start = len(problems)
        seen: dict[str, str] = {}
        for name in names:
            quantity, err, factor = _match_key(name, schema)
            if err:
                problems.append(Problem(file, where(name), err))
                continue
            assert quantity is not None
            if quantity in seen:
                problems.append(Problem(file, where(name), f"{quantity!r} already given as {seen[quantity]!r}"))
                continue
            seen[quantity] = name
            self.quantity_of[name] = quantity
            spec = schema[quantity]
            self.rename[name] = quantity if spec.kind in _UNITLESS else canonical_name(quantity, spec.kind)
            self.factors[name] = factor
        for quantity, spec in schema.items():
            if spec.required and quantity not in seen:
                shown = quantity if spec.kind in _UNITLESS else canonical_name(quantity, spec.kind)
                problems.append(Problem(file, where(""), f"missing column {shown!r}"))
        self.ok = len(problems) == start

    def spec(self, name: str) -> _Field:
        return self.schema[self.quantity_of[name]]

    def is_text(self, name: str) -> bool:
        return self.spec(name).kind == "text"


def _header_where(name: str) -> str:
    return f"line 1, column {name!r}" if name else "line 1"


def read_csv_table(path: Path, schema: dict[str, _Field], problems: list[Problem]) -> Columns | None:
    """Read a CSV against ``schema``.

    Returns
    -------
    dict of canonical column name -> array (float64 in base units; ``str`` objects for
    text columns), or None when a problem was found (appended to ``problems``).
    """
    file = str(path)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            first = fh.readline()
    except OSError as exc:
        problems.append(Problem(file, "", f"cannot read: {exc.strerror}"))
        return None
    except UnicodeDecodeError as exc:
        problems.append(Problem(file, f"byte {exc.start}", f"not UTF-8 text ({exc.reason}): expected a CSV file"))
        return None
    if not first.strip():
        problems.append(Problem(file, "line 1", "file is empty: expected a header line of column names"))
        return None
    try:
        raw_names = next(csv.reader(io.StringIO(first)))
    except csv.Error as exc:
        problems.append(Problem(file, "line 1", f"malformed CSV header: {exc}"))
        return None
    if "\x00" in first:
        problems.append(Problem(file, "line 1", "NUL bytes in the header: not a CSV text file"))
        return None
    names = [n.strip() for n in raw_names]
    if all(_is_number(n) for n in names):
        problems.append(Problem(file, "line 1", "no header line: the first line holds numbers; expected column "
                                f"names ({_expected_names(schema)})"))
        return None
    head = _Header(names, schema, file, _header_where, problems)
    if not head.ok:
        return None
    fast = _read_fast(path, raw_names, head)
    if fast is not None:
        return fast
    return _read_checked(path, head, problems)


def _read_fast(path: Path, raw_names: list[str], head: _Header) -> Columns | None:
    """pyarrow's reader with fixed column types; None whenever the careful pass must run."""
    # deferred for start-up time: pyarrow
    import pyarrow as pa
    import pyarrow.csv as pacsv

    types = {raw: (pa.string() if head.is_text(name) else pa.float64()) for raw, name in zip(raw_names, head.names)}
    try:
        table = pacsv.read_csv(
            path,
            read_options=pacsv.ReadOptions(use_threads=_USE_THREADS[0]),
            convert_options=pacsv.ConvertOptions(column_types=types, null_values=[], strings_can_be_null=False,
                                                 quoted_strings_can_be_null=False))
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, UnicodeDecodeError, OSError):
        return None
    if table.num_rows == 0 or table.num_columns != len(raw_names):
        return None
    if any(t != types.get(n) for n, t in zip(table.schema.names, table.schema.types)):
        return None
    out: Columns = {}
    for i, name in enumerate(head.names):
        col = table.column(i)
        if head.is_text(name):
            values = np.asarray(col.to_pylist(), dtype=object)
            values = np.asarray([v.strip() for v in values], dtype=object)
            choices = head.spec(name).choices
            if choices and not set(values.tolist()) <= set(choices):
                return None
        else:
            values = _float64_values(col)
            if not np.isfinite(values).all():
                return None
            factor = head.factors[name]
            if factor != 1.0:
                values = values * factor
        out[head.rename[name]] = values
    return out


def _float64_values(col) -> np.ndarray:  # noqa: ANN001  (a pyarrow ChunkedArray of float64)
    """The column's values as a float64 array, from its buffers: pyarrow's ``to_numpy`` imports pandas
    (0.2 s) on first use, which a command that only checks or summarises files need not pay."""
    if any(c.null_count for c in col.chunks):  # not with the reader's options (no null values); to be safe
        return col.to_numpy()
    parts = [np.frombuffer(c.buffers()[1], dtype=np.float64, count=len(c), offset=8 * c.offset) for c in col.chunks]
    return np.concatenate(parts) if len(parts) != 1 else parts[0].copy()


# One-element list so that worker processes can turn pyarrow's threads off (a process per core).
_USE_THREADS = [True]


def single_threaded_reading() -> None:
    """Read CSV files on the calling thread only (for worker processes, one per core)."""
    _USE_THREADS[0] = False


def _read_checked(path: Path, head: _Header, problems: list[Problem]) -> Columns | None:
    """pandas' C parser and a value-by-value check that words every problem."""
    # deferred for start-up time: pandas
    import pandas as pd

    file = str(path)
    try:  # only here, not on the fast path: a file pyarrow reads is text (its numbers parsed, its strings valid UTF-8)
        path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        problems.append(Problem(file, f"byte {exc.start}", f"not UTF-8 text ({exc.reason}): expected a CSV file"))
        return None
    start = len(problems)
    names = head.names
    text_cols = [n for n in names if head.is_text(n)]
    try:
        df = pd.read_csv(path, skipinitialspace=True, dtype={c: str for c in text_cols},
                         keep_default_na=False, na_values=[], engine="c")
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError) as exc:
        problems.append(Problem(file, "", f"malformed CSV: {exc}".strip()))
        return None
    df.columns = [c.strip() for c in df.columns]
    if len(df) == 0:
        problems.append(Problem(file, "line 2", "no data rows after the header"))
        return None
    out: Columns = {}
    for name in names:
        spec = head.spec(name)
        col = df[name]
        if spec.kind == "text":
            if spec.choices:
                bad = ~col.isin(spec.choices)
                if bad.any():
                    i = int(np.argmax(bad.to_numpy()))
                    problems.append(Problem(file, f"line {i + 2}, column {name!r}",
                                            f"{col.iloc[i]!r} is not one of {', '.join(spec.choices)}"))
            out[head.rename[name]] = col.to_numpy(dtype=object)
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
        factor = head.factors[name]
        out[head.rename[name]] = values * factor if factor != 1.0 else values
    if len(problems) > start:
        return None
    return out


def columns_from_arrays(arrays: dict[str, Any], schema: dict[str, _Field], file: str,
                        problems: list[Problem], where: Callable[[str], str]) -> Columns | None:
    """Check named numeric arrays from a binary file against ``schema``; base units, canonical names.

    ``where(name)`` words the location of a column for a message (``"column 'beam_V'"``,
    ``"TDMS channel 'Balance/Beam'"``).
    """
    start = len(problems)
    names = list(arrays)
    head = _Header(names, schema, file, where, problems)
    if not head.ok:
        return None
    out: Columns = {}
    for name in names:
        if head.is_text(name):
            problems.append(Problem(file, where(name), "text columns are not read from a binary record"))
            continue
        values = np.asarray(arrays[name])
        if values.dtype.kind != "f":
            problems.append(Problem(file, where(name), f"expected float32 or float64 numbers, found {values.dtype}"))
            continue
        values = values.astype(float)
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.argmax(bad))
            extra = f" ({int(bad.sum())} bad values in this column)" if bad.sum() > 1 else ""
            problems.append(Problem(file, f"row {i + 1}, {where(name)}", f"{float(values[i])!r} is not a finite number{extra}"))
            continue
        factor = head.factors[name]
        out[head.rename[name]] = values * factor if factor != 1.0 else values
    lengths = {len(v) for v in out.values()}
    if len(lengths) > 1:
        problems.append(Problem(file, "", f"columns of unequal length ({', '.join(f'{k}: {len(v)}' for k, v in out.items())})"))
    elif lengths == {0}:
        problems.append(Problem(file, "", "no samples"))
    return out if len(problems) == start else None


def write_csv_table(path: Path, columns: dict[str, Any], units: dict[str, str] | None, float_format: str) -> None:
    """Write canonical base-unit columns, converting those named in ``units`` (canonical -> suffix)."""
    # deferred for start-up time: pandas
    import pandas as pd

    out = pd.DataFrame()
    for col, values in columns.items():
        target = (units or {}).get(col)
        if target is None:
            out[col] = values
            continue
        parts = split_name(col)
        unit = UNITS[target]
        if parts is None or unit.dimension != UNITS[col[len(parts[0]) + 1:]].dimension:
            raise ValueError(f"cannot write column {col!r} in unit {target!r}")
        out[f"{parts[0]}_{target}"] = from_base(np.asarray(values, dtype=float), unit)
    path.parent.mkdir(parents=True, exist_ok=True)
    out.to_csv(path, index=False, float_format=float_format, lineterminator="\n")
