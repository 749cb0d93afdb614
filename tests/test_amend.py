"""Closing the loop: what the finder learns becomes part of the versioned rig model, and the numbers get right.

Truth: the shipped samples' parameter files (sample_loads/paper_rig.toml, hidden_lag.toml), read by the
simulator's own ``run_truth``; nothing here is copied from the code's output.
"""

import copy
import json
import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np

import pytest
import sqlalchemy as sa
from typer.testing import CliRunner

from stingcal.amend import amend
from stingcal.formats import load_campaign
from stingcal.reduction import reduce_record
from stingcal.simulator import load_spec, run_truth, simulate_campaign, spec_from_dict
from stingcal.store.repository import Store
from stingcal.workflow import process_campaign
from stingcal_cli.main import app
from conftest import share_diagnoses

SAMPLE = Path("sample_loads/paper_rig")
TRUTH = run_truth(load_spec("sample_loads/paper_rig.toml"))
VERSION_TABLES = ("calibration_versions", "tare_versions", "calibration_sources", "tare_sources")


@pytest.fixture(scope="module")
def amended(tmp_path_factory, shared_dir):
    """``process --amend`` on the shipped sample into a fresh store (its diagnoses, the demo's: shared)."""
    st = Store(str(tmp_path_factory.mktemp("amend") / "s.sqlite"), actor="tester")
    st.upgrade()
    with pytest.MonkeyPatch.context() as mp:
        share_diagnoses(shared_dir, mp.setattr)
        return st, process_campaign(st, SAMPLE, None, amend=True)


def _z(v, truth):
    return (v["value"] - truth) / v["stderr"]


def test_process_amend_recovers_the_sample_truth(amended):
    _, out = amended
    terms = [a["term"] for a in out["amendments"]]
    assert terms == ["sting_damping"]  # the sample's concealed 1 % sting damping, nothing else
    beta = out["amendments"][0]["parameters"]["sting_beta"]
    assert abs(beta["value"] - 1.5e-4) < 3 * beta["stderr"]  # paper_rig.toml: beta_s
    tare = out["tare"]
    assert abs(_z(tare["M_thetadot_f_ftlbs_per_rad"], TRUTH["tare"]["M_thetadot_f_ftlbs_per_rad"])) < 3
    assert tare["one_I_y"]["p_value"] > 0.01
    runs = {r["run_id"]: r for r in out["runs"]}
    for rid, t in TRUTH.items():
        if "Cmalpha" not in t:
            continue
        for key in ("Cmq_plus_Cmalphadot", "Cmalpha"):
            v = runs[rid][key]
            assert abs(_z(v, t[key])) < 3, (rid, key, v)
            assert abs(v["value"] / t[key] - 1) < 1e-3, (rid, key, v)
        # the first pass was off by many of its propagated standard errors (the complaint); its failed
        # one-I_y test now widens what it states by that test's Birge ratio (issue 20, part 5)
        first = runs[rid]["unamended"]
        factor = first["stderr_scale"]["factor"]
        assert factor > 1.5 and "one-I_y" in first["stderr_scale"]["source"]
        assert abs(_z(first["Cmq_plus_Cmalphadot"], t["Cmq_plus_Cmalphadot"])) * factor > 5
        assert not runs[rid]["warnings"]
    for rid in ("R-0005", "R-0006"):  # the magnetic damper of -0.35 ft-lb-s/rad
        assert runs[rid]["D_ftlbs_per_rad"]["value"] == pytest.approx(-0.35, rel=3e-3)


def test_first_pass_runs_carry_the_failed_one_I_y_warning(amended):
    st, out = amended
    first = out["unamended_versions"]["tare"]
    # the first pass's stored reductions said the tare was incomplete
    with st.engine.connect() as c:
        rows = c.execute(sa.text("SELECT r.results FROM reductions r JOIN tare_versions t ON r.tare_pk = t.id "
                                 "WHERE t.id = :pk"), {"pk": int(first.split("-")[1])}).all()
    warned = [json.loads(r[0]) if isinstance(r[0], str) else r[0] for r in rows]
    assert warned and all(any("not consistent with one I_y" in w for w in r["warnings"]) for r in warned)


def test_stated_uncertainty_includes_the_amendment_parameters(amended):
    st, out = amended
    cal, tare = out["calibration"]["version"], out["tare"]["version"]
    c = st.constants(cal, tare)
    assert "sting_beta" in c.cov_names and "sting_damping" in c.terms
    rec = next(r for r in load_campaign(SAMPLE).runs if r.header.run_id == "R-0008")
    model = load_campaign(SAMPLE).model_for(rec)
    full = reduce_record(rec, model, c)
    # the same constants with sting_beta known exactly: the covariance conditional on it.  For any
    # (linearised) output the conditional variance is the full one less beta's share, so the stated
    # error must be larger with beta's uncertainty in than with it conditioned out.
    i = c.cov_names.index("sting_beta")
    S = np.asarray(c.cov)
    cond = S - np.outer(S[:, i], S[i, :]) / S[i, i]
    cond[i, :] = cond[:, i] = 0.0
    known = reduce_record(rec, model, replace(c, cov=cond))
    assert full.stderr["Cmq_plus_Cmalphadot"] > 1.01 * known.stderr["Cmq_plus_Cmalphadot"]


def test_amending_twice_adds_nothing_and_never_updates_a_version(amended):
    st, out = amended
    camp = load_campaign(SAMPLE)
    statements = []
    sa.event.listen(st.engine, "before_cursor_execute",
                    lambda conn, cur, stmt, params, ctx, many: statements.append(stmt.upper()))

    def count():
        with st.engine.connect() as c:
            return {t: c.execute(sa.text(f"SELECT COUNT(*) FROM {t}")).scalar() for t in VERSION_TABLES}

    before = count()
    again = amend(st, camp, approve=True)  # against the amended versions in effect: nothing new
    assert not again.amendments and not again.created
    first = out["unamended_versions"]
    repeat = amend(st, camp, calibration=first["calibration"], tare=first["tare"])  # the first diagnosis again
    assert [a.term for a in repeat.amendments] == ["sting_damping"]
    assert not repeat.created and repeat.tare == out["tare"]["version"] and not repeat.record["new"]
    assert count() == before
    touched = [s for s in statements if s.lstrip().startswith(("UPDATE", "DELETE"))
               and any(t.upper() in s for t in VERSION_TABLES)]
    assert not touched


def test_amended_version_names_its_diagnosis(amended):
    st, out = amended
    v = next(x for x in st.list_versions() if x["version"] == out["tare"]["version"])
    assert v["made_by"].startswith("amendment from DIAG-") and "sting_damping" in v["terms"]
    d = st.diff(out["unamended_versions"]["tare"], out["tare"]["version"])
    added = {t["term"]: t for t in d["terms"] if t["change"] == "added"}
    assert set(added) == {"sting_damping"}
    prov = d["made_by"][out["tare"]["version"]]
    assert prov["diagnosis"]["sha256"] and prov["findings"][0]["rms_after"] < prov["findings"][0]["rms_before"]
    audit = st.audit_data("R-0008")
    found = [t for t in audit["model"]["terms"] if t["found_by"]]
    assert [t["term"] for t in found] == ["sting_damping"]
    assert audit["model"]["before"]["tare"] == out["unamended_versions"]["tare"]


def test_hidden_lag_amended_tare_recovers_the_flexure_damping(tmp_path):
    st = Store(str(tmp_path / "h.sqlite"), actor="tester")
    st.upgrade()
    out = process_campaign(st, "sample_loads/hidden_lag", None, amend=True)
    assert "channel_delay:beam_V" in [a["term"] for a in out["amendments"]]
    truth = run_truth(load_spec("sample_loads/hidden_lag.toml"))["tare"]["M_thetadot_f_ftlbs_per_rad"]
    assert abs(_z(out["tare"]["M_thetadot_f_ftlbs_per_rad"], truth)) < 3
    first = out["diagnoses"][0]
    assert first["against"]["tare"] != out["tare"]["version"]


def test_yaw_campaign_amended_gives_the_pitch_numbers(amended, tmp_path):
    """The sample's parameters with plane = yaw and the span set to the chord: the same loads, the same
    records; amended, the yaw pair is the pitch pair (damping equal, stiffness sign flipped, physics.md 3)."""
    _, pitch = amended
    raw = tomllib.loads(Path("sample_loads/paper_rig.toml").read_text())
    raw = copy.deepcopy(raw)
    raw["rig"]["plane"] = "yaw"
    raw["rig"]["model"]["ref_span_ft"] = raw["rig"]["model"]["ref_chord_ft"]
    folder = simulate_campaign(spec_from_dict(raw), tmp_path / "yaw", seed=raw["seed"])
    st = Store(str(tmp_path / "y.sqlite"), actor="tester")
    st.upgrade()
    yaw = process_campaign(st, folder, None, amend=True)
    assert [a["term"] for a in yaw["amendments"]] == [a["term"] for a in pitch["amendments"]]
    p = {r["run_id"]: r for r in pitch["runs"]}
    for r in yaw["runs"]:
        q = p[r["run_id"]]
        for k in ("D_ftlbs_per_rad", "M_alpha_ftlb_per_rad"):
            assert r[k]["value"] == pytest.approx(q[k]["value"], rel=1e-9, abs=1e-12)
        if r["condition"] == "wind":
            assert r["Cnr_minus_Cnbetadot_cos_alpha"]["value"] == pytest.approx(q["Cmq_plus_Cmalphadot"]["value"],
                                                                                rel=1e-9)
            assert r["Cnbeta_cos_alpha"]["value"] == pytest.approx(-q["Cmalpha"]["value"], rel=1e-9)


def test_cli_diagnose_amend_makes_drafts_and_bench_and_tare_fit_take_terms(tmp_path, shared_diagnoses):
    db = str(tmp_path / "cli.sqlite")
    r = CliRunner().invoke(app, ["process", str(SAMPLE), "--db", db, "--reports", str(tmp_path / "rep"), "--json"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["diagnose", str(SAMPLE), "--db", db, "--amend", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert [a["term"] for a in d["store"]["amendments"]] == ["sting_damping"]
    new = d["store"]["versions_created"]
    versions = {v["version"]: v for v in json.loads(CliRunner().invoke(app, ["list", "versions", "--db", db,
                                                                            "--json"]).stdout)}
    assert all(versions[v]["state"] == "draft" for v in new)
    again = json.loads(CliRunner().invoke(app, ["diagnose", str(SAMPLE), "--db", db, "--amend", "--json"]).stdout)
    assert again["store"]["versions_created"] == []  # the same diagnosis, the same content: reused
    r = CliRunner().invoke(app, ["tare", "fit", str(SAMPLE), "--with", "sting_damping", "--json"])
    assert r.exit_code == 0, r.output
    tare = json.loads(r.stdout)["tare"]
    assert "sting_damping" in tare["terms"] and tare["parameters"]["sting_beta"]["unit"] == "s"
    r = CliRunner().invoke(app, ["bench", "fit", str(SAMPLE), "--with", "hysteresis:beam", "--json"])
    assert r.exit_code == 0, r.output
    cs = json.loads(r.stdout)
    assert "beam_V:unload" in cs["constants"] and cs["constants"]["beam_V:unload"]["unit"] == "V"
    bad = CliRunner().invoke(app, ["tare", "fit", str(SAMPLE), "--with", "hysteresis:beam"])
    assert bad.exit_code == 1 and "belong to the calibration" in bad.output
    bad = CliRunner().invoke(app, ["bench", "fit", str(SAMPLE), "--with", "wobble"])
    assert bad.exit_code == 1 and "wobble" in bad.output
    assert math.isfinite(tare["M_thetadot_f_ftlbs_per_rad"]["value"])
