"""Do the amended numbers cover the truth?  Blind cases with wind runs, processed with and without --amend.

    python benchmarks/concealed/coverage.py --per-effect 5 --clean 10 --out benchmarks/concealed/coverage

Each case is a blind case of ``stingcal.concealed`` (a random rig with one concealed effect of random
size, or none) with four Mach 2.5 wind runs added (``case_spec(n_wind=4)``: forced at alpha_m 0, 2, 4
deg and a free run, coefficients drawn at random; the concealed effect acts on them too).  Each is
run through ``process --amend`` into a fresh store: the first pass is what ``process`` reports without
the loop, the amended pass what it reports with it.  For every wind run the error in
``Cmq + Cmalphadot`` (and ``Cmalpha``) is scored in its own stated standard errors, both ways, against
the simulator's truth (``stingcal.simulator.run_truth``).

Scored per effect family, over the cases where the effect was *found* (its term is in the amended
versions: found by the finder, or among the defaults for the sting motion and the load-dependent
stiffness): the fraction of wind-run 95 % intervals (|z| < 1.96) that cover the truth, amended and
unamended.  Target (issue 11): amended coverage >= 90 % for every family the reduction can correct.

Issue 20: ``--outside N`` adds N cases per outside effect (``stingcal.concealed.OUTSIDE_EFFECTS``: physics the
catalogue lacks, acting on the bench, the vacuum records and the wind runs alike) and rig variant
(``--variants``, default rigid and flexible gaged stings), scored over every case (the catalogue cannot find
them): does ``process --amend`` still cover the truth, or say it cannot?

    python benchmarks/concealed/coverage.py --per-effect 0 --clean 0 --outside 1 --out /tmp/cov-outside
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from stingcal.concealed import EFFECT_SIZES, OUTSIDE_EFFECTS, case_spec
from stingcal.effects import split_ref
from stingcal.simulator import run_truth, simulate_campaign, spec_from_dict
from stingcal.store.repository import Store
from stingcal.workflow import process_campaign

N_WIND = 4
KEYS = ("Cmq_plus_Cmalphadot", "Cmalpha")


def one_case(args: tuple) -> dict:
    folder, effect, size, seed = args[:4]
    variant = args[4] if len(args) > 4 else ""  # issue 20's outside cases: the rig variant
    accept = bool(args[5]) if len(args) > 5 else False  # process --amend --accept-proposals
    noise_seed = args[6] if len(args) > 6 else seed  # --repeat-flagged: the same rig with fresh noise
    t0 = time.perf_counter()
    shutil.rmtree(folder, ignore_errors=True)  # a fresh case and a fresh store
    outside = effect in OUTSIDE_EFFECTS
    spec = spec_from_dict(case_spec(effect, size, seed, n_wind=N_WIND, sting_variant=variant, flexure_unload=outside))
    simulate_campaign(spec, folder, seed=noise_seed)
    truth = run_truth(spec)
    store = Store(str(Path(folder) / "store.sqlite"), actor="benchmark")
    store.upgrade()
    try:
        out = process_campaign(store, folder, None, amend=True, accept_proposals=accept)
    except Exception as exc:  # noqa: BLE001 - a benchmark records every failure and goes on
        return {"case": Path(folder).name, "effect": effect, "size": size, "seed": seed, "variant": variant,
                "outside": outside, "error": repr(exc)}
    finally:
        store.engine.dispose()
    terms = set(out["calibration"].get("terms", [])) | set(out["tare"].get("terms", []))
    found_effects = {split_ref(t)[0] for t in terms}
    runs = []
    for r in out["runs"]:
        if r["condition"] != "wind":
            continue
        t = truth[r["run_id"]]
        z = {}
        for k in KEYS:
            a, u = r[k], r["unamended"][k]
            z[k] = {"amended": (a["value"] - t[k]) / a["stderr"], "unamended": (u["value"] - t[k]) / u["stderr"],
                    "rel_amended": a["value"] / t[k] - 1, "rel_unamended": u["value"] / t[k] - 1,
                    "in_ci_amended": a["ci95"][0] <= t[k] <= a["ci95"][1],
                    "in_ci_unamended": u["ci95"][0] <= t[k] <= u["ci95"][1], "dof_amended": a.get("dof"),
                    # issue 20: an amendment that moves a number further from the truth by more than one of its
                    # standard errors and states it more certain than the first pass did
                    "worse_and_narrower": (abs(a["value"] - t[k]) > abs(u["value"] - t[k]) + a["stderr"]
                                           and a["stderr"] < u["stderr"]),
                    "scale_amended": (r.get("stderr_scale") or {}).get("factor", 1.0),
                    # the first pass's error in the amended pass's standard errors, before its Birge widening
                    "unamended_in_amended_se": (u["value"] - t[k]) / a["stderr"]}
        runs.append({"run_id": r["run_id"], "technique": r["technique"], "z": z, "warnings": len(r["warnings"])})
    shutil.rmtree(folder, ignore_errors=True)
    return {"case": Path(folder).name, "effect": effect, "size": size, "seed": seed, "variant": variant,
            "outside": outside, "accept_proposals": accept, "amendments": [a["term"] for a in out["amendments"]], "terms": sorted(terms),
            "found": effect is not None and effect in found_effects, "runs": runs,
            "unexplained": sum(len(d["unexplained"]) for d in out["diagnoses"][-1:]),
            "seconds": time.perf_counter() - t0}


def summarise(results: list[dict], wall: float) -> str:
    ok = [r for r in results if "error" not in r]
    errors = [r for r in results if "error" in r]
    lines = [f"cases: {len(results)} ({sum(r['effect'] is not None for r in results)} with a concealed effect), "
             f"{N_WIND} wind runs each; wall time {wall:.0f} s; failures: {len(errors)}", ""]
    lines.append("coverage: the share of wind runs whose reported 95 % interval (ci95: t quantile at the "
                 "Welch-Satterthwaite dof) holds the truth, over the cases where the effect was found")
    lines.append(f"{'effect':26s} {'cases':>5s} {'found':>5s} {'runs':>5s}  {'amended 95% cover':>18s}  "
                 f"{'unamended':>10s}  {'median |z| am/un':>17s}  {'max |rel| am':>12s}")

    def cover(rs: list[dict], which: str, key: str = "Cmq_plus_Cmalphadot") -> tuple[int, int]:
        """Runs whose reported 95 % interval (t quantile at the effective dof) holds the truth."""
        hits = [w["z"][key][f"in_ci_{which}"] for r in rs for w in r["runs"]]
        return sum(hits), len(hits)

    groups = list(EFFECT_SIZES) + [None] + list(OUTSIDE_EFFECTS)
    for eff in groups:
        rs = [r for r in ok if r["effect"] == eff]
        # an outside effect cannot be found (the catalogue lacks it): every case is scored
        found = [r for r in rs if r["found"] or eff is None or eff in OUTSIDE_EFFECTS]
        if not rs:
            continue
        ca, n = cover(found, "amended")
        cu, _ = cover(found, "unamended")
        za = [abs(w["z"]["Cmq_plus_Cmalphadot"]["amended"]) for r in found for w in r["runs"]]
        zu = [abs(w["z"]["Cmq_plus_Cmalphadot"]["unamended"]) for r in found for w in r["runs"]]
        rel = [abs(w["z"]["Cmq_plus_Cmalphadot"]["rel_amended"]) for r in found for w in r["runs"]]
        name = (eff + " (outside: all)") if eff in OUTSIDE_EFFECTS else (eff or "(clean)")
        lines.append(f"{name:26s} {len(rs):5d} {len(found):5d} {n:5d}  {ca:4d}/{n:<4d} {100 * ca / max(n, 1):5.1f} %   "
                     f"{100 * cu / max(n, 1):7.1f} %   {np.median(za or [math.nan]):7.2f} / {np.median(zu or [math.nan]):<7.2f}"
                     f"  {max(rel or [math.nan]):10.2e}")
    worse = [(r["case"], w["run_id"], k) for r in ok for w in r["runs"] for k in KEYS
             if w["z"][k].get("worse_and_narrower")]
    lines += ["", f"runs an amendment moved further from the truth by more than one standard error while stating "
                  f"it more certain: {len(worse)} (target 0)" + (f": {worse[:8]}" if worse else "")]
    outs = [r for r in ok if r.get("outside")]
    if outs:
        for key in KEYS:
            ca, n = cover(outs, "amended", key)
            cu, _ = cover(outs, "unamended", key)
            lines.append(f"outside effects, {key}: amended 95 % intervals cover {ca}/{n} ({100 * ca / max(n, 1):.1f} %),"
                         f" first pass (scaled) {cu}/{n} ({100 * cu / max(n, 1):.1f} %)"
                         + ("; with --accept-proposals" if outs[0].get("accept_proposals") else ""))
    ok = [r for r in ok if not r.get("outside")]  # the totals are the catalogue's, as before issue 20
    if not ok:
        return "\n".join(lines)
    ca, n = cover([r for r in ok if r["found"] or r["effect"] is None], "amended", "Cmalpha")
    lines += ["", f"Cmalpha, all found and clean cases: amended 95 % intervals cover {ca}/{n} "
                  f"({100 * ca / max(n, 1):.1f} %)"]
    zs = [abs(w["z"]["Cmq_plus_Cmalphadot"]["amended"]) for r in ok if r["found"] or r["effect"] is None
          for w in r["runs"]]
    lines.append(f"Cmq + Cmalphadot, all found and clean cases: |z| < 1.96 (a normal interval) on "
                 f"{sum(z < 1.96 for z in zs)}/{len(zs)} ({100 * np.mean(np.array(zs) < 1.96):.1f} %); "
                 f"cases with every run covered: {sum(all(w['z']['Cmq_plus_Cmalphadot']['in_ci_amended'] for w in r['runs']) for r in ok if r['found'] or r['effect'] is None)}"
                 f"/{sum(1 for r in ok if r['found'] or r['effect'] is None)}")
    bad = [(r["case"], r["effect"], w["run_id"], w["z"]["Cmq_plus_Cmalphadot"]["amended"]) for r in ok
           if r["found"] or r["effect"] is None for w in r["runs"]
           if not w["z"]["Cmq_plus_Cmalphadot"]["in_ci_amended"]]
    if bad:
        lines += ["", "amended intervals that miss (case, effect, run, z): " +
                  "; ".join(f"{c} {e} {rid} {z:+.1f}" for c, e, rid, z in bad)]
    if errors:
        lines += ["", "failures: " + "; ".join(f"{r['case']} {r['effect']}: {r['error'][:120]}" for r in errors)]
    return "\n".join(lines)


def summarise_repeats(flagged: list[tuple[dict, tuple]], again: list[dict], every_key: bool = False) -> str:
    """Each flagged case rerun with fresh noise: how often a run is flagged, and the amended and first-pass
    errors' means in the amended standard errors (a systematic move shows as a mean, noise as a scatter).
    ``every_key``: every derivative of each case (``--repeat-cases``), flagged or not, and the amended
    intervals' coverage over the repeats."""
    lines = ["cases rerun with fresh noise on the same rig: per derivative, the runs flagged worse-and-narrower, "
             "and the mean (sd) over the repeats' runs of the amended error and of the first pass's, both in the "
             "amended standard error"]
    for r, _ in flagged:
        reps = [a for a in again if "error" not in a and a["case"].startswith(r["case"] + "-rep")]
        for k in KEYS:
            if not every_key and not any(w["z"][k].get("worse_and_narrower") for w in r["runs"]):
                continue
            if every_key:
                cov = [w["z"][k]["in_ci_amended"] for a in reps for w in a["runs"]]
                lines.append(f"  {r['case']} ({r['effect']}) {k}: amended 95 % intervals cover {sum(cov)}/{len(cov)}; "
                             "per run, amended z mean (sd): " + ", ".join(
                                 f"{w['run_id']} {w['technique']} "
                                 f"{np.mean([a['runs'][i]['z'][k]['amended'] for a in reps]):+.2f} "
                                 f"({np.std([a['runs'][i]['z'][k]['amended'] for a in reps], ddof=1):.2f})"
                                 for i, w in enumerate(reps[0]["runs"])) if reps else "")
            za = np.array([w["z"][k]["amended"] for a in reps for w in a["runs"]])
            zu = np.array([w["z"][k]["unamended_in_amended_se"] for a in reps for w in a["runs"]])
            fired = sum(w["z"][k]["worse_and_narrower"] for a in reps for w in a["runs"])
            lines.append(f"  {r['case']} ({r['effect']}) {k}: {len(reps)} repeats, flagged {fired}/{len(za)} runs; "
                         f"amended {za.mean():+.2f} ({za.std(ddof=1):.2f}), first pass {zu.mean():+.2f} "
                         f"({zu.std(ddof=1):.2f}); |mean amended| {abs(za.mean()):.2f} vs first pass {abs(zu.mean()):.2f}")
    return "\n".join(lines)


def _repeats_of(j: tuple, n: int, rng: np.random.Generator) -> list[tuple]:
    """``n`` reruns of job ``j`` on the same rig with fresh noise (one_case's args)."""
    return [(j[0] + f"-rep{i}", *j[1:4], j[4] if len(j) > 4 else "", j[5] if len(j) > 5 else False,
             int(rng.integers(1, 2**31))) for i in range(n)]


def repeat_cases(jobs: list[tuple], names: list[str], n: int, rng: np.random.Generator, workers: int,
                 out: Path) -> int:
    """``--repeat-cases``: the named cases alone, each rerun ``n`` times with fresh noise (is a miss systematic?)."""
    chosen = [j for j in jobs if Path(j[0]).name in names]
    missing = sorted(set(names) - {Path(j[0]).name for j in chosen})
    if missing:
        raise SystemExit(f"--repeat-cases: no such case in this draw (seed, --per-effect, --clean): {missing}")
    reps = [r for j in chosen for r in _repeats_of(j, n, rng)]
    with ProcessPoolExecutor(workers) as ex:
        again = list(ex.map(one_case, reps))
    out.mkdir(parents=True, exist_ok=True)
    (out / "repeats.json").write_text(json.dumps(again, indent=1, default=str))
    flagged = [({"case": Path(j[0]).name, "effect": j[1]}, j) for j in chosen]
    text = summarise_repeats(flagged, again, every_key=True)
    (out / "summary_repeats.txt").write_text(text + "\n")
    print(text)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--per-effect", type=int, default=5)
    ap.add_argument("--clean", type=int, default=10)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/concealed/coverage"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--effects", default="", help="comma-separated subset of the effects")
    ap.add_argument("--outside", type=int, default=0,
                    help="cases per outside effect (issue 20; stingcal.concealed.OUTSIDE_EFFECTS) and rig variant")
    ap.add_argument("--outside-effects", default="", help="comma-separated subset of the outside effects")
    ap.add_argument("--variants", default="rigid,flexible", help="rig variants of the outside cases")
    ap.add_argument("--repeat-flagged", type=int, default=0,
                    help="rerun each case with a worse-and-narrower run N times with fresh noise (the same rig): "
                         "is the amendment's move systematic, or the noise of an honest error bar?")
    ap.add_argument("--repeat-cases", default="",
                    help="comma-separated case names (case-059,...): rerun only these, --repeat-flagged times (8 if "
                         "not given) with fresh noise, and report every derivative's scatter (the main run skipped)")
    ap.add_argument("--accept-proposals", action="store_true",
                    help="process --amend --accept-proposals: apply the generic terms the diagnoses propose")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    cases_dir = Path("/tmp") / f"stingcal-coverage-{args.seed}{'-accept' if args.accept_proposals else ''}"
    cases_dir.mkdir(parents=True, exist_ok=True)
    only = [e for e in args.effects.split(",") if e]
    jobs, k = [], 0
    for eff, es in EFFECT_SIZES.items():
        for _ in range(args.per_effect):
            size = float(math.exp(rng.uniform(math.log(es.low), math.log(es.high))))
            seed = int(rng.integers(1, 2**31))
            if not only or eff in only:
                jobs.append((str(cases_dir / f"case-{k:03d}"), eff, size, seed))
            k += 1
    for _ in range(args.clean):
        jobs.append((str(cases_dir / f"case-{k:03d}"), None, 0.0, int(rng.integers(1, 2**31))))
        k += 1
    only_out = [e for e in args.outside_effects.split(",") if e]
    for eff, es in OUTSIDE_EFFECTS.items():  # drawn after the catalogue's, so those draws are unchanged
        for variant in [v for v in args.variants.split(",") if v]:
            for _ in range(args.outside):
                size = float(math.exp(rng.uniform(math.log(es.low), math.log(es.high))))
                seed = int(rng.integers(1, 2**31))
                if not only_out or eff in only_out:
                    jobs.append((str(cases_dir / f"case-{k:03d}"), eff, size, seed, variant, args.accept_proposals))
                k += 1
    if args.repeat_cases:
        return repeat_cases(jobs, [c for c in args.repeat_cases.split(",") if c], args.repeat_flagged or 8, rng,
                            args.workers, args.out)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as ex:
        results = list(ex.map(one_case, jobs))
    wall = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    text = summarise(results, wall)
    flagged = [(r, j) for r in results if "error" not in r for j in jobs if Path(j[0]).name == r["case"]
               and any(w["z"][k].get("worse_and_narrower") for w in r["runs"] for k in KEYS)]
    if args.repeat_flagged and flagged:
        reps = [x for r, j in flagged for x in _repeats_of(j, args.repeat_flagged, rng)]
        with ProcessPoolExecutor(args.workers) as ex:
            again = list(ex.map(one_case, reps))
        (args.out / "repeats.json").write_text(json.dumps(again, indent=1, default=str))
        text += "\n\n" + summarise_repeats(flagged, again)
    (args.out / "summary.txt").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
