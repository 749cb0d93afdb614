"""CLI: exit codes, stdout data only, problems listed."""

import json
import shutil
from pathlib import Path

from typer.testing import CliRunner

from stingcal_cli.main import app
from conftest import SAMPLE_SPEC, assert_wind_truth, rigid_sting_readings

runner = CliRunner()
SAMPLE = Path("sample_loads/paper_rig")


def test_check_clean_exits_0():
    r = runner.invoke(app, ["check", str(SAMPLE), "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout) == []


def test_check_lists_problems_and_exits_1(tmp_path):
    camp = tmp_path / "c"
    shutil.copytree(SAMPLE, camp)
    (camp / "runs/R-0003.json").unlink()
    (camp / "bench/B-0003.csv").unlink()
    r = runner.invoke(app, ["check", str(camp), "--json"])
    assert r.exit_code == 1
    files = sorted(Path(p["file"]).name for p in json.loads(r.stdout))
    assert files == ["B-0003.json", "R-0003.csv"]


def test_simulate_writes_a_clean_campaign(tmp_path):
    spec = json.loads(json.dumps(__import__("tomllib").loads(Path("sample_loads/paper_rig.toml").read_text())))
    spec["runs"] = spec["runs"][:1]
    spec["bench"] = spec["bench"][:1]
    p = tmp_path / "p.json"
    p.write_text(json.dumps(spec))
    r = runner.invoke(app, ["simulate", str(p), str(tmp_path / "out"), "--seed", "5"])
    assert r.exit_code == 0, r.output
    assert runner.invoke(app, ["check", str(tmp_path / "out")]).exit_code == 0


def test_domain_error_is_one_line_exit_1(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{}")
    r = runner.invoke(app, ["simulate", str(p), str(tmp_path / "o")])
    assert r.exit_code == 1
    assert "bad.json (field rig): required field is missing" in r.output and r.output.count("\n") == 1


def test_usage_error_exits_2():
    assert runner.invoke(app, ["check"]).exit_code == 2


def _entry(*args: str) -> "subprocess.CompletedProcess":
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "stingcal_cli.main", *args], capture_output=True, text=True)


def test_the_entry_point_keeps_exit_codes_output_and_a_clean_store(tmp_path):
    """The console script ends with os._exit after its work: every byte of stdout still arrives, the exit
    codes are the documented ones, and the SQLite store is closed (no write-ahead log left beside it)."""
    db = tmp_path / "s.sqlite"
    r = _entry("process", str(SAMPLE), "--db", str(db), "--reports", str(tmp_path / "rep"), "--json",
               "--audits", "none")
    assert r.returncode == 0, r.stderr
    assert len(json.loads(r.stdout)["runs"]) == 10  # the whole document, flushed before the exit
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep", "s.sqlite"]  # no s.sqlite-wal, -shm
    r = _entry("list", "runs", "--db", str(db), "--json")
    assert r.returncode == 0 and len(json.loads(r.stdout)) == 10
    r = _entry("import", str(tmp_path / "missing"), "--db", str(db))
    assert r.returncode == 1 and r.stderr.strip().startswith("error: ") and "missing" in r.stderr
    assert _entry("check").returncode == 2
    assert _entry("--help").returncode == 0


def test_every_command_has_help():
    for cmd in ["simulate", "check", "summary", "demo", "reduce", "bench", "tare", "init", "db", "import",
                "approve", "retire", "show", "list", "diff", "audit", "process", "plan", "status", "results"]:
        r = runner.invoke(app, [cmd, "--help"])
        assert r.exit_code == 0 and "Usage" in r.output


def test_reduce_json_recovers_the_sample_truth():
    """R-0008 was simulated with Cmq + Cmalphadot = -8.4 and Cmalpha = -0.62 (sample_loads/paper_rig.toml)."""
    r = runner.invoke(app, ["reduce", str(SAMPLE / "runs/R-0008.csv"), "--constants",
                            "sample_loads/paper_rig.true-constants.json", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert abs(d["Cmq_plus_Cmalphadot"]["value"] / -8.4 - 1) < 0.005
    assert abs(d["Cmalpha"]["value"] / -0.62 - 1) < 0.005
    assert d["sting"]["source"] == "measured" and d["Cmalpha"]["stderr"] > 0


def test_reduce_bad_constants_names_the_field(tmp_path):
    p = tmp_path / "c.json"
    p.write_text('{"constants": {"K_b_ftlb_per_V": 1.2, "K_x": 3}}')
    r = runner.invoke(app, ["reduce", str(SAMPLE / "runs/R-0008.csv"), "--constants", str(p)])
    assert r.exit_code == 1
    assert "field constants.K_x" in r.output and "K_f_rad_per_V" in r.output


def test_demo_processes_the_sample_into_a_fresh_store(tmp_path, shared_diagnoses):
    r = runner.invoke(app, ["demo", "--json", "--reports", str(tmp_path / "rep"), "--db", str(tmp_path / "d.sqlite")])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert len(d["runs"]) == 10
    assert_wind_truth(d["runs"])  # within 3 stated standard errors (the calibration's and the tare's included)
    # fitted, not true, constants: the sample's truth is in sample_loads/paper_rig.toml
    assert abs(d["tare"]["omega_nf_rad_per_s"]["value"] - 53.92) < 0.05
    assert (tmp_path / "rep" / "campaign.html").exists()
    assert len(list((tmp_path / "rep").glob("audit_R-*.html"))) == 10
    # it ends with a bench plan and what it buys, within the loads the sample's sessions applied
    plan = d["plan"]
    assert plan["target"].startswith("Cmq_plus_Cmalphadot@") and plan["points"]
    assert 0 < plan["stderr_after_predicted"] < plan["stderr_before"]
    limits = {"pivot_force_lb": 60.0, "pivot_moment_ftlb": 30.0, "applied_moment_ftlb": 20.0,
              "applied_angle_rad": 0.035, "normal_load_lb": 100.0, "axial_load_lb": 40.0}  # paper_rig.toml's levels
    assert all(abs(v) <= limits[k] + 1e-9 for p in plan["points"] for k, v in p.items() if k in limits)
    # then the year of rig VKF-2 (sample_loads/history_year), campaign by campaign, against its truth.json
    h = d["history"]
    assert [c["campaign"] for c in h["campaigns"]] == sorted(c["campaign"] for c in h["campaigns"])
    assert [c["test_id"] for c in h["campaigns"] if c["test_id"]] == [f"TF-2026-0{i}" for i in range(1, 6)]
    truth = json.loads(Path("sample_loads/history_year/truth.json").read_text())
    true = {(c["test_id"], r["run_id"]): r["derivatives"]["Cmalpha"] for c in truth["campaigns"] for r in c["runs"]
            if r["condition"] == "wind"}
    for run in (x for x in h["runs"] if x["condition"] == "wind" and x["technique"] == "forced"):
        z = (run["Cmalpha"]["value"] - true[(run.get("test_id", ""), run["run_id"])]) / run["Cmalpha"]["stderr"]
        # after the flexure change (8 June) and before the recalibration (22 June) the stiffness is wrong
        assert abs(z) > 10 if run.get("test_id") == "TF-2026-03" else abs(z) < 3, (run.get("test_id"), run["run_id"], z)
        assert any("overdue" in w for w in run["warnings"]) == (run.get("test_id") in ("TF-2026-02", "TF-2026-03"))
    assert h["status"][0]["rig_id"] == "VKF-2" and h["status"][0]["calibration"]["runs_reduced"] == 4
    # and the history says what the sample's spec hides (sample_loads/history_year.toml): M_theta_f steps between
    # the first and the second calibration (the flexure change of 8 June), K_b drifts; the check after the step fails
    cals = [c["calibration"] for c in h["campaigns"] if c["calibration"]]
    drift = h["history"]["drift"]
    assert drift["M_theta_f"]["kind"] == "step" and drift["M_theta_f"]["flagged_at"] == cals[1]
    assert drift["K_b"]["kind"] == "drift" and drift["K_b"]["flagged_at"] in cals[1:]
    assert {c["session"]: c["verdict"] for c in h["history"]["checks"]}["C-0002"] == "fail"
    # run twice: the demo's store is recreated, not appended to (the paper rig alone, which an explicit
    # --campaign asks for: the year is the default sample's second part)
    r2 = runner.invoke(app, ["demo", "--json", "--reports", str(tmp_path / "rep"), "--db", str(tmp_path / "d.sqlite"),
                             "--campaign", str(SAMPLE)])
    assert "history" not in json.loads(r2.stdout)
    assert json.loads(r2.stdout)["calibration"]["version"] == "CAL-0001"


def test_bench_fit_json_and_plots(tmp_path):
    r = runner.invoke(app, ["bench", "fit", str(SAMPLE), "--json", "--plots", str(tmp_path)])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert abs(d["constants"]["K_b"]["value"] - 1.2) < 4 * d["constants"]["K_b"]["stderr"]
    assert d["constants"]["M_theta_f"]["unit"] == "ft-lb/rad"
    assert d["reciprocity"]["ci95"][0] <= 0 <= d["reciprocity"]["ci95"][1]
    assert len(list(tmp_path.glob("bench_*.png"))) == 6


def test_tare_fit_writes_constants_the_reduction_reads(tmp_path):
    out_file = tmp_path / "c.json"
    r = runner.invoke(app, ["tare", "fit", str(SAMPLE), "--out", str(out_file), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    # uncorrected, low: between the rigid readings of the sample's vacuum and bench records (its truth's model)
    rigid = d["tare"]["rigid_sting"]["omega_nf_rad_per_s"]
    readings = rigid_sting_readings(SAMPLE_SPEC).values()
    assert min(readings) - 3 * rigid["stderr"] < rigid["value"] < max(readings) + 3 * rigid["stderr"] < 0.955 * 53.92
    r = runner.invoke(app, ["reduce", str(SAMPLE / "runs/R-0008.csv"), "-c", str(out_file), "--json"])
    assert r.exit_code == 0, r.output
    assert abs(json.loads(r.stdout)["Cmalpha"]["value"] / -0.62 - 1) < 0.01


def test_bench_fit_add_term_reports_f_test():
    r = runner.invoke(app, ["bench", "fit", str(SAMPLE), "--json", "--add", "beam:unload"])
    assert r.exit_code == 0, r.output
    row = json.loads(r.stdout)["added_terms"][0]
    assert row["kind"] == "beam" and row["p_value"] > 0.001  # the sample has no hysteresis
    bad = runner.invoke(app, ["bench", "fit", str(SAMPLE), "--add", "beam:wobble"])
    assert bad.exit_code == 1 and "term 'wobble'" in bad.output
