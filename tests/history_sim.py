"""Simulated calibration histories: bench sessions from true constants that step, drift or stay, fitted
with :func:`stingcal.calibration.calibrate` (the standard errors are the fits' own).  Shared by
``tests/test_history.py`` and ``benchmarks/history/drift.py``."""

from __future__ import annotations

import math
from dataclasses import replace
from datetime import datetime, timedelta, timezone

import numpy as np

from stingcal.calibration import calibrate
from stingcal.model import Flexure, Sting
from stingcal.simulator import BenchPlan, Bridges, simulate_bench

T0 = datetime(2026, 1, 5, 8, 0, tzinfo=timezone.utc)
BR = Bridges(K_b=1.2, K_f=0.007, K_s=8.0, zero_b=0.012, zero_f=-0.008, zero_s=0.02)
FL = Flexure(-938.0, dM_theta_f_dN=-0.2, dM_theta_f_dA=0.05)
EI = 29e6 * 144 * math.pi * (1.5 / 12) ** 4 / 64
ST = Sting.cantilever(2.4, EI, m_t=0.30, J_t=0.010, beta=0.0, d=0.5)


def plans(i: int, when: datetime) -> list[BenchPlan]:
    """Calibration ``i``'s four bench sessions (distinct ids), taken at ``when``."""
    return [
        BenchPlan("beam", f"B-{i:02d}1", when, levels=(-5, -3, -1, 0, 1, 3, 5), repeats=4, noise_V=2e-4),
        BenchPlan("flexure_angle", f"B-{i:02d}2", when, levels=(-0.035, -0.02, -0.01, 0, 0.01, 0.02, 0.035),
                  repeats=4, noise_V=2e-4),
        BenchPlan("flexure_stiffness", f"B-{i:02d}3", when, levels=(-20, -10, 0, 10, 20), second_levels=(0, 50, 100),
                  third_levels=(0, 40), repeats=2, noise_V=2e-4),
        BenchPlan("sting", f"B-{i:02d}4", when, levels=(-60, -30, 0, 30, 60), second_levels=(-30, 0, 30),
                  repeats=2, noise_V=2e-4, z_noise_ft=2e-5, theta_noise_rad=2e-5),
    ]


def truth(i: int, name: str, shift, br: Bridges = BR, fl: Flexure = FL) -> tuple[Bridges, Flexure]:
    """The bridges and flexure of calibration ``i`` when constant ``name`` (``K_b`` or ``M_theta_f``) is
    offset by ``shift(i)`` [its unit]."""
    if name == "K_b":
        return replace(br, K_b=br.K_b + shift(i)), fl
    return br, replace(fl, M_theta_f=fl.M_theta_f + shift(i))


def calibration_history(n: int, rng: np.random.Generator, name: str = "K_b", shift=lambda i: 0.0,
                        days: float = 30.0, rig: str = "VKF-1B", t0: datetime = T0,
                        base: tuple[Bridges, Flexure, Sting] = (BR, FL, ST),
                        kinds: tuple[str, ...] | None = None) -> tuple[list[dict], list[list]]:
    """``n`` calibrations ``days`` apart from ``t0`` (jittered by up to a quarter), each fitted from its own
    four sessions, as the versions :func:`stingcal.history.series` reads; also the sessions of each.
    ``base``: the true bridges, flexure and sting the shift is added to; ``kinds``: only these session
    kinds (default: all four)."""
    versions, sessions = [], []
    for i in range(n):
        when = t0 + timedelta(days=days * i + float(rng.uniform(-0.25, 0.25)) * days)
        br, fl = truth(i, name, shift, base[0], base[1])
        ss = [simulate_bench(p, rig, br, fl, base[2], None, rng) for p in plans(i + 1, when)
              if kinds is None or p.kind in kinds]
        d = calibrate(ss).to_dict()
        values = {k: {kk: e[kk] for kk in ("value", "stderr", "unit", "dof")} for k, e in d["constants"].items()}
        versions.append({"version": f"CAL-{i + 1:04d}", "kind": "CAL", "effective_from": when, "state": "approved",
                         "sources": [s.header.session_id for s in ss], "values": values})
        sessions.append(ss)
    return versions, sessions
