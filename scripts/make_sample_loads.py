"""Regenerate the shipped sample campaigns from their parameter files.

    python scripts/make_sample_loads.py

Writes ``sample_loads/<name>/`` for every ``sample_loads/<name>.toml``; the same
files and seed always give the same campaign byte for byte.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from stingcal.simulator import load_spec, simulate_campaign

HERE = Path(__file__).resolve().parents[1] / "sample_loads"

if __name__ == "__main__":
    for spec_path in sorted(HERE.glob("*.toml")):
        out = HERE / spec_path.stem
        if out.exists():
            shutil.rmtree(out)
        simulate_campaign(load_spec(spec_path), out)
        print(f"wrote {out.relative_to(HERE.parent)}")
