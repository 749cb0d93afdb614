"""Is the drawn step right once the effect's true size is known?  The oracle power beside the plan's.

    python benchmarks/plan/probe_oracle.py benchmarks/plan/decide_mc_est_seed{SEED}.jsonl 6 7 8 9 --out FILE

For each scored case of a decide benchmark file whose true side is H1 (a single-parameter effect), the plan
is made again (``plan_decide``, deterministic for its seed) with ``decision.step_power`` wrapped: every call
is also drawn with the true side's parameters conditioned on the effect's own parameter at its simulated
value (the truth), the others scattering about their estimates with the existing records' conditional
covariance.  That "oracle" power is what the step would predict if the plan knew the size; set beside the
plan's power and the fraction the finder decided right in the stored reruns, it tells a wrong step
(oracle far from the reruns) from a size the existing records could not pin down (oracle near the reruns,
plan far from both: the plan's flat scatter of the size against the benchmark's drawn sizes).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import decide_plans as DP  # noqa: E402

import stingcal.plan.decide as DE  # noqa: E402
from stingcal.concealed import baseline_for, case_spec  # noqa: E402
from stingcal.discrepancy import diagnose_campaign  # noqa: E402
from stingcal.formats import load_campaign  # noqa: E402
from stingcal.plan.decision import _basis  # noqa: E402
from stingcal.simulator import simulate_campaign, spec_from_dict  # noqa: E402

_step_power = DE.step_power
_calls: list[tuple[tuple, float, float]] = []
_TRUE: dict[str, float] = {}


def _oracle_z(truth, fixed, n_prior, z_x, true_value):
    """``z_x`` with the draws' own parameter set to its true value (a Gaussian conditional, column by column)."""
    c = truth.own[0]
    _, s, Vt = _basis(truth.J[fixed])
    dof_t = max(len(fixed) - n_prior - truth.k, 1)
    scale = max(float(truth.r[fixed] @ truth.r[fixed]) / dof_t, 1.0)
    T = Vt.T / s * math.sqrt(scale)  # parameter draw = T z
    z = z_x[: T.shape[1]]
    delta = T @ z
    Cc = T @ T[c]  # C[:, c]
    # the rows' perturbation is the residual's (model - data) at the estimates: the truth's data are the model at
    # theta_true, so the perturbation is J (theta_hat - theta_true), a parameter draw of minus the offset
    want = float(truth.own_values[0]) - true_value
    # delta' = delta + C[:, c] / C[c, c] (want - delta_c) ; z' = T^+ delta' (delta' in T's column space)
    adj = np.outer(Cc / Cc[c], want - delta[c])
    z_new = z + np.linalg.lstsq(T, adj, rcond=None)[0]
    out = z_x.copy()
    out[: T.shape[1]] = z_new
    return out


def _both(base, cands, truth, fixed, idx, chosen, n_prior, *a, **k):
    plan = _step_power(base, cands, truth, fixed, idx, chosen, n_prior, *a, **k)
    tv = _TRUE.get(truth.term)
    oracle = math.nan
    if tv is not None and truth.own and len(chosen):
        zx = _oracle_z(truth, fixed, n_prior, k["z_x"], tv)
        oracle = _step_power(base, cands, truth, fixed, idx, chosen, n_prior, *a, **{**k, "z_x": zx})
    _calls.append((tuple(chosen), plan, oracle))
    return plan


def one(row: dict) -> dict:
    DE.step_power = _both
    _calls.clear()
    eff = row["effect"]
    term = DP.TERM.get(eff, eff)
    _TRUE.clear()
    _TRUE[term] = row["size"]
    folder = Path(f"/tmp/probe-oracle/{row['seed']}")
    try:
        raw = case_spec(eff, row["size"], row["seed"])
        simulate_campaign(spec_from_dict(raw), folder, seed=row["seed"])
        camp = load_campaign(folder)
        base = baseline_for(eff)
        d = diagnose_campaign(camp, base).to_dict()
        DE.plan_decide(camp, d, base, runs=2, seed=row["seed"], only={term})
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    final = _calls[-1][0]
    want = final[: row["k"]]
    hit = [c for c in _calls if c[0] == want]
    plan, oracle = (hit[-1][1], hit[-1][2]) if hit else (math.nan, math.nan)
    return {"case": row["case"], "effect": eff, "kind": row["kind"], "k": row["k"], "stored": row["predicted_power"],
            "plan": plan, "oracle": oracle, "right": row["right_rate"]}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("pattern")
    ap.add_argument("seeds", nargs="+", type=int)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    rows = []
    for sd in args.seeds:
        for line in open(args.pattern.replace("{SEED}", str(sd))):
            r = json.loads(line)
            if r.get("scored") and r.get("true_side") == "H1" and r.get("estimates") and len(r["estimates"]) == 1:
                rows.append(dict(r, bench_seed=sd))
    with ProcessPoolExecutor(args.workers) as ex:
        out = list(ex.map(one, rows))
    args.out.write_text("\n".join(json.dumps(o) for o in out) + "\n")
    for lo, hi in ((0.0, 0.2), (0.2, 0.5), (0.5, 0.8), (0.8, 0.95), (0.95, 1.01)):
        b = [o for o in out if lo <= o["stored"] < hi]
        if b:
            print(f"[{lo:.2f}, {min(hi, 1):.2f}): {len(b)} cases; plan {np.mean([o['plan'] for o in b]):.2f} "
                  f"(stored {np.mean([o['stored'] for o in b]):.2f}), oracle {np.nanmean([o['oracle'] for o in b]):.2f}, "
                  f"rerun right {np.mean([o['right'] for o in b]):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
