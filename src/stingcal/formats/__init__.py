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

from .campaign import (blocking, check_campaign, check_members, read_rig_and_bench, convert_campaign, load_campaign, read_bench, read_rig, run_files,
                       write_bench, write_rig)
from .quality import SIGNAL, signal_problems
from .records import DEFAULT_TDMS_CHANNELS, RECORD_SUFFIXES, read_run, run_header_json, write_run
from .schema import BENCH_FORMAT, BENCH_KINDS, RIG_FORMAT, RUN_FORMAT
from .tables import single_threaded_reading
from .types import BenchHeader, BenchSession, Campaign, Flow, ModelInfo, Rig, RunHeader, RunRecord, StaticLoads

__all__ = [
    "RIG_FORMAT", "BENCH_FORMAT", "RUN_FORMAT", "BENCH_KINDS", "RECORD_SUFFIXES", "DEFAULT_TDMS_CHANNELS",
    "ModelInfo", "Rig", "BenchHeader", "BenchSession", "Flow", "StaticLoads", "RunHeader", "RunRecord", "Campaign",
    "read_rig", "read_bench", "read_run", "write_rig", "write_bench", "write_run", "run_header_json",
    "blocking", "check_campaign", "check_members", "read_rig_and_bench", "load_campaign", "run_files", "convert_campaign", "single_threaded_reading",
    "SIGNAL", "signal_problems",
]
