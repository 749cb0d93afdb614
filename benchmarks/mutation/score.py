"""The mutation score of the physics core from ``mutmut results --all true`` (benchmarks/mutation/run.sh).

    python benchmarks/mutation/score.py benchmarks/mutation/results.txt ["stingcal.phasor.*" ...] [--sample]

Per module and over all: mutants killed, survived, with no test reaching them, timed out, not yet run; the
score is killed (a timeout counts as killed: the mutant changed the behaviour) over every mutant run, the
untested ones counting against it.  With globs, only the mutants they match.  With ``--sample`` (the mutants
run are a uniform random sample, ``sample.py``) also the score's 95 % Clopper-Pearson interval as an
estimate over the whole set.  Then every survivor by name.
"""

from __future__ import annotations

import collections
import fnmatch
import sys


def main(argv: list[str]) -> int:
    with_ci = "--sample" in argv
    argv = [a for a in argv if a != "--sample"]
    path, globs = argv[0], argv[1:]
    by_module: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    survivors = []
    for line in open(path, encoding="utf-8"):
        line = line.strip()
        if not line or ":" not in line:
            continue
        name, status = (part.strip() for part in line.rsplit(":", 1))
        if globs and not any(fnmatch.fnmatch(name, g) for g in globs):
            continue
        module = name.split(".x", 1)[0]
        by_module[module][status] += 1
        if status in ("survived", "no tests"):
            survivors.append(f"{name}: {status}")
    total: collections.Counter = collections.Counter()
    print(f"{'module':28s} {'killed':>7s} {'survived':>8s} {'no tests':>8s} {'timeout':>7s} {'not run':>7s} {'score':>7s}"
          + ("  95 % interval" if with_ci else ""))
    for module in sorted(by_module):
        c = by_module[module]
        total.update(c)
        print(_row(module, c, with_ci))
    print(_row("all", total, with_ci))
    print("\nsurvivors:")
    print("\n".join(survivors) or "none")
    return 0


def _row(name: str, c: collections.Counter, with_ci: bool = False) -> str:
    killed = c["killed"] + c["timeout"]
    run = killed + c["survived"] + c["no tests"] + c["suspicious"]
    score = f"{100 * killed / run:.1f} %" if run else "-"
    ci = ""
    if with_ci and run:
        from sample import binomial_interval  # this folder's; scipy only when asked

        lo, hi = binomial_interval(killed, run)
        ci = f"  {100 * lo:.1f} to {100 * hi:.1f} %"
    return (f"{name:28s} {c['killed']:7d} {c['survived']:8d} {c['no tests']:8d} {c['timeout']:7d} "
            f"{c['not checked']:7d} {score:>7s}{ci}")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
