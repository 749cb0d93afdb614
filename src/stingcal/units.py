"""Unit suffixes of the facility formats and their conversion to base units.

Base units are ft, lb, slug, s, rad (volts for bridge outputs, Hz for sample
rates).  A column or field name is ``<quantity>_<unit>``; :func:`split_name`
finds the longest accepted unit suffix, :func:`to_base` converts a value.

Hand-written on purpose: the suffix grammar is the facility's own (``ftlbs_per_rad``
is ft-lb-s/rad), a units library would need a translation table of the same size
and add a dependency without removing any code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["UnitSpec", "UNITS", "BASE_UNIT", "split_name", "to_base", "from_base", "canonical_name"]


@dataclass(frozen=True)
class UnitSpec:
    """One accepted unit suffix.

    Parameters
    ----------
    suffix : str
        The suffix without the leading underscore, e.g. ``"inlb"``.
    dimension : str
        Physical dimension, e.g. ``"moment"``.
    factor : float
        Multiply a value in this unit by ``factor`` to get base units.
    """

    suffix: str
    dimension: str
    factor: float


_SPECS = [
    UnitSpec("ft", "length", 1.0),
    UnitSpec("in", "length", 1.0 / 12.0),
    UnitSpec("lb", "force", 1.0),
    UnitSpec("ftlb", "moment", 1.0),
    UnitSpec("inlb", "moment", 1.0 / 12.0),
    UnitSpec("rad", "angle", 1.0),
    UnitSpec("deg", "angle", math.pi / 180.0),
    UnitSpec("s", "time", 1.0),
    UnitSpec("V", "voltage", 1.0),
    UnitSpec("mV", "voltage", 1.0e-3),
    UnitSpec("slug", "mass", 1.0),
    UnitSpec("slugft2", "inertia", 1.0),
    UnitSpec("hz", "frequency", 1.0),
    UnitSpec("psf", "pressure", 1.0),
    UnitSpec("fps", "velocity", 1.0),
    UnitSpec("ft2", "area", 1.0),
    UnitSpec("lb_per_rad", "force_per_angle", 1.0),
    UnitSpec("ftlb_per_rad", "stiffness", 1.0),
    UnitSpec("ftlbs_per_rad", "damping", 1.0),
]

#: accepted suffix -> spec
UNITS: dict[str, UnitSpec] = {s.suffix: s for s in _SPECS}

#: dimension -> base-unit suffix used in stingcal's canonical names
BASE_UNIT: dict[str, str] = {
    "length": "ft",
    "force": "lb",
    "moment": "ftlb",
    "angle": "rad",
    "time": "s",
    "voltage": "V",
    "mass": "slug",
    "inertia": "slugft2",
    "frequency": "hz",
    "pressure": "psf",
    "velocity": "fps",
    "area": "ft2",
    "force_per_angle": "lb_per_rad",
    "stiffness": "ftlb_per_rad",
    "damping": "ftlbs_per_rad",
}

# Longest first, so that "ftlbs_per_rad" wins over "rad" and "slugft2" over "ft2".
_BY_LENGTH = sorted(UNITS, key=len, reverse=True)


def split_name(name: str) -> tuple[str, UnitSpec] | None:
    """Split ``name`` into its quantity and unit.

    Parameters
    ----------
    name : str
        A column or field name such as ``"applied_moment_inlb"``.

    Returns
    -------
    (str, UnitSpec) or None
        ``("applied_moment", UNITS["inlb"])``; ``None`` when no accepted suffix ends
        the name (the caller decides whether that is a unitless field or an error).
    """
    for suffix in _BY_LENGTH:
        tail = "_" + suffix
        if name.endswith(tail) and len(name) > len(tail):
            return name[: -len(tail)], UNITS[suffix]
    return None


def to_base(value, unit: UnitSpec):
    """Convert ``value`` (scalar or array) from ``unit`` to base units."""
    return value * unit.factor if unit.factor != 1.0 else value


def from_base(value, unit: UnitSpec):
    """Convert ``value`` from base units to ``unit``."""
    return value / unit.factor if unit.factor != 1.0 else value


def canonical_name(quantity: str, dimension: str) -> str:
    """The base-unit name stingcal uses in memory, e.g. ``("z", "length") -> "z_ft"``."""
    return f"{quantity}_{BASE_UNIT[dimension]}"
