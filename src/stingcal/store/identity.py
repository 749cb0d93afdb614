"""Which stored run a run id names: runs are identified by (rig, test entry, run id).

A facility numbers its runs per test entry (formats sheet, "Identifiers across campaigns"): the next
test on a rig starts again at ``R-0001``, and two rigs both have an ``R-0001``.  A command that takes
a run id resolves it here, through the Core tables (the listings load no ORM): with the rig and test
entry when they are given, else by the id alone when it names one run.  An id that names several runs
is refused with the candidates (rig, test entry, recorded time) and how to choose; an id that names
none says so with the filters given and where the id does exist.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

from sqlalchemy import Connection, select

from ..errors import AmbiguousRun, RecordNotFound
from . import tables as t
from .db import in_chunks

__all__ = ["RunKey", "AmbiguousRun", "run_key", "resolve_runs", "run_label", "entry_text"]


class RunKey(NamedTuple):
    """A run's identity, or a query for one: ``rig_id``/``test_id`` None match any (``test_id`` ``""``
    is the runs of no test entry)."""

    run_id: str
    rig_id: str | None = None
    test_id: str | None = None


def run_key(run: str | RunKey, rig_id: str | None = None, test_id: str | None = None) -> RunKey:
    """``run`` as a :class:`RunKey`; a plain id takes ``rig_id`` and ``test_id`` as its filters (a key keeps
    its own, each filled in from them where it has none)."""
    if isinstance(run, RunKey):
        return RunKey(run.run_id, rig_id if run.rig_id is None else run.rig_id,
                      test_id if run.test_id is None else run.test_id)
    return RunKey(str(run), rig_id, test_id)


def entry_text(test_id: str) -> str:
    """A test entry as a sentence says it."""
    return f"test entry {test_id!r}" if test_id else "no test entry"


def run_label(run_id: str, test_id: str = "") -> str:
    """A run as a table or message shows it: ``R-0001``, or ``R-0001 (TF-2)`` in a test entry."""
    return f"{run_id} ({test_id})" if test_id else run_id


def _filters(key: RunKey) -> str:
    parts = []
    if key.rig_id is not None:
        parts.append(f"rig {key.rig_id!r}")
    if key.test_id is not None:
        parts.append(entry_text(key.test_id))
    return f" of {', '.join(parts)}" if parts else ""


def _where(row: Any) -> str:
    return f"rig {row.rig_name} {entry_text(row.test_id)} (recorded {row.recorded_at.isoformat()})"


def resolve_runs(c: Connection, runs: Sequence[str | RunKey], rig_id: str | None = None,
                 test_id: str | None = None) -> list[Any]:
    """The stored run row (the ``runs`` table with the rig's id as ``rig_name``) each of ``runs`` names, in
    their order.

    Parameters
    ----------
    runs : run ids or :class:`RunKey` (a key's rig and test entry, where given, select among runs of one id)
    rig_id, test_id : the filters of a plain id (``test_id`` ``""``: the runs of no test entry)

    Raises
    ------
    AmbiguousRun : an id names several runs: the message lists them and says to add ``--rig`` and ``--test``
    RecordNotFound : an id names none (with the filters given): the message says where the id is stored
    """
    keys = [run_key(r, rig_id, test_id) for r in runs]
    ids = list(dict.fromkeys(k.run_id for k in keys))
    by_id: dict[str, list[Any]] = {}
    q = select(t.runs, t.rigs.c.rig_id.label("rig_name")).join(t.rigs, t.runs.c.rig_pk == t.rigs.c.id)
    for chunk in in_chunks(ids):
        for row in c.execute(q.where(t.runs.c.run_id.in_(chunk))):
            by_id.setdefault(row.run_id, []).append(row)
    out = []
    for k in keys:
        found = [r for r in by_id.get(k.run_id, [])
                 if (k.rig_id is None or r.rig_name == k.rig_id) and (k.test_id is None or r.test_id == k.test_id)]
        if len(found) == 1:
            out.append(found[0])
            continue
        if not found:
            elsewhere = by_id.get(k.run_id, [])
            hint = ("; it is stored for " + ", ".join(_where(r) for r in elsewhere)) if elsewhere else ""
            raise RecordNotFound(f"no run {k.run_id!r}{_filters(k)} in the store{hint}"
                                 + ("" if elsewhere else ": import its campaign first"))
        found.sort(key=lambda r: (r.rig_name, r.test_id, r.recorded_at))
        eg = found[0]
        raise AmbiguousRun(f"run {k.run_id!r}{_filters(k)} names {len(found)} stored runs: "
                           + "; ".join(_where(r) for r in found)
                           + f". Say which with --rig R --test T (e.g. --rig {eg.rig_name} --test "
                           f"{eg.test_id or repr('')}; --test '' is the runs of no test entry)")
    return out
