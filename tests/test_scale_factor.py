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
