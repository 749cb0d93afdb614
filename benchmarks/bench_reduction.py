"""Benchmark of the reduction (issue 3), all measured in one run on the same simulated records.

    python benchmarks/bench_reduction.py [--n 100] [--seconds 30] [--fs 2000]

1. speed of the whole reduction per record against a baseline written as a user would
   (scipy ``curve_fit``: 4-parameter sine per channel for forced records, damped sine
   per channel for free records; the same algebra after it);
2. throughput in samples/s as a fraction of one numpy ``sum`` pass over the same arrays;
3. end to end per record (read the facility CSV + reduce), split into parse and reduce;
4. scatter of the damping estimate over noisy repeats against the Cramer-Rao bound for
   a sinusoid in white noise (per-channel phasor variance 2 sigma^2 / N, propagated
   through the same reduction Jacobian).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from scipy.optimize import curve_fit

from stingcal.demod import ForcedDemod, FreeDemod, demod_forced, demod_free
from stingcal.formats import Flow, RunHeader, read_run, write_run
from stingcal.model import Aero, Body, Flexure, RigDynamics, Sting
from stingcal.reduction import Constants, RunContext, reduce_demod
from stingcal.simulator import Bridges, simulate_record

T0 = datetime(2026, 12, 3, tzinfo=timezone.utc)
BR = Bridges(K_b=1.2, K_f=0.007, K_s=8.0)
NOISE = 2e-3


def rig() -> tuple[RigDynamics, Constants, RunContext]:
    EI = 29e6 * 144 * math.pi * (1.5 / 12) ** 4 / 64
    st = Sting.cantilever(2.4, EI, m_t=0.3, J_t=0.01, beta=1.5e-4, d=0.5)
    aero = Aero.from_coefficients(-0.62, -8.4, 410.0, 1960.0, 0.974, 0.866, F_N_alpha=640.0, alpha_m=0.035)
    dyn = RigDynamics(Body(938 / 53.92**2, 0.6, 0.233 / 0.6), Flexure(-938.0, -0.04), st, aero=aero)
    c = Constants(K_b=BR.K_b, K_f=BR.K_f, K_s=BR.K_s, M_theta_f=-938.0, I_y=dyn.body.I_y, M_thetadot_f=-0.04,
                  d=st.d, dz_dF=st.dz_dF, dz_dM=st.dz_dM, dtheta_s_dF=st.dtheta_s_dF, dtheta_s_dM=st.dtheta_s_dM,
                  J_t=st.J_t, m_t=st.m_t, sting_beta=st.beta)
    ctx = RunContext(m=0.6, x_cg=0.233 / 0.6, V=1960.0, alpha_m=0.035, q=410.0, area=0.974, length=0.866,
                     F_N_alpha=640.0)
    return dyn, c, ctx


def baseline_forced(t, channels):
    """What a user writes: curve_fit a*sin(w t + p) + c per channel, p0 from the FFT peak."""
    y = channels["flexure_V"]
    f = np.fft.rfftfreq(len(t), t[1] - t[0])
    w0 = 2 * np.pi * f[np.argmax(np.abs(np.fft.rfft(y - y.mean())))]
    model = lambda tt, a, w, p, c: a * np.sin(w * tt + p) + c  # noqa: E731
    phasors, cov = {}, {}
    w_fit = w0
    for name, v in channels.items():
        popt, pcov = curve_fit(model, t, v, p0=[np.std(v) * 1.414, w_fit, 0.0, v.mean()])
        a, w, p, _ = popt
        if name == "flexure_V":
            w_fit = w
        # a sin(w t + p) = Re(a e^{i(p - pi/2)} e^{i w t})
        phasors[name] = a * np.exp(1j * (p - np.pi / 2))
        cov[name] = np.eye(2) * pcov[0, 0]
    return ForcedDemod(omega=w_fit, omega_se=0.0, phasors=phasors, phasor_cov=cov, noise_V={}, t_start=0.0,
                       n_samples=len(t))


def baseline_free(t, channels):
    """curve_fit a e^{l t} cos(w t + p) + c per channel."""
    y = channels["flexure_V"]
    f = np.fft.rfftfreq(len(t), t[1] - t[0])
    w0 = 2 * np.pi * f[np.argmax(np.abs(np.fft.rfft(y - y.mean())))]
    model = lambda tt, a, l, w, p, c: a * np.exp(l * tt) * np.cos(w * tt + p) + c  # noqa: E731
    phasors, cov = {}, {}
    lam, w_fit = -0.5, w0
    for name, v in channels.items():
        popt, pcov = curve_fit(model, t, v, p0=[np.max(np.abs(v)), lam, w_fit, 0.0, 0.0], maxfev=20000)
        a, l, w, p, _ = popt
        if name == "flexure_V":
            lam, w_fit = l, w
        phasors[name] = a * np.exp(1j * p)
        cov[name] = np.eye(2) * pcov[0, 0]
    return FreeDemod(lam=lam, omega_d=w_fit, cov_s=np.zeros((2, 2)), phasors=phasors, phasor_cov=cov, noise_V={},
                     sting_mode=None, sting_mode_status="not fitted (baseline)", n_samples=len(t))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100, help="records of each technique")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--fs", type=float, default=2000.0)
    ap.add_argument("--parse-n", type=int, default=10, help="records written and read back for the end-to-end split")
    ap.add_argument("--crb-n", type=int, default=200, help="noisy repeats for the Cramer-Rao comparison")
    ap.add_argument("--repeats", type=int, default=7, help="timing passes over all records (medians reported)")
    ap.add_argument("--baseline-repeats", type=int, default=3, help="passes that also time the curve_fit baseline")
    args = ap.parse_args()
    dyn, c, ctx = rig()
    rng = np.random.default_rng(1)
    records = []
    for tech in ("forced", "free"):
        for i in range(args.n):
            h = RunHeader(f"R-{tech}-{i}", "VKF-1B", tech, "wind", T0, args.fs,
                          flow=Flow(mach=2.5, q_psf=410.0, velocity_fps=1960.0, alpha_m_rad=0.035))
            rec, _ = simulate_record(dyn, BR, h, duration_s=args.seconds, omega=2 * math.pi * 9.0, steady=True,
                                     noise_V=NOISE, rng=rng, amplitude_rad=math.radians(1.0 if tech == "forced" else 2.0))
            records.append(rec)
    n_samples = sum(len(r.t_s) * (1 + len(r.channels)) for r in records)

    def ours(rec):
        dm = demod_forced(rec.t_s, rec.channels) if rec.header.technique == "forced" else demod_free(rec.t_s, rec.channels)
        return reduce_demod(dm, c, ctx, sting="measured")

    def base(rec):
        dm = (baseline_forced if rec.header.technique == "forced" else baseline_free)(rec.t_s, rec.channels)
        return reduce_demod(dm, c, ctx, sting="measured")

    def timed(fn):
        t_a = time.perf_counter()
        out = [fn(r) for r in records]
        return time.perf_counter() - t_a, out

    def sum_pass():
        for r in records:
            for v in (r.t_s, *r.channels.values()):
                v.sum()

    # This machine's speed wanders by up to 40 % from one pass to the next, so every measure is taken
    # over --repeats passes, stingcal, the baseline and the sum interleaved within each pass (the same
    # conditions for all three), and the median of the per-pass ratios is reported with its range.
    t_ours_l, t_base_l, t_sum_l = [], [], []
    for rep in range(args.repeats):
        t_o, red_ours = timed(ours)
        t_a = time.perf_counter()
        sum_pass()
        t_s = time.perf_counter() - t_a
        t_ours_l.append(t_o)
        t_sum_l.append(t_s)
        if rep < args.baseline_repeats:
            t_b, red_base = timed(base)
            t_base_l.append(t_b)
    t_ours, t_base, t_sum = (float(np.median(v)) for v in (t_ours_l, t_base_l, t_sum_l))
    speed = [b / o for b, o in zip(t_base_l, t_ours_l)]
    thr = [100 * s / o for s, o in zip(t_sum_l, t_ours_l)]
    D_true = dyn.aero.D
    err_ours = np.median([abs(r.values["D"] / D_true - 1) for r in red_ours])
    err_base = np.median([abs(r.values["D"] / D_true - 1) for r in red_base])

    # end to end: write a few records in the facility format, read and reduce them
    with tempfile.TemporaryDirectory() as tmp:
        paths = [write_run(Path(tmp), r) for r in records[: args.parse_n // 2] + records[args.n: args.n + args.parse_n // 2]]
        t_parse = t_red = 0.0
        for p in paths:
            t_a = time.perf_counter()
            rec = read_run(p)
            t_b = time.perf_counter()
            ours(rec)
            t_parse += t_b - t_a
            t_red += time.perf_counter() - t_b

    # Cramer-Rao: forced records, damping scatter against the bound
    D_est = []
    crb = None
    for i in range(args.crb_n):
        h = RunHeader("R-crb", "VKF-1B", "forced", "wind", T0, args.fs)
        rec, _ = simulate_record(dyn, BR, h, duration_s=min(args.seconds, 10.0), omega=2 * math.pi * 9.0, steady=True,
                                 noise_V=NOISE, rng=rng)
        dm = demod_forced(rec.t_s, rec.channels)
        red = reduce_demod(dm, c, ctx, sting="measured")
        D_est.append(red.values["D"])
        if crb is None:
            N = dm.n_samples
            T = rec.t_s[-1] - rec.t_s[0]
            A_f = abs(dm.phasors["flexure_V"])
            ideal = ForcedDemod(omega=dm.omega, omega_se=math.sqrt(24 * NOISE**2 / (A_f**2 * N * T**2)),
                                phasors=dm.phasors, phasor_cov={k: np.eye(2) * 2 * NOISE**2 / N for k in dm.phasors},
                                noise_V={}, t_start=0.0, n_samples=N)
            crb = reduce_demod(ideal, c, ctx, sting="measured").stderr["D"]
    scatter = float(np.std(D_est, ddof=1))

    n_rec = len(records)
    print(f"records: {args.n} forced + {args.n} free, {args.seconds:g} s at {args.fs:g} Hz, 3 channels, noise {NOISE} V")
    print(f"timing passes: {args.repeats} (baseline in the first {len(t_base_l)}); medians, [min, max] over passes")
    print(f"1. whole reduction per record: stingcal {1e3 * t_ours / n_rec:.2f} ms, curve_fit baseline "
          f"{1e3 * t_base / n_rec:.1f} ms -> {np.median(speed):.1f}x faster [{min(speed):.1f}, {max(speed):.1f}] "
          f"(median |D error|: stingcal {100 * err_ours:.3f} %, baseline {100 * err_base:.3f} %)")
    print(f"2. throughput: {n_samples / t_ours / 1e6:.2f} M samples/s; numpy sum pass {n_samples / t_sum / 1e6:.0f} "
          f"M samples/s -> {np.median(thr):.2f} % of the memory-bound limit [{min(thr):.2f}, {max(thr):.2f}]")
    m = len(paths)
    print(f"3. end to end per record ({m} records): parse {1e3 * t_parse / m:.1f} ms, reduce {1e3 * t_red / m:.1f} ms "
          f"({100 * t_parse / (t_parse + t_red):.0f} % parsing)")
    print(f"4. damping scatter over {args.crb_n} repeats: {scatter:.3e} ft-lb-s/rad; Cramer-Rao bound {crb:.3e} "
          f"-> ratio {scatter / crb:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
