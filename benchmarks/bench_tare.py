"""The tare fit's per-record solves: Gauss-Newton (now) against Levenberg-Marquardt (before), on the same data.

    python benchmarks/bench_tare.py [--cases 6] [--seed 5]

The tare's homogeneity test (one ``I_y`` for every record) solves each record for its own ``I_y`` once,
then again with each shared constant nudged by +-1e-6 of itself (2 x ~15 nudges x the records): a few
hundred 1- or 2-unknown solves per fit.  ``stingcal.tare.fit._record_solve`` does them by Gauss-Newton steps
from the record's own solution; the baseline is what the fit did before, ``scipy.optimize.least_squares``
(method ``lm``, forward-difference Jacobian), patched in for the same calls.  Measured in one run, on
simulated campaigns (clean, and with a sting damping the default tare leaves out, so that the records'
residuals are large): CPU time of ``tare_campaign`` (best of 3) both ways, and the one-I_y chi2 both ways.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import scipy.optimize

import stingcal.tare.fit as tare_fit
from stingcal.calibration import calibrate
from stingcal.concealed import case_spec
from stingcal.formats import load_campaign
from stingcal.simulator import simulate_campaign, spec_from_dict
from stingcal.tare.campaign import tare_campaign

NOW = tare_fit._record_solve


def lm_solve(fun, z0):
    """The baseline: the per-record solve as the fit made it before (Levenberg-Marquardt)."""
    f = scipy.optimize.least_squares(fun, z0, method="lm", xtol=1e-14, ftol=1e-14)
    return f.x, f.jac


def timed(camp, cs, solver) -> tuple[float, float]:
    tare_fit._record_solve = solver
    try:
        best, chi2 = float("inf"), 0.0
        for _ in range(3):
            t = time.process_time()
            tf = tare_campaign(camp, cs)
            best = min(best, time.process_time() - t)
            chi2 = tf.chi2
        return best, chi2
    finally:
        tare_fit._record_solve = NOW


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=6)
    ap.add_argument("--seed", type=int, default=5)
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="stingcal-bench-tare-"))
    ratios = []
    try:
        for k in range(a.cases):
            eff, size = (None, 0.0) if k % 2 == 0 else ("sting_damping", 3e-4)
            folder = work / f"case-{k}"
            spec = spec_from_dict(case_spec(eff, size, a.seed + k))
            simulate_campaign(spec, folder, seed=a.seed + k)
            camp = load_campaign(folder)
            cs = calibrate(camp.bench)
            t_lm, chi_lm = timed(camp, cs, lm_solve)
            t_gn, chi_gn = timed(camp, cs, NOW)
            ratios.append(t_lm / t_gn)
            print(f"case {k} ({eff or 'clean'}): tare fit CPU {t_lm:.2f} s (LM) / {t_gn:.2f} s (GN) = "
                  f"{t_lm / t_gn:.2f}x; one-I_y chi2 {chi_lm:.6g} (LM) {chi_gn:.6g} (GN), "
                  f"relative difference {chi_gn / chi_lm - 1:+.1e}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"median speed-up of the whole tare fit: {statistics.median(ratios):.2f}x over {len(ratios)} campaigns")


if __name__ == "__main__":
    main()
