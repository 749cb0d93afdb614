"""Bench sessions from true constants: the known-load grid of each session kind and its bridge readings."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from ..errors import ModelError
from ..formats import BenchHeader, BenchSession
from ..model import Flexure, Sting
from .records import Bridges, Effects, _finish_channel
from .structure import bench_flexure_angle, flexure_at, static_loop_moment, sting_at, structural_flexure

if TYPE_CHECKING:  # the reduction's constants, only named in an annotation
    pass


# --------------------------------------------------------------------------- bench sessions
@dataclass(frozen=True)
class BenchPlan:
    """How one bench session is taken.

    Attributes
    ----------
    kind : str            ``beam``, ``flexure_angle``, ``flexure_stiffness`` or ``sting``
    session_id : str
    started_at : datetime
    levels : tuple        load levels in base units of the primary load
        (``applied_moment_ftlb``, ``applied_angle_rad``, ``applied_moment_ftlb``, ``pivot_force_lb``)
    second_levels : tuple second load: normal loads [lb] (flexure_stiffness, beam) or pivot moments [ft-lb] (sting)
    third_levels : tuple  axial loads [lb] (flexure_stiffness)
    repeats : int         passes through the levels
    unload : bool         each pass loads up then back down (``direction`` column)
    read_interval_s : float  time between points (``time_s`` column); 0 writes none
    noise_V : float [V]   bridge noise (1 sigma)
    scatter : float       relative scatter of the applied load about its nominal level (recorded exactly)
    z_noise_ft, theta_noise_rad : float  dial-gage and inclinometer noise (sting sessions)
    purpose : str         ``calibration`` (fitted) or ``check`` (a check-load session: its loads may be any the
        rig takes, inside or beyond the calibration's; it is predicted from the calibration, never fitted)
    """

    kind: str
    session_id: str
    started_at: datetime
    levels: tuple[float, ...]
    second_levels: tuple[float, ...] = (0.0,)
    third_levels: tuple[float, ...] = (0.0,)
    repeats: int = 1
    unload: bool = False
    read_interval_s: float = 30.0
    noise_V: float = 1e-4
    scatter: float = 0.0
    z_noise_ft: float = 1e-5
    theta_noise_rad: float = 1e-5
    operator: str = "sim"
    notes: str = ""
    #: ``calibration`` (fitted) or ``check`` (a check-load session: predicted, never fitted)
    purpose: str = "calibration"
    #: explicit points instead of the grid: rows of (primary, second, third) nominal loads in the units of
    #: ``levels`` (a planned design, :mod:`stingcal.plan`), each with its ``directions`` entry (default ``load``)
    loads: tuple[tuple[float, float, float], ...] = ()
    directions: tuple[str, ...] = ()


def _bench_grid(plan: BenchPlan) -> tuple[np.ndarray, list[str]]:
    """Rows of (primary, second, third) nominal loads and their directions."""
    if plan.loads:
        return (np.array(plan.loads, dtype=float).reshape(-1, 3),
                list(plan.directions) if plan.directions else ["load"] * len(plan.loads))
    rows: list[tuple[float, float, float]] = []
    dirs: list[str] = []  # each pass loads from levels[0] to levels[-1], then unloads back
    for _ in range(plan.repeats):
        for s in plan.second_levels:
            for a in plan.third_levels:
                up = list(plan.levels)
                seq = [(v, "load") for v in up]
                if plan.unload:
                    seq += [(v, "unload") for v in reversed(up[:-1])]
                for v, d in seq:
                    rows.append((v, s, a))
                    dirs.append(d)
    return np.array(rows, dtype=float), dirs


def simulate_bench(plan: BenchPlan, rig_id: str, bridges: Bridges, flexure: Flexure, sting: Sting | None,
                   effects: Effects | None = None, rng: np.random.Generator | None = None) -> BenchSession:
    """Simulate one known-load bench session (physics.md section 7).

    The flexure's structural effects (a nonlinear spring, a drifting or daily stiffness, a hysteretic
    loss: :mod:`.structure`) act on the flexure-stiffness session, the sting's compliance drift on the
    sting session, each point at its time (``started_at + time_s``); the flexure-angle session applies
    angles directly and sees none of them.
    """
    eff = effects or Effects()
    rng = rng or np.random.default_rng()
    grid, dirs = _bench_grid(plan)
    n = len(grid)
    loads = grid * (1.0 + plan.scatter * rng.standard_normal(grid.shape)) if plan.scatter else grid.copy()
    t = np.arange(n) * plan.read_interval_s
    cols: dict[str, np.ndarray] = {"point": np.arange(1, n + 1)}
    if plan.read_interval_s:
        cols["time_s"] = t
    unloading = np.array([d == "unload" for d in dirs])
    primary = loads[:, 0]
    centre, half = 0.5 * (primary.max() + primary.min()), max(0.5 * (primary.max() - primary.min()), 1e-300)
    loop = 1.0 - ((primary - centre) / half) ** 2  # 0 at the turning points, 1 at mid-range
    hysteresis = {ch: (h * unloading if eff.hysteresis_shape.get(ch, "offset") == "offset"
                       else 0.5 * h * loop * np.where(unloading, 1.0, -1.0))
                  for ch, h in eff.hysteresis_V.items()}
    for ch, (a, tau) in eff.zero_warmup_V.items():
        hysteresis[ch] = hysteresis.get(ch, 0.0) + a * (1.0 - np.exp(-t / tau))

    def volts(ch: str, clean: np.ndarray, zero: float, extra_sources: dict[str, np.ndarray]) -> np.ndarray:
        v = _finish_channel(ch, clean, t, extra_sources, zero, eff, plan.noise_V, rng, None)
        return v + hysteresis.get(ch, 0.0)

    if plan.kind == "beam":
        M = loads[:, 0]
        cols["applied_moment_ftlb"] = M
        src = {"normal_load_lb": loads[:, 1]}
        cols["beam_V"] = volts("beam_V", M / bridges.K_b, bridges.zero_b, src)
        if loads[:, 1].any():
            cols["normal_load_lb"] = loads[:, 1]
    elif plan.kind == "flexure_angle":
        th = loads[:, 0]
        cols["applied_angle_rad"] = th
        cols["flexure_V"] = volts("flexure_V", th / bridges.K_f, bridges.zero_f, {})
    elif plan.kind == "flexure_stiffness":
        M, N, A = loads[:, 0], loads[:, 1], loads[:, 2]
        if structural_flexure(eff):  # the structure's own effects, at each point's time (structure.py)
            when = [plan.started_at + timedelta(seconds=float(s)) for s in t]
            K0 = np.array([flexure_at(flexure, eff, w).M_theta_f for w in when])
            k_lin = -(K0 + flexure.dM_theta_f_dN * N + flexure.dM_theta_f_dA * A)
            rising = 1.0 if plan.levels[-1] >= plan.levels[0] else -1.0
            loop = static_loop_moment(eff.hysteretic_loss, M, np.where(unloading, -rising, rising))
            th = bench_flexure_angle(M, k_lin, eff.quadratic_stiffness, eff.cubic_stiffness, loop)
        else:
            th = -M / (flexure.M_theta_f + flexure.dM_theta_f_dN * N + flexure.dM_theta_f_dA * A)
        cols.update(applied_moment_ftlb=M, normal_load_lb=N, axial_load_lb=A)
        cols["flexure_V"] = volts("flexure_V", th / bridges.K_f, bridges.zero_f, {"normal_load_lb": N})
    elif plan.kind == "sting":
        if sting is None:
            raise ModelError("a sting bench session needs a flexible sting")
        F, Mp = loads[:, 0], loads[:, 1]
        if eff.sting_compliance_drift_per_h:  # the sting at each point's time (structure.py)
            G = np.stack([sting_at(sting, eff, plan.started_at + timedelta(seconds=float(s))).G for s in t])
            w, th_s = np.einsum("kij,jk->ik", G, np.vstack([F, Mp]))
        else:
            w, th_s = sting.G @ np.vstack([F, Mp])
        cols.update(pivot_force_lb=F, pivot_moment_ftlb=Mp)
        cols["sting_V"] = volts("sting_V", (Mp + sting.d * F) / bridges.K_s, bridges.zero_s, {})
        cols["z_ft"] = -w + rng.normal(0.0, plan.z_noise_ft, n)
        cols["theta_s_rad"] = th_s + rng.normal(0.0, plan.theta_noise_rad, n)
    else:
        raise ModelError(f"unknown bench kind {plan.kind!r}")
    if plan.unload or plan.directions:
        cols["direction"] = np.array(dirs)
    header = BenchHeader(session_id=plan.session_id, rig_id=rig_id, kind=plan.kind, started_at=plan.started_at,
                         operator=plan.operator, notes=plan.notes, purpose=plan.purpose)
    return BenchSession(header=header, points=pd.DataFrame(cols))
