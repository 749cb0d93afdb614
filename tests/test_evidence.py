"""Nothing lost, nothing let in: the store keeps the records, ids are safe, bad inputs get messages, work resumes."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa

from stingcal.errors import InputDataError
from stingcal.formats import check_campaign, load_campaign, read_bench, read_run, run_files
from stingcal.hashing import record_hash, session_hash
from stingcal.paths import output_path
from stingcal.store.repository import Store
from stingcal.workflow import process_campaign
from conftest import small_campaign
from test_store import dump

CLI = [sys.executable, "-m", "stingcal_cli.main"]


@pytest.fixture(scope="module")
def camp(tmp_path_factory):
    return small_campaign(tmp_path_factory.mktemp("ev") / "camp", seed=61)


def _cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + list(args), capture_output=True, text=True, cwd=cwd, timeout=600)


# ----------------------------------------------------------------- the store holds the evidence
def test_a_moved_campaign_folder_changes_nothing_the_store_can_do(db_url, camp, tmp_path):
    folder = tmp_path / "camp"
    shutil.copytree(camp, folder)
    st = Store(db_url)
    st.upgrade()
    res = process_campaign(st, folder, tmp_path / "rep", workers=2, audits="none")
    before = {r["run_id"]: r["D_ftlbs_per_rad"] for r in res["runs"]}
    hashes = {p.stem: record_hash(read_run(p)) for p in run_files(folder)}
    sessions = {p.stem: session_hash(read_bench(p)) for p in sorted((folder / "bench").glob("*.csv"))}
    shutil.move(folder, tmp_path / "moved")  # the engineer's disk is cleaned
    from stingcal.workflow import write_audit

    assert write_audit(st, "R-0008", tmp_path / "a.html").stat().st_size > 0
    red, _ = st.reduce("R-0008")
    assert red.to_dict()["D_ftlbs_per_rad"] == before["R-0008"]
    again = st.reduce_many(st.run_ids(), workers=2, force=True)
    assert {o.run_id: o.results["D_ftlbs_per_rad"] for o in again} == before
    camp_back = st.stored_campaign("VKF-1B")
    assert {r.header.run_id: record_hash(r) for r in camp_back.runs} == hashes
    from stingcal.discrepancy import diagnose_campaign

    base = ("sting_motion", "load_dependent_stiffness")
    from_store = diagnose_campaign(camp_back, base, 0.01).to_dict()
    from_files = diagnose_campaign(load_campaign(tmp_path / "moved"), base, 0.01).to_dict()
    assert from_store == from_files  # the store's campaign is the campaign: the same diagnosis, number for number
    assert {s.header.session_id: session_hash(s) for s in camp_back.bench} == sessions
    written = st.export(tmp_path / "exp")
    out = tmp_path / "exp" / "VKF-1B"
    assert check_campaign(out) == []
    assert {p.stem: record_hash(read_run(p)) for p in run_files(out)} == hashes  # same columns and values
    assert {p.stem: session_hash(read_bench(p)) for p in sorted((out / "bench").glob("*.csv"))} == sessions
    assert len(written) == len(hashes) + len(sessions)
    assert st.verify() == []
    st.engine.dispose()


def _processed(db: Path, camp: Path) -> Store:
    """A SQLite store holding the campaign, fitted, approved and reduced."""
    st = Store(db)
    st.upgrade()
    process_campaign(st, camp, None, workers=1)
    return st


def test_verify_names_a_damaged_record_and_exits_1(tmp_path, camp):
    from test_store import _damage_stored_record

    db = tmp_path / "s.sqlite"
    st = _processed(db, camp)
    assert st.verify() == []
    _damage_stored_record(st.engine, "R-0003", "change")
    p = _cli("verify", "--db", str(db))
    assert p.returncode == 1
    assert "run R-0003" in p.stdout and "do not match the record's hash" in p.stdout
    st.engine.dispose()


def test_verify_finds_a_version_changed_behind_the_triggers(tmp_path, camp):
    db = tmp_path / "s.sqlite"
    st = _processed(db, camp)
    with st.engine.begin() as c:
        for table in ("calibration_versions", "tare_versions"):
            c.execute(sa.text(f"DROP TRIGGER IF EXISTS immutable_update_{table}"))
        c.execute(sa.text("UPDATE tare_versions SET \"values\" = :v WHERE id = 1"),
                  {"v": json.dumps({**json.loads(c.execute(sa.text("SELECT \"values\" FROM tare_versions WHERE id = 1"))
                                                 .scalar()), "I_y_slugft2": {"value": 0.3, "stderr": 1e-4}})})
    probs = st.verify()
    assert any(p.startswith("TARE-0001: its stored values differ") and "I_y_slugft2" in p for p in probs), probs
    st.engine.dispose()


def test_backup_restores_to_the_same_store(tmp_path, camp):
    db = tmp_path / "s.sqlite"
    st = _processed(db, camp)
    p = _cli("db", "backup", str(tmp_path / "b.sqlite"), "--db", str(db))
    assert p.returncode == 0, p.stderr
    assert _cli("db", "backup", str(tmp_path / "b.sqlite"), "--db", str(db)).returncode == 1  # never overwritten
    restored = Store(tmp_path / "b.sqlite")
    assert dump(restored.engine) == dump(st.engine)
    assert restored.verify() == []
    red, _ = restored.reduce("R-0008")  # the restored store works on its own
    assert red.to_dict()["D_ftlbs_per_rad"] == st.reduce("R-0008")[0].to_dict()["D_ftlbs_per_rad"]
    st.engine.dispose()
    restored.engine.dispose()


def test_store_size_and_compression_are_reported_per_record(tmp_path, camp):
    st = Store(tmp_path / "s.sqlite")
    st.upgrade()
    st.import_campaign(camp)
    with st.engine.connect() as c:
        raw, stored, n = c.execute(sa.text("SELECT sum(raw_bytes), sum(stored_bytes), count(*) FROM records")).first()
        layouts = [json.loads(x) if isinstance(x, str) else x for x in c.execute(sa.text("SELECT layout FROM records")).scalars()]
    assert n == len(run_files(camp))
    assert raw == sum(8 * len(read_run(p).t_s) * (1 + len(read_run(p).channels)) for p in run_files(camp))
    assert stored < raw  # compressed
    assert all(col["dtype"] in ("<f4", "<f8") for lay in layouts for col in lay)
    st.engine.dispose()


# ----------------------------------------------------------------- safe ids and output paths
def test_a_traversal_id_is_refused_by_check_and_import_and_nothing_is_written_outside(tmp_path, camp):
    bad = tmp_path / "bad"
    shutil.copytree(camp, bad)
    h = json.loads((bad / "runs" / "R-0008.json").read_text())
    h["run_id"] = "../../../tmp/adv/pwned"
    (bad / "runs" / "R-0008.json").write_text(json.dumps(h))
    probs = check_campaign(bad)
    assert any(p.where == "field run_id" and "not a safe id" in p.what for p in probs)
    db = tmp_path / "s.sqlite"
    st = Store(db)
    st.upgrade()
    empty = dump(st.engine)
    with pytest.raises(InputDataError, match="not a safe id"):
        st.import_campaign(bad)
    assert dump(st.engine) == empty
    p = _cli("process", str(bad), "--db", str(db), "--reports", str(tmp_path / "rep"), cwd=tmp_path)
    assert p.returncode == 1 and "not a safe id" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "rep").exists() and not Path("/tmp/adv/pwned").exists()
    for name in ("../x.html", "a/b", "..", "", "x\x00y"):
        with pytest.raises(InputDataError, match="outside"):
            output_path(tmp_path, name)
    assert output_path(tmp_path, "audit_R-0008.html") == tmp_path / "audit_R-0008.html"
    st.engine.dispose()


@pytest.mark.parametrize("value", [".hidden", "a" * 65, "a b", "R/1", "é", ""])
def test_unsafe_ids_are_format_errors_naming_the_field(tmp_path, camp, value):
    bad = tmp_path / "bad"
    shutil.copytree(camp, bad)
    h = json.loads((bad / "rig.json").read_text())
    h["rig_id"] = value
    (bad / "rig.json").write_text(json.dumps(h))
    assert any(p.file.endswith("rig.json") and p.where == "field rig_id" and "not a safe id" in p.what
               for p in check_campaign(bad))


# ----------------------------------------------------------------- bad records: a message, the others reduced
def _rewrite(path: Path, fn) -> None:
    rec = read_run(path)
    cols = {"t_s": rec.t_s, **rec.channels}
    cols = fn(cols)
    lines = [",".join(cols)] + [",".join(repr(float(c[i])) for c in cols.values()) for i in range(len(cols["t_s"]))]
    path.write_text("\n".join(lines) + "\n")


def test_records_that_read_but_cannot_be_reduced_fail_alone_with_their_reason(tmp_path, camp):
    bad = tmp_path / "bad"
    shutil.copytree(camp, bad)
    runs = bad / "runs"

    def flat(c):
        c["beam_V"] = np.full_like(c["beam_V"], 1.25)
        return c

    def short(c):
        return {k: v[:3] for k, v in c.items()}

    def huge(c):
        c["flexure_V"] = c["flexure_V"].copy()
        c["flexure_V"][50] = 1e308
        return c

    def clipped(c):
        y = c["flexure_V"].copy()
        top = np.quantile(y, 0.9)
        c["flexure_V"] = np.minimum(y, top)
        return c

    for rid, fn in (("R-0008", flat), ("R-0009", short), ("R-0010", huge), ("R-0002", clipped)):
        _rewrite(runs / f"{rid}.csv", fn)
    probs = check_campaign(bad)
    kinds = {Path(p.file).stem: p for p in probs}
    assert all(p.kind == "signal" for p in probs) and set(kinds) == {"R-0008", "R-0009", "R-0010", "R-0002"}
    assert "flat" in kinds["R-0008"].what and "'beam_V'" in kinds["R-0008"].where
    assert "too short" in kinds["R-0009"].what
    assert "absurd sample 1e+308" in kinds["R-0010"].what and "row 51" in kinds["R-0010"].where
    assert "clipped" in kinds["R-0002"].what
    db = tmp_path / "s.sqlite"
    p = _cli("process", str(bad), "--db", str(db), "--reports", str(tmp_path / "rep"), "--json", "--workers", "2")
    assert p.returncode == 1, p.stderr
    assert "Traceback" not in p.stderr
    out = json.loads(p.stdout)
    failed = {f["run_id"]: f["reason"] for f in out["failures"]}
    assert set(failed) == {"R-0008", "R-0009", "R-0010", "R-0002"}
    assert "flat" in failed["R-0008"] and "too short" in failed["R-0009"]
    assert {r["run_id"] for r in out["runs"]} == {p.stem for p in run_files(bad)} - set(failed)
    assert "4 run(s) could not be reduced" in p.stderr
    page = (tmp_path / "rep" / "campaign.html").read_text()
    assert "4 run(s) could not be reduced" in page and "R-0009: " in page
    with Store(db).engine.connect() as c:
        assert c.execute(sa.text("SELECT count(*) FROM reduction_failures")).scalar() == 4
    p = _cli("reduce", "--all", "--db", str(db))  # reduce --all: the same failures, the others skipped, exit 1
    assert p.returncode == 1 and "FAILED R-0009" in p.stderr and "already reduced" in p.stderr


@pytest.mark.parametrize("content", [bytes(range(256)) * 20, "t_s,flexure_V\n0,1\n".encode("utf-16"),
                                     b"t_s,flexure_V,beam_V\n0,1,2\n\x00\x00\x00"],
                         ids=["every-byte", "utf-16", "trailing-nuls"])
def test_undecodable_records_are_messages_and_the_store_is_unchanged(tmp_path, camp, content):
    bad = tmp_path / "bad"
    shutil.copytree(camp, bad)
    (bad / "runs" / "R-0008.csv").write_bytes(content)
    probs = check_campaign(bad)
    assert probs and all("R-0008.csv" in p.file for p in probs)
    db = tmp_path / "s.sqlite"
    st = Store(db)
    st.upgrade()
    empty = dump(st.engine)
    for cmd in (["check", str(bad)], ["process", str(bad), "--db", str(db), "--reports", str(tmp_path / "r")]):
        p = _cli(*cmd)
        assert p.returncode == 1 and "Traceback" not in p.stderr + p.stdout
        assert "R-0008.csv" in p.stderr + p.stdout
    assert dump(st.engine) == empty
    st.engine.dispose()


def test_an_unforeseen_error_is_one_line_and_debug_shows_the_traceback(tmp_path):
    p = _cli("reduce", "--all", "--db", "postgresql+psycopg://nobody:x@127.0.0.1:1/none")
    assert p.returncode in (1, 2) and "Traceback" not in p.stderr and p.stderr.strip()
    p = _cli("--debug", "reduce", "--all", "--db", "postgresql+psycopg://nobody:x@127.0.0.1:1/none")
    assert "Traceback" in p.stderr


# ----------------------------------------------------------------- resume
def test_reduce_all_resumes_and_force_reduces_again(tmp_path, camp):
    db = tmp_path / "s.sqlite"
    st = _processed(db, camp)
    n = len(st.run_ids())
    counts = lambda: {r["run_id"]: r["reductions"] for r in st.list_runs()}  # noqa: E731
    assert set(counts().values()) == {1}
    p = _cli("reduce", "--all", "--db", str(db), "--json")
    assert p.returncode == 0 and {r["status"] for r in json.loads(p.stdout)} == {"skipped"}
    assert set(counts().values()) == {1}
    process_campaign(st, camp, None, workers=2)  # process again: versions reused, nothing reduced twice
    assert set(counts().values()) == {1} and len(st.list_versions()) == 2
    p = _cli("reduce", "--all", "--db", str(db), "--force", "--json")
    assert p.returncode == 0 and len(json.loads(p.stdout)) == n and set(counts().values()) == {2}
    st.engine.dispose()


KILL_REDUCE = """
import sys, time
from stingcal.store.repository import Store
st = Store(sys.argv[1])
def slow(rid):
    print("reduced", rid, flush=True)
    time.sleep(0.3)
st.reduce_many(st.run_ids(), workers=2, progress=slow, batch=2, force=False, keep_going=True)
print("finished", flush=True)
"""


def _kill_after(cmd: list[str], lines: int) -> None:
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(Path("tests").resolve())})
    for _ in range(lines):
        assert p.stdout.readline()
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    assert p.returncode == -signal.SIGKILL
    time.sleep(0.5)


def test_killed_reduce_all_resumes_with_no_duplicate(db_url, camp):
    st = Store(db_url)
    st.upgrade()
    st.import_campaign(camp)
    cal, _ = st.fit_bench("VKF-1B")
    tare, _ = st.fit_tare("VKF-1B", cal)
    st.approve(cal)
    st.approve(tare)
    _kill_after([sys.executable, "-c", KILL_REDUCE, db_url], 5)
    done = {r["run_id"]: r["reductions"] for r in st.list_runs()}
    assert set(done.values()) <= {0, 1} and 0 < sum(done.values()) < len(done)  # whole batches, part of the runs
    res = st.reduce_many(st.run_ids(), workers=2, force=False)
    assert {o.status for o in res if done[o.run_id]} == {"skipped"}
    assert {r["run_id"]: r["reductions"] for r in st.list_runs()} == {rid: 1 for rid in done}
    st.engine.dispose()


KILL_AMEND = """
import sys
from stingcal.store.repository import Store
from stingcal.workflow import process_campaign
st = Store(sys.argv[1])
process_campaign(st, sys.argv[2], None, amend=True, workers=1, progress=lambda label: print(label, flush=True))
print("finished", flush=True)
"""


def test_killed_process_amend_resumes_with_no_duplicate(db_url, tmp_path, shared_diagnoses):
    folder = small_campaign(tmp_path / "am", seed=71, rig_id="RIG-M", prefix="M")
    st = Store(db_url)
    st.upgrade()
    p = subprocess.Popen([sys.executable, "-c", KILL_AMEND, db_url, str(folder)], stdout=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONPATH": str(Path("tests").resolve())})
    while True:  # kill it inside the first diagnosis, after the first pass was stored
        line = p.stdout.readline()
        assert line, "the process ended before its diagnosis"
        if line.startswith("diagnosing"):
            break
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    time.sleep(0.5)
    res = process_campaign(st, folder, None, amend=True, workers=2)
    assert res["failures"] == []
    with st.engine.connect() as c:
        for table in ("calibration_versions", "tare_versions"):
            dup = c.execute(sa.text(f"SELECT content_hash, count(*) FROM {table} GROUP BY content_hash "
                                    "HAVING count(*) > 1")).all()
            assert dup == [], table
        dup = c.execute(sa.text("SELECT run_pk, calibration_pk, tare_pk, count(*) FROM reductions "
                                "GROUP BY run_pk, calibration_pk, tare_pk HAVING count(*) > 1")).all()
        assert dup == []
    st.engine.dispose()
