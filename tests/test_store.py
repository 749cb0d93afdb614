"""The versioned store on SQLite and PostgreSQL: migrations, immutability, provenance, lookup, reliability."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import sqlalchemy as sa

from stingcal.errors import ImmutableRecordError, InputDataError, RecordNotFound, StingcalError
from stingcal.store.db import current_revision, downgrade, head_revision, make_engine, session_scope, upgrade
from stingcal.store.repository import Store
from stingcal.store.schema import CalibrationVersion
from stingcal.workflow import process_campaign
from conftest import SAMPLE_SPEC, small_campaign

TRUTH = SAMPLE_SPEC["truth"]


def dump(engine) -> dict:
    """Every row of every table, for exact before/after comparisons."""
    out = {}
    insp = sa.inspect(engine)
    with engine.connect() as c:
        for t in sorted(insp.get_table_names()):
            out[t] = sorted(map(str, c.execute(sa.text(f"SELECT * FROM {t}")).all()))
    return out


@pytest.fixture
def store(db_url):
    st = Store(db_url, actor="tester")
    st.upgrade()
    yield st
    st.engine.dispose()


@pytest.fixture(scope="module")
def camp(tmp_path_factory):
    return small_campaign(tmp_path_factory.mktemp("c") / "camp", seed=11)


# ----------------------------------------------------------------- migrations
def test_upgrade_from_empty_and_round_trip(db_url):
    e = make_engine(db_url)
    assert current_revision(e) is None
    upgrade(e)
    assert current_revision(e) == head_revision() == "0006"
    tables = set(sa.inspect(e).get_table_names())
    assert {"rigs", "runs", "calibration_versions", "tare_versions", "reductions", "audit_log", "records", "reduction_failures"} <= tables
    downgrade(e, "base")
    assert current_revision(e) is None
    assert set(sa.inspect(e).get_table_names()) <= {"alembic_version"}
    upgrade(e)
    assert current_revision(e) == "0006"
    e.dispose()


def test_the_migrated_schema_is_the_models_schema(db_url):
    """Alembic's comparison of a store upgraded to head with the tables the library declares finds
    nothing to change: the migrations and the models describe one schema (columns, types, nullability,
    keys, indexes)."""
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from stingcal.store.schema import Base

    e = make_engine(db_url)
    upgrade(e)
    with e.connect() as c:
        diffs = compare_metadata(MigrationContext.configure(c), Base.metadata)
    e.dispose()
    assert diffs == []


def test_migration_carries_data(db_url):
    """0002 adds runs.duration_s and fills it for runs stored under 0001."""
    e = make_engine(db_url)
    upgrade(e, "0001")
    with e.begin() as c:
        c.execute(sa.text("INSERT INTO rigs (id, rig_id, plane, description, model, sting_gage_instrumented, "
                          "content_hash, imported_at) VALUES (1, 'R', 'pitch', '', '{}', true, 'h', :t)"),
                  {"t": "2026-12-01 00:00:00"})
        c.execute(sa.text("INSERT INTO runs (id, run_id, rig_pk, technique, condition, recorded_at, header, n_samples, "
                          "record_hash, source_path, imported_at) VALUES (1, 'R-1', 1, 'free', 'vacuum', :t, :h, 4001, "
                          "'x', '/nowhere', :t)"), {"t": "2026-12-01 00:00:00", "h": json.dumps({"sample_rate_hz": 2000.0})})
    upgrade(e)
    with e.connect() as c:
        assert c.execute(sa.text("SELECT duration_s FROM runs WHERE run_id = 'R-1'")).scalar() == pytest.approx(2.0)
    # and the re-protected table is immutable again
    with pytest.raises(sa.exc.DBAPIError, match="immutable"):
        with e.begin() as c:
            c.execute(sa.text("UPDATE runs SET duration_s = 1.0"))
    e.dispose()


def test_old_schema_is_refused_until_upgraded(db_url, camp):
    e = make_engine(db_url)
    upgrade(e, "0001")
    st = Store(db_url, engine=e)
    with pytest.raises(StingcalError, match="revision 0001.*stingcal db upgrade"):
        st.import_campaign(camp)
    st.upgrade()
    assert st.import_campaign(camp).runs_added
    e.dispose()


def test_head_revision_constant_is_alembics_head():
    """The store checks its schema against HEAD_REVISION without loading Alembic: it must be the scripts' head."""
    from stingcal.store.db import HEAD_REVISION

    assert HEAD_REVISION == head_revision()


def test_schema_is_checked_once_per_engine_but_again_after_a_downgrade(db_url, camp):
    e = make_engine(db_url)
    st = Store(db_url, engine=e)
    st.upgrade()
    st.import_campaign(camp)
    downgrade(e, "0001")  # a migration through the store's own module clears the process's mark
    with pytest.raises(StingcalError, match="revision 0001"):
        st.run_ids()
    e.dispose()


# ----------------------------------------------------------------- provenance and immutability
def test_import_twice_is_detected_and_not_duplicated(store, camp):
    first = store.import_campaign(camp)
    assert len(first.sessions_added) == 4 and len(first.runs_added) == 10
    before = dump(store.engine)
    second = store.import_campaign(camp)
    assert second.sessions_added == () and second.runs_added == ()
    assert len(second.sessions_skipped) == 4 and len(second.runs_skipped) == 10
    assert dump(store.engine) == before


def _join_checkpoints() -> None:
    import threading

    for t in threading.enumerate():
        if t.name == "stingcal-wal-checkpoint":
            t.join(60)


def test_sqlite_import_leaves_the_log_copy_to_a_thread(tmp_path, camp, monkeypatch):
    """The import's commit does not copy SQLite's write-ahead log into the file (0.33 s of a 1,010-run
    import); a thread does, after it; the connections check-point automatically again afterwards."""
    import stingcal.store.importing as importing
    from stingcal.store.db import defer_checkpoint

    st = Store(tmp_path / "s.sqlite")
    st.upgrade()
    with session_scope(st.engine) as s:
        defer_checkpoint(s)
        assert s.connection().exec_driver_sql("PRAGMA wal_autocheckpoint").scalar() == 0
    conns = [st.engine.raw_connection() for _ in range(3)]  # the deferred one among them, back from the pool
    assert {c.driver_connection.execute("PRAGMA wal_autocheckpoint").fetchone()[0] for c in conns} == {1000}
    for c in conns:
        c.close()
    _join_checkpoints()
    empty = (tmp_path / "s.sqlite").stat().st_size  # the schema alone
    made = []
    monkeypatch.setattr(importing, "checkpoint_in_background", made.append)  # no copy: the data stay in the log
    rep = st.import_campaign(camp)
    assert made == [st.engine] and len(rep.runs_added) == 10
    with st.engine.connect() as c:
        stored = c.exec_driver_sql("SELECT sum(stored_bytes) FROM records").scalar()
    assert stored > 100_000 and (tmp_path / "s.sqlite").stat().st_size - empty < stored  # not in the file yet
    monkeypatch.undo()
    importing.checkpoint_in_background(st.engine)
    _join_checkpoints()
    assert (tmp_path / "s.sqlite").stat().st_size - empty > stored  # the thread copied the records in
    assert Store(tmp_path / "s.sqlite").list_runs()[0]["run_id"]  # and a new connection reads them
    st.engine.dispose()


def _retag_session(stem, new_id, scale):
    """A copy of bench session ``stem`` (path without suffix) under ``new_id``, its readings scaled."""
    import pandas as pd

    head = json.loads(stem.with_suffix(".json").read_text())
    head["session_id"] = new_id
    stem.with_name(new_id + ".json").write_text(json.dumps(head))
    df = pd.read_csv(stem.with_suffix(".csv"))
    volts = [c for c in df.columns if c.endswith("_V")]
    df[volts] = df[volts] * scale
    df.to_csv(stem.with_name(new_id + ".csv"), index=False)


def test_failed_import_leaves_database_exactly_as_it_was(store, camp, tmp_path):
    store.import_campaign(camp)
    before = dump(store.engine)
    bad = tmp_path / "bad"
    small_campaign(bad, seed=12, rig_id="VKF-2", prefix="X")
    lines = (bad / "runs/XR-0005.csv").read_text().splitlines()
    lines[400] = lines[400].replace(lines[400].split(",")[1], "oops", 1)  # a bad value in the middle
    (bad / "runs/XR-0005.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputDataError, match=r"XR-0005.csv \(line 401, column 'flexure_V'\): 'oops'"):
        store.import_campaign(bad)
    assert dump(store.engine) == before
    # a conflict found while writing (a run id of this rig and test entry already stored with another record)
    # rolls back the rest too: the new session of the same campaign is not kept
    other = tmp_path / "other"
    shutil.copytree(camp, other)
    lines = (other / "runs/R-0001.csv").read_text().splitlines()
    cells = lines[400].split(",")
    cells[1] = repr(float(cells[1]) + 1e-3)                                   # header says R-0001, data differ
    lines[400] = ",".join(cells)
    (other / "runs/R-0001.csv").write_text("\n".join(lines) + "\n")
    _retag_session(other / "bench/B-0001", "B-0099", scale=1.001)
    with pytest.raises(InputDataError, match="run 'R-0001' of rig 'VKF-1B', no test entry .* is already stored "
                                             "with another record"):
        store.import_campaign(other)
    assert dump(store.engine) == before


def test_versions_cannot_be_changed_through_the_library_or_raw_sql(store, camp):
    store.import_campaign(camp)
    label, _ = store.fit_bench("VKF-1B")
    with pytest.raises(ImmutableRecordError, match="cannot change calibration_versions row CAL-0001"):
        with session_scope(store.engine) as s:
            v = s.get(CalibrationVersion, 1)
            v.effective_from = v.effective_from.replace(year=2020)
    with pytest.raises(ImmutableRecordError, match="cannot delete"):
        with session_scope(store.engine) as s:
            s.delete(s.get(CalibrationVersion, 1))
    for sql in ["UPDATE calibration_versions SET created_by = 'mallory'", "DELETE FROM calibration_versions",
                "DELETE FROM audit_log", "UPDATE runs SET source_path = '/elsewhere'",
                "DELETE FROM version_states"]:
        with pytest.raises(sa.exc.DBAPIError, match="immutable"):
            with store.engine.begin() as c:
                c.execute(sa.text(sql))
    assert store.list_versions()[0]["created_by"] == "tester"


def test_hashes_identify_inputs_and_constants(store, camp):
    store.import_campaign(camp)
    a, _ = store.fit_bench("VKF-1B")
    b, _ = store.fit_bench("VKF-1B")
    va, vb = store.list_versions()
    assert (va["version"], vb["version"]) == (a, b) == ("CAL-0001", "CAL-0002")
    assert va["sha256"] == vb["sha256"]  # the same data fit to the same constants
    assert vb["supersedes"] == "CAL-0001"
    run = store.show_run("R-0001")
    assert len(run["record_sha256"]) == 64


def test_the_catalog_lists_and_compares_without_the_orm(store, camp, db_url):
    """list versions/runs, show run and diff answer from the Core tables: states follow the approve/retire
    events, labels and links are right, and (in a fresh process) the ORM is never loaded for them."""
    from stingcal.store.catalog import Catalog

    store.import_campaign(camp)
    cal1, tare1 = _fit_and_approve(store)
    store.reduce("R-0008")
    store.reduce("R-0008")
    cal2, _ = store.fit_bench("VKF-1B")
    store.retire(cal1)
    cat = Catalog(engine=store.engine)
    states = {v["version"]: (v["state"], v["supersedes"], v.get("calibration")) for v in cat.list_versions()}
    assert states == {cal1: ("retired", None, None), cal2: ("draft", cal1, None), tare1: ("approved", None, cal1)}
    runs = {r["run_id"]: r["reductions"] for r in cat.list_runs()}
    assert len(runs) == 10 and runs["R-0008"] == 2 and sum(runs.values()) == 2
    shown = cat.show_run("R-0008")  # its versions were retired/replaced by a draft since its reductions
    assert shown["latest_reduction"]["calibration"] == cal1 and shown["lookup"]["calibration"] is None
    assert f"{cal1} not used: it is retired" in shown["lookup"]["explanation"][0]
    d = cat.diff(cal1, cal2)  # the same sessions fitted twice: nothing moved
    assert d["constants"] and all(r["change"] == 0.0 and r["sigmas"] == 0.0 for r in d["constants"])
    with pytest.raises(InputDataError, match="compare two calibrations or two tares"):
        cat.diff(cal1, tare1)
    with pytest.raises(RecordNotFound, match="no version CAL-0009"):
        cat.diff(cal1, "CAL-0009")
    with pytest.raises(InputDataError, match="expected a version label"):
        cat.diff(cal1, "CALIBRATION")
    code = ("import sys; from stingcal.store.catalog import Catalog; c = Catalog(sys.argv[1]); "
            "c.list_versions(); c.list_runs(); c.diff(sys.argv[2], sys.argv[2]); c.show_run('R-0008'); "
            "print(sorted(m for m in sys.modules if m.startswith(('sqlalchemy.orm', 'stingcal.store.schema'))))")
    p = subprocess.run([sys.executable, "-c", code, db_url, cal1], capture_output=True, text=True)
    assert p.returncode == 0 and p.stdout.strip() == "[]", p.stderr


# ----------------------------------------------------------------- lookup
def _fit_and_approve(store, rig="VKF-1B"):
    cal, _ = store.fit_bench(rig)
    tare, _ = store.fit_tare(rig, cal)
    store.approve(cal)
    store.approve(tare)
    return cal, tare


def test_lookup_needs_approved_versions(store, camp):
    store.import_campaign(camp)
    cal, _ = store.fit_bench("VKF-1B")
    with pytest.raises(RecordNotFound, match="no approved calibration version in effect.*CAL-0001 not used: it is draft"):
        store.lookup("R-0008")
    store.approve(cal)
    with pytest.raises(StingcalError, match="CAL-0001 is approved: it cannot become approved"):
        store.approve(cal)
    store.retire(cal)
    with pytest.raises(StingcalError, match="CAL-0001 is retired: it cannot become approved"):
        store.approve(cal)


def test_newer_calibration_with_later_effective_time_is_not_used_for_older_runs(store, camp, tmp_path):
    store.import_campaign(camp)
    cal1, tare1 = _fit_and_approve(store)
    later = tmp_path / "later"
    small_campaign(later, seed=14, prefix="L", bench_day=10, keep_wind=False)  # a recalibration on 10 December
    shutil.rmtree(later / "runs")
    store.import_campaign(later)
    cal2, _ = store.fit_bench("VKF-1B", [f"LB-000{i}" for i in range(1, 5)])
    store.approve(cal2)
    red, lk = store.reduce("R-0008")
    assert (lk.calibration, lk.tare) == (cal1, tare1)
    assert any(f"{cal2} not used: effective from 2026-12-10" in line for line in lk.explanation)
    shown = store.show_run("R-0008")
    assert shown["latest_reduction"]["calibration"] == cal1
    assert any("after the run" in line for line in shown["lookup"]["explanation"])


def test_pinned_versions_and_retired_ones(store, camp):
    store.import_campaign(camp)
    cal1, tare1 = _fit_and_approve(store)
    cal2, tare2 = _fit_and_approve(store)
    assert store.lookup("R-0008").calibration == cal2  # same effective time: the newest
    lk = store.lookup("R-0008", calibration=cal1, tare=tare1)
    assert lk.pinned and (lk.calibration, lk.tare) == (cal1, tare1)
    store.retire(cal2, "bad weights")
    lk = store.lookup("R-0008")
    assert lk.calibration == cal1 and any(f"{cal2} not used: it is retired" in line for line in lk.explanation)
    with pytest.raises(StingcalError, match="fitted with CAL-0002, not CAL-0001"):
        store.reduce("R-0008", calibration=cal1, tare=tare2)


def test_audit_log_records_who_did_what(store, camp):
    store.import_campaign(camp)
    cal, tare = _fit_and_approve(store)
    store.reduce("R-0008")
    actions = [(e["action"], e["entity_id"]) for e in store.audit_log()]
    assert ("import", "R-0008") in actions and ("fit", cal) in actions and ("approve", tare) in actions
    assert ("reduce", "R-0008") in actions
    assert all(e["actor"] == "tester" for e in store.audit_log())


def _damage_stored_record(engine, run_id: str, how: str) -> None:
    """Bypass the immutability trigger (as an attacker or a failing disk would) and damage a stored record."""
    with engine.begin() as c:
        h = c.execute(sa.text("SELECT record_hash FROM runs WHERE run_id = :r"), {"r": run_id}).scalar()
        if engine.dialect.name == "sqlite":
            c.execute(sa.text("DROP TRIGGER IF EXISTS immutable_update_records"))
            c.execute(sa.text("DROP TRIGGER IF EXISTS immutable_delete_records"))
        else:
            c.execute(sa.text("DROP TRIGGER IF EXISTS immutable_records ON records"))
        if how == "delete":
            c.execute(sa.text("DELETE FROM records WHERE sha256 = :h"), {"h": h})
        else:
            from stingcal.store.blobs import pack_columns, unpack_columns

            data, layout = c.execute(sa.text("SELECT data, layout FROM records WHERE sha256 = :h"), {"h": h}).first()
            layout = layout if isinstance(layout, list) else json.loads(layout)
            cols = unpack_columns(bytes(data), layout)
            cols["flexure_V"][100] += 1e-6
            new, _ = pack_columns(cols)
            c.execute(sa.text("UPDATE records SET data = :d WHERE sha256 = :h"), {"d": new, "h": h})


def test_the_store_reduces_its_own_copy_and_refuses_a_damaged_one(store, camp, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(camp, copy)
    store.import_campaign(copy)
    _fit_and_approve(store)
    before, _ = store.reduce("R-0008")
    lines = (copy / "runs/R-0008.csv").read_text().splitlines()
    lines[10] = lines[10][:-1] + ("1" if lines[10][-1] != "1" else "2")
    (copy / "runs/R-0008.csv").write_text("\n".join(lines) + "\n")
    after, _ = store.reduce("R-0008")  # the file changed on disk: the store's own record is reduced
    assert after.to_dict() == before.to_dict()
    _damage_stored_record(store.engine, "R-0008", "change")
    with pytest.raises(InputDataError, match="stored samples do not match the record's hash"):
        store.reduce("R-0008")


def test_a_run_without_its_stored_record_is_read_from_its_file_and_checked(store, camp, tmp_path):
    """Runs imported before the store kept records (revision 0003) are read from their files, as then."""
    copy = tmp_path / "copy"
    shutil.copytree(camp, copy)
    store.import_campaign(copy)
    _fit_and_approve(store)
    _damage_stored_record(store.engine, "R-0008", "delete")
    store.reduce("R-0008")
    lines = (copy / "runs/R-0008.csv").read_text().splitlines()
    lines[10] = lines[10][:-1] + ("1" if lines[10][-1] != "1" else "2")
    (copy / "runs/R-0008.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputDataError, match="record changed since import"):
        store.reduce("R-0008")


# ----------------------------------------------------------------- the whole workflow
def test_process_recovers_the_truth(store, tmp_path):
    folder = small_campaign(tmp_path / "p", seed=21, duration=4.0)
    res = process_campaign(store, folder)
    c = res["calibration"]["constants"]
    truth = {"K_b_ftlb_per_V": TRUTH["K_b_ftlb_per_V"], "K_f_rad_per_V": TRUTH["K_f_rad_per_V"],
             "K_s_ftlb_per_V": TRUTH["K_s_ftlb_per_V"], "M_theta_f_ftlb_per_rad": TRUTH["flexure"]["M_theta_f_ftlb_per_rad"]}
    L, EI = TRUTH["sting"]["length_ft"], TRUTH["sting"]["EI_lbft2"]
    truth.update({"dz_dF_ft_per_lb": -L**3 / (3 * EI), "dz_dM_ft_per_ftlb": -L**2 / (2 * EI),
                  "dtheta_s_dF_rad_per_lb": L**2 / (2 * EI), "dtheta_s_dM_rad_per_ftlb": L / EI})
    for k, v in truth.items():
        assert abs(c[k]["value"] - v) < 3 * c[k]["stderr"], k
    wind = {r["run_id"]: r for r in res["runs"] if r["condition"] == "wind"}
    for spec_run in SAMPLE_SPEC["runs"]:
        if spec_run["condition"] != "wind" or spec_run["technique"] != "forced":
            continue
        r = wind[spec_run["run_id"]]
        assert r["Cmq_plus_Cmalphadot"]["value"] == pytest.approx(spec_run["aero"]["Cmq_plus_Cmalphadot"], rel=0.02)
        assert r["Cmalpha"]["value"] == pytest.approx(spec_run["aero"]["Cm_alpha"], rel=0.01)
        assert r["sting"]["source"] == "measured"
    assert all(r["Cmalpha"] is None for r in res["runs"] if r["condition"] != "wind")


# ----------------------------------------------------------------- reliability with real processes
SCRIPT = """
import sys, time
from stingcal.store.repository import Store
from stingcal.workflow import process_campaign
st = Store(sys.argv[1], actor=sys.argv[3])
print("start", flush=True)
process_campaign(st, sys.argv[2])
print("done", flush=True)
"""


def test_two_processes_import_and_reduce_at_once(db_url, tmp_path):
    st = Store(db_url)
    st.upgrade()
    a = small_campaign(tmp_path / "a", seed=31, rig_id="RIG-A", prefix="A")
    b = small_campaign(tmp_path / "b", seed=32, rig_id="RIG-B", prefix="B")
    env = {**os.environ, "PYTHONPATH": str(Path("tests").resolve())}
    procs = [subprocess.Popen([sys.executable, "-c", SCRIPT, db_url, str(c), f"proc-{c.name}"], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in (a, b)]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, e
    runs = st.list_runs()
    assert len(runs) == 20 and all(r["reductions"] == 1 for r in runs)  # no write was lost
    assert {v["rig_id"] for v in st.list_versions()} == {"RIG-A", "RIG-B"}
    if db_url.endswith(".sqlite"):
        with st.engine.connect() as c:
            assert c.execute(sa.text("PRAGMA integrity_check")).scalar() == "ok"
    st.engine.dispose()


KILL_SCRIPT = """
import sys, time
from stingcal.store.repository import Store
st = Store(sys.argv[1])
def slow(label):
    print("stored", label, flush=True)
    time.sleep(0.5)
st.import_campaign(sys.argv[2], progress=slow)
print("finished", flush=True)
"""


def test_process_killed_during_import_leaves_a_consistent_database(db_url, tmp_path):
    st = Store(db_url)
    st.upgrade()
    before = dump(st.engine)
    folder = small_campaign(tmp_path / "k", seed=41, rig_id="RIG-K", prefix="K")
    p = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, db_url, str(folder)], stdout=subprocess.PIPE, text=True)
    first = p.stdout.readline()
    assert first.startswith("stored")  # it is inside the import transaction
    time.sleep(0.3)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    assert p.returncode == -signal.SIGKILL
    if not db_url.endswith(".sqlite"):
        time.sleep(1.0)  # the server notices the dropped connection and rolls back
    assert dump(st.engine) == before  # nothing of the killed import is visible
    if db_url.endswith(".sqlite"):
        with st.engine.connect() as c:
            assert c.execute(sa.text("PRAGMA integrity_check")).scalar() == "ok"
    rep = st.import_campaign(folder)  # and the same import now goes through
    assert len(rep.runs_added) == 10
    st.engine.dispose()


def test_a_calibration_version_keeps_when_the_bench_measured_the_flexure_stiffness(store, camp):
    """A stiffness trend is counted from the flexure-stiffness session's mean read time: the stored version
    gives it back (the session's start plus its points' mean time), and so do the constants read from it."""
    from stingcal.formats import load_campaign

    store.import_campaign(camp)
    label, cs = store.fit_bench("VKF-1B")
    stiff = next(s for s in load_campaign(camp).bench if s.header.kind == "flexure_stiffness")
    expected = stiff.header.started_at.timestamp() + float(stiff.points["time_s"].mean())
    assert cs.t_stiffness_s == pytest.approx(expected, abs=1e-3)
    assert store.constants(label).t_stiffness_s == pytest.approx(expected, abs=1e-3)
