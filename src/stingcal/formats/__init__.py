"""Readers and writers for the facility data formats (``shared/docs/formats.md``).

A campaign folder holds ``rig.json``, ``bench/NAME.{csv,json}`` and
``runs/NAME.{csv|parquet|tdms,json}``.  Readers convert every unit-suffixed column or
field to base units (ft, lb, slug, s, rad, V, Hz) and rename it to stingcal's canonical
name (``z_in`` -> ``z_ft``).  Every problem found is collected as a
:class:`~stingcal.errors.Problem` naming the file, the line or field, and what is
wrong; readers raise :class:`~stingcal.errors.InputDataError` carrying all of them.

Modules: ``schema`` (fields, header parsing), ``types`` (the dataclasses), ``tables``
(CSV and columnar arrays), ``quality`` (signal problems of a record that reads), ``records`` (oscillation records in CSV, Parquet, TDMS),
``campaign`` (folders, bench sessions, the rig, conversion).  Nothing here touches the
database, and nothing here imports pandas until a DataFrame is asked for.
"""

import importlib
from typing import Any

#: where each public name lives; a submodule loads on first use (``from stingcal.formats import RunHeader``
#: does not load the CSV, Parquet and TDMS readers, nor numpy: commands that only read the store start faster)
_WHERE = {
    **dict.fromkeys(("blocking", "check_campaign", "check_members", "read_rig_and_bench", "convert_campaign",
                     "load_campaign", "read_bench", "read_rig", "run_files", "write_bench", "write_rig"), "campaign"),
    **dict.fromkeys(("SIGNAL", "signal_problems"), "quality"),
    **dict.fromkeys(("DEFAULT_TDMS_CHANNELS", "RECORD_SUFFIXES", "read_run", "run_header_json", "write_run"), "records"),
    **dict.fromkeys(("BENCH_FORMAT", "BENCH_KINDS", "BENCH_PURPOSES", "FULL_SCALE_FIELDS", "RIG_FORMAT",
                     "RUN_FORMAT"), "schema"),
    "single_threaded_reading": "tables",
    **dict.fromkeys(("BenchHeader", "BenchSession", "Campaign", "Flow", "ModelInfo", "Rig", "RigPolicy", "RunHeader",
                     "RunRecord", "StaticLoads", "DEFAULT_CHECK_TOLERANCE_PCT_FS"), "types"),
}


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(list(globals()) + list(_WHERE))


__all__ = [
    "RIG_FORMAT", "BENCH_FORMAT", "RUN_FORMAT", "BENCH_KINDS", "RECORD_SUFFIXES", "DEFAULT_TDMS_CHANNELS",
    "ModelInfo", "Rig", "RigPolicy", "DEFAULT_CHECK_TOLERANCE_PCT_FS", "BENCH_PURPOSES", "FULL_SCALE_FIELDS",
    "BenchHeader", "BenchSession", "Flow", "StaticLoads", "RunHeader", "RunRecord", "Campaign",
    "read_rig", "read_bench", "read_run", "write_rig", "write_bench", "write_run", "run_header_json",
    "blocking", "check_campaign", "check_members", "read_rig_and_bench", "load_campaign", "run_files", "convert_campaign", "single_threaded_reading",
    "SIGNAL", "signal_problems",
]
