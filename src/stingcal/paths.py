"""Safe identifiers and the one place where a file name built from an id becomes a path.

Rig, session and run ids come from files a tool did not write; they name the files stingcal
writes (``audit_R-0008.html``, ``runs/R-0008.csv``).  :data:`SAFE_ID` is the only accepted
form, checked when a header is read; :func:`output_path` builds every such path and refuses
one that would leave its folder, whatever the id (a second line of defence).
"""

from __future__ import annotations

import re
from pathlib import Path

from .errors import InputDataError, Problem

__all__ = ["SAFE_ID", "SAFE_ID_RULE", "is_safe_id", "output_path"]

#: letters, digits, ``-``, ``_`` and ``.``; not starting with ``.``; 1 to 64 characters
SAFE_ID = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,63}")
SAFE_ID_RULE = "letters, digits, '-', '_' and '.', not starting with '.', at most 64 characters"


def is_safe_id(value: object) -> bool:
    """Whether ``value`` is a string of :data:`SAFE_ID`'s form."""
    return isinstance(value, str) and SAFE_ID.fullmatch(value) is not None


def output_path(folder: str | Path, name: str) -> Path:
    """``folder / name`` for a file stingcal writes, refused unless it stays inside ``folder``.

    Raises
    ------
    InputDataError
        When ``name`` has a path separator, is ``.``/``..`` or resolves outside ``folder``.
    """
    folder = Path(folder)
    bad = ("/" in name or "\\" in name or name in ("", ".", "..") or "\x00" in name)
    target = folder / name
    if not bad:
        root = folder.resolve()
        resolved = target.resolve()
        bad = resolved.parent != root
    if bad:
        raise InputDataError(Problem(str(folder), "output file", f"{name!r} would be written outside {folder}: "
                                     f"a file name built from an id must use {SAFE_ID_RULE}"))
    return target
