"""The history page of a simulated year: eight calibrations of one rig, ``K_b`` stepping at the fifth and
``M_theta_f`` drifting, two check sessions; written as HTML and screenshotted by headless Chromium.

    python benchmarks/history/page.py            # writes benchmarks/history/history_page.{html,png}
"""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from datetime import timedelta
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
from history_sim import T0, calibration_history  # noqa: E402

from stingcal.history import analyse  # noqa: E402
from stingcal.history_page import write_history_html  # noqa: E402

HERE = Path(__file__).resolve().parent


def main() -> int:
    rng = np.random.default_rng(2026)
    se_kb, se_m = 1.53e-5, 0.0239  # the plans' standard errors of K_b [ft-lb/V] and M_theta_f [ft-lb/rad]
    kb, _ = calibration_history(8, rng, "K_b", lambda i: 6 * math.sqrt(2) * se_kb if i >= 4 else 0.0,
                                days=45, kinds=("beam",))
    m, _ = calibration_history(8, np.random.default_rng(7), "M_theta_f", lambda i: 1.5 * se_m * i, days=45,
                               kinds=("flexure_angle", "flexure_stiffness"))
    versions = []
    for a, b in zip(kb, m):  # one calibration: the beam from one, the flexure from the other
        versions.append({**a, "values": {**a["values"], "K_f": b["values"]["K_f"], "M_theta_f": b["values"]["M_theta_f"]},
                         "sources": a["sources"] + b["sources"]})
    versions[-1]["state"] = "draft"
    checks = [{"session": "C-01", "rig": "VKF-1B", "version": "CAL-0002", "verdict": "pass",
               "checked_at": (T0 + timedelta(days=60)).isoformat()},
              {"session": "C-02", "rig": "VKF-1B", "version": "CAL-0004", "verdict": "fail",
               "checked_at": (T0 + timedelta(days=170)).isoformat()}]
    rep = {"rig": "VKF-1B", **analyse(versions, ["K_b", "M_theta_f", "K_f"]), "checks": checks}
    page = write_history_html(rep, HERE / "history_page.html")
    for n, d in rep["drift"].items():
        print(f"{n}: {d['kind'] or 'nothing'} flagged at {d['flagged_at']}")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        print("no chromium: no screenshot (apt-get install -y chromium)")
        return 0
    shot = HERE / "history_page.png"
    subprocess.run([chromium, "--headless", "--disable-gpu", "--no-sandbox", "--hide-scrollbars",
                    "--window-size=800,1560", f"--screenshot={shot}", page.as_uri()], check=True, capture_output=True)
    print(f"{page}\n{shot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
