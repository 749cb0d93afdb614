"""The results as a table: one row per run with its latest reduction, for a plotting tool or a database.

Column names follow the formats sheet ("Units in column and field names"): a number's column ends in
its unit suffix (``alpha_m_deg``, ``D_ftlbs_per_rad``, ``frequency_rad_per_s``); a statistic of a
quantity is named ``<quantity>_<statistic>_<unit>`` (``D_stderr_ftlbs_per_rad``,
``M_alpha_ci95_lo_ftlb_per_rad``).  **A numeric column without a unit suffix is dimensionless**
(``mach``, the coefficients ``Cmq_plus_Cmalphadot`` and ``Cmalpha`` with their ``_stderr``,
``_ci95_lo``, ``_ci95_hi``; the ``_dof`` columns, ``sting_eps_abs``, ``stderr_scale``): the table's
``units`` map says ``"1"`` for them, and names every other column's unit in words.  Text columns
(ids, states, warnings) have the unit ``""``; times are ISO 8601 UTC.
"""

from __future__ import annotations

import json
import math
from datetime import datetime
from pathlib import Path
from typing import Any

from sqlalchemy import Connection, func, select

from ..errors import InputDataError, Problem
from . import tables as t
from .catalog import _states, version_label

__all__ = ["ResultsMixin", "RESULT_FORMATS", "write_results", "column_unit"]

#: ``--format`` choices of ``stingcal results``
RESULT_FORMATS = ("csv", "parquet", "json")

#: unit suffixes of the table's columns, longest first, with the unit in words
_SUFFIXES = {"ftlbs_per_rad": "ft-lb-s/rad", "ftlb_per_rad": "ft-lb/rad", "rad_per_s": "rad/s", "per_s": "1/s",
             "deg": "deg", "psf": "lb/ft^2", "fps": "ft/s"}
_TEXT = {"rig_id", "test_id", "run_id", "recorded_at", "technique", "condition", "sting_source", "calibration",
         "calibration_state", "tare", "tare_state", "software_version", "reduced_at", "warnings"}
#: the derivatives and coefficients of a reduction, in the order the table gives them
_QUANTITIES = ("D_ftlbs_per_rad", "M_alpha_ftlb_per_rad", "Cmq_plus_Cmalphadot", "Cmalpha",
               "Cnr_minus_Cnbetadot_cos_alpha", "Cnbeta_cos_alpha")
#: columns kept even when every row is empty
_KEEP = _TEXT | {"mach", "alpha_m_deg", "q_psf", "velocity_fps"}
#: the uncorrected and correction parts of a reduction are keyed without units: their units
_PART_UNITS = {"D": "ftlbs_per_rad", "M_alpha": "ftlb_per_rad"}


def _split(key: str) -> tuple[str, str]:
    """``(quantity, unit suffix)`` of a column name (``""`` when dimensionless)."""
    for suffix in _SUFFIXES:
        if key.endswith("_" + suffix):
            return key[: -len(suffix) - 1], suffix
    return key, ""


def _name(quantity: str, stat: str, suffix: str) -> str:
    return "_".join(p for p in (quantity, stat, suffix) if p)


def column_unit(name: str) -> str:
    """The unit of a results column in words: ``"1"`` when dimensionless, ``""`` for text."""
    if name in _TEXT:
        return ""
    return _SUFFIXES.get(_split(name)[1], "1")


def _row(run: Any, red: Any, states: dict[str, dict[int, str]]) -> dict[str, Any]:
    r = red.results
    flow = (run.header or {}).get("flow") or {}
    alpha = flow.get("alpha_m_deg")
    if alpha is None and flow.get("alpha_m_rad") is not None:
        alpha = math.degrees(flow["alpha_m_rad"])
    out: dict[str, Any] = {"rig_id": run.rig_name, "test_id": run.test_id, "run_id": run.run_id,
                           "recorded_at": run.recorded_at.isoformat(), "technique": run.technique,
                           "condition": run.condition, "mach": flow.get("mach"), "alpha_m_deg": alpha,
                           "q_psf": flow.get("q_psf"), "velocity_fps": flow.get("velocity_fps")}
    for key in _QUANTITIES:  # every one, None where the run has none: the columns keep one order
        v = r.get(key) if isinstance(r.get(key), dict) else {}
        q, u = _split(key)
        ci = v.get("ci95") or [None, None]
        out[key] = v.get("value")
        out[_name(q, "stderr", u)] = v.get("stderr")
        out[_name(q, "ci95_lo", u)] = ci[0]
        out[_name(q, "ci95_hi", u)] = ci[1]
        out[_name(q, "dof", "")] = v.get("dof")
    out["frequency_rad_per_s"] = r.get("frequency_rad_per_s")
    out["decay_rate_per_s"] = r.get("decay_rate_per_s")
    sting = r.get("sting") or {}
    out.update(sting_source=sting.get("source") or red.sting_source, sting_Gamma_deg=sting.get("Gamma_deg"),
               sting_eps_abs=sting.get("eps_abs"))
    for part in ("correction", "uncorrected"):
        got = r.get(part) or {}
        for q in ("D", "M_alpha", *(_split(k)[0] for k in _QUANTITIES[2:])):
            out[_name(q, part, _PART_UNITS.get(q, ""))] = got.get(q)
    scale = r.get("stderr_scale") or {}
    warnings = list(r.get("warnings") or [])
    out.update(stderr_scale=scale.get("factor", 1.0),
               calibration=version_label("CAL", red.calibration_pk),
               calibration_state=states["CAL"].get(red.calibration_pk, "draft"),
               tare=version_label("TARE", red.tare_pk), tare_state=states["TARE"].get(red.tare_pk, "draft"),
               software_version=red.software_version, reduced_at=red.created_at.isoformat(),
               n_warnings=len(warnings), warnings=" | ".join(warnings))
    return out


class ResultsMixin:
    """:class:`~stingcal.store.repository.Store`'s results table."""

    def results_table(self, rig_id: str | None = None, since: datetime | None = None) -> dict[str, Any]:
        """One row per run with its latest reduction (of rig ``rig_id``, recorded at or after ``since``).

        Returns ``{"columns": [names], "units": {name: unit in words}, "rows": [{name: value}]}`` (rows in
        time order; a column a run lacks, such as a vacuum run's coefficients, is None).  Column names and
        units: the module's docstring.
        """
        def work(c: Connection) -> dict[str, Any]:
            red = t.reductions
            newest = select(red.c.run_pk, func.max(red.c.id).label("id")).group_by(red.c.run_pk).subquery()
            q = (select(t.runs, t.rigs.c.rig_id.label("rig_name"), red.c.id.label("red_id"))
                 .join(t.rigs, t.runs.c.rig_pk == t.rigs.c.id).join(newest, newest.c.run_pk == t.runs.c.id)
                 .join(red, red.c.id == newest.c.id))
            if rig_id:
                q = q.where(t.rigs.c.rig_id == rig_id)
            if since is not None:
                q = q.where(t.runs.c.recorded_at >= since)
            runs = c.execute(q.order_by(t.runs.c.recorded_at, t.rigs.c.rig_id, t.runs.c.test_id,
                                        t.runs.c.run_id)).all()
            reds = {}
            ids = [r.red_id for r in runs]
            for i in range(0, len(ids), 500):
                for row in c.execute(select(red).where(red.c.id.in_(ids[i:i + 500]))):
                    reds[row.id] = row
            states = {"CAL": _states(c, "CAL"), "TARE": _states(c, "TARE")}
            return [_row(r, reds[r.red_id], states) for r in runs]

        rows = self._read(work)
        names = list(rows[0]) if rows else []
        # a quantity no run has (the yaw coefficients of a pitch rig) is left out
        names = [n for n in names if n in _KEEP or any(r[n] is not None for r in rows)]
        rows = [{n: r[n] for n in names} for r in rows]
        return {"columns": names, "units": {n: column_unit(n) for n in names}, "rows": rows}


def write_results(table: dict[str, Any], fmt: str, path: str | Path | None = None) -> str | None:
    """Write a :meth:`ResultsMixin.results_table` as ``csv``, ``parquet`` or ``json`` to ``path``; with no
    path, return the text (CSV or JSON; Parquet needs a file).

    CSV: a header row of the column names, numbers at full precision (they read back to the same
    floats); Parquet: the same columns, the units map in the schema's metadata (``stingcal:units``);
    JSON: the table itself (``columns``, ``units``, ``rows``).
    """
    if fmt not in RESULT_FORMATS:
        raise InputDataError(Problem("results", "--format", f"{fmt!r} is not one of {', '.join(RESULT_FORMATS)}"))
    if fmt == "json":
        text = json.dumps(table, indent=1, allow_nan=False) + "\n"
        if path is None:
            return text
        Path(path).write_text(text, encoding="utf-8")
        return None
    # deferred for start-up time: pandas
    import pandas as pd

    frame = pd.DataFrame(table["rows"], columns=table["columns"])
    if fmt == "csv":
        text = frame.to_csv(index=False)
        if path is None:
            return text
        Path(path).write_text(text, encoding="utf-8")
        return None
    if path is None:
        raise InputDataError(Problem("results", "--out", "Parquet is binary: name the file to write (--out FILE)"))
    # deferred for start-up time: pyarrow
    import pyarrow as pa
    import pyarrow.parquet as pq

    tab = pa.Table.from_pandas(frame, preserve_index=False)
    meta = dict(tab.schema.metadata or {})
    meta[b"stingcal:units"] = json.dumps(table["units"]).encode()
    pq.write_table(tab.replace_schema_metadata(meta), str(path))
    return None
