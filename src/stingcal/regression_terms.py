"""The bench regressions' term library: named design-matrix columns and the physics sheet's models.

A :class:`Term` builds one column of a design matrix from a bench session's points (physics.md
section 7); :data:`TERMS` names every column a model may use (loads, products, powers, a hysteresis
loop, a warm-up, a drift), :data:`BASE_MODELS` and :data:`DEFAULT_MODELS` the regressions of each
session kind.  Pure data over arrays: the session fits (:mod:`stingcal.session_fits`) and the bench
terms of the effect catalogue (:mod:`stingcal.effects.bridges`) both read it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["Term", "TERMS", "BASE_MODELS", "DEFAULT_MODELS"]


@dataclass(frozen=True)
class Term:
    """One named column of a design matrix.

    Attributes
    ----------
    name : str            e.g. ``"applied_moment_ftlb"`` or ``"normal_load_lb*flexure_V"``
    columns : tuple       the session columns it needs
    build : callable      ``DataFrame -> ndarray``
    """

    name: str
    columns: tuple[str, ...]
    build: Callable[[pd.DataFrame], np.ndarray]


def _col(name: str) -> Term:
    return Term(name, (name,), lambda df, n=name: df[n].to_numpy(dtype=float))


def _prod(a: str, b: str) -> Term:
    return Term(f"{a}*{b}", (a, b), lambda df: df[a].to_numpy(dtype=float) * df[b].to_numpy(dtype=float))


def _square(a: str) -> Term:
    return Term(f"{a}^2", (a,), lambda df: df[a].to_numpy(dtype=float) ** 2)


def _cube(a: str) -> Term:
    return Term(f"{a}^3", (a,), lambda df: df[a].to_numpy(dtype=float) ** 3)


def _loop(a: str) -> Term:
    """A hysteresis loop that closes at the load cycle's turning points: ``+-(1 - u^2)`` on unloading /
    loading points, ``u`` the load over the half range about the range's centre (largest at mid-range)."""
    def build(df: pd.DataFrame) -> np.ndarray:
        x = df[a].to_numpy(dtype=float)
        centre, half = 0.5 * (x.max() + x.min()), max(0.5 * (x.max() - x.min()), 1e-300)
        sgn = np.where((df["direction"] == "unload").to_numpy(), 1.0, -1.0)
        return sgn * (1.0 - ((x - centre) / half) ** 2)
    return Term(f"loop({a})", (a, "direction"), build)


def _warmup(fraction: float) -> Term:
    """A zero that warms up exponentially over the session: ``1 - e^{-(t - t_0)/tau}``, ``tau`` a fraction of
    the session's length."""
    def build(df: pd.DataFrame) -> np.ndarray:
        t = df["time_s"].to_numpy(dtype=float)
        tau = max(fraction * float(np.ptp(t)), 1e-300)
        return 1.0 - np.exp(-(t - t.min()) / tau)
    return Term(f"warmup({fraction:g})", ("time_s",), build)


CONST = Term("const", (), lambda df: np.ones(len(df)))
UNLOAD = Term("unload", ("direction",), lambda df: (df["direction"] == "unload").to_numpy(dtype=float))
DRIFT = Term("time_s", ("time_s",), lambda df: df["time_s"].to_numpy(dtype=float))

#: every named term a model may use
TERMS: dict[str, Term] = {t.name: t for t in [
    CONST, UNLOAD, DRIFT,
    _col("applied_moment_ftlb"), _col("applied_angle_rad"), _col("flexure_V"), _col("normal_load_lb"),
    _col("axial_load_lb"), _col("pivot_force_lb"), _col("pivot_moment_ftlb"),
    _prod("normal_load_lb", "flexure_V"), _prod("axial_load_lb", "flexure_V"),
    _prod("pivot_force_lb", "pivot_moment_ftlb"), _prod("normal_load_lb", "axial_load_lb"),
    _square("applied_moment_ftlb"), _square("applied_angle_rad"), _square("flexure_V"),
    _square("pivot_force_lb"), _square("pivot_moment_ftlb"),
    _cube("applied_moment_ftlb"), _cube("applied_angle_rad"), _cube("flexure_V"), _cube("pivot_moment_ftlb"),
    _loop("applied_moment_ftlb"), _loop("applied_angle_rad"), _loop("pivot_force_lb"),
    _warmup(1 / 8), _warmup(1 / 3),
]}

#: kind -> list of (response, terms): the physics sheet's models without any catalogue term
BASE_MODELS: dict[str, list[tuple[str, tuple[str, ...]]]] = {
    "beam": [("beam_V", ("const", "applied_moment_ftlb"))],
    "flexure_angle": [("flexure_V", ("const", "applied_angle_rad"))],
    "flexure_stiffness": [("applied_moment_ftlb", ("flexure_V", "const"))],
    "sting": [("sting_V", ("const", "pivot_moment_ftlb", "pivot_force_lb")),
              ("z_ft", ("const", "pivot_force_lb", "pivot_moment_ftlb")),
              ("theta_s_rad", ("const", "pivot_force_lb", "pivot_moment_ftlb"))],
}

#: kind -> list of (response, default terms); the physics sheet's models with the default calibration
#: terms (:data:`stingcal.effects.DEFAULT_CALIBRATION_TERMS`: the load-dependent stiffness)
DEFAULT_MODELS: dict[str, list[tuple[str, tuple[str, ...]]]] = {
    "beam": [("beam_V", ("const", "applied_moment_ftlb"))],
    "flexure_angle": [("flexure_V", ("const", "applied_angle_rad"))],
    "flexure_stiffness": [("applied_moment_ftlb", ("flexure_V", "normal_load_lb*flexure_V",
                                                   "axial_load_lb*flexure_V", "const", "normal_load_lb",
                                                   "axial_load_lb"))],
    "sting": [("sting_V", ("const", "pivot_moment_ftlb", "pivot_force_lb")),
              ("z_ft", ("const", "pivot_force_lb", "pivot_moment_ftlb")),
              ("theta_s_rad", ("const", "pivot_force_lb", "pivot_moment_ftlb"))],
}
