"""The finder's blind spots (issue 12): uncalibrated stings, pairs of effects, second shapes, physics outside the
catalogue, many clean cases, and detection probability against an oracle.

    python benchmarks/concealed/groups.py --out benchmarks/concealed/groups            # every group
    python benchmarks/concealed/groups.py --groups pairs,outside --out /tmp/g          # some

Groups (each case a random rig of ``stingcal.concealed``; labels kept apart from the cases):

- ``uncalibrated``: a sting with no gage and no bench session; the sting's motion is the concealed effect.
- ``pairs``: two effects at once, from different families or the same family's records and bench sides,
  drawn at random from the catalogue (at least six distinct pairs).
- ``shapes``: the second shape of every family that has one (a hysteresis loop closing at the turning
  points, a cubic bridge curve, an exponential zero warm-up over a quarter of the session).
- ``outside``: three effects of this benchmark's own that the catalogue does not hold (the finder is not
  tuned to them; they live here only): a flexure stiffness that drifts with the time of day, a
  frequency-independent (hysteretic) loss in the flexure, a hardening (cubic) flexure spring.
- ``clean``: no concealed effect.
- ``curves``: single effects at sizes around their threshold, for detection probability against the oracle
  (the F test of the true term, at the true location, in its true shape, at the finder's level).

Scored: the top finding right (pairs: both effects among the findings) on cases at >= 3x threshold (the
oracle strength; for pairs the weaker effect's); outside cases reported as unexplained with a proposal,
and how often a catalogue effect is named for them; false alarms on clean cases; tracebacks (none allowed:
``diagnose_campaign`` returns findings or unexplained entries for any campaign ``check`` accepts).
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
import scipy.optimize

from stingcal.concealed import EFFECT_SHAPES, EFFECT_SIZES, baseline_for, case_spec
from stingcal.discrepancy import diagnose_campaign, oracle_strength
from stingcal.formats import load_campaign
from stingcal.simulator import simulate_campaign, spec_from_dict

FAMILY = {"sting_motion": "sting", "sting_mode": "sting", "sting_damping": "sting", "unbalance": "structural",
          "gravity_pendulum": "structural", "dry_friction": "structural", "amplitude_damping": "structural",
          "load_dependent_stiffness": "structural", "channel_delay": "channel", "bridge_crosstalk": "bridges",
          "bridge_nonlinearity": "bridges", "hysteresis": "bridges", "zero_drift": "bridges"}
ORACLE_SHAPE = {"loop": "loop", "cubic": "cubic", "warmup": "warmup3"}


# --------------------------------------------------------------------------- the out-of-catalogue physics
def _outside(raw: dict, kind: str, size: float) -> None:
    """Physics the catalogue does not hold, set on the simulator's truth (never in a header)."""
    fl = raw["truth"]["flexure"]
    K0 = fl["M_theta_f_ftlb_per_rad"]
    runs = raw["runs"]
    if kind == "stiffness_drift":  # the flexure stiffens through the morning (temperature)
        for i, r in enumerate(runs):
            r["flexure"] = {"M_theta_f_ftlb_per_rad": K0 * (1 + size * (i - (len(runs) - 1) / 2) / len(runs))}
    elif kind == "hysteretic_loss":  # a loss per cycle independent of frequency: damping eta K / omega
        wn = math.sqrt(-K0 / raw["truth"]["I_y_slugft2"])
        for r in runs:
            w = 2 * math.pi * r["frequency_hz"] if "frequency_hz" in r else wn
            r["flexure"] = {"M_thetadot_f_ftlbs_per_rad": fl["M_thetadot_f_ftlbs_per_rad"] + size * K0 / w}
    elif kind == "cubic_spring":  # a hardening flexure, moment -k3 theta^3
        raw["effects"]["cubic_stiffness_ftlb_per_rad3"] = size
    else:
        raise ValueError(kind)


OUTSIDE_SIZES = {"stiffness_drift": (1e-3, 2e-2), "hysteretic_loss": (3e-4, 5e-3), "cubic_spring": (50.0, 2000.0)}
#: size ranges of the curves where the blind cases' ranges sit above the threshold (every sting damping
#: case in them is found) or reach far below it
CURVE_RANGES = {"sting_damping": (3e-9, 3e-6)}
#: the shapes group's sizes: from near each shape's threshold up (their blind-case ranges start far below)
SHAPE_RANGES = {("hysteresis", "loop"): (3e-4, 2e-2), ("bridge_nonlinearity", "cubic"): (1e-5, 1e-3),
                ("zero_drift", "warmup"): (5e-4, 3e-2)}


# --------------------------------------------------------------------------- one case
def one_case(job: dict) -> dict:
    folder = Path(job["folder"])
    shutil.rmtree(folder, ignore_errors=True)
    t0 = time.perf_counter()
    out = {**{k: v for k, v in job.items() if k != "folder"}, "case": folder.name}
    try:
        raw = case_spec(job.get("effect"), job.get("size", 0.0), job["seed"], shape=job.get("shape", ""),
                        also=tuple(tuple(a) for a in job.get("also", [])),
                        uncalibrated_sting=job.get("uncalibrated", False))
        if job.get("outside"):
            _outside(raw, job["outside"], job["size_outside"])
        simulate_campaign(spec_from_dict(raw), folder, seed=job["seed"])
        camp = load_campaign(folder)
        concealed = [e for e in [job.get("effect")] + [a[0] for a in job.get("also", [])] if e]
        base = tuple(b for b in ("sting_motion", "load_dependent_stiffness") if b not in concealed)
        t1 = time.perf_counter()
        d = diagnose_campaign(camp, base)
        out["diagnose_s"] = time.perf_counter() - t1
        out["findings"] = [f.effect for f in d.findings]
        out["terms"] = [f.term for f in d.findings]
        out["unresolved"] = [f.effect for f in d.unresolved]
        out["unexplained"] = len(d.unexplained)
        out["proposals"] = [u.get("proposal", {}).get("term") if u.get("proposal") else None for u in d.unexplained]
        out["failed_steps"] = [u["failed_step"] for u in d.unexplained if u.get("failed_step")]
        if job.get("oracle", True):
            st = {}
            for e, sh in [(job.get("effect"), job.get("shape", ""))] + [(a[0], a[2]) for a in job.get("also", [])]:
                if e:
                    st[e] = oracle_strength(camp, base, e, shape=ORACLE_SHAPE.get(sh, ""))
            out["strength"] = st
        if job.get("effect") == "sting_motion":
            f = next((f for f in d.findings if f.effect == "sting_motion"), None)
            out["sting_determination"] = None if f is None else f.where.get("determination", {}).get("condition_number")
    except Exception as exc:  # noqa: BLE001 - the benchmark counts tracebacks; it never stops at one
        out["traceback"] = "".join(traceback.format_exception(exc))[-2000:]
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    out["seconds"] = time.perf_counter() - t0
    return out


# --------------------------------------------------------------------------- drawing the cases
def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def jobs_for(groups: list[str], rng: np.random.Generator, root: Path, n: dict[str, int]) -> list[dict]:
    jobs: list[dict] = []

    def add(group: str, **kw) -> None:
        jobs.append({"group": group, "folder": str(root / f"case-{len(jobs):04d}"), "seed": int(rng.integers(1, 2**31)),
                     **kw})

    if "uncalibrated" in groups:
        es = EFFECT_SIZES["sting_motion"]
        for _ in range(n["uncalibrated"]):
            add("uncalibrated", effect="sting_motion", size=_log_uniform(rng, 0.05, es.high * 3), uncalibrated=True)
    if "pairs" in groups:
        effects = [e for e in EFFECT_SIZES if e not in ("sting_motion", "load_dependent_stiffness")]
        while len([j for j in jobs if j["group"] == "pairs"]) < n["pairs"]:
            a, b = rng.choice(effects, 2, replace=False)
            if FAMILY[a] == FAMILY[b] and not {a, b} & {"bridge_crosstalk", "bridge_nonlinearity"}:
                continue  # pairs across families (or a bridge effect's records and bench sides)
            # sizes from the upper third of each range: a pair scored at >= 3x needs both effects seen
            sa = EFFECT_SIZES[a]
            sb = EFFECT_SIZES[b]
            add("pairs", effect=str(a), size=_log_uniform(rng, sa.low ** (1 / 3) * sa.high ** (2 / 3), sa.high),
                also=[[str(b), _log_uniform(rng, sb.low ** (1 / 3) * sb.high ** (2 / 3), sb.high), ""]])
    if "shapes" in groups:
        for (eff, shape), (lo, hi) in SHAPE_RANGES.items():
            for _ in range(n["shapes"]):
                add("shapes", effect=eff, shape=shape, size=_log_uniform(rng, lo, hi))
    if "outside" in groups:
        for kind, (lo, hi) in OUTSIDE_SIZES.items():
            for _ in range(n["outside"]):
                add("outside", outside=kind, size_outside=_log_uniform(rng, lo, hi), oracle=False)
    if "clean" in groups:
        for _ in range(n["clean"]):
            add("clean", oracle=False)
    if "curves" in groups:
        only = n.get("curve_effects") or []
        for eff, es in EFFECT_SIZES.items():
            if only and eff not in only:
                continue
            lo, hi = CURVE_RANGES.get(eff, (es.low, es.high))
            for _ in range(n["curves"]):
                add("curves", effect=eff, size=_log_uniform(rng, lo, hi))
        for (eff, shape), es in EFFECT_SHAPES.items():
            if only and f"{eff}/{shape}" not in only:
                continue
            lo, hi = CURVE_RANGES.get(f"{eff}/{shape}", (es.low, es.high))
            for _ in range(n["curves"]):
                add("curves", effect=eff, shape=shape, size=_log_uniform(rng, lo, hi))
    return jobs


# --------------------------------------------------------------------------- scoring
def _right(r: dict) -> bool:
    want = {r["effect"]} | {a[0] for a in r.get("also", [])}
    got = r.get("findings", [])
    if r.get("also"):
        return want <= set(got)
    return bool(got) and got[0] == r["effect"]


def _strong(r: dict) -> bool:
    st = r.get("strength") or {}
    return bool(st) and min(st.values()) >= 3


def _logistic_s50(sizes: np.ndarray, hit: np.ndarray) -> float:
    """Size at 50 % detection from a logistic fit in log size (maximum likelihood)."""
    x = np.log(sizes)
    if hit.all() or not hit.any():
        return math.nan

    def nll(p: np.ndarray) -> float:
        z = (x - p[0]) / math.exp(p[1])
        pr = np.clip(1 / (1 + np.exp(-z)), 1e-9, 1 - 1e-9)
        return -float(np.sum(hit * np.log(pr) + (1 - hit) * np.log(1 - pr)))

    with np.errstate(over="ignore"):
        res = scipy.optimize.minimize(nll, [float(np.median(x)), 0.0], method="Nelder-Mead")
    mu = float(np.clip(res.x[0], x.min() - 1.0, x.max() + 1.0))  # a step at the edge of the sizes drawn
    return float(math.exp(mu))


def summarise(results: list[dict], wall: float) -> tuple[str, dict]:
    lines = [f"{len(results)} cases, wall time {wall:.0f} s; tracebacks: "
             f"{sum('traceback' in r for r in results)}; failed finder steps: "
             f"{sum(len(r.get('failed_steps', [])) for r in results)}", ""]
    ok = [r for r in results if "traceback" not in r]
    for group in ("uncalibrated", "pairs", "shapes"):
        rs = [r for r in ok if r["group"] == group]
        if not rs:
            continue
        strong = [r for r in rs if _strong(r)]
        hits = [r for r in strong if _right(r)]
        lines.append(f"{group}: right at >= 3x threshold {len(hits)}/{len(strong)} "
                     f"({100 * len(hits) / max(len(strong), 1):.0f} %); any size {sum(_right(r) for r in rs)}/{len(rs)}")
        for r in strong:
            if not _right(r):
                what = r["effect"] + ("/" + r["shape"] if r.get("shape") else "") + "".join(f" + {a[0]}" for a in r.get("also", []))
                lines.append(f"  miss {r['case']}: {what} -> {r['findings']} (unresolved {r['unresolved']}, "
                             f"unexplained {r['unexplained']}; strengths {', '.join(f'{k} {v:.1f}' for k, v in r['strength'].items())})")
        if group == "shapes":
            for key in sorted({(r['effect'], r['shape']) for r in rs}):
                sub = [r for r in strong if (r["effect"], r["shape"]) == key]
                shape_ok = [r for r in sub if any(t.split("/")[-1].startswith(key[1]) for t in r["terms"] if "/" in t)]
                lines.append(f"  {key[0]}/{key[1]}: right {sum(_right(r) for r in sub)}/{len(sub)}, "
                             f"the shape named {len(shape_ok)}/{len(sub)}")
        if group == "pairs":
            pairs = sorted({tuple(sorted((r["effect"], r["also"][0][0]))) for r in rs})
            lines.append(f"  distinct pairs: {len(pairs)}: " + "; ".join(f"{a}+{b}" for a, b in pairs))
    rs = [r for r in ok if r["group"] == "outside"]
    if rs:
        unexp = [r for r in rs if r["unexplained"] and any(r["proposals"])]
        named = [r for r in rs if r["findings"]]
        lines.append(f"outside the catalogue: reported unexplained with a proposal {len(unexp)}/{len(rs)} "
                     f"({100 * len(unexp) / len(rs):.0f} %); a catalogue effect named {len(named)}/{len(rs)} "
                     f"({100 * len(named) / len(rs):.0f} %)")
        for kind in OUTSIDE_SIZES:
            sub = [r for r in rs if r["outside"] == kind]
            props: dict[str, int] = {}
            for r in sub:
                for p in r["proposals"]:
                    if p:
                        props[p] = props.get(p, 0) + 1
            lines.append(f"  {kind}: unexplained+proposal {sum(r in unexp for r in sub)}/{len(sub)}, named "
                         f"{sum(bool(r['findings']) for r in sub)}/{len(sub)} ({sorted({e for r in sub for e in r['findings']})}); "
                         f"proposals: {props}")
    rs = [r for r in ok if r["group"] == "clean"]
    if rs:
        fa = [r for r in rs if r["findings"] or r["unexplained"]]
        lines.append(f"clean: false alarms {len(fa)}/{len(rs)} ({100 * len(fa) / len(rs):.1f} %)"
                     + (": " + "; ".join(f"{r['case']} {r['findings'] or 'unexplained'}" for r in fa) if fa else ""))
    curves = {}
    rs = [r for r in ok if r["group"] == "curves"]
    if rs:
        lines += ["", "detection probability against size: the size at 50 % detection, finder (named among the "
                      "findings) over the oracle (its strength >= 1), from a logistic fit in log size"]
        for key in sorted({(r["effect"], r.get("shape", "")) for r in rs}):
            sub = [r for r in rs if (r["effect"], r.get("shape", "")) == key]
            sz = np.array([r["size"] for r in sub])
            finder = np.array([r["effect"] in r["findings"] for r in sub], dtype=float)
            oracle = np.array([r["strength"][r["effect"]] >= 1 for r in sub], dtype=float)
            s_f, s_o = _logistic_s50(sz, finder), _logistic_s50(sz, oracle)
            name = key[0] + (f"/{key[1]}" if key[1] else "")
            curves[name] = {"sizes": sz.tolist(), "finder": finder.tolist(), "oracle": oracle.tolist(),
                            "s50_finder": s_f, "s50_oracle": s_o}
            ratio = s_f / s_o if s_o > 0 and math.isfinite(s_o) and math.isfinite(s_f) else math.nan
            curves[name]["ratio"] = ratio
            lines.append(f"  {name:30s} n {len(sub):3d}  finder {s_f:10.3g}  oracle {s_o:10.3g}  ratio {ratio:6.2f}"
                         f"  (detected: finder {int(finder.sum())}, oracle {int(oracle.sum())})")
    return "\n".join(lines), curves


def plot_curves(curves: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(curves)
    cols = 4
    fig, axes = plt.subplots((n + cols - 1) // cols, cols, figsize=(14, 2.6 * ((n + cols - 1) // cols)), squeeze=False)
    for ax, (name, c) in zip(axes.ravel(), curves.items()):
        sz = np.array(c["sizes"])
        edges = np.geomspace(sz.min(), sz.max() * 1.0001, 7)
        mid = np.sqrt(edges[:-1] * edges[1:])
        for key, mk, col in (("finder", "o", "C0"), ("oracle", "x", "C3")):
            y = np.array(c[key])
            ax.semilogx(sz, y + (0.04 if key == "oracle" else -0.04), mk, ms=3, alpha=0.4, color=col)
            frac = [y[(sz >= a) & (sz < b)].mean() if ((sz >= a) & (sz < b)).any() else np.nan
                    for a, b in zip(edges[:-1], edges[1:])]
            ax.semilogx(mid, frac, "-" + mk, color=col, label=f"{key} (50 % at {c[f's50_{key}']:.2g})")
        ax.set_title(name, fontsize=9)
        ax.set_ylim(-0.1, 1.1)
        ax.legend(fontsize=6)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.suptitle("detection probability against effect size (share detected per size bin; points are cases): the "
                 "finder beside the oracle (true term, location, shape; same false-alarm level)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def resummarise(out: Path) -> None:
    """Score a finished run again from its results.json (after a change to the scoring only)."""
    results = json.loads((out / "results.json").read_text())
    text, curves = summarise(results, sum(r.get("seconds", 0.0) for r in results) / 2)
    (out / "summary.txt").write_text(text + "\n")
    if curves:
        (out / "curves.json").write_text(json.dumps(curves, indent=1))
        plot_curves(curves, out / "detection.png")
    print(text)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--groups", default="uncalibrated,pairs,shapes,outside,clean,curves")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/concealed/groups"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=2028)
    ap.add_argument("--n-uncalibrated", type=int, default=12)
    ap.add_argument("--n-pairs", type=int, default=16)
    ap.add_argument("--n-shapes", type=int, default=8)
    ap.add_argument("--n-outside", type=int, default=8)
    ap.add_argument("--n-clean", type=int, default=200)
    ap.add_argument("--n-curves", type=int, default=24)
    ap.add_argument("--curve-effects", default="", help="comma-separated effects (or effect/shape) for the curves")
    args = ap.parse_args()
    groups = [g for g in args.groups.split(",") if g]
    rng = np.random.default_rng(args.seed)
    root = Path("/tmp") / f"stingcal-groups-{args.seed}"
    n = {"uncalibrated": args.n_uncalibrated, "pairs": args.n_pairs, "shapes": args.n_shapes,
         "outside": args.n_outside, "clean": args.n_clean, "curves": args.n_curves,
         "curve_effects": [e for e in args.curve_effects.split(",") if e]}
    jobs = jobs_for(groups, rng, root, n)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as ex:
        results = list(ex.map(one_case, jobs, chunksize=1))
    wall = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    text, curves = summarise(results, wall)
    (args.out / "summary.txt").write_text(text + "\n")
    if curves:
        (args.out / "curves.json").write_text(json.dumps(curves, indent=1))
        plot_curves(curves, args.out / "detection.png")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
