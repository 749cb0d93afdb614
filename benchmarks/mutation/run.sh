#!/usr/bin/env bash
# Mutation testing of the physics core (issue 21, part 6): mutmut over stingcal.phasor, .reduction, .model and
# .tare (pyproject.toml [tool.mutmut]: the modules and the fast test files that exercise them), then the score.
#
#   benchmarks/mutation/run.sh                                   # every mutant of the four (about 3200)
#   benchmarks/mutation/run.sh "stingcal.phasor.*" "stingcal.model.*"   # some modules (mutmut's globs)
#
# One worker under nice (the machine is shared); mutmut keeps its results in mutants/ and resumes there.
set -euo pipefail
cd "$(dirname "$0")/../.."
MUTMUT=${MUTMUT:-mutmut}
PYTHON=${PYTHON:-python}
nice -n 10 "$MUTMUT" run --max-children "${WORKERS:-1}" "$@" || true  # a survivor is not a failure of the run
RESULTS=${RESULTS:-benchmarks/mutation/results.txt}  # the reduction and tare sample: results-reduction-tare.txt
"$MUTMUT" results --all true > "$RESULTS"
"$PYTHON" benchmarks/mutation/score.py "$RESULTS" "$@"
