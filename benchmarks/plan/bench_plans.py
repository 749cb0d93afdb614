"""Bench plans on random rigs: is the predicted standard error what doing the plan gives, and does it beat
spreading the same points evenly?

For each of ``--rigs`` random rigs (bridge constants, flexure stiffness and its load dependence, a sting
compliance, bench sessions of random size, range and balance, noise levels: all drawn from ``--seed``):

1. the rig's bench sessions are simulated and calibrated (``stingcal.calibration.calibrate``);
2. a target constant is drawn and ``stingcal.plan.bench.plan_bench`` plans ``4..10`` points (criterion A);
3. the plan is done ``--repeats`` times with fresh noise on the **true** rig with its **true** noise, and on
   the rig's current **estimates** with the fits' residual noise (what ``plan bench --simulate`` does); each
   is refitted, and the target's scatter is the realised standard error;
4. the same number of points per kind spread evenly over the same ranges gives the comparison variance.

Printed: the fraction of rigs whose realised standard error is within +-20 % of the prediction (both ways of
simulating, and binned by the residual degrees of freedom of the target's regression: the prediction uses the
fit's own residual variance, whose relative error is about ``1/sqrt(2 dof)``), and the median over rigs of
``(var_before - var_planned) / (var_before - var_uniform)`` (the planned points' variance cut over the even
points'; >= 1.25 means a 25 % larger cut).  Deterministic for a given seed.

    nice -n 10 python benchmarks/plan/bench_plans.py --rigs 60 --repeats 200 --seed 1
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from datetime import datetime, timedelta, timezone

import numpy as np

from stingcal.calibration import calibrate
from stingcal.model import Flexure, Sting
from stingcal.plan.bench import plan_bench, points_by_kind, simulate_plan, uniform_variance
from stingcal.plan.target import constant_target
from stingcal.simulator.bench import BenchPlan, simulate_bench
from stingcal.simulator.records import Bridges

TARGETS = ["K_b", "zero_b", "K_f", "M_theta_f", "dM_theta_f_dN", "dM_theta_f_dA", "K_s", "d", "dz_dF",
           "dtheta_s_dM"]
T0 = datetime(2026, 12, 1, 8, 0, tzinfo=timezone.utc)


def _levels(rng: np.random.Generator, fs: float, n: int) -> tuple[float, ...]:
    """A session's load levels as laboratories take them: a random part of the range, sometimes one-sided."""
    lo = -fs * rng.uniform(0.2, 1.0) if rng.random() < 0.7 else 0.0
    hi = fs * rng.uniform(0.3, 1.0)
    return tuple(np.round(np.linspace(lo, hi, n), 6))


def random_rig(rng: np.random.Generator, size: int = 1) -> tuple[Bridges, Flexure, Sting, dict, list]:
    """A rig's truth, its noise and its bench sessions (``size`` times the passes through the loads)."""
    bridges = Bridges(K_b=rng.uniform(0.6, 2.0), K_f=rng.uniform(0.004, 0.012), K_s=rng.uniform(4.0, 12.0),
                      zero_b=rng.normal(0, 0.02), zero_f=rng.normal(0, 0.02), zero_s=rng.normal(0, 0.02))
    flex = Flexure(M_theta_f=-rng.uniform(500.0, 1500.0), dM_theta_f_dN=rng.normal(0, 0.3),
                   dM_theta_f_dA=rng.normal(0, 0.3))
    c11, c22 = rng.uniform(1e-4, 4e-4), rng.uniform(5e-5, 2e-4)
    c12 = rng.uniform(-0.5, 0.5) * math.sqrt(c11 * c22)
    sting = Sting(G=np.array([[c11, c12], [c12, c22]]), m_t=0.3, J_t=0.01, d=rng.uniform(0.3, 0.7))
    noise = {"beam": {"noise_V": 10 ** rng.uniform(-3.5, -2.5)}, "flexure_angle": {"noise_V": 10 ** rng.uniform(-3.5, -2.5)},
             "flexure_stiffness": {"noise_V": 10 ** rng.uniform(-3.5, -2.5)},
             "sting": {"noise_V": 10 ** rng.uniform(-3.5, -2.5), "z_noise_ft": 10 ** rng.uniform(-5.5, -4.5),
                       "theta_noise_rad": 10 ** rng.uniform(-5.5, -4.5)}}
    fs_M, fs_th, fs_F, fs_Mp = rng.uniform(4, 10), rng.uniform(0.02, 0.05), rng.uniform(40, 80), rng.uniform(20, 40)
    plans = [
        BenchPlan("beam", "B-1", T0, _levels(rng, fs_M, int(rng.integers(4, 9))), repeats=size * int(rng.integers(1, 4)),
                  unload=True, **noise["beam"]),
        BenchPlan("flexure_angle", "B-2", T0 + timedelta(hours=1), _levels(rng, fs_th, int(rng.integers(4, 9))),
                  repeats=size * int(rng.integers(1, 4)), unload=True, **noise["flexure_angle"]),
        BenchPlan("flexure_stiffness", "B-3", T0 + timedelta(hours=2), _levels(rng, 3 * fs_M, int(rng.integers(3, 7))),
                  second_levels=tuple(np.linspace(0.0, rng.uniform(50, 150), int(rng.integers(2, 4)))),
                  third_levels=(0.0, float(rng.uniform(10, 40))), repeats=size, **noise["flexure_stiffness"]),
        BenchPlan("sting", "B-4", T0 + timedelta(hours=3), _levels(rng, fs_F, int(rng.integers(3, 7))),
                  second_levels=tuple(np.round(np.linspace(-fs_Mp * rng.uniform(0.3, 1), fs_Mp, int(rng.integers(2, 5))), 6)),
                  repeats=size, **noise["sting"]),
    ]
    sessions = [simulate_bench(p, "RND", bridges, flex, sting if p.kind == "sting" else None, rng=rng) for p in plans]
    return bridges, flex, sting, noise, sessions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--size", type=int, default=1, help="passes through each session's loads (x1: 5-40 residual dof)")
    a = ap.parse_args()
    rows = []
    t_start = time.perf_counter()
    plan_times = []
    for i in range(a.rigs):
        rng = np.random.default_rng([a.seed, i])
        bridges, flex, sting, noise, sessions = random_rig(rng, a.size)
        cs = calibrate(sessions)
        name = TARGETS[int(rng.integers(len(TARGETS)))]
        n = int(rng.integers(4, 11))
        tg = constant_target(cs, name)
        t = time.perf_counter()
        plan = plan_bench(cs, sessions, tg, n)
        plan_times.append(time.perf_counter() - t)
        pts = points_by_kind(plan.points)
        true_sim = simulate_plan(cs, sessions, tg, pts, a.repeats, seed=a.seed * 1000 + i,
                                 truth=(bridges, flex, sting), noise=noise)
        est_sim = simulate_plan(cs, sessions, tg, pts, a.repeats, seed=a.seed * 1000 + i + 500)
        v0, v1 = plan.stderr_bench_before**2, plan.stderr_bench_after**2
        vu = uniform_variance(cs, sessions, tg, plan)
        kind = plan.points[0]["kind"]
        dof = min(f.dof for f in cs.fits[kind])
        rows.append({"rig": i, "target": name, "n": n, "kinds": sorted(pts), "dof": dof,
                     "pred": plan.stderr_after_predicted, "true": true_sim["stderr_after_realised"],
                     "est": est_sim["stderr_after_realised"], "u": plan.predicted_rel_uncertainty,
                     "u_sim": true_sim["realised_rel_uncertainty"], "gain": (v0 - v1) / (v0 - vu) if v0 > vu else math.inf})
        r = rows[-1]
        print(f"rig {i:3d} {name:14s} n={n:2d} {','.join(r['kinds']):28s} dof={dof:3d}  realised/predicted: "
              f"true {r['true'] / r['pred']:.3f}, estimates {r['est'] / r['pred']:.3f}; cut over even {r['gain']:.2f}",
              flush=True)
    within = lambda key, rs: sum(abs(r[key] / r["pred"] - 1) <= 0.2 for r in rs)  # noqa: E731
    print()
    print(f"session size x{a.size}; rigs: {len(rows)}, repeats per simulation: {a.repeats} (scatter's own relative uncertainty "
          f"{1 / math.sqrt(2 * (a.repeats - 1)):.1%}), seed {a.seed}, {time.perf_counter() - t_start:.0f} s in all, "
          f"planning {statistics.median(plan_times) * 1e3:.0f} ms a plan (median)")
    print(f"realised within +-20 % of predicted, simulated on the true rig:      {within('true', rows)}/{len(rows)}"
          f" = {within('true', rows) / len(rows):.0%}")
    print(f"realised within +-20 % of predicted, simulated on the estimates:     {within('est', rows)}/{len(rows)}"
          f" = {within('est', rows) / len(rows):.0%}")
    for lo, hi in ((0, 15), (15, 30), (30, 60), (60, 10**9)):
        rs = [r for r in rows if lo <= r["dof"] < hi]
        if rs:
            print(f"  residual dof {lo}-{hi if hi < 10**9 else 'more'}: true rig {within('true', rs)}/{len(rs)}, "
                  f"estimates {within('est', rs)}/{len(rs)}; median |true/pred - 1| "
                  f"{statistics.median(abs(r['true'] / r['pred'] - 1) for r in rs):.1%}")
    cov = sum(abs(r["true"] / r["pred"] - 1) <= 2 * math.hypot(r["u"], r["u_sim"]) for r in rows)
    print(f"realised on the true rig within 2 stated uncertainties of the prediction (the plan's "
          f"predicted_rel_uncertainty and the repeats'): {cov}/{len(rows)} = {cov / len(rows):.0%}")
    gains = [r["gain"] for r in rows]
    print(f"planned variance cut / even points' cut: median {statistics.median(gains):.2f} "
          f"(quartiles {np.percentile(gains, 25):.2f}, {np.percentile(gains, 75):.2f}); >= 1.25 in "
          f"{sum(g >= 1.25 for g in gains)}/{len(gains)}")


if __name__ == "__main__":
    main()
