"""The finder's blind spots (issue 12): uncalibrated stings, pairs of effects, second shapes, physics outside the
catalogue, many clean cases, and detection probability against an oracle.

    python benchmarks/concealed/groups.py --out benchmarks/concealed/groups            # every group
    python benchmarks/concealed/groups.py --groups pairs,outside --out /tmp/g          # some
    python benchmarks/concealed/groups.py --groups outside,unsettled,friction,clean --n-clean 40 --workers 2 \
        --out benchmarks/concealed/groups                                             # issue 20's groups

Groups (each case a random rig of ``stingcal.concealed``; labels kept apart from the cases):

- ``uncalibrated``: a sting with no gage and no bench session; the sting's motion is the concealed effect.
- ``pairs``: two effects at once, from different families or the same family's records and bench sides,
  drawn at random from the catalogue (at least six distinct pairs).
- ``shapes``: the second shape of every family that has one (a hysteresis loop closing at the turning
  points, a cubic bridge curve, an exponential zero warm-up over a quarter of the session).
- ``outside`` (issue 20): physics the catalogue does not hold, each a switch of the simulator that acts on every
  measurement it physically touches, bench sessions and records alike (``stingcal.concealed.OUTSIDE_EFFECTS``,
  ``stingcal.simulator.structure``): a hardening and a softening cubic flexure spring, an asymmetric (quadratic)
  spring, a flexure stiffness drifting with the clock, one following the day's temperature, a
  frequency-independent (hysteretic) loss, a drifting sting compliance; on rigid gaged stings (the gage and the
  sting session show them rigid), flexible gaged ones and a few ungaged ones.  Every case's flexure-stiffness
  session loads up and back down.
- ``unsettled``: dry friction at about 3x its threshold and up, in forced records that start 0.2 to 1 s after
  their drive was switched on from rest (not steady): friction is to be named and the records flagged not
  steady.
- ``friction``: dry friction strong enough that a per-record damping change competes as a proxy
  (``friction_proxy``), and dry friction with a lag on the beam channel (``friction_lag``): both to be named.
- ``clean``: no concealed effect.  ``clean_variants``: none either, on the outside group's rigs (rigid and
  flexible gaged stings, the flexure session loading up and down): that group's false-alarm control.
- ``curves``: single effects at sizes around their threshold, for detection probability against the oracle
  (the F test of the true term, at the true location, in its true shape, at the finder's level).

Scored: the top finding right (pairs: both effects among the findings) on cases at >= 3x threshold (the
oracle strength; for pairs the weaker effect's); outside cases: a catalogue effect named (<= 5 %),
unexplained with a located signature (>= 90 %), and where the finder's generic library holds the true form
(cubic spring, drift, hysteretic loss) the proposal that term (>= 80 %) with its coefficient within 3
standard errors of the truth; the friction groups: friction (and the lag) named, unsettled records flagged; false alarms on clean cases; tracebacks (none allowed:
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

from stingcal.concealed import EFFECT_SHAPES, EFFECT_SIZES, OUTSIDE_EFFECTS, baseline_for, case_spec
from stingcal.discrepancy import diagnose_campaign, misfit_strength, oracle_strength
from stingcal.formats import load_campaign
from stingcal.simulator import simulate_campaign, spec_from_dict

FAMILY = {"sting_motion": "sting", "sting_mode": "sting", "sting_damping": "sting", "unbalance": "structural",
          "gravity_pendulum": "structural", "dry_friction": "structural", "amplitude_damping": "structural",
          "load_dependent_stiffness": "structural", "channel_delay": "channel", "bridge_crosstalk": "bridges",
          "bridge_nonlinearity": "bridges", "hysteresis": "bridges", "zero_drift": "bridges"}
ORACLE_SHAPE = {"loop": "loop", "cubic": "cubic", "warmup": "warmup3"}


# --------------------------------------------------------------------------- the out-of-catalogue physics
#: the outside effects (``stingcal.concealed.OUTSIDE_EFFECTS``: simulator switches acting on the bench and the
#: records alike) and the rig variants each is drawn on; the ungaged ones (a diagnosis of 40 to 320 s) are few
OUTSIDE_VARIANTS = {"cubic_spring": ("rigid", "flexible"), "softening_spring": ("rigid", "flexible"),
                    "quadratic_spring": ("rigid", "flexible"), "stiffness_drift": ("rigid", "flexible"),
                    "stiffness_daily": ("rigid", "flexible"), "hysteretic_loss": ("rigid", "flexible"),
                    "sting_compliance_drift": ("flexible",)}
OUTSIDE_UNGAGED = ("cubic_spring", "stiffness_drift", "hysteretic_loss")
#: the finder's generic terms that are the true form of an outside effect, and the parameter they carry
TRUE_FORM = {"cubic_spring": "stiffness k3 theta^3", "softening_spring": "stiffness k3 theta^3",
             "stiffness_drift": "stiffness trend with time of day", "hysteretic_loss": "damping c / omega"}
#: the curves group's sizes where the blind-case range would miss the threshold
CURVE_RANGES = {"sting_damping": (3e-9, 3e-6)}
#: the shapes group's sizes: from near each shape's threshold up (their blind-case ranges start far below)
SHAPE_RANGES = {("hysteresis", "loop"): (3e-4, 2e-2), ("bridge_nonlinearity", "cubic"): (1e-5, 1e-3),
                ("zero_drift", "warmup"): (5e-4, 3e-2)}
#: unsettled forced records: the record starts this long after the drive was switched on from rest [s]
SETTLE_S = (0.2, 1.0)
#: dry friction sizes of the unsettled and friction groups: from about 3x its threshold up [ft-lb]
FRICTION_STRONG = (2e-3, 3e-2)


def job_spec(job: dict, noise_scale: float = 1.0) -> dict:
    """The simulator spec of one job's case (``stingcal.concealed.case_spec`` with the job's variants);
    ``noise_scale=1e-6``: its noise-free twin."""
    return case_spec(job.get("effect") or job.get("outside"), job.get("size", 0.0), job["seed"], noise_scale=noise_scale,
                     shape=job.get("shape", ""), also=tuple(tuple(a) for a in job.get("also", [])),
                     uncalibrated_sting=job.get("uncalibrated", False), sting_variant=job.get("variant", ""),
                     flexure_unload=job.get("flexure_unload", False),
                     settle_s=tuple(job["settle_s"]) if job.get("settle_s") else None)


def case_truth(job: dict, raw: dict) -> dict:
    """A case's truth for its label: the effect's size and unit, the rig variant, the rig's flexure and sting,
    and where the finder's generic library holds the effect's form, that term and its value in the finder's
    units and signs (the flexure moment ``-k3 theta^3``; a stiffness trend in ft-lb/rad of restoring stiffness
    per hour; a loss ``c / omega`` with ``c = eta |M_theta_f|`` in ft-lb/rad)."""
    kind = job.get("outside") or job.get("effect")
    es = OUTSIDE_EFFECTS.get(kind) or EFFECT_SIZES.get(kind) if kind else None
    K0 = raw["truth"]["flexure"]["M_theta_f_ftlb_per_rad"]
    size = job.get("size", 0.0)
    out = {"effect": kind, "size": size, "unit": es.unit if es else "", "variant": job.get("variant") or
           ("ungaged" if job.get("uncalibrated") else "flexible"), "M_theta_f_ftlb_per_rad": K0,
           "sting_EI_lbft2": raw["truth"]["sting"]["EI_lbft2"],
           "sting_gage": raw["rig"].get("sting_gage_instrumented", True),
           "also": job.get("also", []), "settle_s": {r["run_id"]: r["settle_s"] for r in raw["runs"] if "settle_s" in r}}
    if kind in ("cubic_spring", "softening_spring"):
        out.update(true_form=TRUE_FORM[kind], true_value=size if kind == "cubic_spring" else -size,
                   k3_ftlb_per_rad3=size if kind == "cubic_spring" else -size)
    elif kind == "stiffness_drift":  # the vacuum records are on one day: a linear trend in its hours
        out.update(true_form="stiffness trend with time of day", true_value=-size * K0)
    elif kind == "hysteretic_loss":  # vacuum and damper records carry no static load: M_theta_f_eff = M_theta_f
        out.update(true_form="damping c / omega", true_value=-size * K0)
    return out


# --------------------------------------------------------------------------- one case
def one_case(job: dict) -> dict:
    folder = Path(job["folder"])
    shutil.rmtree(folder, ignore_errors=True)
    t0 = time.perf_counter()
    out = {**{k: v for k, v in job.items() if k != "folder"}, "case": folder.name}
    try:
        raw = job_spec(job)
        out["truth"] = case_truth(job, raw)
        simulate_campaign(spec_from_dict(raw), folder, seed=job["seed"])
        camp = load_campaign(folder)
        concealed = [e for e in [job.get("effect")] + [a[0] for a in job.get("also", [])] if e]
        # an ungaged rig's sting has no bench constants: its motion (true physics of every case) is for the
        # finder to fit from the records, as in the uncalibrated group, so it is not in the baseline
        ungaged = job.get("uncalibrated") or job.get("variant") == "ungaged"
        base = tuple(b for b in ("sting_motion", "load_dependent_stiffness")
                     if b not in concealed and not (ungaged and b == "sting_motion"))
        t1, c1 = time.perf_counter(), time.process_time()
        d = diagnose_campaign(camp, base)
        # wall time, and this worker's own CPU time (the machine is shared: the wall time carries the others' load)
        out["diagnose_s"] = time.perf_counter() - t1
        out["diagnose_cpu_s"] = time.process_time() - c1
        out["findings"] = [f.effect for f in d.findings]
        out["terms"] = [f.term for f in d.findings]
        out["unresolved"] = [f.effect for f in d.unresolved]
        out["unexplained"] = len(d.unexplained)
        out["proposals"] = [u.get("proposal", {}).get("term") if u.get("proposal") else None for u in d.unexplained]
        out["failed_steps"] = [u["failed_step"] for u in d.unexplained if u.get("failed_step")]
        out["unresolved_terms"] = [f.term for f in d.unresolved]
        # what each unexplained entry carries (where, signature, proposal), for scoring again without rerunning
        out["unexplained_entries"] = [{k: u.get(k) for k in ("where", "signature", "proposal", "failed_step", "detail")}
                                      for u in d.unexplained]
        out["steady_flags"] = _steady_flags(d)
        if job.get("oracle", True):
            st = {}
            for e, sh in [(job.get("effect"), job.get("shape", ""))] + [(a[0], a[2]) for a in job.get("also", [])]:
                if e:
                    st[e] = oracle_strength(camp, base, e, shape=ORACLE_SHAPE.get(sh, ""))
            out["strength"] = st
        if job.get("outside"):
            out["strength_outside"] = outside_strength(job, camp, base, folder)
        if job.get("settle_s") and job.get("oracle", True):
            # the oracle on unsettled records is blunted by the transient it does not model either: the size
            # against threshold is scored on the same rig with its records settled
            twin = {k: v for k, v in job.items() if k != "settle_s"}
            tfold = Path(str(folder) + "-settled")
            simulate_campaign(spec_from_dict(job_spec(twin)), tfold, seed=job["seed"])
            try:
                out["strength_settled"] = {e: oracle_strength(load_campaign(tfold), base, e) for e in concealed}
            finally:
                shutil.rmtree(tfold, ignore_errors=True)
            # what the finder may use: the records that are steady (an unsteady one is set aside, rightly, as a
            # signal problem); an effect is scored at >= 3x on that evidence
            kept = kept_records(camp)
            out["strength_kept"] = {e: oracle_strength(kept, base, e) for e in concealed}
        if job.get("effect") == "sting_motion":
            f = next((f for f in d.findings if f.effect == "sting_motion"), None)
            out["sting_determination"] = None if f is None else f.where.get("determination", {}).get("condition_number")
    except Exception as exc:  # noqa: BLE001 - the benchmark counts tracebacks; it never stops at one
        out["traceback"] = "".join(traceback.format_exception(exc))[-2000:]
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    out["seconds"] = time.perf_counter() - t0
    return out


def outside_strength(job: dict, camp, base: tuple[str, ...], folder: Path) -> dict[str, float]:
    """An outside case's strength against threshold (``stingcal.discrepancy.misfit_strength``): what the
    baseline cannot absorb of the case's noise-free twin, bench sessions and records together, on the
    catalogue strengths' scale (1 = an oracle that knew the effect's form detects it half the time), less
    what the baseline leaves of the same rig without the effect (its own physics the baseline lacks)."""
    tfold, rfold = Path(str(folder) + "-noise-free"), Path(str(folder) + "-noise-free-without")
    simulate_campaign(spec_from_dict(job_spec(job, noise_scale=1e-6)), tfold, seed=job["seed"])
    simulate_campaign(spec_from_dict(job_spec({**job, "outside": None, "size": 0.0}, noise_scale=1e-6)), rfold,
                      seed=job["seed"])
    try:
        return misfit_strength(camp, load_campaign(tfold), base, reference=load_campaign(rfold))
    finally:
        shutil.rmtree(tfold, ignore_errors=True)
        shutil.rmtree(rfold, ignore_errors=True)


def kept_records(camp):
    """The campaign without its unsteady vacuum and bench records (``stingcal.steady``), as the finder sets
    them aside."""
    import dataclasses

    from stingcal.steady import unsteady_records

    bad = {p["record"] for _, p in unsteady_records(r for r in camp.runs if r.header.condition in ("vacuum", "bench"))}
    return dataclasses.replace(camp, runs=[r for r in camp.runs if r.header.run_id not in bad])


def _steady_flags(d) -> list[str]:
    """Whatever the diagnosis says about records that have not settled (the finder had no such check as of
    c05c6dc: this looks for any mention of it in what the diagnosis returns, its signal problems included)."""
    import re

    text = json.dumps({"findings": [f.__dict__ for f in d.findings], "unresolved": [f.__dict__ for f in d.unresolved],
                       "unexplained": d.unexplained, "residuals": d.residuals,
                       "signal_problems": getattr(d, "signal_problems", [])}, default=str)
    return sorted(set(re.findall(r"[^\"]{0,60}(?:not steady|unsteady|not settled|unsettled|transient)[^\"]{0,60}",
                                 text, flags=re.I)))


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
        # every outside case's flexure-stiffness session loads up and back down (so a loop can show)
        for kind, variants in OUTSIDE_VARIANTS.items():
            es = OUTSIDE_EFFECTS[kind]
            for variant in variants:
                for _ in range(n["outside"]):
                    add("outside", outside=kind, size=_log_uniform(rng, es.low, es.high), variant=variant,
                        flexure_unload=True, oracle=False)
        for kind in OUTSIDE_UNGAGED:
            es = OUTSIDE_EFFECTS[kind]
            for _ in range(n["outside_ungaged"]):
                # the upper half of the range: a diagnosis this slow is spent on cases that should be seen
                add("outside", outside=kind, size=_log_uniform(rng, math.sqrt(es.low * es.high), es.high),
                    variant="ungaged", flexure_unload=True, oracle=False)
    if "unsettled" in groups:
        for _ in range(n["unsettled"]):
            add("unsettled", effect="dry_friction", size=_log_uniform(rng, *FRICTION_STRONG), settle_s=list(SETTLE_S))
    if "friction" in groups:
        # friction strong enough that a per-record damping change competes with it as a proxy
        for _ in range(n["friction"]):
            add("friction_proxy", effect="dry_friction", size=_log_uniform(rng, *FRICTION_STRONG))
        # friction with a lag on the beam channel: both to be named
        cd = EFFECT_SIZES["channel_delay"]
        for _ in range(n["friction"]):
            add("friction_lag", effect="dry_friction", size=_log_uniform(rng, *FRICTION_STRONG),
                also=[["channel_delay", _log_uniform(rng, cd.low ** (1 / 3) * cd.high ** (2 / 3), cd.high), ""]])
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
    # (drawn last, so every other group's draws are what they were without it)
    if "clean_variants" in groups:  # the outside group's rigs with nothing concealed: its false-alarm control
        for variant in ("rigid", "flexible"):
            for _ in range(n.get("clean_variants", 0)):
                add("clean_variants", variant=variant, flexure_unload=True, oracle=False)
    return jobs


# --------------------------------------------------------------------------- scoring
def _right(r: dict) -> bool:
    want = {r["effect"]} | {a[0] for a in r.get("also", [])}
    got = r.get("findings", [])
    if r.get("also"):
        return want <= set(got)
    return bool(got) and got[0] == r["effect"]


def _right_any(r: dict) -> bool:
    """Every concealed effect among the findings (wherever in their order)."""
    want = {r["effect"]} | {a[0] for a in r.get("also", [])}
    return want <= set(r.get("findings", []))


def _located(u: dict) -> bool:
    """An unexplained entry whose signature says where: records or sessions, and what part or channel."""
    sig = u.get("signature") or {}
    where = u.get("where") or {}
    return bool(sig) and bool(sig.get("records") or sig.get("sessions") or where.get("records") or where.get("sessions"))


def _true_param(r: dict) -> tuple[str, float] | None:
    """The generic term of the finder's library that is the true form of the case's effect, and its value."""
    tr = r.get("truth") or {}
    return (tr["true_form"], tr["true_value"]) if tr.get("true_form") else None


def _proposal_z(r: dict) -> tuple[bool, float | None]:
    """(the proposal holds the true form, its coefficient's z against the truth) over the unexplained entries."""
    tp = _true_param(r)
    if tp is None:
        return False, None
    form, value = tp
    for u in r.get("unexplained_entries", []):
        prop = u.get("proposal") or {}
        for name, par in (prop.get("parameters") or {}).items():
            if name.startswith(form):
                z = (par["value"] - value) / par["stderr"] if par.get("stderr") else math.inf
                return True, float(z)
    return False, None


def _misnamed(r: dict) -> list[str]:
    """The catalogue findings of an outside case, less the rig's own physics (an ungaged rig's sting motion,
    found from the records, is true of every case)."""
    own = {"sting_motion"} if r.get("variant") == "ungaged" else set()
    return [e for e in r["findings"] if e not in own]


def outside_summary(rs: list[dict]) -> list[str]:
    """Issue 20's done-when figures for the outside group, overall and per effect and rig variant."""
    def row(sub: list[dict]) -> dict:
        named = [r for r in sub if _misnamed(r)]
        loc = [r for r in sub if any(_located(u) for u in r.get("unexplained_entries", []))]
        seen = [r for r in sub if _misnamed(r) or r["unresolved"] or r["unexplained"]]
        form = [r for r in sub if _true_param(r)]
        right = [r for r in form if _proposal_z(r)[0]]
        zs = [_proposal_z(r)[1] for r in right]
        return {"n": len(sub), "named": len(named), "located": len(loc), "seen": len(seen), "form": len(form),
                "right": len(right), "z_ok": sum(abs(z) <= 3 for z in zs), "zs": zs}

    def pct(a: int, b: int) -> str:
        return f"{a}/{b} ({100 * a / b:.0f} %)" if b else "0/0"

    t = row(rs)
    lines = [f"outside the catalogue ({t['n']} cases, every size): a catalogue effect named {pct(t['named'], t['n'])} "
             f"(target <= 5 %); unexplained with a located signature {pct(t['located'], t['n'])}; anything reported "
             f"{pct(t['seen'], t['n'])}; true-form proposal {pct(t['right'], t['form'])}, its "
             f"coefficient within 3 standard errors {pct(t['z_ok'], t['form'])}"]
    scored = [r for r in rs if "strength_outside" in r]
    if scored:
        # as the catalogue's effects are scored: on the cases an oracle that knew the form would see, >= 3x its
        # threshold (misfit_strength); a catalogue effect named is counted over every case above
        strong = [r for r in scored if r["strength_outside"]["strength"] >= 3]
        s3 = row(strong)
        lines.append(f"  at >= 3x threshold ({s3['n']} of {len(scored)} cases; strength = misfit_strength): named "
                     f"{pct(s3['named'], s3['n'])}; unexplained with a located signature {pct(s3['located'], s3['n'])} "
                     f"(target >= 90 %); true-form proposal {pct(s3['right'], s3['form'])} (target >= 80 %), its "
                     f"coefficient within 3 standard errors {pct(s3['z_ok'], s3['form'])}")
        weak = [r for r in scored if r["strength_outside"]["strength"] < 3]
        lines.append("  below 3x: " + ", ".join(
            f"{r['case']} {r['outside']} {r['strength_outside']['strength']:.2f}x"
            + (" named " + "+".join(_misnamed(r)) if _misnamed(r) else "")
            + (" located" if any(_located(u) for u in r.get("unexplained_entries", [])) else "") for r in weak))
        misses = [r for r in strong if _misnamed(r) or not any(_located(u) for u in r.get("unexplained_entries", []))
                  or (_true_param(r) and not _proposal_z(r)[0])]
        lines += [f"  miss at >= 3x: {r['case']} {r['outside']} {r['variant']} {r['strength_outside']['strength']:.1f}x: "
                  f"named {_misnamed(r)}, proposals {r['proposals']}" for r in misses]
    for kind in dict.fromkeys(r["outside"] for r in rs):
        for variant in dict.fromkeys(r["variant"] for r in rs if r["outside"] == kind):
            sub = [r for r in rs if r["outside"] == kind and r["variant"] == variant]
            x = row(sub)
            props: dict[str, int] = {}
            for r in sub:
                for p in r["proposals"]:
                    if p:
                        props[p] = props.get(p, 0) + 1
            names = sorted({e for r in sub for e in r["terms"]})
            lines.append(f"  {kind:22s} {variant:8s} n {x['n']:2d}: named {x['named']} {names}; located {x['located']}; "
                         f"reported {x['seen']}" + (f"; true form {x['right']}/{x['form']}, z " +
                                                     ", ".join(f"{z:+.1f}" for z in x["zs"]) if x["form"] else "")
                         + f"; proposals {props}")
    return lines


def _strong(r: dict) -> bool:
    st = r.get("strength_kept") or r.get("strength_settled") or r.get("strength") or {}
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


def _timing(rs: list[dict]) -> str:
    """Median and largest diagnosis time of a group's cases [s], wall and the worker's CPU."""
    out = []
    for key, what in (("diagnose_s", "wall"), ("diagnose_cpu_s", "CPU")):
        v = [r[key] for r in rs if key in r]
        if v:
            out.append(f"{what} median {np.median(v):.1f} s, max {max(v):.1f} s")
    return "diagnosis time: " + ("; ".join(out) if out else "not recorded")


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
        lines.append("  " + _timing(rs))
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
        lines += outside_summary(rs)
    for group, what in (("unsettled", "dry friction in forced records that have not settled"),
                        ("friction_proxy", "strong dry friction (a per-record damping proxy competes)"),
                        ("friction_lag", "dry friction with a lag on beam_V (both to be named)")):
        sub = [r for r in ok if r["group"] == group]
        if not sub:
            continue
        strong = [r for r in sub if _strong(r)]
        named = [r for r in sub if _right_any(r)]
        line = (f"{group} ({what}): named {len(named)}/{len(sub)} ({100 * len(named) / len(sub):.0f} %); at >= 3x "
                f"{sum(_right_any(r) for r in strong)}/{len(strong)}")
        if group == "unsettled":
            flagged = [r for r in sub if r.get("steady_flags")]
            both = [r for r in named if r.get("steady_flags")]
            line += (f"; records flagged not steady {len(flagged)}/{len(sub)}; named AND flagged {len(both)}/{len(sub)}")
        lines.append(line)
        for r in sub:
            if not _right_any(r):
                lines.append(f"  miss {r['case']}: {r['effect']} {r['size']:.3g}" + "".join(f" + {x[0]} {x[1]:.3g}" for x in r.get("also", []))
                             + f" -> {r['findings']} (unresolved {r['unresolved']}, unexplained {r['unexplained']}, "
                               f"proposals {r['proposals']}; strengths {', '.join(f'{k} {v:.1f}' for k, v in (r.get('strength') or {}).items())}"
                               + (f", settled twin {', '.join(f'{k} {v:.1f}' for k, v in r['strength_settled'].items())}"
                                  if r.get("strength_settled") else "")
                               + (f", on the steady records kept {', '.join(f'{k} {v:.1f}' for k, v in r['strength_kept'].items())}"
                                  if r.get("strength_kept") else "") + ")")
    for r in ok:
        if r["group"] == "clean_variants":
            r.setdefault("variant", "")
    rs = [r for r in ok if r["group"] == "clean_variants"]
    if rs:
        fa = [r for r in rs if r["findings"] or r["unexplained"]]
        lines.append(f"clean_variants (the outside group's rigs, nothing concealed): false alarms {len(fa)}/{len(rs)}"
                     + (": " + "; ".join(f"{r['case']} {r['variant']} {r['terms'] or 'unexplained'}" for r in fa) if fa else ""))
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


def resummarise(out: Path, strengths: Path | None = None) -> None:
    """Score a finished run again from its results.json (after a change to the scoring only); ``strengths``: a
    JSON of ``{case: misfit_strength(...)}`` computed afterwards for its outside cases (``--strengths``)."""
    results = json.loads((out / "results.json").read_text())
    if strengths is not None:
        st = json.loads(strengths.read_text())
        for r in results:
            if r["case"] in st:
                r["strength_outside"] = st[r["case"]]
    text, curves = summarise(results, sum(r.get("seconds", 0.0) for r in results) / 2)
    (out / "summary.txt").write_text(text + "\n")
    if curves:
        (out / "curves.json").write_text(json.dumps(curves, indent=1))
        plot_curves(curves, out / "detection.png")
    print(text)


def labels_for(jobs: list[dict]) -> dict:
    """Every case's truth, apart from the case folders (which the finder alone sees)."""
    out = {}
    for job in jobs:
        raw = job_spec(job)
        out[Path(job["folder"]).name] = {"group": job["group"], "seed": job["seed"], "shape": job.get("shape", ""),
                                         **case_truth(job, raw)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--groups", default="uncalibrated,pairs,shapes,outside,unsettled,friction,clean,curves,clean_variants")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/concealed/groups"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=2028)
    ap.add_argument("--n-uncalibrated", type=int, default=12)
    ap.add_argument("--n-pairs", type=int, default=16)
    ap.add_argument("--n-shapes", type=int, default=8)
    ap.add_argument("--n-outside", type=int, default=3, help="outside cases per effect and gaged rig variant")
    ap.add_argument("--n-outside-ungaged", type=int, default=1, help="ungaged outside cases per effect (slow)")
    ap.add_argument("--n-unsettled", type=int, default=10)
    ap.add_argument("--n-friction", type=int, default=8, help="cases of each friction group (proxy, lag pair)")
    ap.add_argument("--n-clean", type=int, default=200)
    ap.add_argument("--n-clean-variants", type=int, default=10, help="clean cases per outside rig variant")
    ap.add_argument("--n-curves", type=int, default=24)
    ap.add_argument("--curve-effects", default="", help="comma-separated effects (or effect/shape) for the curves")
    ap.add_argument("--work", type=Path, default=None,
                    help="folder for the simulated cases (default /tmp/stingcal-groups-SEED; two runs of one seed at once "
                         "need two)")
    args = ap.parse_args()
    groups = [g for g in args.groups.split(",") if g]
    rng = np.random.default_rng(args.seed)
    root = args.work or Path("/tmp") / f"stingcal-groups-{args.seed}"
    n = {"uncalibrated": args.n_uncalibrated, "pairs": args.n_pairs, "shapes": args.n_shapes,
         "outside": args.n_outside, "outside_ungaged": args.n_outside_ungaged, "unsettled": args.n_unsettled,
         "friction": args.n_friction, "clean": args.n_clean, "clean_variants": args.n_clean_variants, "curves": args.n_curves,
         "curve_effects": [e for e in args.curve_effects.split(",") if e]}
    jobs = jobs_for(groups, rng, root, n)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"labels_seed{args.seed}.json").write_text(json.dumps(labels_for(jobs), indent=1))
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
