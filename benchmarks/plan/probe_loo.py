"""Does the drawn leave-one-out check lower a case's predicted power?  Reruns cases of a decide benchmark
file with ``decision.step_power`` wrapped: each call is also drawn without the held-out check
(``held=None``), and the powers of the calls at the plan's final number of records are printed, both
ways, beside the stored prediction and rerun rate.

    python benchmarks/plan/probe_loo.py benchmarks/plan/decide_mc_est_seed{SEED}.jsonl SEED:CASE [SEED:CASE ...]

Each case is rerun once (one repeat of its planned records), so its "rerun now" is one more draw.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import decide_plans as DP  # noqa: E402

import stingcal.plan.decide as DE  # noqa: E402

_calls: list[tuple[int, float, float]] = []
_step_power = DE.step_power


def _both(*a, **k):
    full = _step_power(*a, **k)
    _calls.append((len(a[5]), full, _step_power(*a, **{**k, "held": None})))
    return full


def main(argv: list[str]) -> int:
    DE.step_power = _both
    pattern = argv[0]
    for spec in argv[1:]:
        sd, case = map(int, spec.split(":"))
        r = [json.loads(line) for line in open(pattern.replace("{SEED}", str(sd)))][case]
        job = {k: r[k] for k in ("case", "effect", "size", "seed", "k")}
        job.update(repeats=1, folder=f"/tmp/probe-loo/{sd}-{case}")
        _calls.clear()
        out = DP.one_case(job)
        most = max((c[0] for c in _calls), default=0)
        last = [(round(f, 2), round(n, 2)) for m, f, n in _calls if m == most][-4:]
        print(f"{spec} {r['effect']} k={r['k']} predicted {r['predicted_power']:.2f} right {r['right_rate']}; "
              f"last calls (with, without the held-out check): {last}; rerun now {out.get('decided')}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
