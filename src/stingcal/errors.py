"""One exception hierarchy for stingcal.

Every exception derives from :class:`StingcalError` and also from the built-in
exception a caller would naturally catch (``ValueError``, ``LookupError``...), so
code that catches the built-in keeps working.  Messages name the file, record,
row or field, what was expected, what was found, and, where there is one, the fix.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "StingcalError",
    "InputDataError",
    "Problem",
    "UnitError",
    "ModelError",
    "FitError",
    "RankDeficientError",
    "RecordNotFound",
    "AmbiguousRun",
    "ImmutableRecordError",
]


class StingcalError(Exception):
    """Base class of every error stingcal raises on purpose."""


@dataclass(frozen=True)
class Problem:
    """One thing wrong with one input file.

    Parameters
    ----------
    file : str
        Path of the offending file (as given, relative to the campaign where possible).
    where : str
        Row, line or field, e.g. ``"line 17, column beam_V"`` or ``"field flow.mach"``;
        empty when the problem concerns the whole file.
    what : str
        What is wrong, with the value found and what was expected.
    kind : str
        ``"format"`` (the file cannot be taken in: nothing is imported), ``"signal"`` (the
        record reads but cannot be reduced: it is imported and its reduction stored as failed) or
        ``"steady"`` (a forced record not steady over its fitted span: reduced, with the problem among
        its warnings; the finder sets it aside).
    """

    file: str
    where: str
    what: str
    kind: str = "format"

    def __str__(self) -> str:
        loc = f" ({self.where})" if self.where else ""
        return f"{self.file}{loc}: {self.what}"


class InputDataError(StingcalError, ValueError):
    """An input file or value is malformed.

    Carries every :class:`Problem` found, so a test engineer can fix them all
    in one pass.
    """

    def __init__(self, problems: list[Problem] | Problem | str):
        if isinstance(problems, str):
            problems = [Problem("<input>", "", problems)]
        elif isinstance(problems, Problem):
            problems = [problems]
        self.problems: list[Problem] = list(problems)
        if len(self.problems) == 1:
            msg = str(self.problems[0])
        else:
            msg = f"{len(self.problems)} problems:\n" + "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(msg)

    def __reduce__(self):  # noqa: ANN204  (pickles with its problems, e.g. from a worker process)
        return (type(self), (self.problems,))


class UnitError(InputDataError):
    """A column or field carries a unit suffix stingcal does not accept."""


class ModelError(StingcalError, ValueError):
    """Physical parameters that do not make a valid rig model (e.g. zero inertia)."""


class FitError(StingcalError, ValueError):
    """A fit could not be made or is not trustworthy."""


class RankDeficientError(FitError):
    """A design matrix cannot identify every constant; the message names which."""


class RecordNotFound(StingcalError, LookupError):
    """A run, session, rig or version that was asked for does not exist."""


class AmbiguousRun(StingcalError, LookupError):
    """A run id that names several stored runs (of several rigs or test entries); the message lists them
    and says how to choose (``--rig``, ``--test``)."""


class ImmutableRecordError(StingcalError, PermissionError):
    """An attempt to change or delete a versioned, immutable record."""
