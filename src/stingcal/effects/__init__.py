"""Model terms: every piece of physics the finder can name, with one definition each.

One module per family:

* :mod:`.bridges`: nonlinearity, hysteresis, zero drift, crosstalk of the strain-gage bridges;
* :mod:`.structural`: load-dependent flexure stiffness, dry friction, velocity-squared damping,
  undeclared unbalance, gravity pendulum;
* :mod:`.sting`: the sting's motion, damping and tip inertia;
* :mod:`.channel`: a lag on one instrument channel;
* :mod:`.records`: how the terms enter the records' model (the tare equation and the reduction).

The finder (:mod:`stingcal.discrepancy`) tests terms from :data:`EFFECTS`; the bench fits
(:mod:`stingcal.calibration`), the tare (:mod:`stingcal.tare`) and the reduction apply the same
terms.  A term is referred to by the effect's id or ``id:where`` (``channel_delay:beam_V``,
``hysteresis:beam``); :func:`parse_terms` reads a comma-separated list of them.
"""

from __future__ import annotations

from ..errors import InputDataError, Problem
from ..quantities import CONSTANT_FIELDS
from . import bridges, channel, generic, sting, structural
from .base import Effect, Parameter, RecordInfo, RigLimits, inadmissible, split_ref

__all__ = ["EFFECTS", "Effect", "Parameter", "RecordInfo", "RigLimits", "inadmissible", "split_ref", "effect", "check_terms", "parse_terms",
           "parameters_of", "record_parameters_of", "parameter_file_keys", "version_for", "canonical_terms",
           "DEFAULT_CALIBRATION_TERMS", "field_values", "moves", "parameter"]

_ALL = {e.id: e for e in [*bridges.EFFECTS, *channel.EFFECTS, *sting.EFFECTS, *structural.EFFECTS, *generic.EFFECTS]}
#: catalogue order (the finder's candidates of one step are tried in it)
_ORDER = ("sting_motion", "load_dependent_stiffness", "unbalance", "gravity_pendulum", "dry_friction",
          "amplitude_damping", "channel_delay", "bridge_crosstalk", "bridge_nonlinearity", "hysteresis", "zero_drift",
          "sting_mode", "sting_damping", "generic")
EFFECTS: dict[str, Effect] = {k: _ALL[k] for k in _ORDER}

#: terms a calibration includes unless told otherwise (the physics sheet's stiffness fit)
DEFAULT_CALIBRATION_TERMS = ("load_dependent_stiffness",)


def effect(ref: str) -> Effect:
    """The effect a term reference names (``"channel_delay:beam_V"`` -> channel_delay)."""
    eff, _ = split_ref(ref)
    if eff not in EFFECTS:
        raise InputDataError(Problem("terms", ref, f"unknown term; known: {', '.join(EFFECTS)}"))
    return EFFECTS[eff]


def check_terms(refs: list[str] | tuple[str, ...]) -> list[str]:
    """Messages for every reference that names no catalogue term or takes a wrong qualifier."""
    out = []
    for ref in refs:
        eff, where = split_ref(ref)
        if eff not in EFFECTS:
            out.append(f"unknown term {ref!r}; known: {', '.join(EFFECTS)}")
            continue
        msg = EFFECTS[eff].check_where(where)
        if msg:
            out.append(msg)
    return out


def parse_terms(text: str | list[str] | tuple[str, ...], source: str = "--with") -> tuple[str, ...]:
    """``"sting_damping,channel_delay:beam_V"`` (or a list of such strings) as checked references."""
    items = [text] if isinstance(text, str) else list(text)
    refs = tuple(r.strip() for item in items for r in item.split(",") if r.strip())
    problems = [Problem(source, ref, msg) for ref, msg in ((r, m) for r in refs for m in check_terms([r]))]
    if problems:
        raise InputDataError(problems)
    return canonical_terms(refs)


def canonical_terms(refs: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """References without repeats, in catalogue order (so that equal models compare and hash equal)."""
    seen = list(dict.fromkeys(refs))
    return tuple(sorted(seen, key=lambda r: (_ORDER.index(split_ref(r)[0]) if split_ref(r)[0] in _ORDER else 99, r)))


def parameters_of(ref: str) -> tuple[Parameter, ...]:
    """Every parameter the version carrying ``ref`` reports for it."""
    return effect(ref).parameters(split_ref(ref)[1])


def record_parameters_of(ref: str) -> tuple[Parameter, ...]:
    """The parameters of ``ref`` that the records' model reads."""
    return effect(ref).record_parameters(split_ref(ref)[1])


def version_for(ref: str) -> str:
    """``"calibration"`` or ``"tare"``: which version carries the term."""
    return effect(ref).version_for(split_ref(ref)[1])


def field_values(values: dict[str, float]) -> tuple[dict[str, float], dict[str, float]]:
    """Term parameter values split into the constants' fields they set and the rest (``Constants.params``)."""
    prm = _parameter_index()
    fields: dict[str, float] = {}
    others: dict[str, float] = {}
    for n, v in values.items():
        p = prm.get(n)
        if p is not None and p.fields:
            for f, k in p.fields:
                fields[f] = k * v
        elif n in CONSTANT_FIELDS:
            fields[n] = v
        else:
            others[n] = v
    return fields, others


def moves(terms: tuple[str, ...] | list[str] | set[str]) -> bool:
    """Whether the terms let the sting move (``sting_motion`` in either form)."""
    return any(split_ref(t)[0] == "sting_motion" for t in terms)


_INDEX: dict[str, Parameter] = {}


def _qualifiers(e: Effect) -> list[str]:
    """Every qualifier an effect accepts: none, each channel or kind, and each shape of each."""
    out = [""] + list(e.wheres)
    shapes = getattr(e, "shapes", lambda: ())()
    out += [f"{w}/{sh}" for w in ("",) + tuple(e.wheres) for sh in shapes]
    return [q for q in out if e.check_where(q) is None]


def _parameter_index() -> dict[str, Parameter]:
    if not _INDEX:
        for e in EFFECTS.values():
            for where in _qualifiers(e):
                for p in e.parameters(where) + e.record_parameters(where):
                    _INDEX.setdefault(p.name, p)
    return _INDEX


def parameter(name: str) -> Parameter | None:
    """The term parameter of that name (None for a name no term has)."""
    return _parameter_index().get(name)


def parameter_file_keys() -> dict[str, str]:
    """Every term parameter's name -> its unit-suffixed key in files."""
    return {n: p.file_key for n, p in _parameter_index().items()}
