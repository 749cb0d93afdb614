"""Records plans on random rigs: is the predicted standard error what doing the plan gives, and does it beat
spreading the same records evenly over the candidates' frequencies?

For each of ``--rigs`` random rigs (the concealed benchmark's clean rigs, ``stingcal.concealed.case_spec``
with no effect: random bridges, flexure, sting compliance and damping, model, noise, bench sessions and
vacuum records, all drawn from ``--seed``):

1. the campaign is simulated, calibrated (``calibrate``) and its tare fitted (``tare_campaign``), as
   ``process`` does;
2. a target is drawn (``I_y`` or ``M_thetadot_f``) and ``stingcal.plan.records.plan_records`` plans 1 to 3
   vacuum records (the records' share of the target's variance, the bench constants held exact);
3. the tare's records and the planned ones are made ``--repeats`` times with fresh noise on the **true** rig
   (its true constants, sting damping and noise) and, as ``plan records --simulate`` does, on the rig's
   **estimates** (unless ``--no-estimates``); the tare is refitted each time and the target's scatter is the realised standard error of
   the records' share;
4. the same number of forced records spread evenly over the candidates' frequency ratios (0.6 to 1.5 of
   ``omega_nf``, end to end) gives the comparison variance.

Printed per rig and summarised: realised / predicted (true rig, estimates), within +-20 %, and the median of
``(var_before - var_planned) / (var_before - var_even)``.  Deterministic for a given seed.

    nice -n 10 python benchmarks/plan/records_plans.py --rigs 50 --repeats 60 --seed 1 --workers 2 --no-estimates
"""

from __future__ import annotations

import argparse
import math
import shutil
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path

import numpy as np

from stingcal.calibration import calibrate
from stingcal.concealed import case_spec
from stingcal.formats import load_campaign
from stingcal.plan.records import FREQUENCY_RATIOS, candidate_records, plan_records, records_share, simulate_records_plan
from stingcal.simulator import simulate_campaign, spec_from_dict
from stingcal.simulator.campaign import true_constants
from stingcal.tare.campaign import calibration_constants, combine_constants, tare_campaign


def even_ratios(n: int) -> list[float]:
    """``n`` forced records' frequency ratios spread evenly over the candidates' range, end to end."""
    lo, hi = min(FREQUENCY_RATIOS), max(FREQUENCY_RATIOS)
    return [0.5 * (lo + hi)] if n == 1 else list(np.linspace(lo, hi, n))


def one_rig(i: int, seed: int, repeats: int, work: Path, estimates: bool = True) -> dict:
    rng = np.random.default_rng([seed, i])
    folder = work / f"rig-{i:03d}"
    shutil.rmtree(folder, ignore_errors=True)
    spec = spec_from_dict(case_spec(None, 0.0, int(rng.integers(1, 2**31))))
    simulate_campaign(spec, folder, seed=int(rng.integers(1, 2**31)))
    camp = load_campaign(folder)
    cs = calibrate(camp.bench)
    tf = tare_campaign(camp, cs)
    cal, c = calibration_constants(cs), combine_constants(cs, tf)
    vac = [r for r in camp.runs if r.header.condition in ("vacuum", "bench")]
    models = [camp.model_for(r) for r in vac]
    terms = tuple(t for t in tf.terms if t != "sting_motion")
    target = ("I_y", "M_thetadot_f")[int(rng.integers(2))]
    runs = int(rng.integers(1, 4))
    g = {target: 1.0}
    t0 = time.perf_counter()
    plan = plan_records(vac, models, cal, c, g, 0.0, target=target, unit="", value=c.value(target), runs=runs,
                        plane=camp.rig.plane, sting=tf.sting_source, terms=terms, seed=i)
    t_plan = time.perf_counter() - t0
    kw = dict(repeats=repeats, plane=camp.rig.plane, sting=tf.sting_source, terms=terms)
    # the true rig: its constants for the dynamics (the refits hold the calibration's estimates exact, as the
    # plan's prediction does); the estimates: what plan records --simulate does
    truth = true_constants(spec)
    on_true = simulate_records_plan(vac, models, cal, truth, g, 0.0, plan.records, seed=seed * 1000 + i, **kw)
    on_est = (simulate_records_plan(vac, models, cal, c, g, 0.0, plan.records, seed=seed * 1000 + i + 500, **kw)
              if estimates else {"stderr_records_realised": math.nan})
    # the same number of forced records at evenly spread frequencies
    even = [r for _, r in candidate_records(vac, models[0], c, seed=10_000 + i,
                                            ratios=tuple(even_ratios(len(plan.records))), free=False)]
    v0 = plan.stderr_records_before**2
    v1 = plan.stderr_records_after**2
    vu = records_share(vac + even, models + [models[0]] * len(even), cal, g, plane=camp.rig.plane,
                       sting=tf.sting_source, terms=terms)
    shutil.rmtree(folder, ignore_errors=True)
    return {"rig": i, "target": target, "runs": len(plan.records), "terms": list(tf.terms),
            "chosen": [d["frequency_ratio"] for d in plan.records], "pred": plan.stderr_records_after,
            "before": plan.stderr_records_before, "true": on_true["stderr_records_realised"],
            "est": on_est["stderr_records_realised"], "u_sim": on_true["realised_rel_uncertainty"],
            "gain": (v0 - v1) / (v0 - vu) if v0 > vu else math.inf, "plan_s": t_plan}


def safe_rig(i: int, seed: int, repeats: int, work: Path, estimates: bool = True) -> dict:
    """:func:`one_rig`, a failure recorded with its reason (a benchmark counts every failure and goes on)."""
    try:
        return one_rig(i, seed, repeats, work, estimates)
    except Exception as exc:  # noqa: BLE001
        return {"rig": i, "error": repr(exc)}


def report(r: dict, say) -> None:
    if "error" in r:
        say(f"rig {r['rig']:3d} FAILED: {r['error'][:200]}")
        return
    say(f"rig {r['rig']:3d} {r['target']:13s} runs={r['runs']} at {r['chosen']} terms={','.join(r['terms'])}: "
        f"records' share {r['before']:.3g} -> {r['pred']:.3g} predicted; realised/predicted: true "
        f"{r['true'] / r['pred']:.3f}, estimates {r['est'] / r['pred']:.3f}; cut over even {r['gain']:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=60)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--no-estimates", action="store_true",
                    help="skip the simulation on the estimates (what plan records --simulate does): half the time")
    ap.add_argument("--out", type=Path, default=None, help="write the per-rig lines and the summary here")
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="stingcal-records-plans-"))
    lines: list[str] = []

    def say(s: str) -> None:
        print(s, flush=True)
        lines.append(s)

    rows = []
    t_start = time.perf_counter()
    with ProcessPoolExecutor(a.workers) as ex:
        done = ex.map(partial(safe_rig, seed=a.seed, repeats=a.repeats, work=work, estimates=not a.no_estimates),
                      range(a.rigs))
        for r in done:
            rows.append(r)
            report(r, say)
    shutil.rmtree(work, ignore_errors=True)
    failed = [r for r in rows if "error" in r]
    rows = [r for r in rows if "error" not in r]
    within = lambda key: sum(abs(r[key] / r["pred"] - 1) <= 0.2 for r in rows)  # noqa: E731
    n = len(rows)
    say("")
    say(f"failures: {len(failed)}" + (": " + "; ".join(f"rig {r['rig']}: {r['error'][:120]}" for r in failed)
                                       if failed else ""))
    say(f"rigs: {n}, repeats per simulation: {a.repeats} (scatter's own relative uncertainty "
        f"{1 / math.sqrt(2 * (a.repeats - 1)):.1%}), seed {a.seed}, {time.perf_counter() - t_start:.0f} s in all, "
        f"planning {statistics.median(r['plan_s'] for r in rows):.1f} s a plan (median)")
    say(f"records' share realised within +-20 % of predicted, simulated on the true rig:  {within('true')}/{n} "
        f"= {within('true') / n:.0%}")
    if not a.no_estimates:
        say(f"records' share realised within +-20 % of predicted, simulated on the estimates: {within('est')}/{n} "
            f"= {within('est') / n:.0%}")
    ratios = [r["true"] / r["pred"] for r in rows]
    say(f"realised/predicted on the true rig: median {statistics.median(ratios):.3f}, quartiles "
        f"{np.percentile(ratios, 25):.3f}, {np.percentile(ratios, 75):.3f}")
    gains = [r["gain"] for r in rows]
    say(f"planned variance cut / even records' cut: median {statistics.median(gains):.2f} "
        f"(quartiles {np.percentile(gains, 25):.2f}, {np.percentile(gains, 75):.2f}); >= 1.25 in "
        f"{sum(g >= 1.25 for g in gains)}/{n}")
    if a.out:
        a.out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
