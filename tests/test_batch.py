"""Campaign-scale work: worker processes give the same numbers in the same order, on SQLite and PostgreSQL."""

from __future__ import annotations

import html
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from stingcal.errors import InputDataError
from stingcal.formats import check_campaign
from stingcal.store.repository import Store
from stingcal.workflow import flagged, process_campaign
from conftest import small_campaign


@pytest.fixture(scope="module")
def camp(tmp_path_factory):
    return small_campaign(tmp_path_factory.mktemp("b") / "camp", seed=21)


def _fitted(db_url: str, camp: Path) -> Store:
    st = Store(db_url, actor="tester")
    st.upgrade()
    st.import_campaign(camp, workers=2)  # the raw records go into the store
    cal, _ = st.fit_bench("VKF-1B")
    tare, _ = st.fit_tare("VKF-1B", cal)
    st.approve(cal)
    st.approve(tare)
    return st


def test_workers_give_identical_results_in_the_same_order(db_url, camp):
    st = _fitted(db_url, camp)
    ids = st.run_ids()
    seen: list[str] = []
    one = st.reduce_many(ids, workers=1)
    two = st.reduce_many(ids, workers=2, progress=seen.append, batch=3)
    assert seen == ids  # the progress callback counts runs, in order
    assert [o.run_id for o in two] == ids and {o.status for o in one + two} == {"reduced"}
    assert [o.reduction.to_dict() for o in one] == [o.reduction.to_dict() for o in two]  # every number, bit for bit
    assert [o.results for o in one] == [o.results for o in two]
    assert [o.lookup for o in one] == [o.lookup for o in two]
    lean = st.reduce_many(ids, workers=2, reductions=False)  # what process and reduce --all ask for
    assert [o.reduction for o in lean] == [None] * len(ids)
    assert [o.results for o in lean] == [o.results for o in one]  # the same numbers without the objects
    runs = {r["run_id"]: r["reductions"] for r in st.list_runs()}
    assert set(runs.values()) == {3}  # every pass stored, nothing lost between batches
    st.engine.dispose()


SCRIPT = """
import sys
from stingcal.store.repository import Store
st = Store(sys.argv[1], actor=sys.argv[2])
ids = sys.argv[3].split(",")
res = st.reduce_many(ids, workers=2, batch=2)
print(",".join(r.run_id for r in res))
"""


def test_two_processes_reduce_disjoint_runs_into_one_store(db_url, camp):
    st = _fitted(db_url, camp)
    ids = st.run_ids()
    halves = [ids[0::2], ids[1::2]]
    env = {**os.environ, "PYTHONPATH": str(Path("tests").resolve())}
    procs = [subprocess.Popen([sys.executable, "-c", SCRIPT, db_url, f"proc-{i}", ",".join(h)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i, h in enumerate(halves)]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (o, e), h in zip(procs, outs, halves):
        assert p.returncode == 0, e
        assert o.strip().split(",") == h
    runs = {r["run_id"]: r["reductions"] for r in st.list_runs()}
    assert runs == {rid: 1 for rid in ids}
    # what the two processes stored is what one process computes
    import sqlalchemy as sa

    from stingcal.store.db import session_scope
    from stingcal.store.schema import ReductionRow, RunRow

    with session_scope(st.engine) as s:
        stored = dict(s.execute(sa.select(RunRow.run_id, ReductionRow.results).join(RunRow)).all())
    mine = {o.run_id: o.results for o in st.reduce_many(ids, workers=1)}
    for rid in ids:
        assert stored[rid]["D_ftlbs_per_rad"] == mine[rid]["D_ftlbs_per_rad"]
    st.engine.dispose()


def test_import_in_workers_finds_the_same_problems_as_check(camp, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(camp, bad)
    rec = sorted((bad / "runs").glob("*.csv"))[3]
    lines = rec.read_text().splitlines()
    lines[5] = lines[5].split(",")[0] + ",abc" + "," * (lines[5].count(","))
    rec.write_text("\n".join(lines[:6] + lines[7:]) + "\n")
    (bad / "runs" / "R-9999.json").write_text("{}")
    expect = check_campaign(bad)
    for workers in (1, 2):
        st = Store(tmp_path / f"s{workers}.sqlite")
        st.upgrade()
        with pytest.raises(InputDataError) as err:
            st.import_campaign(bad, workers=workers)
        assert sorted(map(str, err.value.problems)) == sorted(map(str, expect)) and expect
        st.engine.dispose()


def test_process_writes_the_campaign_report_and_audits_as_asked(tmp_path, camp):
    st = Store(tmp_path / "s.sqlite")
    st.upgrade()
    res = process_campaign(st, camp, tmp_path / "rep", workers=2, audits="none")
    assert [Path(p).name for p in res["reports"]] == ["campaign.html"]
    assert all("version_warnings" not in r for r in res["runs"])  # the JSON keys stay as they were
    n_flagged = sum(flagged(r) for r in res["runs"])
    res = process_campaign(st, camp, tmp_path / "rep2", workers=1, audits="flagged")
    assert len(res["reports"]) == 1 + n_flagged
    res = process_campaign(st, camp, tmp_path / "rep3", workers=2, audits="all")
    audits = sorted((tmp_path / "rep3").glob("audit_*.html"))
    assert len(audits) == len(res["runs"])
    # the versions' plots are made once, in the shared folder, and every audit links them
    cal = res["calibration"]["version"]
    pngs = sorted((tmp_path / "rep3" / "assets" / cal).glob("*.png"))
    assert pngs
    for a in audits:
        text = a.read_text()
        assert f'src="assets/{cal}/{pngs[0].name}"' in text and "<svg" in text
        assert len(text) < 45_000  # no embedded images
    st.engine.dispose()


def test_a_warning_every_run_carries_is_stated_once_in_the_campaign_report(tmp_path):
    """The sample's first pass: its tare fails the one-I_y test, so every run carries that warning."""
    st = Store(tmp_path / "s.sqlite")
    st.upgrade()
    res = process_campaign(st, "sample_loads/paper_rig", tmp_path / "rep", workers=2, audits="flagged")
    shared = {w for r in res["runs"] for w in r["warnings"]}
    assert any("one I_y" in w for w in shared)
    assert len(res["reports"]) == 1  # a version's warning flags no run's audit
    page = (tmp_path / "rep" / "campaign.html").read_text()
    assert all(page.count(html.escape(w)) == 1 for w in shared)  # stated once, not on every row
    assert f"({len(res['runs'])} runs)" in page
    st.engine.dispose()


def test_flagged_means_a_warning_of_the_runs_own():
    base = {"warnings": ["TARE-0001: not one I_y"], "version_warnings": ["TARE-0001: not one I_y"]}
    assert not flagged(base)
    assert flagged({**base, "warnings": base["warnings"] + ["the record is short"]})


def test_the_bench_fit_made_during_the_import_is_the_store_path_fit(db_url, camp):
    """process fits the bench inside the import's transaction (a savepoint) while the records are read: the
    version it makes has the content a plain fit_bench of the stored sessions gives (the second finds and
    reuses it), and the numbers of both fits are equal; on SQLite and PostgreSQL."""
    st = Store(db_url)
    st.upgrade()
    imp = st.import_campaign(camp, workers=2, fit_bench=True)
    assert imp.calibration is not None
    label, cs = imp.calibration
    again, cs2 = st.fit_bench("VKF-1B", reuse=True)
    assert again == label
    assert cs.names == cs2.names and (cs.values == cs2.values).all() and (cs.cov == cs2.cov).all()
    assert [v["version"] for v in st.list_versions()] == [label]
    st.engine.dispose()


def test_a_bench_fit_that_fails_during_the_import_leaves_the_import_stored(db_url, camp, monkeypatch):
    """A failing fit is rolled back to its savepoint: the campaign is imported, no version is made, and
    fit_bench afterwards raises the error itself."""
    import stingcal.calibration as calibration
    from stingcal.errors import FitError

    def broken(*_a, **_k):
        raise FitError("bench fit failed on purpose")

    monkeypatch.setattr(calibration, "calibrate", broken)
    st = Store(db_url)
    st.upgrade()
    imp = st.import_campaign(camp, workers=1, fit_bench=True)
    assert imp.calibration is None and imp.runs_added
    assert st.list_versions() == [] and len(st.run_ids()) == len(imp.runs_added)
    with pytest.raises(FitError, match="on purpose"):
        st.fit_bench("VKF-1B")
    st.engine.dispose()


def test_audits_written_by_workers_are_the_pages_one_process_writes(tmp_path, camp, monkeypatch):
    """With many audits and two workers the pages after each version pair's first are written in worker
    processes (forced here for a small campaign): the same files, byte for byte, as one process writes."""
    import stingcal.workflow as workflow

    calls = []
    real = workflow.run_audits

    def spy(tasks, *a, **k):
        calls.append(len(tasks))
        return real(tasks, *a, **k)

    monkeypatch.setattr(workflow, "run_audits", spy)
    monkeypatch.setattr("stingcal.workflow._MIN_POOL_AUDITS", 1)
    pages = {}
    for workers in (1, 2):
        st = Store(tmp_path / f"s{workers}.sqlite")
        st.upgrade()
        res = process_campaign(st, camp, tmp_path / f"rep{workers}", workers=workers, audits="all")
        pages[workers] = {Path(p).name: Path(p).read_bytes() for p in res["reports"][1:]}
        st.engine.dispose()
    assert calls and calls[0] == len(pages[2]) - 1  # all but the first page came from the workers
    assert pages[1].keys() == pages[2].keys() and len(pages[1]) > 4
    stamp = re.compile(rb"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d+\+00:00")  # when each store wrote its rows
    for name in pages[1]:
        assert stamp.sub(b"T", pages[1][name]) == stamp.sub(b"T", pages[2][name]), name
