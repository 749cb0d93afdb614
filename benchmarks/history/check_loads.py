"""Check loads on random rigs: do the prediction intervals cover, is a version off detected, how often is a
correct one called wrong?  (issue 22, "Done when", the check-load lines.)

For each of ``--rigs`` random rigs (random true bridge constants, zeros, flexure stiffness and its load
dependence, sting compliance, reading noise, calibration designs), the four bench sessions are simulated
from the truth and calibrated (:func:`stingcal.calibration.calibrate`, the default model), then one check
session of each kind is simulated from the same truth with loads of its own (random levels and
combinations, up to 1.2 times the calibration's range).  Each check session is predicted by the
calibration's regression of its kind (:mod:`stingcal.check_loads`).

1. Coverage: the fraction of check points whose reading is inside its 95 % and 99.7 % prediction
   intervals (target 95 +- 1.5 % and 99.7 +- 0.3 % over >= 2,000 points on >= 100 rigs).
2. False verdicts: the fraction of sessions on the correct calibration called inconsistent or failed
   (target <= 1 %; the whole-session test is at 1 %).
3. Detection: the same sessions against the calibration with one coefficient of the regression (a
   constant: a zero, a sensitivity, the flexure stiffness or its load dependence, the sting's gage
   distance), chosen at random, moved so that the predictions of the session's points are off by ``k``
   of their prediction standard errors (root mean square over the points: a zero moves every point by
   about k of them, a sensitivity the points far from zero most); detected when the session is
   inconsistent or fails (target >= 95 % at k = 5).  The stricter reading, the largest shift over the
   points k standard errors (the others less), is reported beside it.

Usage::

    nice -n 10 python benchmarks/history/check_loads.py --rigs 300 --seed 1
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone

import numpy as np
import scipy.stats

from stingcal.calibration import calibrate
from stingcal.check_loads import CHECK_LOAD, CHECK_RESPONSE, check_model, check_session, full_scale_of
from stingcal.model import Flexure, Sting
from stingcal.regression_terms import TERMS
from stingcal.simulator import BenchPlan, Bridges, simulate_bench

T0 = datetime(2026, 12, 1, 8, 0, tzinfo=timezone.utc)
KS = (3.0, 4.0, 5.0)


def _levels(rng: np.random.Generator, top: float, n: int) -> tuple[float, ...]:
    """``n`` levels spread over [-top, top], each jittered (a design of its own)."""
    base = np.linspace(-top, top, n)
    return tuple(float(v) for v in base + rng.uniform(-0.2, 0.2, n) * top / n)


#: calibration designs: (levels, repeats) of the beam and flexure-angle sessions, levels x normal loads x
#: axial loads of the stiffness session, pivot forces x 3 moments of the sting session (upper bounds exclusive)
DESIGNS = {"lab": {"levels": (7, 12), "repeats": (2, 4), "stiffness": (5, 8), "normal": (3, 4), "axial": (2, 3),
                   "sting": (5, 8)},
           "small": {"levels": (5, 8), "repeats": (1, 2), "stiffness": (4, 6), "normal": (2, 3), "axial": (2, 3),
                     "sting": (4, 6)}}


def random_rig(rng: np.random.Generator, design: str = "lab"
               ) -> tuple[Bridges, Flexure, Sting, list[BenchPlan], list[BenchPlan]]:
    """True constants, a calibration design (:data:`DESIGNS`) and a check design of one random rig."""
    d = {k: (lambda lo_hi: lambda: int(rng.integers(*lo_hi)))(v) for k, v in DESIGNS[design].items()}
    br = Bridges(K_b=rng.uniform(0.8, 1.6), K_f=rng.uniform(0.004, 0.010), K_s=rng.uniform(5.0, 12.0),
                 zero_b=rng.normal(0, 0.02), zero_f=rng.normal(0, 0.02), zero_s=rng.normal(0, 0.02))
    fl = Flexure(rng.uniform(-1200.0, -700.0), dM_theta_f_dN=rng.uniform(-0.3, 0.0), dM_theta_f_dA=rng.uniform(0.0, 0.1))
    EI = 29e6 * 144 * math.pi * (rng.uniform(1.2, 1.8) / 12) ** 4 / 64
    st = Sting.cantilever(rng.uniform(2.0, 3.0), EI, m_t=0.3, J_t=0.01, d=rng.uniform(0.3, 0.7))
    noise = rng.uniform(1e-4, 4e-4)
    Mb, th, Mf, Fp, Mp = rng.uniform(3, 8), rng.uniform(0.02, 0.05), rng.uniform(10, 30), rng.uniform(40, 80), \
        rng.uniform(20, 40)
    Nmax, Amax = rng.uniform(50, 150), rng.uniform(20, 60)
    cal = [
        BenchPlan("beam", "B-1", T0, levels=_levels(rng, Mb, d["levels"]()), repeats=d["repeats"](), noise_V=noise),
        BenchPlan("flexure_angle", "B-2", T0, levels=_levels(rng, th, d["levels"]()), repeats=d["repeats"](),
                  noise_V=noise),
        BenchPlan("flexure_stiffness", "B-3", T0, levels=_levels(rng, Mf, d["stiffness"]()),
                  second_levels=tuple(np.linspace(0, Nmax, d["normal"]())),
                  third_levels=tuple(np.linspace(0, Amax, d["axial"]())), noise_V=noise),
        BenchPlan("sting", "B-4", T0, levels=_levels(rng, Fp, d["sting"]()),
                  second_levels=_levels(rng, Mp, 3), noise_V=noise, z_noise_ft=2e-5, theta_noise_rad=2e-5),
    ]

    def within(top: float, n: int) -> tuple[float, ...]:
        return tuple(float(v) for v in rng.uniform(-1.2 * top, 1.2 * top, n))

    chk = [
        BenchPlan("beam", "C-1", T0, levels=within(Mb, int(rng.integers(4, 11))), noise_V=noise, purpose="check"),
        BenchPlan("flexure_angle", "C-2", T0, levels=within(th, int(rng.integers(4, 11))), noise_V=noise,
                  purpose="check"),
        BenchPlan("flexure_stiffness", "C-3", T0, levels=within(Mf, int(rng.integers(2, 5))),
                  second_levels=tuple(rng.uniform(0, 1.2 * Nmax, 2)), third_levels=(float(rng.uniform(0, 1.2 * Amax)),),
                  noise_V=noise, purpose="check"),
        BenchPlan("sting", "C-4", T0, levels=within(Fp, int(rng.integers(2, 5))), second_levels=within(Mp, 2),
                  noise_V=noise, purpose="check"),
    ]
    return br, fl, st, cal, chk


@dataclass
class Tally:
    points: int = 0
    in95: int = 0
    in997: int = 0
    sessions: int = 0
    false: int = 0
    detected: dict[float, int] = field(default_factory=lambda: {k: 0 for k in KS})
    detected_worst: dict[float, int] = field(default_factory=lambda: {k: 0 for k in KS})


def run(n_rigs: int, seed: int, design: str = "lab") -> dict[str, Tally]:
    rng = np.random.default_rng(seed)
    tallies: dict[str, Tally] = {k: Tally() for k in CHECK_LOAD}
    for _ in range(n_rigs):
        br, fl, st, cal_plans, chk_plans = random_rig(rng, design)
        cal = [simulate_bench(p, "R", br, fl, st, rng=rng) for p in cal_plans]
        cs = calibrate(cal)
        for plan in chk_plans:
            kind = plan.kind
            fit = next(f for f in cs.fits[kind] if f.response == CHECK_RESPONSE[kind])
            fs = full_scale_of(CHECK_LOAD[kind], None, [s.points for s in cal if s.header.kind == kind])
            model = check_model(fit, fs)
            pts = simulate_bench(plan, "R", br, fl, st, rng=rng).points
            res = check_session(model, pts, plan.session_id)
            t = tallies[kind]
            t.sessions += 1
            t.false += res.verdict != "pass"
            for p in res.points:
                t.points += 1
                t.in95 += p.pi95[0] <= p.reading <= p.pi95[1]
                t.in997 += p.pi997[0] <= p.reading <= p.pi997[1]
            # one constant off: a coefficient chosen at random, moved by k prediction stderrs (RMS over the
            # points; and, the stricter reading, at the point it moves most)
            j = int(rng.integers(len(model.terms)))
            ratio = np.abs(TERMS[model.terms[j]].build(pts)) / np.array([p.stderr for p in res.points])
            sign = rng.choice([-1.0, 1.0])
            for k in KS:
                for unit, hits in ((1.0 / np.sqrt(np.mean(ratio ** 2)), t.detected),
                                   (1.0 / np.max(ratio), t.detected_worst)):
                    off = check_session(model.with_coefficient(model.terms[j], sign * k * unit), pts, plan.session_id)
                    hits[k] += off.verdict in ("inconsistent", "fail")
    return tallies


def _ci(hits: int, n: int) -> str:
    """A 95 % Clopper-Pearson interval of a proportion, in %."""
    lo = scipy.stats.beta.ppf(0.025, hits, n - hits + 1) if hits else 0.0
    hi = scipy.stats.beta.ppf(0.975, hits + 1, n - hits) if hits < n else 1.0
    return f"[{100 * lo:.2f}, {100 * hi:.2f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rigs", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--design", choices=sorted(DESIGNS), default="lab",
                    help="calibration designs: lab (14-33 beam points...) or small (5-7: residual dof 3-5)")
    a = ap.parse_args()
    t0 = time.perf_counter()
    tallies = run(a.rigs, a.seed, a.design)
    total = Tally()
    for t in tallies.values():
        total.points += t.points
        total.in95 += t.in95
        total.in997 += t.in997
        total.sessions += t.sessions
        total.false += t.false
        for k in KS:
            total.detected[k] += t.detected[k]
            total.detected_worst[k] += t.detected_worst[k]
    print(f"{a.rigs} random rigs ({a.design} calibration designs), seed {a.seed}: {total.points} check points in {total.sessions} check sessions "
          f"({time.perf_counter() - t0:.0f} s)")
    head = ("kind", "points", "95 % PI coverage [%]", "99.7 % PI coverage [%]", "sessions",
            "false verdicts [%]") + tuple(f"detected at {k:g} se [%]" for k in KS) + tuple(
            f"worst point at {k:g} se [%]" for k in KS)
    print(" | ".join(head))
    for name, t in [*tallies.items(), ("all", total)]:
        row = (name, str(t.points), f"{100 * t.in95 / t.points:.2f} {_ci(t.in95, t.points)}",
               f"{100 * t.in997 / t.points:.2f} {_ci(t.in997, t.points)}", str(t.sessions),
               f"{100 * t.false / t.sessions:.2f} {_ci(t.false, t.sessions)}") + tuple(
            f"{100 * t.detected[k] / t.sessions:.1f}" for k in KS) + tuple(
            f"{100 * t.detected_worst[k] / t.sessions:.1f}" for k in KS)
        print(" | ".join(row))
    ok = (abs(100 * total.in95 / total.points - 95) <= 1.5 and abs(100 * total.in997 / total.points - 99.7) <= 0.3
          and total.false <= 0.01 * total.sessions and total.detected[5.0] >= 0.95 * total.sessions
          and a.rigs >= 100 and total.points >= 2000)
    print("targets (95 +- 1.5 %, 99.7 +- 0.3 %, false <= 1 %, detected at 5 se >= 95 %, >= 100 rigs, "
          f">= 2000 points): {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
