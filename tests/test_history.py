"""The rig's history: the change test, the drift detector (against the simulator's truth and closed forms),
the store's history report and its JSON, the HTML page (also as a real headless Chromium renders it)."""

import json
import os
import math
import re
import shutil
import subprocess
from datetime import timedelta

import numpy as np
import pytest
from typer.testing import CliRunner

from stingcal.formats.campaign import write_bench, write_rig
from stingcal.history import analyse, change_z, detect, moved_constants, series, source_correlation
from stingcal.history_page import history_html, write_history_html
from stingcal.simulator import load_spec
from stingcal.store.repository import Store
from stingcal.store.history import history_report
from stingcal_cli.main import app
from history_sim import BR, T0, calibration_history

runner = CliRunner()


# ----------------------------------------------------------------- the change test
def test_change_z_closed_form_and_shared_sources():
    assert change_z(3.0, 1.0, 0.0, 1.0) == pytest.approx(3.0 / math.sqrt(2.0))
    # half the sources shared: rho = 2 / sqrt(4 * 4) = 0.5, var = 1 + 1 - 2 * 0.5 = 1
    rho = source_correlation(["a", "b", "c", "d"], ["a", "b", "e", "f"])
    assert rho == pytest.approx(0.5)
    assert change_z(3.0, 1.0, 0.0, 1.0, rho) == pytest.approx(3.0)
    assert change_z(1.0, 1.0, 0.0, 1.0, 1.0) is None  # a refit of the same data: no test
    assert source_correlation([], ["a"]) == 0.0


def _synthetic(x, s=1.0, dof=None):
    return [{"version": f"CAL-{i + 1:04d}", "kind": "CAL", "effective_from": T0 + timedelta(days=30 * i),
             "state": "approved", "sources": [f"B-{i}"],
             "values": {"K_b": {"value": float(v), "stderr": s, "unit": "ft-lb/V", "dof": dof}}} for i, v in enumerate(x)]


def test_change_test_false_rate_is_its_level():
    rng = np.random.default_rng(3)
    sig = [p["significant"] for _ in range(400) for p in series(_synthetic(rng.standard_normal(6)))["K_b"][1:]]
    # 2000 comparisons at 1 %: binomial sd 0.22 %
    assert abs(np.mean(sig) - 0.01) < 0.008


# ----------------------------------------------------------------- the detector
def test_detector_false_alarm_rate_is_alpha_on_stable_histories():
    """Known standard errors: the per-constant false-alarm probability is the alpha asked for."""
    rng = np.random.default_rng(4)
    alarms = [detect(series(_synthetic(rng.standard_normal(8)))["K_b"], 0.05)["flagged_at"] is not None
              for _ in range(1500)]
    assert abs(np.mean(alarms) - 0.05) < 0.017  # binomial sd 0.56 %


def test_detector_flags_a_synthetic_step_and_drift():
    x = np.random.default_rng(5).standard_normal(10) * 0.3
    step = x + np.where(np.arange(10) >= 6, 8.0, 0.0)
    d = detect(series(_synthetic(step))["K_b"], 0.001)
    assert (d["flagged_at"], d["kind"]) == ("CAL-0007", "step")
    assert d["estimate"] == pytest.approx(8.0, abs=0.6)
    drift = x + 1.5 * np.arange(10)  # 1.5 se per version: 4 se reached at version 3.7
    d = detect(series(_synthetic(drift))["K_b"], 0.001)
    assert d["kind"] == "drift" and abs(int(d["flagged_at"][-4:]) - 3.7) <= 2
    assert d["estimate"] == pytest.approx(1.5 / 30, rel=0.2)  # per day: versions are 30 days apart


def test_simulated_calibrations_step_flagged_at_its_version_others_quiet():
    """Six calibrations fitted from simulated sessions; K_b steps by 6 combined se at the fourth."""
    rng = np.random.default_rng(11)
    se = 1.55e-5  # K_b's standard error with these plans [ft-lb/V]
    versions, _ = calibration_history(6, rng, "K_b", lambda i: 6 * math.sqrt(2) * se if i >= 3 else 0.0)
    rep = analyse(versions)
    assert rep["drift"]["K_b"]["flagged_at"] == "CAL-0004" and rep["drift"]["K_b"]["kind"] == "step"
    assert rep["drift"]["K_b"]["estimate"] == pytest.approx(6 * math.sqrt(2) * se, rel=0.35)
    assert [n for n, d in rep["drift"].items() if d["flagged_at"] and n != "K_b"] == []
    pts = rep["constants"]["K_b"]
    assert pts[3]["significant"] and pts[3]["change_z"] > 3
    for p in pts:  # the intervals cover the truth of each calibration
        true = BR.K_b + (6 * math.sqrt(2) * se if p["version"] >= "CAL-0004" else 0.0)
        assert p["interval95"][0] - 3 * p["stderr"] < true < p["interval95"][1] + 3 * p["stderr"]


# ----------------------------------------------------------------- the store, the CLI, the page
def _history_store(db_url, tmp_path, n=4, step_at=2):
    """A store with ``n`` calibrations of rig VKF-1B from distinct simulated sessions; K_b steps by about
    8 combined se from calibration ``step_at`` (0-based); all approved but the last."""
    spec = load_spec("sample_loads/paper_rig.toml")
    camp = tmp_path / "camp"
    write_rig(camp / "rig.json", spec.rig)
    rng = np.random.default_rng(2)
    _, sessions = calibration_history(n, rng, "K_b", lambda i: 2.0e-4 if i >= step_at else 0.0,
                                      rig=spec.rig.rig_id)
    for ss in sessions:
        for s in ss:
            write_bench(camp / "bench", s, units={"z_ft": "in"} if s.header.kind == "sting" else None)
    st = Store(db_url, actor="tester")
    st.upgrade()
    st.import_campaign(camp)
    labels = []
    for i, ss in enumerate(sessions):
        label, _ = st.fit_bench(spec.rig.rig_id, [s.header.session_id for s in ss])
        if i < n - 1:
            st.approve(label, "history test")
        labels.append(label)
    return st, spec.rig.rig_id, labels


CHECKS = [{"session": "C-01", "rig": "VKF-1B", "version": "CAL-0001", "verdict": "pass",
           "checked_at": (T0 + timedelta(days=15)).isoformat(), "session_started_at": (T0 + timedelta(days=15)).isoformat(),
           "worst_error_pct_fs": 0.05, "rms_pct_fs": 0.02},
          {"session": "C-02", "rig": "VKF-1B", "version": "CAL-0002", "verdict": "fail",
           "checked_at": (T0 + timedelta(days=50)).isoformat(), "session_started_at": (T0 + timedelta(days=50)).isoformat(),
           "worst_error_pct_fs": 0.6, "rms_pct_fs": 0.3}]


def test_history_json_shape_from_the_store(db_url, tmp_path):
    st, rig, labels = _history_store(db_url, tmp_path)
    r = runner.invoke(app, ["history", "--rig", rig, "--db", db_url, "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert set(d["constants"]) >= {"K_b", "K_f", "K_s", "M_theta_f", "dM_theta_f_dN", "dz_dF", "dtheta_s_dM"}
    assert not set(d["constants"]) & {"zero_b", "zero_f", "zero_s"}
    kb = d["constants"]["K_b"]
    assert [p["version"] for p in kb] == labels
    assert {"version", "effective_from", "value", "stderr", "change_z", "significant"} <= set(kb[0])
    assert [p["state"] for p in kb] == ["approved"] * 3 + ["draft"]
    assert kb[0]["change_z"] is None and kb[2]["significant"] and kb[2]["change_z"] > 4
    assert d["units"]["K_b"] == "ft-lb/V" and d["checks"] == []
    assert set(d["drift"]) == set(d["constants"]) and "flagged_at" in d["drift"]["K_b"]
    assert d["detector"]["false_alarm_per_history"] == 0.01
    r = runner.invoke(app, ["history", "K_b", "M_theta_f", "--rig", rig, "--db", db_url])
    assert r.exit_code == 0 and "K_b [ft-lb/V]" in r.stdout and "change z" in r.stdout, r.stdout
    page = tmp_path / "h.html"
    r = runner.invoke(app, ["history", "--rig", rig, "--db", db_url, "--html", str(page), "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["constants"].keys() == d["constants"].keys()
    text = page.read_text()
    assert text.count('<svg class="history-chart"') == len(d["constants"])
    assert _count(text, "K_b", r'<circle class="version"') == 4
    r = runner.invoke(app, ["history", "nope", "--rig", rig, "--db", db_url])
    assert r.exit_code == 1 and "nope" in r.output
    st.check_results = lambda rig_id: CHECKS  # what the check loads' store will answer
    assert [c["verdict"] for c in history_report(st, rig, ["K_b"])["checks"]] == ["pass", "fail"]


def _report_with_checks():
    rng = np.random.default_rng(8)
    x = rng.standard_normal(5) + np.where(np.arange(5) >= 3, 9.0, 0.0)
    versions = _synthetic(x)
    versions[-1]["state"] = "draft"
    for v, y in zip(versions, rng.standard_normal(5)):
        v["values"]["M_theta_f"] = {"value": -938.0 + 0.03 * y, "stderr": 0.03, "unit": "ft-lb/rad", "dof": None}
    return {"rig": "VKF-1B", **analyse(versions), "checks": CHECKS}


def _count(page: str, constant: str, pattern: str) -> int:
    svg = re.search(rf'<svg class="history-chart" data-constant="{constant}".*?</svg>', page, re.S).group(0)
    return len(re.findall(pattern, svg))


def test_history_page_marks_versions_checks_and_changes():
    rep = _report_with_checks()
    page = history_html(rep)
    assert "http" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "")  # self-contained
    for name in ("K_b", "M_theta_f"):
        assert _count(page, name, r'<circle class="version"') == 5
        assert _count(page, name, r'data-state="approved"') == 4
        assert _count(page, name, r'<g class="check" data-check-verdict="pass"') == 1
        assert _count(page, name, r'<g class="check" data-check-verdict="fail"') == 1
    assert _count(page, "K_b", r'<circle class="significant"') >= 1
    assert _count(page, "K_b", r'<path class="flag" data-version="CAL-0004"') == 1
    assert page.count('<table class="history-table"') == 2


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def test_history_page_in_headless_chromium(tmp_path):
    if CHROMIUM is None:
        if os.environ.get("STINGCAL_TEST_BROWSER") or os.environ.get("CI"):
            pytest.fail("no chromium binary on PATH in CI: .ci/run must install it (apt-get install -y chromium)")
        pytest.skip("no chromium binary on PATH (apt-get install -y chromium; .ci/run does)")
    page = write_history_html(_report_with_checks(), tmp_path / "history.html")
    args = [CHROMIUM, "--headless", "--disable-gpu", "--no-sandbox", "--disable-dev-shm-usage",
            f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run(args + ["--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120,
                         check=True).stdout
    charts = re.findall(r'<svg class="history-chart" data-constant="([^"]+)"', dom)
    assert charts == ["K_b", "M_theta_f"]
    for name in charts:
        assert _count(dom, name, r'<circle class="version"') == 5
        assert _count(dom, name, r'<g class="check"') == 2
    shot = tmp_path / "history.png"
    subprocess.run(args + ["--hide-scrollbars", "--window-size=800,1400", f"--screenshot={shot}", page.as_uri()],
                   capture_output=True, timeout=120, check=True)
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 5000


# ----------------------------------------------------------------- the diagnosis sees the history
def test_finder_lists_the_constants_that_moved_and_joins_the_stiffness_trend():
    from stingcal.discrepancy.finder import _join_history_evidence

    rng = np.random.default_rng(9)
    se = 0.0241  # M_theta_f's standard error with these plans [ft-lb/rad]
    versions, sessions = calibration_history(6, rng, "M_theta_f", lambda i: 3.0 * se * i)  # 15 se in total
    rep = analyse(versions)
    moved = {m["constant"]: m for m in moved_constants(rep)}
    assert set(moved) == {"M_theta_f"} and moved["M_theta_f"]["kind"] == "drift"
    assert moved["M_theta_f"]["estimate"] == pytest.approx(3.0 * se / 30, rel=0.3)  # per day, truth 30 days apart
    from stingcal.discrepancy import diagnose_campaign
    from stingcal.formats import Campaign

    camp = Campaign(root=None, rig=None, bench=sessions[-1][:1], runs=[])  # one beam session: fast
    d = diagnose_campaign(camp, history=rep).to_dict()
    assert [m["constant"] for m in d["history"]["moved"]] == ["M_theta_f"]
    assert "M_theta_f drifts" in d["history"]["explanations"][0]
    assert "history" not in diagnose_campaign(camp).to_dict()
    un = [{"proposal": {"term": "stiffness trend with time of day", "parameters": {}}}]
    _join_history_evidence(un, list(moved.values()))
    assert "calibration history agrees" in un[0]["proposal"]["evidence"][0]


def test_cli_diagnose_on_a_rig_with_history_says_which_constants_moved(db_url, tmp_path, monkeypatch):
    """The CLI hands the store's history to the finder (stubbed here: its records fit takes a minute; the
    finder's own use of the history is the test above) and prints and stores what moved."""
    import stingcal.discrepancy as finder_pkg
    from conftest import small_campaign
    from stingcal.discrepancy.finder import _history_section
    from stingcal.discrepancy.results import Diagnosis

    def stub(camp, baseline=(), alpha=0.01, constants=None, history=None):
        return Diagnosis([], [], [], tuple(baseline), [], history=_history_section(history, moved_constants(history)))

    monkeypatch.setattr(finder_pkg, "diagnose_campaign", stub)

    spec = load_spec("sample_loads/paper_rig.toml")
    st = Store(db_url, actor="tester")
    st.upgrade()
    st.import_campaign(small_campaign(tmp_path / "camp", seed=3, keep_wind=False))
    cal, _ = st.fit_bench(spec.rig.rig_id)
    tare, _ = st.fit_tare(spec.rig.rig_id, cal)
    st.approve(cal)
    st.approve(tare)
    # four later calibrations from their own sessions; K_b steps by about 10 combined se at the third
    later = tmp_path / "later"
    write_rig(later / "rig.json", spec.rig)
    _, sessions = calibration_history(4, np.random.default_rng(4), "K_b", lambda i: 2.5e-4 if i >= 2 else 0.0,
                                      rig=spec.rig.rig_id, t0=T0.replace(year=2027),
                                      base=(spec.bridges, spec.flexure, spec.sting))
    for ss in sessions:
        for s in ss:
            write_bench(later / "bench", s, units={"z_ft": "in"} if s.header.kind == "sting" else None)
    st.import_campaign(later)
    labels = [st.fit_bench(spec.rig.rig_id, [s.header.session_id for s in ss])[0] for ss in sessions]
    rep = history_report(st, spec.rig.rig_id, ["I_y", "M_thetadot_f", "K_b"])  # tare values beside the bench's
    assert [p["version"] for p in rep["constants"]["I_y"]] == [tare] and rep["units"]["I_y"] == "slug-ft^2"
    assert rep["constants"]["M_thetadot_f"][0]["value"] < 0  # physics.md: the flexure's damping is negative
    assert [p["version"] for p in rep["constants"]["K_b"]] == [cal] + labels
    r = runner.invoke(app, ["diagnose", "--rig", spec.rig.rig_id, "--db", db_url, "--json"])
    assert r.exit_code == 0, r.output
    h = json.loads(r.stdout)["history"]
    assert [m["constant"] for m in h["moved"]] == ["K_b"]
    assert h["moved"][0]["flagged_at"] == labels[2] and h["moved"][0]["kind"] == "step"
    assert st.diagnoses()[-1]["history"]["moved"][0]["constant"] == "K_b"  # stored with the diagnosis
    r = runner.invoke(app, ["diagnose", "--rig", spec.rig.rig_id, "--db", db_url])
    assert "MOVED: K_b stepped" in r.stdout, r.stdout
