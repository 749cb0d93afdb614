"""Regenerate the shipped sample campaigns from their parameter files.

    python scripts/make_sample_loads.py

Writes ``sample_loads/<name>/`` and ``<name>.true-constants.json`` (the true constants)
for every campaign spec ``sample_loads/<name>.toml``, and ``sample_loads/<name>/`` (its campaign
folders in time order and ``truth.json``) for every history spec (a file with ``[[campaigns]]``); the
same files and seed always give the same campaigns byte for byte.
"""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

from stingcal.reduction import write_constants
from stingcal.simulator import load_spec, simulate_campaign, true_constants
from stingcal.simulator.history import is_history_spec, load_history_spec, simulate_history

HERE = Path(__file__).resolve().parents[1] / "sample_loads"

if __name__ == "__main__":
    for spec_path in sorted(HERE.glob("*.toml")):
        out = HERE / spec_path.stem
        if out.exists():
            shutil.rmtree(out)
        if is_history_spec(tomllib.loads(spec_path.read_text(encoding="utf-8"))):
            simulate_history(load_history_spec(spec_path), out)
            print(f"wrote {out.relative_to(HERE.parent)} (campaign folders and truth.json)")
            continue
        spec = load_spec(spec_path)
        simulate_campaign(spec, out)
        consts = HERE / f"{spec_path.stem}.true-constants.json"
        write_constants(consts, true_constants(spec),
                        note="simulator truth for this campaign: stands in for fitted constants until bench/tare fits")
        print(f"wrote {out.relative_to(HERE.parent)} and {consts.relative_to(HERE.parent)}")
