"""Check-load sessions in the store (SQLite and PostgreSQL): stored once, approval refused on a failing one
unless overridden, and a failed check after approval warning every reduction from its time on.

The check sessions come from the simulator's truth: a correct one from the campaign's own truth, a failing
one from a beam whose true K_b has moved by 1 % since the calibration (0.05 ft-lb at 5 ft-lb: 1 % of full
scale, four times the 0.25 % tolerance).
"""

import copy
import json
import shutil
from dataclasses import replace
from datetime import datetime, timezone

import numpy as np
import pytest
import sqlalchemy as sa
from typer.testing import CliRunner

from stingcal.errors import StingcalError
from stingcal.formats import write_bench
from stingcal.simulator import BenchPlan, simulate_bench, simulate_campaign, spec_from_dict
from stingcal.demod import demod_record
from stingcal.reports import audit_html
from stingcal_cli.main import app
from conftest import SAMPLE_SPEC, small_campaign
from test_store import store  # noqa: F401  (the fixture: a fresh store on SQLite and PostgreSQL)

runner = CliRunner()


def _failing_check(folder, spec_raw, session_id, started_at, seed=3):
    """A beam check session read on a beam whose K_b moved by 1 % (the truth, not the calibration, moved)."""
    spec = spec_from_dict(spec_raw)
    plan = BenchPlan("beam", session_id, started_at, levels=(-4.0, -2.0, 1.0, 3.0, 5.0), noise_V=2e-4,
                     purpose="check")
    s = simulate_bench(plan, spec.rig.rig_id, replace(spec.bridges, K_b=spec.bridges.K_b * 1.01), spec.flexure,
                       spec.sting, rng=np.random.default_rng(seed))
    (folder / "bench").mkdir(parents=True, exist_ok=True)
    write_bench(folder / "bench", s)


@pytest.fixture(scope="module")
def bench_campaign(tmp_path_factory):
    """The sample rig's bench sessions, a correct check session (a spec plan with purpose = "check") and a
    failing one."""
    raw = copy.deepcopy(SAMPLE_SPEC)
    raw["runs"] = []
    raw["bench"].append({"kind": "beam", "session_id": "C-0001", "started_at": "2026-12-01T15:00:00Z",
                         "levels": [-4.5, -2.0, 0.5, 2.5, 4.0], "noise_V": 2e-4, "purpose": "check"})
    folder = simulate_campaign(spec_from_dict(raw), tmp_path_factory.mktemp("chk") / "camp", seed=4)
    _failing_check(folder, raw, "C-0002", datetime(2026, 12, 1, 16, 0, tzinfo=timezone.utc))
    return folder


def test_check_sessions_are_stored_once_and_approval_refuses_a_failing_one_unless_overridden(store, bench_campaign):
    store.import_campaign(bench_campaign)
    label, _ = store.fit_bench("VKF-1B")
    first = store.check_sessions("VKF-1B")
    assert [(c["session"], c["version"], c["verdict"], c["new"]) for c in first] == [
        ("C-0001", label, "pass", True), ("C-0002", label, "fail", True)]
    failed = [p["point"] for p in first[1]["points"] if p["verdict"] == "fail"]
    assert failed and abs(first[1]["worst_error_pct_fs"]) > 0.25
    # the error as load: the moved K_b makes a reading at M stand for M / 1.01, so its error is about -M/101
    for p in first[1]["points"]:
        assert p["error_load_ftlb"] == pytest.approx(-p["applied_ftlb"] / 101, abs=3e-3)
    again = store.check_sessions("VKF-1B")
    assert [c["new"] for c in again] == [False, False]
    assert len(store.check_results("VKF-1B")) == 2
    with pytest.raises(sa.exc.DBAPIError, match="immutable"), store.engine.begin() as c:  # the database refuses
        c.execute(sa.text("UPDATE check_results SET verdict = 'pass'"))
    with pytest.raises(StingcalError, match=r"C-0002 \(point\(s\) " + ", ".join(map(str, failed))) as exc:
        store.approve(label, "bench done")
    assert "--override" in str(exc.value)
    assert store.version_info(label)["state"] == "draft"  # not approved; the checks it ran stay stored
    store.approve(label, "bench done", override="bridge re-bonded; recalibration booked for Monday")
    row = next(v for v in store.list_versions() if v["version"] == label)
    assert row["state"] == "approved"
    assert row["approval"]["override"].startswith("bridge re-bonded; recalibration booked for Monday")
    assert "C-0002" in row["approval"]["override"]
    log = [e for e in store.audit_log(label) if e["action"] == "approve"]
    assert log[-1]["detail"]["override"] == "bridge re-bonded; recalibration booked for Monday"
    assert log[-1]["detail"]["failed_checks"] == ["C-0002"]
    res = store.check_results()
    assert {"session", "rig", "version", "verdict", "checked_at", "session_started_at", "worst_error_pct_fs",
            "rms_pct_fs"} <= set(res[0])
    assert [r["session"] for r in res] == ["C-0001", "C-0002"] and res[0]["rig"] == "VKF-1B"


def test_bench_check_command_exit_codes_and_json(store, bench_campaign):
    db = store.engine.url.render_as_string(hide_password=False)
    store.import_campaign(bench_campaign)
    store.fit_bench("VKF-1B")
    r = runner.invoke(app, ["bench", "check", "--session", "C-0001", "--json", "--db", db])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    s = d["sessions"][0]
    assert (s["session"], s["version"], s["verdict"]) == ("C-0001", "CAL-0001", "pass")
    assert {"point", "verdict", "error_pct_fs", "z"} <= set(s["points"][0])
    r = runner.invoke(app, ["bench", "check", "--rig", "VKF-1B", "--db", db])
    assert r.exit_code == 1
    assert "[ft-lb]" in r.stdout and "[V]" in r.stdout and "[% FS]" in r.stdout and "FAIL" in r.stdout
    r = runner.invoke(app, ["approve", "CAL-0001", "--db", db])
    assert r.exit_code == 1 and "C-0002" in r.output
    r = runner.invoke(app, ["approve", "CAL-0001", "--override", "known beam fault", "--db", db])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["list", "versions", "--db", db])
    assert "known beam fault" in r.stdout


def test_a_check_failed_after_approval_warns_every_reduction_from_its_time_on(store, tmp_path):
    camp = small_campaign(tmp_path / "camp", seed=5, duration=2.0)
    store.import_campaign(camp)
    cal, _ = store.fit_bench("VKF-1B")
    store.approve(cal)
    tare, _ = store.fit_tare("VKF-1B")
    store.approve(tare)
    before = {o.run_id: o.results for o in store.reduce_many(store.run_ids(), reductions=False)}
    assert not any("check-load" in w for r in before.values() for w in r["warnings"])
    # after the approval, a check session between the tare runs (Dec 2) and the wind runs (Dec 3) fails
    later = tmp_path / "later"
    later.mkdir()
    shutil.copy(camp / "rig.json", later / "rig.json")
    _failing_check(later, SAMPLE_SPEC, "C-0009", datetime(2026, 12, 3, 8, 0, tzinfo=timezone.utc))
    store.import_campaign(later)
    out = {o.run_id: o for o in store.reduce_many(store.run_ids(), reductions=False, force=False)}
    for rid, o in out.items():
        warned = [w for w in o.results["warnings"] if "C-0009" in w]
        recorded = datetime.fromisoformat(o.results["recorded_at"]) if "recorded_at" in o.results else None
        wind = rid in ("R-0007", "R-0008", "R-0009", "R-0010")
        assert bool(warned) == wind, (rid, o.results["warnings"], recorded)
        if wind:
            assert o.status == "reduced"  # not skipped: the stored reduction lacked the warning
            assert "after CAL-0001's approval" in warned[0] and "recalibrate" in warned[0]
    audit = store.audit_data("R-0008")
    assert any("C-0009" in w for w in audit["reduction"]["results"]["warnings"])
    assert [c["verdict"] for c in audit["calibration"]["checks"]] == ["fail"]
    rec = audit["record"]  # the audit page (without the plots write_audit adds: 6 s of refitting and drawing)
    page = audit_html(audit, demod_record(rec.t_s, rec.channels, rec.header.technique))
    assert "C-0009" in page and "Check-load sessions against it" in page
    r = runner.invoke(app, ["reduce", "--all", "--workers", "1", "--db",
                            store.engine.url.render_as_string(hide_password=False)])
    assert r.exit_code == 0 and "R-0007" in r.output and "check-load session C-0009" in r.output, r.output
    # once a new calibration is approved in effect from before the wind runs, they carry no warning
    new, _ = store.fit_bench("VKF-1B", effective_from=datetime(2026, 12, 3, 9, 0, tzinfo=timezone.utc))
    store.approve(new)
    tare2, _ = store.fit_tare("VKF-1B", calibration=new,
                              effective_from=datetime(2026, 12, 3, 9, 0, tzinfo=timezone.utc))
    store.approve(tare2)
    again = {o.run_id: o.results for o in store.reduce_many(["R-0008"], reductions=False)}
    assert not any("C-0009" in w for w in again["R-0008"]["warnings"])


def test_process_stops_at_a_failing_check_and_takes_override(store, bench_campaign, tmp_path):
    """`process` approves the calibration it fits: a failing check session against it stops it there (nothing
    approved, the versions left as drafts) until --override gives the reason, which the approval records."""
    db = store.engine.url.render_as_string(hide_password=False)
    r = runner.invoke(app, ["process", str(bench_campaign), "--db", db, "--reports", str(tmp_path / "r"),
                            "--json"])
    assert r.exit_code == 1 and "C-0002" in r.output and "--override" in r.output, r.output
    assert {v["state"] for v in store.list_versions()} == {"draft"}
    r = runner.invoke(app, ["process", str(bench_campaign), "--db", db, "--reports", str(tmp_path / "r"),
                            "--json", "--override", "K_b re-bonded; recalibration booked"])
    assert r.exit_code == 0, r.output
    label = json.loads(r.stdout)["calibration"]["version"]
    row = next(v for v in store.list_versions() if v["version"] == label)
    assert row["state"] == "approved" and row["approval"]["override"].startswith("K_b re-bonded")
