"""Does the history's drift detector flag a step at the right version and a drift in time, and stay quiet
on stable histories?  Simulated calibration histories against the simulator's truth.

Each history is 6-12 bench calibrations about 30 days apart, each fitted with
:func:`stingcal.calibration.calibrate` from its own four simulated sessions (so the standard errors are
the fits' own), analysed by :func:`stingcal.history.analyse` over all its constants together:

* ``stable``: the true constants stay; any flag on any of its 11 constants is a false alarm of that history;
* ``step``: ``K_b`` (or ``M_theta_f``) steps by ``--step`` combined standard errors
  (``sqrt(se_k^2 + se_{k-1}^2)``) at a version drawn from the third to the last but one; success: the
  constant is flagged at exactly that version;
* ``drift``: the constant drifts linearly from the first to the last calibration by ``--drift`` standard
  errors in total; success: flagged within two versions of the one at which the drift has reached 4
  standard errors.  Two readings of "standard errors": *combined*, as for the step (the change from the
  first calibration over ``sqrt(se_1^2 + se_k^2)``, i.e. ``sqrt(2) se``), and *single*, one
  calibration's ``se`` (a drift ``sqrt(2)`` times smaller: the stricter reading).  Only the sessions that determine the moving constant are simulated
  (the beam session for ``K_b``; the flexure sessions for ``M_theta_f``), and it is tested at the level
  a report over all 11 constants gives each (1 % / 11): the same test as in the whole report, at half
  the cost; the other constants' false alarms are the ``stable`` histories' business.

    nice -n 10 python benchmarks/history/drift.py --n 200
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
from history_sim import BR, FL, calibration_history  # noqa: E402

from stingcal.history import DRIFT_ALPHA, analyse, detect, series  # noqa: E402

#: the constants of a whole bench calibration (what the stable histories are analysed over)
CONSTANTS = 11
#: the sessions that determine each moving constant
KINDS = {"K_b": ("beam",), "M_theta_f": ("flexure_angle", "flexure_stiffness")}



def typical_se(name: str, rng: np.random.Generator) -> float:
    """The mean standard error of ``name`` over a few stable calibrations [its unit]."""
    v, _ = calibration_history(6, rng, kinds=KINDS[name])
    return float(np.mean([x["values"][name]["stderr"] for x in v]))


def one(kind: str, rng: np.random.Generator, name: str, se: float, size: float) -> tuple[bool, dict]:
    n = int(rng.integers(6, 13))
    info: dict = {"n": n}
    if kind == "stable":
        v, _ = calibration_history(n, rng)
        rep = analyse(v)
        assert len(rep["drift"]) == CONSTANTS, sorted(rep["drift"])
        flagged = [k for k, d in rep["drift"].items() if d["flagged_at"]]
        info["flagged"] = flagged
        return not flagged, info
    if kind == "step":
        k = int(rng.integers(2, n - 1))  # 0-based: at least two versions before it, one after
        delta = size * math.sqrt(2.0) * se
        v, _ = calibration_history(n, rng, name, lambda i: delta if i >= k else 0.0, kinds=KINDS[name])
        d = detect(series(v, [name])[name], DRIFT_ALPHA / CONSTANTS)
        info.update(at=k + 1, flagged_at=d["flagged_at"], kind=d["kind"])
        return d["flagged_at"] == f"CAL-{k + 1:04d}", info
    beta = size * se * (math.sqrt(2.0) if kind == "drift-combined" else 1.0) / (n - 1)
    v, _ = calibration_history(n, rng, name, lambda i: beta * i, kinds=KINDS[name])
    k4 = 1 + 4.0 / (size / (n - 1))  # 1-based version at which the drift has reached 4 se
    d = detect(series(v, [name])[name], DRIFT_ALPHA / CONSTANTS)
    got = int(d["flagged_at"].split("-")[1]) if d["flagged_at"] else None
    info.update(k4=k4, flagged_at=d["flagged_at"], kind=d["kind"])
    return got is not None and abs(got - k4) <= 2.0, info


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=200, help="histories per scenario")
    ap.add_argument("--stable", type=int, default=200, help="stable histories")
    ap.add_argument("--step", type=float, default=4.0, help="step size [combined standard errors]")
    ap.add_argument("--drift", type=float, default=6.0, help="total drift [standard errors of one calibration]")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    t = time.time()
    se = {name: typical_se(name, rng) for name in ("K_b", "M_theta_f")}
    print(f"histories of 6-12 bench calibrations; typical standard errors: K_b {se['K_b']:.3g} ft-lb/V "
          f"(true {BR.K_b}), M_theta_f {se['M_theta_f']:.3g} ft-lb/rad (true {FL.M_theta_f})")
    for kind, size, count in (("step", args.step, args.n), ("drift-combined", args.drift, args.n),
                              ("drift-single", args.drift, args.n), ("stable", 0.0, args.stable)):
        if not count:
            continue
        ok, infos = 0, []
        for i in range(count):
            name = ("K_b", "M_theta_f")[i % 2]
            good, info = one(kind, rng, name, se[name], size)
            ok += good
            infos.append(info)
        if kind == "stable":
            alarms = count - ok
            hi = _upper95(alarms, count)
            print(f"  stable: {alarms}/{count} histories with any false alarm over all 11 constants = "
                  f"{100 * alarms / count:.2f} % (95 % upper bound {100 * hi:.2f} %)")
        else:
            missed = sum(1 for x in infos if not x["flagged_at"])
            shape = kind.split("-")[0]
            as_other = sum(1 for x in infos if x["flagged_at"] and x["kind"] != shape)
            unit = "combined se" if kind != "drift-single" else "se of one calibration"
            what = "at the right version" if shape == "step" else "within two versions of reaching 4"
            print(f"  {shape} of {size:g} {unit}: {ok}/{count} = {100 * ok / count:.1f} % flagged {what}"
                  f" ({missed} not flagged, {as_other} called a {'drift' if shape == 'step' else 'step'})")
    print(f"  ({time.time() - t:.0f} s)")
    return 0


def _upper95(k: int, n: int) -> float:
    """The one-sided 95 % Clopper-Pearson upper bound of a rate from ``k`` of ``n``."""
    # deferred for start-up time: scipy
    import scipy.stats

    return 1.0 if k >= n else float(scipy.stats.beta.ppf(0.95, k + 1, n - k))


if __name__ == "__main__":
    sys.exit(main())
