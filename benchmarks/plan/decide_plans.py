"""Records plans that decide a diagnosis's open hypotheses, checked on the truth (issue 23's second criterion).

    nice -n 10 python benchmarks/plan/decide_plans.py --cases 120 --repeats 2 --workers 2 --seed 2 \
        --out benchmarks/plan/decide_seed2.jsonl

Each case is a concealed-benchmark rig (:func:`stingcal.concealed.case_spec`, a flexible gaged sting)
with one records effect at 0.8 to 2 times the size the finder detects half the time (the
``s50_finder`` of ``benchmarks/concealed/groups/curves_seed2028.json``).  The case is diagnosed; it is
*undecided* when the true term is unresolved, accepted with an alternative channel, or not accepted
at all.  The plan (``plan_decide``: it knows nothing of the truth) lists its pairs; the pair holding
the true term is the one scored.  The first ``k`` planned records (``k`` 1 or 2, drawn per case, so the
predicted powers spread) are simulated ``--repeats`` times on the **true** rig with fresh noise, added
to the campaign and the finder is rerun: the fraction that decides the true hypothesis, against the
power the plan predicted for it.  One JSON line per case; ``--summary FILE`` prints the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from stingcal.concealed import baseline_for, case_spec
from stingcal.discrepancy import diagnose_campaign
from stingcal.formats import load_campaign
from stingcal.plan.decide import check_decide, plan_decide
from stingcal.plan.hypotheses import decided
from stingcal.simulator import simulate_campaign, spec_from_dict
from stingcal.simulator.campaign import run_dynamics
from stingcal.simulator.records import simulate_record

#: the finder's 50 % detection sizes (benchmarks/concealed/groups/curves_seed2028.json, s50_finder)
S50 = {"channel_delay": 5.02e-7, "unbalance": 1.39e-3, "amplitude_damping": 8.03e-4, "bridge_crosstalk": 5.17e-4,
       "gravity_pendulum": 2.54e-2, "dry_friction": 1.85e-4}
TERM = {"channel_delay": "channel_delay:beam_V", "bridge_crosstalk": "bridge_crosstalk:sting_V"}


def truth_maker(raw: dict):
    """``make(specs, rng)``: the planned records simulated on the case's true rig (its noise, its ADC)."""
    spec = spec_from_dict(raw)
    noise = raw["runs"][0]["noise_V"]

    def make(specs: list[dict], rng: np.random.Generator) -> list:
        out = []
        for s in specs:
            run = {"run_id": s["run_id"], "technique": s["technique"], "condition": "vacuum",
                   "recorded_at": s["recorded_at"].isoformat(), "sample_rate_hz": s["sample_rate_hz"]}
            dyn, hdr = run_dynamics(spec, run)
            rec, _ = simulate_record(dyn, spec.bridges, hdr, duration_s=s["duration_s"],
                                     omega=2 * math.pi * (s.get("frequency_hz") or 0.0),
                                     amplitude_rad=math.radians(s["amplitude_deg"]), steady=True,
                                     sting_gage=spec.rig.sting_gage_instrumented, effects=spec.effects, noise_V=noise,
                                     adc_bits=16, rng=rng)
            out.append(rec)
        return out

    return make


def one_case(job: dict) -> dict:
    out = dict(job)
    folder = Path(job["folder"])
    t0 = time.perf_counter()
    try:
        eff = job["effect"]
        raw = case_spec(eff, job["size"], job["seed"])
        simulate_campaign(spec_from_dict(raw), folder, seed=job["seed"])
        camp = load_campaign(folder)
        base = baseline_for(eff)
        d = diagnose_campaign(camp, base).to_dict()
        term = TERM.get(eff, eff)
        found = {f["term"]: f for f in d["findings"]}
        state = ("decided" if term in found and not found[term]["where"].get("alternatives") else
                 "channel" if term in found else
                 "unresolved" if any(f["term"] == term for f in d["unresolved"]) else "not_found")
        out.update(state=state, findings=list(found), unresolved=[f["term"] for f in d["unresolved"]])
        if state == "decided":
            return out
        # only the pairs that hold the true term are planned (each pair's plan is its own: the others do not change
        # it); the plan knows nothing else of the truth
        plan, planned, st = plan_decide(camp, d, base, runs=2, seed=job["seed"], only={term})
        out["pairs"] = [{"label": p["hypotheses"]["label"], "kind": p["hypotheses"]["kind"],
                         "power_after": p["power_after"], "records": [r["power_if"] for r in p["records"]]}
                        for p in plan.pairs]
        mine = [(h, sp, p) for (h, sp), p in zip(planned, plan.pairs) if term in (h.term, h.rival)]
        if not mine:
            out["scored"] = False
            return out
        h, specs, p = mine[0]
        side = "H1" if h.term == term else "H0"
        k = job["k"]
        out.update(scored=True, pair=h.label, kind=h.kind, true_side=side, k=k,
                   predicted_power=p["records"][k - 1]["power_if"][side],
                   predicted_power_f_test=p["records"][k - 1].get("power_f_test", {}).get(side),
                   lambda_true=p["records"][k - 1]["lambda"].get(side, p["records"][k - 1]["lambda"].get("H1")),
                   lambda_scale=p.get("lambda_scale"), power_before=p["power_before"],
                   # H1's own parameters at the existing records (what the powers are computed at), against the truth
                   estimates=p.get("estimates"),
                   planned=[{kk: v for kk, v in s.items() if kk != "recorded_at"} for s in specs[:k]])
        res = check_decide(st, h, specs[:k], job["repeats"], seed=job["seed"], make=truth_maker(raw))
        out["decided"] = res["decided"]
        out["gates"] = res["gates"]  # where each term of the pair stopped in the reruns (hypotheses.why_not)
        out["right_rate"] = res["decided"][side] / res["repeats"]
        # the other pairs (a wrong term as H1): how often the records make the finder accept it
    except Exception as exc:  # noqa: BLE001 - a benchmark counts failures, it never stops at one
        out["traceback"] = "".join(traceback.format_exception(exc))[-2000:]
    finally:
        shutil.rmtree(folder, ignore_errors=True)
        out["seconds"] = time.perf_counter() - t0
    return out


def _estimate_text(b: list[dict]) -> str:
    """Where the true side is H1 and the plan stored its estimates: the true term's first own parameter at the
    existing records against the simulated size (median ratio, mean z = (estimate - truth) / stderr)."""
    ratios, zs = [], []
    for r in b:
        est = r.get("estimates") or {}
        if r.get("true_side") != "H1" or not est:
            continue
        q = next(iter(est.values()))
        ratios.append(q["value"] / r["size"])
        if q["stderr"] > 0:
            zs.append((q["value"] - r["size"]) / q["stderr"])
    if not ratios:
        return ""
    text = f"; estimate / truth median {np.median(ratios):.2f} ({len(ratios)} cases)"
    return text + (f", z mean {np.mean(zs):+.2f}" if zs else "")


def summary(path: Path, key: str = "predicted_power") -> str:
    """The figures of one or more JSON-lines files (``path`` may be a list); ``key`` the prediction scored
    (``predicted_power_f_test``: the F test alone, for the same records)."""
    paths = path if isinstance(path, list) else [path]
    rs = [json.loads(line) for p in paths for line in p.read_text().splitlines() if line.strip()]
    rs = [dict(r, predicted_power=r[key]) if r.get("scored") and r.get(key) is not None else r for r in rs]
    lines = [f"cases run: {len(rs)}; tracebacks: {sum('traceback' in r for r in rs)}"]
    states: dict[str, int] = {}
    for r in rs:
        states[r.get("state", "error")] = states.get(r.get("state", "error"), 0) + 1
    lines.append("diagnosis of the true term: " + ", ".join(f"{k} {v}" for k, v in sorted(states.items())))
    und = [r for r in rs if r.get("state") in ("channel", "unresolved", "not_found")]
    sc = [r for r in und if r.get("scored")]
    lines.append(f"undecided cases: {len(und)}; with a planned pair holding the true term: {len(sc)}")
    if not sc:
        return "\n".join(lines)
    hi = [r for r in sc if r["predicted_power"] >= 0.8]
    n_hi = sum(r["repeats"] for r in hi)
    right_hi = sum(r["decided"][r["true_side"]] for r in hi)
    lines.append(f"predicted power >= 0.8: {len(hi)} cases, decided right {right_hi}/{n_hi} = "
                 f"{right_hi / max(n_hi, 1):.0%} (target >= 80 %)")
    lines.append("calibration (bins of predicted power): bin, cases, mean predicted, fraction decided right "
                 "(repeats), |difference|")
    for lo, hi_ in ((0.0, 0.2), (0.2, 0.5), (0.5, 0.8), (0.8, 0.95), (0.95, 1.01)):
        b = [r for r in sc if lo <= r["predicted_power"] < hi_]
        if not b:
            continue
        n = sum(r["repeats"] for r in b)
        right = sum(r["decided"][r["true_side"]] for r in b)
        mp = float(np.mean([r["predicted_power"] for r in b]))
        se = math.sqrt(max(right / n * (1 - right / n), 0.25 / n) / n)
        lines.append(f"  [{lo:.2f}, {min(hi_, 1):.2f}): {len(b)} cases, {mp:.2f}, {right}/{n} = {right / n:.2f} "
                     f"(+-{se:.2f}), {abs(right / n - mp):.2f}" + _estimate_text(b))
    by_kind: dict[str, list] = {}
    for r in sc:
        by_kind.setdefault(f"{r['kind']} ({r['effect']})", []).append(r)
    for k, b in sorted(by_kind.items()):
        n = sum(r["repeats"] for r in b)
        lines.append(f"  {k}: {len(b)} cases, predicted {np.mean([r['predicted_power'] for r in b]):.2f}, "
                     f"right {sum(r['decided'][r['true_side']] for r in b)}/{n}")
    lines.append(f"median seconds per case: {np.median([r['seconds'] for r in rs]):.0f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=120)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/plan/decide_seed2.jsonl"))
    ap.add_argument("--start", type=int, default=0, help="begin at this case (appending to --out)")
    ap.add_argument("--summary", type=Path, nargs="+", default=None,
                    help="only print the figures of these JSON-lines files (together)")
    ap.add_argument("--key", default="predicted_power", help="the prediction the summary scores "
                    "(predicted_power_f_test: the F test alone)")
    a = ap.parse_args(argv)
    if a.summary:
        print(summary(a.summary, a.key))
        return 0
    rng = np.random.default_rng(a.seed)
    effects = sorted(S50)
    root = Path("/tmp") / f"decide-plans-{a.seed}"
    jobs = []
    for i in range(a.cases):
        eff = effects[i % len(effects)]
        jobs.append({"case": i, "effect": eff, "size": float(S50[eff] * math.exp(rng.uniform(math.log(0.8),
                                                                                           math.log(2.0)))),
                     "seed": int(rng.integers(1, 2**31)), "k": int(rng.integers(1, 3)), "repeats": a.repeats,
                     "folder": str(root / f"case-{i:04d}")})
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with open(a.out, "a" if a.start else "w") as fh, ProcessPoolExecutor(a.workers) as ex:
        for r in ex.map(one_case, jobs[a.start:]):
            fh.write(json.dumps(r, default=str) + "\n")
            fh.flush()
            print(r["case"], r["effect"], r.get("state"), r.get("predicted_power"), r.get("right_rate"),
                  f"{r['seconds']:.0f}s", "TRACEBACK" if "traceback" in r else "", flush=True)
    print(summary(a.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
