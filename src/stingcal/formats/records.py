"""Oscillation records: the header ``runs/NAME.json`` and its data in CSV, Parquet or TDMS.

The formats sheet's "Other record formats": exactly one data file beside the header;
Parquet holds the CSV's columns (float32 or float64); a TDMS file's channels are named
by the header's ``"channels"`` map (facility column -> ``"Group/Channel"``), its time
comes from the waveform properties unless the map names a time channel, and a channel's
``unit_string`` must agree with the unit its facility name states.  The channel map
belongs to the file, not to the record: it is not part of :class:`RunHeader` and not of
the record's hash, so a record converted between formats keeps its hash.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import Problem
from ..units import UNITS, split_name
from .schema import (_RUN_COLUMNS, _RUN_HEADER_SCHEMA, RUN_FORMAT, _iso, _load_json, _parse_object, _raise_if,
                     _write_json)
from .tables import Columns, columns_from_arrays, read_csv_table, write_csv_table
from .types import Flow, RunHeader, RunRecord, StaticLoads

#: Data-file suffixes of a record, in the order a campaign scan lists them.
RECORD_SUFFIXES = (".csv", ".parquet", ".tdms")

#: The channel map :func:`write_run` gives a TDMS file.
DEFAULT_TDMS_CHANNELS = {"t_s": "Record/Time", "flexure_V": "Balance/Flexure", "beam_V": "Balance/Beam",
                         "sting_V": "Sting/Gage"}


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


def read_run_header(json_path: Path, problems: list[Problem]) -> tuple[dict[str, Any], Any]:
    """The parsed header fields (base units) and the raw ``channels`` map (or None)."""
    raw = _load_json(json_path, problems)
    if raw is None:
        return {}, None
    channel_map = None
    if isinstance(raw, dict) and "channels" in raw:
        raw = dict(raw)
        channel_map = raw.pop("channels")
    hdr = _parse_object(raw, _RUN_HEADER_SCHEMA, str(json_path), "", problems)
    _check_run_header(hdr, str(json_path), problems)
    return hdr, channel_map


def read_run(path: str | Path, problems: list[Problem] | None = None) -> RunRecord | None:
    """Read one oscillation record: ``NAME.csv``, ``NAME.parquet`` or ``NAME.tdms`` and ``NAME.json``.

    Checks that ``t_s`` is increasing and evenly sampled at ``sample_rate_hz``
    (to 1 % of a sample interval) and that a forced run has ``beam_V``.

    Parameters
    ----------
    path : the data file (its header is the ``.json`` beside it)
    problems : list, optional; collect instead of raising (the return is then None on a problem)
    """
    path = Path(path)
    own = problems is None
    probs: list[Problem] = [] if own else problems  # type: ignore[assignment]
    start = len(probs)
    json_path = path.with_suffix(".json")
    hdr, channel_map = read_run_header(json_path, probs)
    suffix = path.suffix.lower()
    cols: Columns | None = None
    if channel_map is not None and suffix != ".tdms":
        probs.append(Problem(str(json_path), "field channels", f"a channel map is for a TDMS record; this record is {path.name}"))
    if suffix == ".csv":
        cols = read_csv_table(path, _RUN_COLUMNS, probs)
    elif suffix == ".parquet":
        cols = _read_parquet(path, probs)
    elif suffix == ".tdms":
        cols = _read_tdms(path, json_path, channel_map, hdr.get("sample_rate_hz"), probs)
    else:
        probs.append(Problem(str(path), "", f"unknown record format {suffix!r} (expected one of {', '.join(RECORD_SUFFIXES)})"))
    if cols is not None:
        _check_samples(cols, hdr, path, probs)
    if own:
        _raise_if(probs)
    if len(probs) > start or cols is None:
        return None
    channels = {c: cols[c] for c in ("flexure_V", "beam_V", "sting_V") if c in cols}
    return RunRecord(header=_header_from_run(hdr), t_s=cols["t_s"], channels=channels, source=path)


def _check_samples(cols: Columns, hdr: dict[str, Any], path: Path, problems: list[Problem]) -> None:
    row = (lambda i: f"line {i + 2}") if path.suffix.lower() == ".csv" else (lambda i: f"row {i + 1}")
    t = cols["t_s"]
    dt = np.diff(t)
    if len(t) < 2:
        problems.append(Problem(str(path), "column 't_s'", "a record needs at least two samples"))
    elif (dt <= 0).any():
        i = int(np.argmax(dt <= 0)) + 1
        problems.append(Problem(str(path), f"{row(i)}, column 't_s'",
                                f"time does not increase ({t[i - 1]!r} then {t[i]!r})"))
    elif "sample_rate_hz" in hdr and hdr["sample_rate_hz"] > 0:
        expect = 1.0 / hdr["sample_rate_hz"]
        off = np.abs(dt - expect) > 0.01 * expect
        if off.any():
            i = int(np.argmax(off)) + 1
            problems.append(Problem(str(path), f"{row(i)}, column 't_s'",
                                    f"uneven sampling: step {dt[i - 1]:.6g} s, expected {expect:.6g} s "
                                    f"from sample_rate_hz = {hdr['sample_rate_hz']:g}"))
    if hdr.get("technique") == "forced" and "beam_V" not in cols:
        problems.append(Problem(str(path), "line 1" if path.suffix.lower() == ".csv" else "columns", "a forced run needs a 'beam_V' column (the forcing moment)"))


def _read_parquet(path: Path, problems: list[Problem]) -> Columns | None:
    # deferred for start-up time: pyarrow
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:  # ParquetFile.read, not read_table: the dataset layer costs 1 ms a file (0.5 ms for the whole read)
        table = pq.ParquetFile(path).read(use_threads=False)
    except (pa.ArrowException, OSError) as exc:
        problems.append(Problem(str(path), "", f"cannot read as Parquet: {exc}"))
        return None
    arrays = {name: table.column(name).to_numpy() for name in table.column_names}
    return columns_from_arrays(arrays, _RUN_COLUMNS, str(path), problems, lambda n: f"column {n!r}" if n else "columns")


def _read_tdms(path: Path, json_path: Path, channel_map: Any, sample_rate_hz: float | None,
               problems: list[Problem]) -> Columns | None:
    # deferred for start-up time: npTDMS
    from nptdms import TdmsFile

    start = len(problems)
    if not isinstance(channel_map, dict) or not channel_map:
        problems.append(Problem(str(json_path), "field channels", "a TDMS record needs a 'channels' object mapping "
                                "each column (flexure_V, beam_V, sting_V, optionally t_s) to a TDMS 'Group/Channel'"))
        return None
    for key, where in channel_map.items():
        if not isinstance(where, str) or where.count("/") != 1 or where.startswith("/") or where.endswith("/"):
            problems.append(Problem(str(json_path), f"field channels.{key}", f"expected 'Group/Channel', found {where!r}"))
    if len(problems) > start:
        return None
    tdms, said = _open_tdms(path, TdmsFile)
    if tdms is None:
        problems.append(Problem(str(path), "", f"cannot read as TDMS: {said}"))
        return None
    if said and not any(g.channels() for g in tdms.groups()):
        problems.append(Problem(str(path), "", f"cannot read as TDMS: no channels ({said})"))
        return None
    arrays: dict[str, np.ndarray] = {}
    props: dict[str, dict[str, Any]] = {}
    for key, where in channel_map.items():
        group, name = where.split("/")
        try:
            channel = tdms[group][name]
        except KeyError:
            problems.append(Problem(str(path), f"TDMS channel {where!r}", f"not in the file (mapped as {key!r} in "
                                    f"{json_path.name})"))
            continue
        arrays[key] = np.asarray(channel[:])
        props[key] = dict(channel.properties)
        unit = props[key].get("unit_string")
        parts = split_name(key)
        if unit is not None and parts is not None:
            stated = parts[1]
            given = UNITS.get(str(unit).strip())
            if given is None or given.dimension != stated.dimension or not math.isclose(given.factor, stated.factor):
                problems.append(Problem(str(path), f"TDMS channel {where!r}",
                                        f"unit_string {unit!r} does not agree with {key!r} ({stated.suffix})"))
    if len(problems) > start:
        return None
    time_keys = [k for k in arrays if (split_name(k) or ("",))[0] == "t"]
    if not time_keys:
        first = next(iter(arrays))
        inc = props[first].get("wf_increment")
        if inc is None:
            problems.append(Problem(str(path), f"TDMS channel {channel_map[first]!r}",
                                    "no wf_increment property and no time channel in the map: cannot time the record"))
            return None
        for key in arrays:
            other = props[key].get("wf_increment")
            if other is not None and not math.isclose(float(other), float(inc), rel_tol=1e-9):
                problems.append(Problem(str(path), f"TDMS channel {channel_map[key]!r}",
                                        f"wf_increment {other!r} differs from {channel_map[first]!r}'s {inc!r}"))
        if sample_rate_hz and abs(float(inc) * sample_rate_hz - 1.0) > 1e-6:
            problems.append(Problem(str(path), f"TDMS channel {channel_map[first]!r}",
                                    f"wf_increment {float(inc):.9g} s disagrees with sample_rate_hz = {sample_rate_hz:g} "
                                    f"in {json_path.name} (expected {1.0 / sample_rate_hz:.9g} s)"))
        if len(problems) > start:
            return None
        offset = float(props[first].get("wf_start_offset", 0.0))
        arrays["t_s"] = offset + np.arange(len(arrays[first])) * float(inc)
    return columns_from_arrays(arrays, _RUN_COLUMNS, str(path), problems,
                               lambda k: f"TDMS channel {channel_map.get(k, k)!r} ({k})" if k else "channels")


def _open_tdms(path: Path, TdmsFile: Any) -> tuple[Any, str]:
    """The TDMS file (or None) and what npTDMS complained of, kept off the terminal."""
    class _Keep(logging.Handler):
        def __init__(self) -> None:
            super().__init__(logging.WARNING)
            self.said: list[str] = []

        def emit(self, record: logging.LogRecord) -> None:
            self.said.append(record.getMessage())

    log = logging.getLogger("nptdms")
    keep, propagate = _Keep(), log.propagate
    log.addHandler(keep)
    log.propagate = False
    try:
        return TdmsFile.read(path), "; ".join(keep.said)
    except Exception as exc:  # npTDMS raises ValueError, KeyError, struct.error... on a damaged file
        return None, "; ".join(keep.said + [f"{type(exc).__name__}: {exc}"])
    finally:
        log.removeHandler(keep)
        log.propagate = propagate


# --------------------------------------------------------------------------- writing
def run_header_json(h: RunHeader) -> dict[str, Any]:
    """The header file's JSON object for ``h`` (base units, the facility's names)."""
    header: dict[str, Any] = {"format": RUN_FORMAT, "run_id": h.run_id, "rig_id": h.rig_id,
                              "technique": h.technique, "condition": h.condition,
                              "recorded_at": _iso(h.recorded_at), "sample_rate_hz": h.sample_rate_hz}
    if h.flow is not None:
        # alpha_m in degrees, the facility's custom, when that reads back to the same bits; else in radians
        # (a header written here must give the record the same hash when read again)
        a = h.flow.alpha_m_rad
        alpha = ({"alpha_m_deg": math.degrees(a)} if math.radians(math.degrees(a)) == a else {"alpha_m_rad": a})
        header["flow"] = {"mach": h.flow.mach, "q_psf": h.flow.q_psf, "velocity_fps": h.flow.velocity_fps, **alpha}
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
    return header


def write_run(folder: str | Path, record: RunRecord, float_format: str = "%.10g", fmt: str = "csv") -> Path:
    """Write ``folder/<run_id>.{csv,parquet,tdms}`` and ``.json``; returns the data file's path.

    ``fmt="csv"`` writes numbers with ``float_format``; ``"parquet"`` and ``"tdms"`` keep
    every float64 exactly.  A TDMS file gets :data:`DEFAULT_TDMS_CHANNELS`, with the
    time as its own channel (as many DAQs write it) and as waveform properties.
    """
    folder = Path(folder)
    h = record.header
    header = run_header_json(h)
    columns = {"t_s": np.asarray(record.t_s, dtype=float),
               **{k: np.asarray(v, dtype=float) for k, v in record.channels.items()}}
    if fmt == "csv":
        path = folder / f"{h.run_id}.csv"
        write_csv_table(path, columns, None, float_format)
    elif fmt == "parquet":
        # deferred for start-up time: pyarrow
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = folder / f"{h.run_id}.parquet"
        folder.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path)
    elif fmt == "tdms":
        # deferred for start-up time: npTDMS
        from nptdms import ChannelObject, TdmsWriter

        path = folder / f"{h.run_id}.tdms"
        folder.mkdir(parents=True, exist_ok=True)
        inc = 1.0 / h.sample_rate_hz
        wf = {"wf_increment": inc, "wf_start_offset": float(columns["t_s"][0]), "unit_string": "V"}
        objects = []
        mapping = {}
        for key, values in columns.items():
            group, name = DEFAULT_TDMS_CHANNELS[key].split("/")
            props = dict(wf, unit_string="s") if key == "t_s" else wf
            objects.append(ChannelObject(group, name, values, properties=props))
            mapping[key] = DEFAULT_TDMS_CHANNELS[key]
        with TdmsWriter(str(path)) as writer:
            writer.write_segment(objects)
        header["channels"] = mapping
    else:
        raise ValueError(f"unknown record format {fmt!r} (expected csv, parquet or tdms)")
    _write_json(path.with_suffix(".json"), header)
    return path
