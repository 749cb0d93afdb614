"""The ``stingcal`` command line: a thin Typer layer over the library.

stdout carries data only (tables or ``--json``); messages and progress go to
stderr.  Exit codes: 0 success, 1 a domain error (one line naming the file,
field and value), 2 usage.  ``--db`` takes a SQLite path or a SQLAlchemy URL
(default ``stingcal.sqlite`` in the working folder, or ``$STINGCAL_DB``).
"""

from __future__ import annotations

import atexit
import os
import sys
import threading

from .common import app, err  # first: it sets the BLAS threads before anything loads numpy
from . import files, store_admin, fitting, reducing, browsing, diagnosing, managing, workflow, planning  # noqa: E402,F401,I001  (each registers its commands, in this order)

__all__ = ["app", "main"]


def main() -> None:
    """Console-script entry point.

    A finished command ends the process with :func:`os._exit` once its output is flushed, its threads have
    finished, the ``atexit`` handlers have run and the stores' connections are closed: what that skips,
    the interpreter's teardown of every loaded module, only frees memory, and after a campaign's work
    (statsmodels, scipy, pandas and pyarrow loaded) it costs 0.4-0.6 s (benchmarks/README.md).  An
    uncaught exception (``--debug``) takes the ordinary way out, with its traceback.
    """
    try:
        app()
    except SystemExit as exc:
        _finish(exc.code)
    _finish(0)


def _finish(code: int | str | None) -> None:
    if isinstance(code, str):
        err.print(code, markup=False)
        code = 1
    for t in threading.enumerate():  # what the interpreter would wait for (the store's log copy)
        if t is not threading.main_thread() and not t.daemon:
            t.join()
    atexit._run_exitfuncs()
    if "stingcal.store.db" in sys.modules:
        sys.modules["stingcal.store.db"].dispose_engines()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (stingcal ... | head): nothing more to say there
            pass
    os._exit(int(code or 0))


if __name__ == "__main__":
    main()
