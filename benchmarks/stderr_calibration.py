"""Are the reduction's standard errors right?  Noise-only repeats against the simulator's truth.

For each technique, ``--n`` records of the reduction benchmark's rig (``bench_reduction.rig``) are
simulated with fresh noise and exact constants, reduced, and the z-scores ``(value - truth) / stderr``
of ``D`` and ``M_alpha`` collected.  Their standard deviation is 1 when the stated uncertainty is
right; with ``n`` repeats it scatters by about ``1 / sqrt(2 (n - 1))``, which the output prints
beside it.  (The calibration-uncertainty side is tested by
``tests/test_reduction.py::test_95_percent_intervals_cover_truth``.)

    python benchmarks/stderr_calibration.py --n 300 --seeds 3
    python benchmarks/stderr_calibration.py --n 300 --seeds 3 --free-span 0.182 1.997
"""

from __future__ import annotations

import argparse
import math
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_reduction import BR, rig  # noqa: E402

from stingcal.demod import demod_forced, demod_free  # noqa: E402
from stingcal.formats import RunHeader  # noqa: E402
from stingcal.reduction import reduce_demod  # noqa: E402
from stingcal.simulator import simulate_record  # noqa: E402


def z_scores(technique: str, n: int, seed: int, noise_V: float, seconds: float,
             span: tuple[float, float] | None = None) -> dict[str, np.ndarray]:
    dyn, c, ctx = rig()
    rng = np.random.default_rng(seed)
    t0 = datetime(2026, 12, 14, tzinfo=timezone.utc)
    z: dict[str, list[float]] = {"D": [], "M_alpha": []}
    truth = {"D": dyn.aero.D, "M_alpha": dyn.aero.M_alpha}
    for i in range(n):
        h = RunHeader(f"R-{i}", "VKF-1B", technique, "wind", t0, 1000.0)
        rec, _ = simulate_record(dyn, BR, h, duration_s=seconds, omega=2 * math.pi * 9.0, steady=True,
                                 noise_V=noise_V, rng=rng,
                                 amplitude_rad=math.radians(1.0 if technique == "forced" else 2.0))
        if technique == "forced":
            dm = demod_forced(rec.t_s, rec.channels)
        else:
            dm = demod_free(rec.t_s, rec.channels, span=span)
        red = reduce_demod(dm, c, ctx, sting="measured")
        for k in z:
            z[k].append((red.values[k] - truth[k]) / red.stderr[k])
    return {k: np.array(v) for k, v in z.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=300, help="records per technique and seed")
    ap.add_argument("--seeds", type=int, default=3, help="independent seeds (1, 2, ...)")
    ap.add_argument("--noise", type=float, default=5e-3, help="bridge noise [V]")
    ap.add_argument("--seconds", type=float, default=2.0, help="record length [s]")
    ap.add_argument("--free-span", type=float, nargs=2, metavar=("T0", "T1"), default=None,
                    help="hold the free records' fitted span fixed [s] instead of letting each choose it")
    args = ap.parse_args()
    print(f"noise-only repeats: {args.n} records x {args.seeds} seeds per technique, {args.seconds} s at "
          f"1000 Hz, noise {args.noise} V; sd of z is 1 for right standard errors")
    for tech in ("forced", "free"):
        pooled: dict[str, list[np.ndarray]] = {"D": [], "M_alpha": []}
        for seed in range(1, args.seeds + 1):
            z = z_scores(tech, args.n, seed, args.noise, args.seconds, tuple(args.free_span) if args.free_span else None)
            for k, v in z.items():
                pooled[k].append(v)
            print(f"  {tech:6s} seed {seed}: " + ", ".join(
                f"{k} z sd {v.std(ddof=1):.3f} (mean {v.mean():+.3f})" for k, v in z.items()))
        for k, vs in pooled.items():
            v = np.concatenate(vs)
            print(f"  {tech:6s} pooled {k}: z sd {v.std(ddof=1):.3f} +- {1 / math.sqrt(2 * (len(v) - 1)):.3f}"
                  f" over {len(v)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
