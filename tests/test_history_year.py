"""A rig's history: the simulator's history specs and their truth, what is due (status), the overdue warning
on reductions, and the results as a table.

Truth: the history specs themselves (the shipped ``sample_loads/history_year.toml`` and small ones built
here), read independently of the code under test: bench constants from the written sessions by a
straight-line fit, ages from the spec's dates.
"""

from __future__ import annotations

import copy
import io
import json
import tomllib
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from stingcal.errors import InputDataError
from stingcal.simulator.history import history_folders, history_from_dict, load_history_spec, simulate_history
from stingcal.store.status import overdue_reasons, overdue_warning
from stingcal.formats import RigPolicy
from stingcal_cli.main import app

SAMPLE = Path("sample_loads/history_year")
RAW = tomllib.loads(Path("sample_loads/history_year.toml").read_text(encoding="utf-8"))
UTC = timezone.utc


def _small_raw() -> dict:
    """The shipped spec cut down to bench sessions (beam, flexure stiffness), two wind runs a test entry."""
    raw = copy.deepcopy(RAW)
    raw["templates"]["calibration"]["bench"] = [b for b in raw["templates"]["calibration"]["bench"]
                                                if b["kind"] in ("beam", "flexure_stiffness")]
    raw["templates"]["calibration"]["runs"] = []
    raw["templates"]["test"]["runs"] = [dict(r, duration_s=1.0) for r in raw["templates"]["test"]["runs"][:2]]
    raw["campaigns"] = [c for c in raw["campaigns"] if c["name"] in (
        "2026-01-12-calibration", "2026-02-09-TF-2026-01", "2026-04-20-TF-2026-02", "2026-06-15-TF-2026-03",
        "2026-06-22-calibration")]
    return raw


def _slope(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """The least-squares slope of ``y`` on ``x`` and its standard error."""
    p, cov = np.polyfit(x, y, 1, cov=True)
    return float(p[0]), float(np.sqrt(cov[0, 0]))


def test_history_layout_ids_and_truth(tmp_path):
    raw = _small_raw()
    out = simulate_history(history_from_dict(raw), tmp_path / "h")
    folders = history_folders(out)
    assert [f.name for f in folders] == [c["name"] for c in raw["campaigns"]]  # sorted names are time order
    rigs = [json.loads((f / "rig.json").read_text()) for f in folders]
    assert [r.get("test_id", "") for r in rigs] == ["", "TF-2026-01", "TF-2026-02", "TF-2026-03", ""]
    assert all(r["policy"]["recalibrate_after_days"] == 90 for r in rigs)
    # each test entry's runs start again at R-0001; sessions are numbered through the history
    for f in folders[1:4]:
        assert sorted(p.stem for p in (f / "runs").glob("*.csv")) == ["R-0001", "R-0002"]
    assert sorted(p.stem for p in (folders[0] / "bench").glob("*.csv")) == ["B-0001", "B-0002"]
    assert sorted(p.stem for p in (folders[4] / "bench").glob("*.csv")) == ["B-0003", "B-0004"]
    check = json.loads((folders[3] / "bench" / "C-0002.json").read_text())
    assert check["purpose"] == "check" and check["kind"] == "flexure_stiffness"

    # K_b drifts: each calibration's beam session gives K_b(t) = 1.20 (1 + 1e-6 days since the start)
    start = datetime(2026, 1, 12, tzinfo=UTC)
    kb, se, true = [], [], []
    for f, sid in ((folders[0], "B-0001"), (folders[4], "B-0003")):
        b = pd.read_csv(f / "bench" / f"{sid}.csv")
        t = datetime.fromisoformat(json.loads((f / "bench" / f"{sid}.json").read_text())["started_at"])
        s, s_se = _slope(b["applied_moment_ftlb"], b["beam_V"])  # the noise is in the volts: V on M
        kb.append(1 / s)
        se.append(s_se / s**2)
        true.append(1.20 * (1 + 1e-6 * (t - start).total_seconds() / 86400))
        assert abs(kb[-1] - true[-1]) < 4 * se[-1]
    both = float(np.hypot(*se))
    assert abs((kb[1] - kb[0]) - (true[1] - true[0])) < 4 * both and kb[1] - kb[0] > 3 * both  # 161 days: seen

    # the flexure steps on 8 June: the stiffness sessions before and after, and the check after it
    def stiffness(path: Path) -> float:
        b = pd.read_csv(path)
        b = b[(b["normal_load_lb"] == 0) & (b.get("axial_load_lb", 0) == 0)]
        theta = 0.0070 * b["flexure_V"]  # K_f; its zero drops out of the slope
        s, _ = _slope(b["applied_moment_ftlb"], theta)  # theta = -M / M_theta_f
        return -1 / s

    assert stiffness(folders[0] / "bench" / "B-0002.csv") == pytest.approx(-938.0, rel=2e-4)
    assert stiffness(folders[4] / "bench" / "B-0004.csv") == pytest.approx(-950.0, rel=2e-4)
    assert stiffness(folders[3] / "bench" / "C-0002.csv") == pytest.approx(-950.0, rel=2e-4)

    truth = json.loads((out / "truth.json").read_text())
    tf3 = next(c for c in truth["campaigns"] if c["test_id"] == "TF-2026-03")
    assert tf3["sessions"][0]["constants"]["M_theta_f_ftlb_per_rad"] == -950.0
    assert [r["run_id"] for r in tf3["runs"]] == ["R-0001", "R-0002"]
    assert tf3["runs"][1]["derivatives"]["Cmq_plus_Cmalphadot"] == -8.4  # the template's aero


@pytest.mark.parametrize("change, where", [
    ({"constant": "K_q_ftlb_per_V", "drift_per_day": 1e-6}, "changes[0].constant"),
    ({"constant": "K_b_ftlb_per_V", "drift_per_day": 1e-6, "per_kelvin": 1e-4}, "changes[0]"),
    ({"constant": "K_b_ftlb_per_V", "step_at": "2026-02-01T00:00:00Z"}, "changes[0].step_at"),
])
def test_bad_changes_are_named(change, where):
    raw = _small_raw()
    raw["changes"] = [change]
    with pytest.raises(InputDataError) as e:
        history_from_dict(raw, "h.toml")
    assert e.value.problems[0].where == f"field {where}" or e.value.problems[0].where == where


def test_campaigns_out_of_order_and_test_entries_without_id_are_refused():
    raw = _small_raw()
    raw["campaigns"][1], raw["campaigns"][2] = raw["campaigns"][2], raw["campaigns"][1]
    with pytest.raises(InputDataError, match="time order"):
        history_from_dict(raw, "h.toml")
    raw = _small_raw()
    del raw["campaigns"][1]["test_id"]
    with pytest.raises(InputDataError, match="test_id"):
        history_from_dict(raw, "h.toml")


def test_temperature_change_follows_the_campaign():
    raw = _small_raw()
    raw["changes"] = [{"constant": "K_f_rad_per_V", "per_kelvin": 2e-4, "reference_temperature_C": 20.0}]
    h = history_from_dict(raw)
    t = datetime(2026, 3, 1, tzinfo=UTC)
    assert h.value_at("K_f_rad_per_V", t, 25.0) == pytest.approx(0.0070 * (1 + 2e-4 * 5))
    assert h.value_at("K_f_rad_per_V", t, 20.0) == pytest.approx(0.0070)


def test_simulate_writes_a_history_from_a_json_spec(tmp_path):
    spec = tmp_path / "h.json"
    spec.write_text(json.dumps(_small_raw()))
    r = CliRunner().invoke(app, ["simulate", str(spec), str(tmp_path / "out"), "--seed", "3"])
    assert r.exit_code == 0, r.output
    assert "5 campaign folders and truth.json, 6 bench sessions, 6 runs" in r.output  # 2x2 + 2 checks; 3x2
    assert (tmp_path / "out" / "truth.json").is_file()
    r = CliRunner().invoke(app, ["check", str(tmp_path / "out" / "2026-06-15-TF-2026-03")])
    assert r.exit_code == 0, r.output  # each folder is a clean campaign


def test_shipped_history_is_what_its_spec_generates(tmp_path):
    """sample_loads/history_year must be regenerated (scripts/make_sample_loads.py) when its spec or the
    simulator changes."""
    new = simulate_history(load_history_spec("sample_loads/history_year.toml"), tmp_path / "h")
    files = sorted(p.relative_to(new) for p in new.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(SAMPLE) for p in SAMPLE.rglob("*") if p.is_file())
    for f in files:
        assert (new / f).read_bytes() == (SAMPLE / f).read_bytes(), f
    size = sum((SAMPLE / f).stat().st_size for f in files)
    assert size < 3e6  # the repository stays small


def test_overdue_rules_without_a_store():
    p = RigPolicy(recalibrate_after_days=90, recalibrate_after_runs=10)
    assert overdue_reasons(None, "CAL-0001", 1e4, 10**6) == []  # no policy: nothing due by age or count
    assert overdue_reasons(p, "CAL-0001", 90.0, 10) == []
    why = overdue_reasons(p, "CAL-0001", 90.5, 11)
    assert len(why) == 2 and "90.5" not in why[0] and "CAL-0001" in why[0] and "11 wind runs" in why[1]
    assert overdue_warning([]) is None and "CAL-0001" in overdue_warning(why)


# ------------------------------------------------------------------------------------ with a store
def _process(db: str, folders: list[Path], reports: Path) -> list[dict]:
    outs = []
    for f in folders:
        r = CliRunner().invoke(app, ["process", str(f), "--db", db, "--json", "--audits", "none",
                                     "--reports", str(reports / f.name), "--workers", "1"])
        assert r.exit_code == 0, r.output
        outs.append(json.loads(r.stdout))
    return outs


def test_status_overdue_and_results_on_the_sample(db_url, tmp_path):
    """The sample's first calibration and two test entries (both with R-0001..R-0004): each processed in time
    order; status judged at dates chosen around the policy's 90 days; results read back with pandas to the
    numbers process --json gave."""
    folders = history_folders(SAMPLE)[:3]
    outs = _process(db_url, folders, tmp_path / "rep")
    cal, tf1, tf2 = outs
    assert cal["calibration"]["version"] and cal["tare"]["version"]
    assert tf1["calibration"] is None and tf1["tare"] is None  # a test entry fits nothing: it is reduced
    assert [r["run_id"] for r in tf1["runs"]] == [r["run_id"] for r in tf2["runs"]] == \
        ["R-0001", "R-0002", "R-0003", "R-0004"]
    # overdue: TF-2026-02 was recorded 98 days after the calibration took effect (policy: 90); TF-2026-01, 28
    assert not any("overdue" in w for r in tf1["runs"] for w in r["warnings"])
    assert all(any("overdue" in w and cal["calibration"]["version"] in w for w in r["warnings"])
               for r in tf2["runs"])

    from stingcal.store.repository import Store

    st = Store(db_url)
    effective = datetime(2026, 1, 12, 8, 30, tzinfo=UTC)  # the spec: the beam session, 8.5 h after the start
    early = st.status("VKF-2", datetime(2026, 3, 1, tzinfo=UTC))[0]
    assert early["calibration"]["version"] == cal["calibration"]["version"]
    assert early["calibration"]["age_days"] == pytest.approx((datetime(2026, 3, 1, tzinfo=UTC) - effective)
                                                             / timedelta(days=1))
    assert early["calibration"]["runs_reduced"] == 4 and not early["due"]  # TF-2026-01's wind runs
    late = st.status("VKF-2", datetime(2026, 5, 1, tzinfo=UTC))[0]
    assert late["due"] and late["calibration"]["runs_reduced"] == 8
    assert any(cal["calibration"]["version"] in why and "90 days" in why for why in late["reasons"])
    # the sample's check sessions before the flexure step (8 June) agree with the January calibration (only
    # C-0002, after it, fails): the last one checked by then passed
    assert late["last_check"]["verdict"] == "pass" and late["last_check"]["session"] != "C-0002"

    # a failed check against the calibration makes it due, whatever its age
    def checks(rig):
        return [{"session": "C-0009", "rig": rig, "version": cal["calibration"]["version"], "verdict": "fail",
                 "checked_at": "2026-03-02T00:00:00+00:00", "session_started_at": "2026-02-28T08:00:00+00:00",
                 "worst_error_pct_fs": 1.2, "rms_pct_fs": 0.8}]

    st.check_results = lambda rig: [dict(checks(rig)[0], version="CAL-9999")]  # against another version
    other = st.status("VKF-2", datetime(2026, 3, 1, tzinfo=UTC))[0]
    assert other["last_check"] is None and not other["due"] and any("none recorded" in n for n in other["notes"])
    st.check_results = checks
    failed = st.status("VKF-2", datetime(2026, 3, 1, tzinfo=UTC))[0]
    assert failed["due"] and failed["last_check"]["session"] == "C-0009"
    assert any("C-0009" in why and "failed" in why for why in failed["reasons"])

    r = CliRunner().invoke(app, ["status", "--db", db_url, "--json", "--at", "2026-05-01"])
    assert r.exit_code == 0 and json.loads(r.stdout)["rigs"][0]["due"] is True
    r = CliRunner().invoke(app, ["status", "--db", db_url, "--at", "2026-05-01"])
    assert "age [days]" in r.stdout and "DUE" in r.stdout  # a unit in brackets is printed, not read as markup
    r = CliRunner().invoke(app, ["list", "runs", "--db", db_url])
    assert "duration [s]" in r.stdout

    # R-0001 is stored for two test entries: unscoped, it is refused, naming both; scoped, it is found
    from stingcal.errors import AmbiguousRun

    with pytest.raises(AmbiguousRun, match="TF-2026-01.*TF-2026-02|TF-2026-02.*TF-2026-01"):
        st.reduce_many(["R-0001"])
    # a plan reads each run by its identity too: a wind plan over both entries, a run target named with its entry
    from stingcal.plan.campaign import plan_inputs, wind_plan

    listed = [r for p in wind_plan(st, "VKF-2", 0.002).to_dict()["points"] for r in p["runs"]]
    assert "R-0001 (TF-2026-01)" in listed and "R-0001 (TF-2026-02)" in listed
    with pytest.raises(AmbiguousRun):
        plan_inputs(st, "VKF-2", "Cmq_plus_Cmalphadot@R-0001")
    one = plan_inputs(st, "VKF-2", "Cmq_plus_Cmalphadot@R-0001", test_id="TF-2026-02")
    assert one.tare == next(r for r in tf2["runs"] if r["run_id"] == "R-0001")["versions"].split(" + ")[1]
    again = st.reduce_many(["R-0001"], rig_id="VKF-2", test_id="TF-2026-02", force=False)
    assert again[0].status == "skipped" and again[0].results == next(
        {k: v for k, v in r.items() if k in again[0].results} for r in tf2["runs"] if r["run_id"] == "R-0001")
    r = CliRunner().invoke(app, ["reduce", "--all", "--db", db_url, "--workers", "1"])  # test entry by test entry
    assert r.exit_code == 0 and "12 run(s) already reduced" in r.output, r.output
    # a test entry processed again, as a table: it says it fitted nothing; --amend on it is refused up front
    r = CliRunner().invoke(app, ["process", str(folders[1]), "--db", db_url, "--audits", "none",
                                 "--reports", str(tmp_path / "rep2"), "--workers", "1"])
    assert r.exit_code == 0 and "versions in effect" in r.stdout and "Cmalpha [1]" in r.stdout
    n_versions = len(st.list_versions())
    r = CliRunner().invoke(app, ["process", str(folders[2]), "--db", db_url, "--amend", "--reports",
                                 str(tmp_path / "rep3")])
    assert r.exit_code == 1 and "no calibration bench sessions" in r.output
    assert len(st.list_versions()) == n_versions

    # results --format csv, read back with pandas: the numbers process --json gave, run by run
    r = CliRunner().invoke(app, ["results", "--db", db_url, "--format", "csv", "--rig", "VKF-2"])
    assert r.exit_code == 0, r.output
    table = pd.read_csv(io.StringIO(r.stdout), keep_default_na=False, na_values=[""])
    assert len(table) == 12 and set(table["test_id"].fillna("")) == {"", "TF-2026-01", "TF-2026-02"}
    rows = {(x["test_id"] if isinstance(x["test_id"], str) else "", x["run_id"]): x for x in table.to_dict("records")}
    n = 0
    for out in outs:
        for run in out["runs"]:
            row = rows[(run.get("test_id", ""), run["run_id"])]  # a run of no test entry carries none
            for key, base, unit in (("D_ftlbs_per_rad", "D", "_ftlbs_per_rad"),
                                    ("M_alpha_ftlb_per_rad", "M_alpha", "_ftlb_per_rad"),
                                    ("Cmq_plus_Cmalphadot", "Cmq_plus_Cmalphadot", ""), ("Cmalpha", "Cmalpha", "")):
                if run.get(key) is None:
                    assert np.isnan(row[key])
                    continue
                assert row[key] == run[key]["value"] and row[f"{base}_stderr{unit}"] == run[key]["stderr"]
                assert row[f"{base}_ci95_lo{unit}"] == run[key]["ci95"][0] and row[f"{base}_dof"] == run[key]["dof"]
                n += 1
            assert row["n_warnings"] == len(run["warnings"])
    assert n == 4 * 8 + 2 * 4  # four quantities of 8 wind runs, D and M_alpha of 4 vacuum runs

    # --since, and the other formats: the same rows
    r = CliRunner().invoke(app, ["results", "--db", db_url, "--format", "json", "--since", "2026-04-01"])
    doc = json.loads(r.stdout)
    assert [x["test_id"] for x in doc["rows"]] == ["TF-2026-02"] * 4
    assert doc["units"]["D_stderr_ftlbs_per_rad"] == "ft-lb-s/rad" and doc["units"]["Cmalpha_stderr"] == "1"
    pq = tmp_path / "results.parquet"
    r = CliRunner().invoke(app, ["results", "--db", db_url, "--format", "parquet", "--out", str(pq)])
    assert r.exit_code == 0, r.output
    back = pd.read_parquet(pq)
    assert back["D_ftlbs_per_rad"].tolist() == table["D_ftlbs_per_rad"].tolist()
    import pyarrow.parquet

    assert json.loads(pyarrow.parquet.read_schema(pq).metadata[b"stingcal:units"])["alpha_m_deg"] == "deg"
    bad = CliRunner().invoke(app, ["results", "--db", db_url, "--format", "parquet"])
    assert bad.exit_code == 1 and "--out" in bad.output


def test_the_sample_check_after_the_flexure_change_fails_against_the_january_constants():
    """Closed form, from the truth at the January calibration: each point of C-0002 (after the step) read
    against the January flexure, its error as the moment it stands for in % of the calibration's full scale
    (its largest applied moment, 20 ft-lb: the formats sheet's default) beyond the 0.25 % tolerance; the
    same check against the new flexure (C-0003, after the recalibration) within it."""
    truth = json.loads((SAMPLE / "truth.json").read_text())
    jan = truth["campaigns"][0]["sessions"][0]["constants"]
    june = truth["campaigns"][4]["sessions"][0]["constants"]

    def worst_pct_fs(folder: str, session: str, c: dict) -> float:
        b = pd.read_csv(SAMPLE / folder / "bench" / f"{session}.csv")
        k = -(c["M_theta_f_ftlb_per_rad"] + c["dM_theta_f_dN_ftlb_per_rad_per_lb"] * b["normal_load_lb"]
              + c["dM_theta_f_dA_ftlb_per_rad_per_lb"] * b.get("axial_load_lb", 0.0))
        theta = c["K_f_rad_per_V"] * (b["flexure_V"] - c["zero_f_V"])
        return float((k * theta - b["applied_moment_ftlb"]).abs().max() / 20.0 * 100)

    assert worst_pct_fs("2026-06-15-TF-2026-03", "C-0002", jan) > 3 * 0.25  # 0.96 %: 1.3 % of 15 ft-lb
    assert worst_pct_fs("2026-08-17-TF-2026-04", "C-0003", june) < 0.25
    assert worst_pct_fs("2026-08-17-TF-2026-04", "C-0003", jan) > 3 * 0.25
