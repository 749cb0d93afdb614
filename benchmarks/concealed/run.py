"""Blind cases for the missing-physics finder: generate, diagnose, score.

    python benchmarks/concealed/run.py --per-effect 5 --clean 20 --out benchmarks/concealed/results

Each case is a random rig with one concealed effect of random size (log-uniform over the effect's range
in stingcal.concealed.EFFECT_SIZES, from below its detection threshold up) or none.  Its label is written
to labels.json apart from the case folders; `diagnose` sees only the campaign.  Scored:

- hit rate: the top finding is the concealed effect, over cases whose effect is at least 3 times its
  detection threshold (strength >= 3: sqrt(F / F_critical) of adding the true effect to the baseline);
- false alarms: clean cases with any finding (or unexplained mismatch);
- localisation: a hit whose `where` names the right channel or session;
- residual RMS after the accepted model against the noise floor: expected over noise realisations (from
  the same fit on the noise-free case) and this realisation's (see residual_scores).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import scipy.stats

from stingcal.calibration import fit_regression
from stingcal.concealed import EFFECT_SIZES, baseline_for, case_spec, write_case
from stingcal.discrepancy import diagnose_campaign, oracle_strength, records_misfit
from stingcal.formats import load_campaign

CHANNEL_OF = {"channel_delay": "beam_V", "bridge_crosstalk": "sting_V", "bridge_nonlinearity": "beam_V",
              "hysteresis": "beam_V", "zero_drift": "beam_V", "load_dependent_stiffness": "applied_moment_ftlb"}


def one_case(args: tuple) -> dict:
    folder, effect, size, seed = args
    t0 = time.perf_counter()
    write_case(folder, effect, size, seed)
    camp = load_campaign(folder)
    base = baseline_for(effect)
    t1 = time.perf_counter()
    d = diagnose_campaign(camp, base)
    t2 = time.perf_counter()
    strength = oracle_strength(camp, base, effect) if effect else None
    top = d.findings[0] if d.findings else None
    res = residual_scores(folder, d, top, effect, size, seed) if top is not None else {}
    return {"case": Path(folder).name, "effect": effect, "size": size, "seed": seed, "strength": strength,
            "top": top.effect if top else None, "top_where": top.where if top else None,
            "findings": [f.effect for f in d.findings], "unresolved": [f.effect for f in d.unresolved],
            "unexplained": len(d.unexplained), "rms_end": d.residuals.get("rms_end"), **res,
            "diagnose_s": t2 - t1, "simulate_s": t1 - t0}


def residual_scores(folder: str, d, top, effect: str | None, size: float, seed: int) -> dict:
    """The residual after the accepted model against the noise floor, two ways.

    - ``expected_ratio``: what the accepted model leaves of the *signal*, from the same fit on the
      noise-free case (``case_spec(noise_scale=1e-6)``: the same rig and physics) with the noisy
      case's weights, spans and calibration covariance: ``sqrt(1 + RSS_misfit / dof)``, the residual
      RMS over the noise floor that the fit gives on average over noise realisations. 1 when the
      accepted model reproduces the physics; it has no sampling scatter.
    - ``rms_ratio``: this realisation's residual RMS over the simulated noise SD, dof-corrected.
      ``p_perfect`` is the chance that a perfect model passes ``rms_ratio <= 1.1`` with this fit's
      degrees of freedom (chi-square): a 20-dof RMS scatters by about 16 %.
    """
    clean = load_campaign(write_case(str(folder) + "-noise-free", effect, size, seed, noise_scale=1e-6))
    if top.where.get("sessions"):  # a bench finding: the session's model after its last accepted term
        sid, response = top.where["sessions"][0], top.where["channel"]
        last = [f for f in d.findings if f.where.get("sessions") == [sid] and f.where["channel"] == response][-1]
        spec = case_spec(effect, size, seed)
        noise_V = spec["bench"][0]["noise_V"]
        cs = next(s for s in clean.bench if s.header.session_id == sid)
        if response.endswith("_V"):
            sigma = noise_V
        else:  # the flexure bridge's noise seen in the applied moment, through the load-dependent stiffness
            fl, t = spec["truth"]["flexure"], spec["truth"]
            M_eff = (fl["M_theta_f_ftlb_per_rad"] + fl["dM_theta_f_dN_ftlb_per_rad_per_lb"] * cs.points["normal_load_lb"]
                     + fl["dM_theta_f_dA_ftlb_per_rad_per_lb"] * cs.points["axial_load_lb"])
            sigma = float(np.sqrt(np.mean(M_eff**2))) * t["K_f_rad_per_V"] * noise_V
        misfit = fit_regression(cs.header.kind, cs.points, response, last.model).resid_std ** 2 / sigma**2
        dof = last.dof_after
        ratio = last.rms_after / sigma
    else:  # the records scope's final model (whitened: 1 = the records' noise)
        r = d.residuals
        m = records_misfit(load_campaign(folder), clean, tuple(r["effects"]), tuple(r["bench_effects"]),
                           r["sting_poles_used"])
        misfit, dof, ratio = m["rss_misfit"] / m["dof"], r["dof_end"], r["rms_end_per_dof"]
    return {"rms_ratio": ratio, "dof": dof, "p_perfect": float(scipy.stats.chi2.cdf(1.21 * dof, dof)),
            "expected_ratio": float(np.sqrt(1 + misfit))}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--per-effect", type=int, default=5)
    ap.add_argument("--clean", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/concealed/results"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=2026)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    cases_dir = args.out / "cases"
    cases_dir.mkdir(parents=True, exist_ok=True)
    jobs, labels = [], {}
    k = 0
    for eff, es in EFFECT_SIZES.items():
        for _ in range(args.per_effect):
            size = float(math.exp(rng.uniform(math.log(es.low), math.log(es.high))))
            jobs.append((str(cases_dir / f"case-{k:03d}"), eff, size, int(rng.integers(1, 2**31))))
            k += 1
    for _ in range(args.clean):
        jobs.append((str(cases_dir / f"case-{k:03d}"), None, 0.0, int(rng.integers(1, 2**31))))
        k += 1
    order = rng.permutation(len(jobs))  # blind: case numbers say nothing about the effect
    jobs = [(str(cases_dir / f"case-{i:03d}"),) + jobs[j][1:] for i, j in enumerate(order)]
    for j in jobs:
        labels[Path(j[0]).name] = {"effect": j[1], "size": j[2], "seed": j[3]}
    (args.out / "labels.json").write_text(json.dumps(labels, indent=1))
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as ex:
        results = list(ex.map(one_case, jobs))
    wall = time.perf_counter() - t0
    (args.out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    print(summarise(results, wall))
    return 0


def summarise(results: list[dict], wall: float) -> str:
    lines = []
    eff_cases = [r for r in results if r["effect"]]
    clean = [r for r in results if not r["effect"]]
    strong = [r for r in eff_cases if (r["strength"] or 0) >= 3]
    hits = [r for r in strong if r["top"] == r["effect"]]
    fa = [r for r in clean if r["findings"] or r["unexplained"]]
    loc = [r for r in hits if _located(r)]
    rms_ok = [r for r in hits if r["rms_ratio"] is not None and r["rms_ratio"] <= 1.1]
    floor_ok = [r for r in hits if r["expected_ratio"] <= 1.1]
    expected = sum(r["p_perfect"] for r in hits)
    lines.append(f"cases: {len(eff_cases)} with a concealed effect, {len(clean)} clean; wall time {wall:.0f} s "
                 f"(diagnose median {np.median([r['diagnose_s'] for r in results]):.2f} s a case)")
    lines.append(f"top finding = concealed effect, strength >= 3x threshold: {len(hits)}/{len(strong)} "
                 f"({100 * len(hits) / max(len(strong), 1):.0f} %)")
    lines.append(f"false alarms on clean cases: {len(fa)}/{len(clean)} ({100 * len(fa) / max(len(clean), 1):.0f} %)")
    lines.append(f"localised (right channel/session) among hits: {len(loc)}/{len(hits)}")
    fr = [r["expected_ratio"] for r in hits] or [float("nan")]
    lines.append(f"residual RMS after the accepted model within 10 % of the noise floor (expected over noise, from "
                 f"the same fit on the noise-free case) on hits: {len(floor_ok)}/{len(hits)} (median ratio "
                 f"{np.median(fr):.3f}, max {max(fr):.3f})")
    lines.append(f"  the same against the simulated noise SD (dof-corrected): {len(rms_ok)}/{len(hits)} (median "
                 f"{np.median([r['rms_ratio'] for r in hits] or [float('nan')]):.2f}); a perfect model would pass "
                 f"{expected:.1f}/{len(hits)} on these fits' degrees of freedom")
    lines.append("")
    lines.append(f"{'effect':26s} {'cases':>5s} {'>=3x':>5s} {'hits':>5s} {'any size hit':>12s}  strengths")
    for eff in EFFECT_SIZES:
        rs = [r for r in eff_cases if r["effect"] == eff]
        st = [r for r in rs if (r["strength"] or 0) >= 3]
        h = [r for r in st if r["top"] == eff]
        anyh = [r for r in rs if r["top"] == eff]
        lines.append(f"{eff:26s} {len(rs):5d} {len(st):5d} {len(h):5d} {len(anyh):12d}  "
                     + " ".join(f"{(r['strength'] or 0):.1f}{'*' if r['top'] == eff else ''}" for r in
                                sorted(rs, key=lambda r: r['strength'] or 0)))
    high = [r for r in hits if r["rms_ratio"] > 1.1 or r["expected_ratio"] > 1.1]
    if high:
        lines.append("")
        lines.append("hits above 1.1 (case effect: expected ratio; this realisation's ratio, its dof): " + "; ".join(
            f"{r['case']} {r['effect']}: {r['expected_ratio']:.3f}; {r['rms_ratio']:.2f} ({r['dof']} dof)"
            for r in high))
    misses = [r for r in strong if r["top"] != r["effect"]]
    if misses:
        lines.append("")
        lines.append("misses (strength >= 3): " + "; ".join(f"{r['case']} {r['effect']} -> {r['top']}" for r in misses))
    if fa:
        lines.append("false alarms: " + "; ".join(f"{r['case']} -> {r['findings'] or 'unexplained'}" for r in fa))
    return "\n".join(lines)


def _located(r: dict) -> bool:
    w = r["top_where"] or {}
    want = CHANNEL_OF.get(r["effect"])
    if want is None:
        return bool(w.get("records"))
    return w.get("channel") == want or (r["effect"] == "load_dependent_stiffness" and bool(w.get("sessions")))


if __name__ == "__main__":
    sys.exit(main())
