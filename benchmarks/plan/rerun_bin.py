"""The cases of one bin of predicted power rerun with more repeats: is a bin's miss the reruns' noise?

    python benchmarks/plan/rerun_bin.py 0.2 0.5 6 benchmarks/plan/decide_mc_est_bin02_05_repeats6.jsonl \
        benchmarks/plan/decide_mc_est_seed{6,7,8,9}.jsonl

Every scored case of the given decide files whose stored predicted power is in ``[LOW, HIGH)`` is run again
whole by ``decide_plans.one_case`` (diagnosis, plan, reruns) with ``REPEATS`` reruns of its planned records
instead of the stored 2; the first two reruns are the stored ones (the same noise seeds), so the rest are
new draws.  Prints the bin's mean predicted power, the rate decided right now and as stored.
"""

from __future__ import annotations

import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import decide_plans as DP  # noqa: E402


def main(argv: list[str]) -> int:
    lo, hi, n, out_path, files = float(argv[0]), float(argv[1]), int(argv[2]), Path(argv[3]), argv[4:]
    jobs = []
    for f in files:
        for line in open(f):
            r = json.loads(line)
            if r.get("scored") and lo <= r["predicted_power"] < hi:
                j = {k: r[k] for k in ("case", "effect", "size", "seed", "k")}
                j.update(repeats=n, folder=f"/tmp/rerun-bin/{Path(f).stem}-{r['case']}", file=f,
                         stored_right=r["right_rate"])
                jobs.append(j)
    with ProcessPoolExecutor(2) as ex:
        out = list(ex.map(DP.one_case, jobs))
    out_path.write_text("".join(json.dumps(o) + "\n" for o in out))
    ok = [o for o in out if o.get("scored")]
    print(f"{len(ok)} cases: predicted {np.mean([o['predicted_power'] for o in ok]):.2f}, decided right "
          f"{np.mean([o['right_rate'] for o in ok]):.2f} ({n} reruns each), stored "
          f"{np.mean([o['stored_right'] for o in ok]):.2f} (2 reruns)")
    for o in ok:
        print(Path(o["file"]).stem, o["case"], o["effect"], o["kind"], f"{o['predicted_power']:.2f}", o["decided"],
              o["stored_right"])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
