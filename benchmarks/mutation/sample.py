"""A uniform random sample of mutant names, for a mutation run too long to finish (benchmarks/mutation/README.md).

    mutmut results --all true > all.txt
    python benchmarks/mutation/sample.py all.txt 400 21 "stingcal.reduction.*" "stingcal.tare.*" > sample.txt
    benchmarks/mutation/run.sh $(cat sample.txt)

The names the globs match, sorted, shuffled by ``random.Random(seed)``; the first ``n``.  The same file, size
and seed give the same sample, and a larger ``n`` extends it (the first ``n`` of one permutation).  With
:func:`binomial_interval` ``score.py``'s figures become an estimate of the whole set's score.
"""

from __future__ import annotations

import fnmatch
import random
import sys

from scipy.stats import beta


def sample(names: list[str], n: int, seed: int) -> list[str]:
    """The first ``n`` of the sorted ``names`` shuffled by ``random.Random(seed)``."""
    out = sorted(names)
    random.Random(seed).shuffle(out)
    return out[:n]


def binomial_interval(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson interval of a proportion ``k / n`` (exact: at least ``level`` coverage)."""
    a = (1 - level) / 2
    lo = float(beta.ppf(a, k, n - k + 1)) if k > 0 else 0.0
    hi = float(beta.ppf(1 - a, k + 1, n - k)) if k < n else 1.0
    return lo, hi


def main(argv: list[str]) -> int:
    path, n, seed, globs = argv[0], int(argv[1]), int(argv[2]), argv[3:]
    names = []
    for line in open(path, encoding="utf-8"):
        if ":" not in line:
            continue
        name = line.rsplit(":", 1)[0].strip()
        if not globs or any(fnmatch.fnmatch(name, g) for g in globs):
            names.append(name)
    print("\n".join(sample(names, n, seed)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
