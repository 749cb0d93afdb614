"""What the store hands the worker pool (:mod:`stingcal.batch`): plain functions over records.

Reading records for the import (read, check, hash, pack for the store and, for ``process``,
demodulate: :func:`stream_records`) and reducing runs (:func:`run_reductions`).  The functions touch
no table: the store hands out tasks (a record's file, its stored hash, the model and the constants to
use) and writes what comes back; a reducing worker only reads the raw records through its own
read-only connection.  A record is read, checked and dropped inside one task, so memory does not grow
with the campaign.  Each worker reads CSV files on one thread (one process per core already fills the
machine).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Sequence

from sqlalchemy import text

from ..batch import context, pool_map
from ..errors import FitError, InputDataError, Problem
from ..formats import (BenchSession, Rig, RunHeader, RunRecord, read_run, signal_problems,
                       single_threaded_reading)
from ..hashing import record_hash, record_hash_of, to_plain
from .blobs import pack_columns, unpack_columns
from .db import make_engine

if TYPE_CHECKING:
    from ..constants import Constants
    from ..formats import ModelInfo
    from ..reduction import Reduction

__all__ = ["Demodulated", "RecordSummary", "Packed", "CampaignIndex", "stream_records", "stored_record",
           "ReduceTask", "ReduceOutcome", "run_reductions", "with_warnings"]


@dataclass(frozen=True)
class Demodulated:
    """A record's demodulation and what its reduction needs besides (a few kB, not the samples)."""

    demod: Any
    means_V: dict[str, float]
    channels: tuple[str, ...]
    #: a forced record's steadiness over its fitted span (:class:`stingcal.steady.SteadyCheck`), else None
    steady: Any = None


@dataclass(frozen=True)
class RecordSummary:
    """What the store keeps of a record without its samples: header, file, hash, length; with
    ``demodulated`` when the scan also demodulated it (from the same bytes it hashed), and the
    record's signal problems (it reads, but cannot be reduced: see :mod:`stingcal.formats.quality`)."""

    header: RunHeader
    source: Path
    record_hash: str
    n_samples: int
    duration_s: float
    demodulated: Demodulated | None = None
    signal: tuple[Problem, ...] = ()
    #: the header's plain JSON form, as the store keeps it (made in the worker)
    header_json: dict | None = None


@dataclass(frozen=True)
class Packed:
    """A record's samples packed for the store (:mod:`stingcal.store.blobs`)."""

    data: bytes
    layout: list
    raw_bytes: int


@dataclass
class CampaignIndex:
    """A checked campaign folder: rig, bench sessions (small, kept whole) and record summaries."""

    root: Path
    rig: Rig | None
    bench: list[BenchSession]
    runs: list[RecordSummary]


def _demodulate(rec: RunRecord) -> Demodulated:
    # deferred for start-up time: scipy (demodulation, 0.3 s), which reading, checking and hashing a record do not need
    from ..demod import demod_record
    from ..reduction import channel_means
    from ..steady import forced_record_steadiness

    dm = demod_record(rec.t_s, rec.channels, rec.header.technique)
    return Demodulated(dm, channel_means(rec), tuple(rec.channels), forced_record_steadiness(rec, dm))


def _summarize(path: Path) -> tuple[RecordSummary | None, list[Problem], Packed | None]:
    problems: list[Problem] = []
    rec = read_run(path, problems)
    if rec is None:
        return None, problems, None
    signal = tuple(signal_problems(rec.t_s, rec.channels, str(path)))
    dem = None
    if context().get("demodulate") and not signal:
        try:
            dem = _demodulate(rec)
        except Exception:  # noqa: BLE001  (the reduction demodulates it again and stores why it fails)
            dem = None
    cols = {"t_s": rec.t_s, **rec.channels}
    packed = None
    if context().get("pack"):
        data, layout = pack_columns(cols)
        packed = Packed(data, layout, 8 * len(rec.t_s) * len(cols))
    header_json = to_plain(rec.header, nonfinite="null")  # made once: for the hash and for the store
    summary = RecordSummary(rec.header, path, record_hash_of(header_json, cols), len(rec.t_s),
                            float(rec.t_s[-1] - rec.t_s[0]), dem, signal, header_json)
    return summary, problems + list(signal), packed


def stream_records(paths: Sequence[Path], workers: int = 1, demodulate: bool = False, pack: bool = False
                   ) -> Iterator[tuple[RecordSummary | None, list[Problem], Packed | None]]:
    """Read, check and hash each record in ``workers`` processes; one ``(summary, problems, packed)`` each,
    in ``paths`` order (``packed`` with ``pack``: the samples for the store)."""
    if demodulate:
        # deferred for start-up time: scipy; loaded once here, so that forked workers inherit it
        from .. import reduction  # noqa: F401
    with pool_map(workers, len(paths), {"demodulate": demodulate, "pack": pack}, init=single_threaded_reading) as pmap:
        yield from pmap(_summarize, paths)


# --------------------------------------------------------------------------- reducing runs
def _record_from_store(header_json: dict, expected_hash: str, data: bytes, layout: list, source: str | Path,
                       run_id: str) -> RunRecord:
    """A run's record from the samples the store keeps, checked against the hash taken at import."""
    cols = unpack_columns(data, layout)
    h = record_hash_of(header_json, cols)
    if h != expected_hash:
        raise InputDataError(Problem("store", f"run {run_id}", f"the stored samples do not match the record's hash "
                                     f"(sha256 {h[:12]}..., imported as {expected_hash[:12]}...): the store is "
                                     "damaged; run 'stingcal verify'"))
    t = cols.pop("t_s")
    return RunRecord(header=RunHeader.from_plain(header_json), t_s=t, channels=cols, source=Path(source))


def stored_record(blob: tuple[bytes, Any] | None, header_json: dict, expected_hash: str, source: str | Path,
                  run_id: str) -> RunRecord:
    """A stored run's record: from its packed samples ``blob`` (``(data, layout)``, the store's raw record)
    when the store has them, else from its file (a run imported before revision 0004); checked against the
    hash taken at import either way."""
    if blob is not None:
        data, layout = blob
        layout = layout if isinstance(layout, list) else json.loads(layout)
        return _record_from_store(header_json, expected_hash, bytes(data), layout, source, run_id)
    return _load_verified(source, run_id, expected_hash)


def _worker_connection():
    """The worker's own connection to the store, opened on its first task and kept for the others."""
    ctx = context()
    conn = ctx.get("connection")
    if conn is None and ctx.get("db_url"):
        eng = ctx["engine"] = make_engine(ctx["db_url"])
        conn = ctx["connection"] = eng.connect().execution_options(read_only=True)
    return conn


def _stored_record(task: "ReduceTask") -> RunRecord:
    """The task's record, read by the worker through its own connection to the store."""
    blob = None
    conn = _worker_connection()
    if conn is not None and task.header_json is not None:
        try:
            blob = conn.execute(text("SELECT data, layout FROM records WHERE sha256 = :h"),
                                {"h": task.record_hash}).first()
        finally:
            conn.rollback()  # end the read transaction: no snapshot held between tasks
    return stored_record(blob, task.header_json, task.record_hash, task.source, task.run_id)


def _load_verified(source: str | Path, run_id: str, expected_hash: str) -> RunRecord:
    """Read a stored run's record file and check it is the record that was imported."""
    try:
        rec = read_run(source)
    except InputDataError as exc:
        raise InputDataError(f"run {run_id}: its record file cannot be read any more: {exc}") from exc
    h = record_hash(rec)
    if h != expected_hash:
        raise InputDataError(Problem(str(source), "", f"record changed since import (sha256 {h[:12]}..., "
                                     f"stored {expected_hash[:12]}...): re-import it under a new run_id"))
    return rec


@dataclass(frozen=True)
class ReduceTask:
    """One run to reduce: where its record is, what it must hash to, and what to reduce it with.

    ``pair`` keys the constants handed to every worker once (a campaign has few version pairs).
    ``sting`` is the asked-for sting source, or None for the rig's default.  ``demodulated``:
    the record's demodulation made when it was read and hashed at import (then it is not read again).
    """

    run_id: str
    source: str
    record_hash: str
    model: "ModelInfo"
    plane: str
    pair: tuple[str, str]
    sting: str | None
    sting_gage_instrumented: bool
    header: RunHeader | None = None
    demodulated: Demodulated | None = None
    header_json: dict | None = None
    signal: tuple[Problem, ...] = ()
    #: the run's row in the store and its test entry (runs of several rigs or test entries share ids)
    run_pk: int = 0
    test_id: str = ""
    #: warnings of this run's own about its versions (an overdue calibration at its time), after the pair's
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class ReduceOutcome:
    """A task's result: the reduction (its version pair's warnings first), its JSON-ready form and
    the sting source used, or the error that stopped it."""

    task: ReduceTask
    reduction: "Reduction | None"
    results_json: dict | None
    sting: str
    error: Exception | None = None


def _reduce_one(task: ReduceTask) -> tuple["Reduction | None", dict | None, str, Exception | None]:
    """``(reduction, results_json, sting source, error)`` of one task (the parent adds the task back)."""
    # deferred for start-up time: scipy (the reduction, 0.3 s), which reading a stored record does not need
    from ..reduction import default_sting_source, reduce_demodulated, reduce_record

    try:
        ctx = context()
        constants = ctx["constants"][task.pair]
        dem = task.demodulated
        if task.signal:
            raise InputDataError(list(task.signal))
        if dem is not None and task.header is not None:
            src = task.sting or default_sting_source(task.sting_gage_instrumented, dem.channels)
            red = reduce_demodulated(task.header, dem.demod, dem.means_V, task.model, constants, plane=task.plane,
                                     sting=src, steadiness=dem.steady)
        else:
            rec = _stored_record(task)
            signal = signal_problems(rec.t_s, rec.channels, str(task.source))
            if signal:
                raise InputDataError(signal)
            src = task.sting or default_sting_source(task.sting_gage_instrumented, rec)
            red = reduce_record(rec, task.model, constants, plane=task.plane, sting=src)
        red = with_warnings(red, list(ctx["warnings"][task.pair]) + list(task.warnings))
        results = to_plain(red.to_dict(), nonfinite="null")
        bad = [k for k in ("D_ftlbs_per_rad", "M_alpha_ftlb_per_rad") if results[k]["value"] is None]
        if bad:
            raise FitError(f"run {task.run_id}: the reduction gave a non-finite {', '.join(bad)} (the record's "
                           "oscillation could not be demodulated)")
    except Exception as exc:  # returned to the parent, which decides (a worker never prints)
        return None, None, task.sting or "", exc
    return (red if ctx["keep_reductions"] else None), results, src, None


def _reduce_at(i: int) -> tuple["Reduction | None", dict | None, str, Exception | None]:
    """The ``i``-th task of the pool's context.  The tasks reach the workers with the context (inherited by
    a forked worker, not pickled task by task): only an index goes out, only the result comes back."""
    return _reduce_one(context()["tasks"][i])


def run_reductions(tasks: Sequence[ReduceTask], constants: dict[tuple[str, str], "Constants"],
                   warnings: dict[tuple[str, str], list[str]] | None = None,
                   workers: int = 1, db_url: str | None = None, keep_reductions: bool = True
                   ) -> Iterator[ReduceOutcome]:
    """Reduce ``tasks`` in ``workers`` processes; outcomes in the tasks' order, as they finish.

    ``constants`` and ``warnings`` (what is known to be incomplete about each version pair) are
    keyed by the tasks' ``pair`` and handed to each worker once, with the tasks.  Without
    ``keep_reductions`` an outcome carries the JSON-ready results only (its ``reduction`` is None:
    the :class:`~stingcal.reduction.Reduction` is not sent back from the worker).
    """
    # deferred for start-up time: scipy; loaded once here, so that forked workers inherit it
    from .. import reduction  # noqa: F401

    tasks = list(tasks)
    ctx = {"constants": constants, "warnings": {k: warnings.get(k, []) if warnings else [] for k in constants},
           "db_url": db_url, "engine": None, "connection": None, "tasks": tasks, "keep_reductions": keep_reductions}
    with pool_map(workers, len(tasks), ctx, init=single_threaded_reading, finish=_close_connection) as pmap:
        for task, (red, results, src, exc) in zip(tasks, pmap(_reduce_at, range(len(tasks)))):
            yield ReduceOutcome(task, red, results, src, exc)


def _close_connection(ctx: dict[str, Any]) -> None:
    """Close what :func:`_worker_connection` opened when the tasks ran in the calling process."""
    if ctx.get("connection") is not None:
        ctx["connection"].close()
    if ctx.get("engine") is not None:
        ctx["engine"].dispose()


def with_warnings(red: "Reduction", version_warnings: list[str]) -> "Reduction":
    """The reduction with its version pair's warnings first (each once)."""
    return replace(red, warnings=tuple(dict.fromkeys(list(version_warnings) + list(red.warnings))))


