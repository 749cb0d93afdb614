"""Error bars that admit a misfit (issue 20, part 5): the Birge ratio of a failed consistency test widens
every interval reduced with the versions behind it."""

from __future__ import annotations

import pytest


def test_a_failed_consistency_test_widens_every_interval_by_its_birge_ratio(tmp_path):
    """Reduce one record with the same constants, once as they are and once carrying a Birge ratio of 2.5:
    every standard error and interval half-width is 2.5 times wider, the value unchanged, and it says so."""
    import dataclasses

    from stingcal.formats import load_campaign as load
    from stingcal.reduction import reduce_record
    from stingcal.simulator import spec_from_dict, true_constants

    from stingcal.concealed import case_spec

    raw = case_spec(None, 0.0, 8, n_wind=1)
    spec = spec_from_dict(raw)
    from stingcal.simulator import simulate_campaign

    camp = load(simulate_campaign(spec, tmp_path / "c", seed=8))
    c = true_constants(spec)
    run = next(r for r in camp.runs if r.header.condition == "wind")
    a = reduce_record(run, camp.model_for(run), c)
    b = reduce_record(run, camp.model_for(run), dataclasses.replace(c, stderr_scale=2.5,
                                                                    stderr_scale_source="TARE-9's one-I_y test"))
    for k in ("D", "M_alpha", "Cmq_plus_Cmalphadot", "Cmalpha"):
        assert b.values[k] == a.values[k]
        assert b.stderr[k] == pytest.approx(2.5 * a.stderr[k], rel=1e-12)
        lo_a, hi_a = a.ci95[k]
        lo_b, hi_b = b.ci95[k]
        assert hi_b - lo_b == pytest.approx(2.5 * (hi_a - lo_a), rel=1e-12)
    assert b.to_dict()["stderr_scale"]["factor"] == 2.5 and a.to_dict()["stderr_scale"]["factor"] == 1.0
    assert any("Birge ratio" in w and "TARE-9" in w for w in b.warnings)
    # below 1 it never narrows
    c0 = reduce_record(run, camp.model_for(run), dataclasses.replace(c, stderr_scale=0.5))
    assert c0.stderr["D"] == a.stderr["D"]


def test_runs_reduced_with_a_tare_that_fails_its_one_I_y_test_carry_its_birge_ratio(tmp_path):
    """The shipped sample's first tare fails the one-I_y test (its README says so): every run reduced with it
    is widened by sqrt(chi2/dof) of that test, and says so in the JSON and the warnings."""
    import math

    from stingcal.store.repository import Store
    from stingcal.workflow import process_campaign

    st = Store(str(tmp_path / "s.sqlite"))
    st.upgrade()
    out = process_campaign(st, "sample_loads/paper_rig", None)
    one = out["tare"]["one_I_y"]
    assert not one["consistent"] and one["dof"] > 0
    ratio = math.sqrt(one["chi2"] / one["dof"])
    assert ratio > 1 and one["birge_ratio"] == pytest.approx(ratio, rel=1e-12)
    for r in out["runs"]:
        assert r["stderr_scale"]["factor"] == pytest.approx(ratio, rel=1e-12), r["run_id"]
        assert out["tare"]["version"] in r["stderr_scale"]["source"]
        assert any("Birge ratio" in w for w in r["warnings"])


def test_an_error_bar_is_held_at_the_earlier_one_while_the_residual_stays_unexplained():
    """hold_stderr: a derivative whose standard error shrank is held at the earlier one, its interval widened
    about its own value by the same factor; one that grew, or a value without an error, is left alone."""
    from stingcal.reduction import hold_stderr

    new = {"D_ftlbs_per_rad": {"value": -1.0, "stderr": 0.01, "ci95": [-1.02, -0.98]},
           "Cmalpha": {"value": -0.5, "stderr": 0.2, "ci95": [-0.9, -0.1]}, "Cmq_plus_Cmalphadot": None,
           "warnings": ["w"]}
    old = {"D_ftlbs_per_rad": {"value": -1.1, "stderr": 0.04}, "Cmalpha": {"value": -0.6, "stderr": 0.1}}
    out = hold_stderr(new, old, "DIAG-1's residual stays unexplained")
    assert out["D_ftlbs_per_rad"]["stderr"] == 0.04 and out["D_ftlbs_per_rad"]["value"] == -1.0
    assert out["D_ftlbs_per_rad"]["ci95"] == pytest.approx([-1.08, -0.92])
    assert out["Cmalpha"] == new["Cmalpha"] and out["Cmq_plus_Cmalphadot"] is None
    assert out["stderr_held"]["keys"] == ["D_ftlbs_per_rad"]
    assert out["warnings"][0].startswith("standard error of D_ftlbs_per_rad held") and out["warnings"][1] == "w"
    assert new["D_ftlbs_per_rad"]["stderr"] == 0.01  # the input is not changed


def test_process_amend_never_narrows_what_it_cannot_explain(tmp_path):
    """A hardening flexure spring (outside the catalogue) on a rig with wind runs: the diagnosis leaves the
    records unexplained, so the amended pass is widened by that residual's Birge ratio and no derivative's
    stated standard error is below the first pass's."""
    from stingcal.concealed import case_spec
    from stingcal.simulator import simulate_campaign, spec_from_dict
    from stingcal.store.repository import Store
    from stingcal.workflow import process_campaign

    raw = case_spec("cubic_spring", 1500.0, 7, n_wind=3)
    folder = simulate_campaign(spec_from_dict(raw), tmp_path / "c", seed=7)
    st = Store(str(tmp_path / "s.sqlite"))
    st.upgrade()
    out = process_campaign(st, folder, None, amend=True)
    last = out["diagnoses"][-1]
    assert last["unexplained"], last
    for r in out["runs"]:
        first = r["unamended"]
        assert r["stderr_scale"]["factor"] > 1
        for k in ("D_ftlbs_per_rad", "M_alpha_ftlb_per_rad", "Cmq_plus_Cmalphadot", "Cmalpha"):
            if r.get(k) and first.get(k):
                assert r[k]["stderr"] >= first[k]["stderr"] * (1 - 1e-12), (r["run_id"], k, r[k], first[k])
