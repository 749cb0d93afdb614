"""Work over many items in worker processes: an ordered ``map`` that knows nothing of what it maps.

The store and the workflow hand it plain functions over records (reading and checking them for the
import, reducing runs: :mod:`stingcal.store.workers`; writing audit pages: :mod:`stingcal.workflow`)
and a *context*, the data every task shares (constants, the store's URL), sent to each worker once.
A function reads the context with :func:`context`.  With ``workers=1`` everything runs in the calling
process, in the same order, through the same functions: the numbers do not depend on the number of
workers.

Workers are forked where the platform allows it (the parent's imports are inherited, a worker
starts in milliseconds) and spawned elsewhere.  Only the standard library is imported here
(multiprocessing when a pool starts).
"""

from __future__ import annotations

import gc
import os
from contextlib import contextmanager
from typing import Any, Callable, Iterable, Iterator

__all__ = ["default_workers", "context", "pool_map"]


def default_workers() -> int:
    """The machine's cores (the ``--workers`` default)."""
    return max(1, os.cpu_count() or 1)


_CONTEXT: dict[str, Any] = {}


def context() -> dict[str, Any]:
    """The running pool's context, as the task functions see it (in a worker or in the calling process)."""
    return _CONTEXT


def _init_worker(init: Callable[[], None] | None, ctx: dict[str, Any]) -> None:
    if init is not None:
        init()
    _CONTEXT.clear()
    _CONTEXT.update(ctx)


@contextmanager
def pool_map(workers: int, n_items: int, ctx: dict[str, Any], init: Callable[[], None] | None = None,
             finish: Callable[[dict[str, Any]], None] | None = None
             ) -> Iterator[Callable[[Callable, Iterable], Iterator]]:
    """An ordered ``map`` over ``workers`` processes (the calling process when 1 or one item).

    ``ctx`` is the context of every task (:func:`context`); ``init`` runs once in each worker process
    before its first task; ``finish`` gets the context back when the tasks ran in the calling process
    (to close what they opened there: a worker's resources end with its process).
    """
    if workers <= 1 or n_items <= 1:
        saved = dict(_CONTEXT)
        _CONTEXT.update(ctx)
        try:
            yield map
        finally:
            if finish is not None:
                finish(_CONTEXT)
            _CONTEXT.clear()
            _CONTEXT.update(saved)
        return
    # deferred for start-up time: multiprocessing (20 ms; every command imports this module for --workers)
    import multiprocessing

    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    mp = multiprocessing.get_context(method)
    chunk = max(1, min(16, n_items // (8 * workers)))
    # Python's advice for fork without exec (gc.freeze): the objects that exist now (the loaded modules, the
    # campaign so far) go to the collector's permanent generation while the pool runs, so that neither the
    # workers' collections (which would also copy the pages they touch) nor the parent's scan them again
    gc.freeze()
    try:
        with mp.Pool(min(workers, n_items), initializer=_init_worker, initargs=(init, ctx)) as pool:
            yield lambda fn, items: pool.imap(fn, items, chunksize=chunk)
    finally:
        gc.unfreeze()
