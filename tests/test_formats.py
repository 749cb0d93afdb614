"""Facility formats: round trips and one test per kind of bad input."""

import json
import math
import shutil
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings, strategies as st

from stingcal.errors import InputDataError
from stingcal.formats import (BenchHeader, BenchSession, Flow, ModelInfo, Rig, RunHeader, RunRecord, StaticLoads,
                              check_campaign, load_campaign, read_bench, read_rig, read_run, write_bench, write_rig,
                              write_run)

SAMPLE = Path("sample_loads/paper_rig")
T0 = datetime(2026, 12, 3, 14, 5, 12, tzinfo=timezone.utc)

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@pytest.fixture
def camp(tmp_path):
    dst = tmp_path / "camp"
    shutil.copytree(SAMPLE, dst)
    return dst


def problems_text(folder):
    return "\n".join(str(p) for p in check_campaign(folder))


# ----------------------------------------------------------------- round trips
@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(finite, finite, finite, finite, finite), min_size=1, max_size=30),
       st.sampled_from([None, {"z_ft": "in"}, {"pivot_moment_ftlb": "inlb", "theta_s_rad": "deg"}]))
def test_bench_round_trip(tmp_path_factory, rows, units):
    folder = tmp_path_factory.mktemp("b")
    arr = np.array(rows)
    df = pd.DataFrame({"point": np.arange(1, len(rows) + 1), "pivot_force_lb": arr[:, 0],
                       "pivot_moment_ftlb": arr[:, 1], "sting_V": arr[:, 2], "z_ft": arr[:, 3],
                       "theta_s_rad": arr[:, 4]})
    s = BenchSession(BenchHeader("B-1", "VKF-1B", "sting", T0, "op", "n"), df)
    back = read_bench(write_bench(folder, s, units=units, float_format="%.17g"))
    assert back.header == s.header
    for c in df.columns:
        np.testing.assert_allclose(back.points[c], df[c], rtol=1e-14, atol=1e-300)


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 200), st.floats(10.0, 5000.0), st.booleans(),
       st.floats(-0.2, 0.2), st.floats(0.1, 5.0))
def test_run_round_trip(tmp_path_factory, n, fs, wind, alpha, mach):
    folder = tmp_path_factory.mktemp("r")
    rng = np.random.default_rng(n)
    flow = Flow(mach=mach, q_psf=410.0, velocity_fps=1960.0, alpha_m_rad=alpha) if wind else None
    h = RunHeader("R-9", "VKF-1B", "forced", "wind" if wind else "vacuum", T0, fs, flow=flow,
                  static_loads=StaticLoads(35.1, 12.0, 640.0), static_loads_given=wind,
                  model_overrides={"x_cg_ft": 0.1}, damper_ftlbs_per_rad=None if wind else -0.35)
    rec = RunRecord(h, np.arange(n) / fs, {c: rng.normal(size=n) for c in ("flexure_V", "beam_V", "sting_V")})
    back = read_run(write_run(folder, rec, float_format="%.17g"))
    # the whole header, to the bit (alpha_m is written in degrees only when that reads back the same float);
    # static loads not given are not written and read back as none
    assert back.header == (h if wind else replace(h, static_loads=StaticLoads()))
    for c in rec.channels:
        np.testing.assert_array_equal(back.channels[c], rec.channels[c])


def test_rig_round_trip(tmp_path):
    rig = Rig("VKF-1B", "yaw", ModelInfo("m", 0.4, 0.1, 0.974, 0.866, 1.5, z_cg_ft=0.02), True, "d")
    assert read_rig(write_rig(tmp_path / "rig.json", rig)) == rig


def test_units_are_converted_to_base(camp):
    c = load_campaign(camp)
    sting = [s for s in c.bench if s.header.kind == "sting"][0]
    raw = pd.read_csv(camp / "bench" / "B-0004.csv")
    np.testing.assert_allclose(sting.points["z_ft"], raw["z_in"] / 12.0)
    run = [r for r in c.runs if r.header.run_id == "R-0008"][0]
    assert run.header.flow.alpha_m_rad == pytest.approx(math.radians(2.0))


def test_alternative_unit_in_header(camp):
    p = camp / "runs" / "R-0008.json"
    d = json.loads(p.read_text())
    d["flow"]["alpha_m_rad"] = d["flow"].pop("alpha_m_deg") * math.pi / 180
    p.write_text(json.dumps(d))
    assert check_campaign(camp) == []


def test_sample_campaign_is_clean():
    assert check_campaign(SAMPLE) == []


# ----------------------------------------------------------------- bad input, one kind each
def _edit_json(path, fn):
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


def _edit_csv(path, fn):
    lines = path.read_text().splitlines()
    path.write_text("\n".join(fn(lines)) + "\n")


def test_missing_column(camp):
    df = pd.read_csv(camp / "bench/B-0001.csv").drop(columns=["beam_V"])
    df.to_csv(camp / "bench/B-0001.csv", index=False)
    assert "B-0001.csv (line 1): missing column 'beam_V'" in problems_text(camp)


def test_unknown_column(camp):
    df = pd.read_csv(camp / "bench/B-0001.csv")
    df["temperature_ft"] = 1.0
    df.to_csv(camp / "bench/B-0001.csv", index=False)
    text = problems_text(camp)
    assert "column 'temperature_ft'" in text and "unknown name" in text


def test_unknown_unit_suffix(camp):
    df = pd.read_csv(camp / "bench/B-0001.csv").rename(columns={"applied_moment_ftlb": "applied_moment_Nm"})
    df.to_csv(camp / "bench/B-0001.csv", index=False)
    text = problems_text(camp)
    assert "'applied_moment_Nm': unknown unit suffix '_Nm'" in text and "_inlb" in text


def test_unit_of_wrong_dimension(camp):
    df = pd.read_csv(camp / "bench/B-0001.csv").rename(columns={"applied_moment_ftlb": "applied_moment_in"})
    df.to_csv(camp / "bench/B-0001.csv", index=False)
    assert "unit '_in' is a length, but 'applied_moment' needs a moment unit" in problems_text(camp)


def test_non_numeric_value(camp):
    _edit_csv(camp / "runs/R-0001.csv", lambda L: L[:5] + [L[5].replace(L[5].split(",")[1], "abc", 1)] + L[6:])
    assert "R-0001.csv (line 6, column 'flexure_V'): 'abc' is not a number" in problems_text(camp)


def test_nan_value(camp):
    _edit_csv(camp / "bench/B-0002.csv", lambda L: L[:3] + [L[3].rsplit(",", 1)[0] + ",nan"] + L[4:])
    assert "B-0002.csv (line 4, column 'flexure_V'): 'nan' is not a finite number" in problems_text(camp)


def test_empty_value(camp):
    _edit_csv(camp / "bench/B-0002.csv", lambda L: L[:3] + [L[3].rsplit(",", 1)[0] + ","] + L[4:])
    assert "(line 4, column 'flexure_V'): empty value" in problems_text(camp)


def test_uneven_time(camp):
    df = pd.read_csv(camp / "runs/R-0002.csv")
    df.loc[100:, "t_s"] += 0.0004
    df.to_csv(camp / "runs/R-0002.csv", index=False)
    assert "R-0002.csv (line 102, column 't_s'): uneven sampling" in problems_text(camp)


def test_non_increasing_time(camp):
    df = pd.read_csv(camp / "runs/R-0002.csv")
    df.loc[50, "t_s"] = df.loc[49, "t_s"]
    df.to_csv(camp / "runs/R-0002.csv", index=False)
    assert "R-0002.csv (line 52, column 't_s'): time does not increase" in problems_text(camp)


def test_csv_without_header_file(camp):
    (camp / "runs/R-0003.json").unlink()
    assert "R-0003.csv: data file without its header R-0003.json" in problems_text(camp)


def test_header_without_csv(camp):
    (camp / "bench/B-0003.csv").unlink()
    assert "B-0003.json: header without its data file B-0003.csv" in problems_text(camp)


def test_csv_without_header_line(camp):
    _edit_csv(camp / "bench/B-0002.csv", lambda L: L[1:])
    assert "B-0002.csv (line 1): no header line" in problems_text(camp)


def test_wrong_format_tag(camp):
    _edit_json(camp / "runs/R-0004.json", lambda d: d.__setitem__("format", "stingcal-run/2"))
    assert "R-0004.json (field format): 'stingcal-run/2' is not one of stingcal-run/1" in problems_text(camp)


def test_run_whose_rig_has_no_rig(camp):
    _edit_json(camp / "runs/R-0004.json", lambda d: d.__setitem__("rig_id", "VKF-9Z"))
    assert "R-0004.json (field rig_id): rig 'VKF-9Z' is not this campaign's rig" in problems_text(camp)


def test_runs_without_rig_json(camp):
    (camp / "rig.json").unlink()
    assert "rig.json: missing" in problems_text(camp)


def test_missing_required_field(camp):
    _edit_json(camp / "bench/B-0001.json", lambda d: d.pop("started_at"))
    assert "B-0001.json (field started_at): required field is missing" in problems_text(camp)


def test_time_without_zone(camp):
    _edit_json(camp / "runs/R-0001.json", lambda d: d.__setitem__("recorded_at", "2026-12-02T09:00:00"))
    assert "(field recorded_at): '2026-12-02T09:00:00' has no time zone" in problems_text(camp)


def test_wind_run_without_flow(camp):
    _edit_json(camp / "runs/R-0008.json", lambda d: d.pop("flow"))
    assert "R-0008.json (field flow): a wind run needs a 'flow' object" in problems_text(camp)


def test_bad_direction_value(camp):
    df = pd.read_csv(camp / "bench/B-0001.csv")
    df.loc[3, "direction"] = "up"
    df.to_csv(camp / "bench/B-0001.csv", index=False)
    assert "B-0001.csv (line 5, column 'direction'): 'up' is not one of load, unload" in problems_text(camp)


def test_invalid_json(camp):
    (camp / "runs/R-0001.json").write_text("{\"format\": ")
    assert "R-0001.json (line 1, column 12): invalid JSON" in problems_text(camp)


def test_check_lists_every_problem_and_load_raises_with_all(camp):
    (camp / "runs/R-0003.json").unlink()
    (camp / "bench/B-0003.csv").unlink()
    assert len(check_campaign(camp)) == 2
    with pytest.raises(InputDataError) as exc:
        load_campaign(camp)
    assert len(exc.value.problems) == 2 and isinstance(exc.value, ValueError)


# ----------------------------------------------------------------- policy, test entries, check sessions
def test_rig_policy_and_test_entry_read_in_base_units(camp):
    _edit_json(camp / "rig.json", lambda d: d.update(test_id="TF-2026-12", policy={
        "recalibrate_after_days": 180, "recalibrate_after_runs": 2000, "check_tolerance_pct_fs": 0.5,
        "full_scale": {"applied_moment_inlb": 24.0, "applied_angle_deg": 2.0, "pivot_force_lb": 30.0}}))
    rig = read_rig(camp / "rig.json")
    assert rig.test_id == "TF-2026-12"
    assert rig.policy.recalibrate_after_runs == 2000 and rig.policy.check_tolerance_pct_fs == 0.5
    assert rig.policy.full_scale["applied_moment_ftlb"] == pytest.approx(2.0)       # 24 in-lb = 2 ft-lb
    assert rig.policy.full_scale["applied_angle_rad"] == pytest.approx(math.radians(2.0))
    assert read_rig(write_rig(camp / "again.json", rig)) == rig


@pytest.mark.parametrize("policy, where, what", [
    ({"check_tolerance_pct_fs": -0.25}, "policy.check_tolerance_pct_fs", "must be positive"),
    ({"recalibrate_after_runs": 2.5}, "policy.recalibrate_after_runs", "whole number"),
    ({"full_scale": {"applied_moment_V": 2.0}}, "policy.full_scale.applied_moment_V", "unit"),
    ({"full_scale": {"beam_V": 2.0}}, "policy.full_scale.beam_V", "unknown name"),
])
def test_bad_policy_is_named(camp, policy, where, what):
    _edit_json(camp / "rig.json", lambda d: d.update(policy=policy))
    text = problems_text(camp)
    assert f"rig.json (field {where})" in text and what in text


def test_check_purpose_is_read_and_a_bad_one_named(camp):
    _edit_json(camp / "bench/B-0001.json", lambda d: d.update(purpose="check"))
    assert read_bench(camp / "bench/B-0001.csv").header.purpose == "check"
    assert read_bench(camp / "bench/B-0002.csv").header.purpose == "calibration"      # absent: calibration
    _edit_json(camp / "bench/B-0001.json", lambda d: d.update(purpose="verification"))
    assert "B-0001.json (field purpose): 'verification' is not one of calibration, check" in problems_text(camp)


def test_fields_added_later_keep_the_content_hashes():
    """A rig without test entry or policy, and a calibration session, hash as their plain form without the
    new fields (the stores made before them keep their hashes)."""
    from stingcal.hashing import canonical_json, content_hash, to_plain

    rig = read_rig(SAMPLE / "rig.json")
    plain = to_plain(rig)
    assert "test_id" not in plain and "policy" not in plain
    assert content_hash(rig) == content_hash(json.loads(canonical_json(plain)))
    assert "test_id" in to_plain(replace(rig, test_id="TF-1"))
    head = read_bench(SAMPLE / "bench/B-0001.csv").header
    assert "purpose" not in to_plain(head) and to_plain(replace(head, purpose="check"))["purpose"] == "check"
