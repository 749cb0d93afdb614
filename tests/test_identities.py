"""Years of campaigns in one store (issue 22, part 7): sessions are identified per rig, runs per rig and
test entry, on SQLite and PostgreSQL.

Two rigs both have a ``B-0001`` and an ``R-0001``; two test entries of one rig both have an ``R-0001``.
Imported at once by three processes, all are stored; every command that takes a run id finds the right
run (checked against the record file's own hash, computed here from the file) or asks for ``--rig`` and
``--test``; a store made by the code of revision 0004 (``tests/data/store_0004.sqlite``, made by
``tests/data/make_store_0004.py`` with commit 097d6a6) migrates and reads as that code read it.
"""

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError
from typer.testing import CliRunner

from stingcal.errors import RecordNotFound, StingcalError
from stingcal.formats import read_run
from stingcal.hashing import record_hash
from stingcal.store.db import HEAD_REVISION, current_revision, downgrade, make_engine, upgrade
from stingcal.store.identity import AmbiguousRun, RunKey
from stingcal.store.repository import Store
from stingcal.workflow import process_campaign
from stingcal_cli.main import app
from conftest import small_campaign

runner = CliRunner()
DATA = Path(__file__).parent / "data"


#: rig A's policy (rig.json): it is part of the rig's stored content, and an export must carry it
POLICY = {"recalibrate_after_days": 180.0, "recalibrate_after_runs": 500, "check_tolerance_pct_fs": 0.3}


def _campaign(folder: Path, seed: int, rig_id: str, test_id: str = "", bench_from: Path | None = None,
              policy: dict | None = None) -> Path:
    """A short campaign (no wind runs) of ``rig_id`` in test entry ``test_id``; ``bench_from``: carry that
    campaign's bench sessions (the same files: the rig's sessions, stored once)."""
    small_campaign(folder, seed=seed, rig_id=rig_id, keep_wind=False, duration=1.0)
    rig = json.loads((folder / "rig.json").read_text())
    extra = {**({"test_id": test_id} if test_id else {}), **({"policy": policy} if policy else {})}
    (folder / "rig.json").write_text(json.dumps({**rig, **extra}, indent=1))
    if bench_from is not None:
        shutil.rmtree(folder / "bench")
        shutil.copytree(bench_from / "bench", folder / "bench")
    return folder


@pytest.fixture(scope="module")
def camps(tmp_path_factory):
    """Rig A in test entry TF-1, rig B (no test entry), rig A in test entry TF-2 with TF-1's sessions: each
    has R-0001 to R-0006; A and B both have B-0001 to B-0004."""
    root = tmp_path_factory.mktemp("ids")
    a1 = _campaign(root / "a1", 61, "RIG-A", "TF-1", policy=POLICY)
    b = _campaign(root / "b", 62, "RIG-B")
    a2 = _campaign(root / "a2", 63, "RIG-A", "TF-2", bench_from=a1, policy=POLICY)
    return {"a1": a1, "b": b, "a2": a2}


def _file_hash(folder: Path, run_id: str) -> str:
    """The record's hash from its file (the truth a stored run is checked against)."""
    return record_hash(read_run(folder / "runs" / f"{run_id}.csv"))


# ----------------------------------------------------------------- three imports at once
IMPORT_SCRIPT = """
import json, sys, time
from pathlib import Path
from stingcal.store.repository import Store
st = Store(sys.argv[1], actor=sys.argv[3])
print("ready", flush=True)
go = Path(sys.argv[4])
while not go.exists():
    time.sleep(0.01)
rep = st.import_campaign(sys.argv[2])
print(json.dumps({"rig": rep.rig_id, "test": rep.test_id, "runs": list(rep.runs_added),
                  "sessions": list(rep.sessions_added), "attempts": rep.attempts}), flush=True)
"""


def test_three_processes_import_campaigns_that_share_ids_at_once(db_url, camps, tmp_path):
    st = Store(db_url)
    st.upgrade()
    go = tmp_path / "go"
    env = {**os.environ, "PYTHONPATH": str(Path("tests").resolve())}
    procs = [subprocess.Popen([sys.executable, "-c", IMPORT_SCRIPT, db_url, str(c), f"proc-{name}", str(go)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name, c in camps.items()]
    for p in procs:
        assert p.stdout.readline().strip() == "ready"
    go.touch()  # all three start their imports together
    reports = []
    for p in procs:
        out, errs = p.communicate(timeout=300)
        assert p.returncode == 0, errs
        reports.append(json.loads(out.strip().splitlines()[-1]))
    ids = [f"R-000{i}" for i in range(1, 7)]
    assert [(r["rig"], r["test"], sorted(r["runs"])) for r in reports] == [
        ("RIG-A", "TF-1", ids), ("RIG-B", "", ids), ("RIG-A", "TF-2", ids)]
    # rig A's sessions are stored once, by whichever import came first; rig B's are its own
    sessions = {r["rig"]: set() for r in reports}
    for r in reports:
        sessions[r["rig"]] |= set(r["sessions"])
    assert sessions == {"RIG-A": {"B-0001", "B-0002", "B-0003", "B-0004"}, "RIG-B": {"B-0001", "B-0002", "B-0003",
                                                                                    "B-0004"}}
    assert sum(len(r["sessions"]) for r in reports) == 8
    runs = st.list_runs()
    assert sorted((r["rig_id"], r["test_id"]) for r in runs if r["run_id"] == "R-0001") == [
        ("RIG-A", "TF-1"), ("RIG-A", "TF-2"), ("RIG-B", "")]
    assert len(runs) == 18
    for name, rig, test in (("a1", "RIG-A", "TF-1"), ("b", "RIG-B", ""), ("a2", "RIG-A", "TF-2")):
        for rid in ids:  # each identity holds its own campaign's record
            assert st.show_run(rid, rig, test)["record_sha256"] == _file_hash(camps[name], rid)
    if db_url.endswith(".sqlite"):
        with st.engine.connect() as c:
            assert c.execute(sa.text("PRAGMA integrity_check")).scalar() == "ok"
    assert st.verify() == []
    st.engine.dispose()


def test_an_import_that_meets_another_writers_row_is_made_again(db_url, camps):
    """Rig A's TF-2 import starts while TF-1's holds rig A's new row, uncommitted.  On PostgreSQL it waits
    at that row's unique key and is refused when TF-1 commits; it is made again and finds the rig stored
    (on SQLite it waits for the write lock instead).  Both are stored whole."""
    st = Store(db_url)
    st.upgrade()
    holding, release = threading.Event(), threading.Event()

    def hold(label: str) -> None:
        if not holding.is_set():
            holding.set()
            assert release.wait(60)

    first: dict = {}
    t = threading.Thread(target=lambda: first.update(rep=Store(db_url).import_campaign(camps["a1"], progress=hold)))
    t.start()
    assert holding.wait(60)
    second: dict = {}
    t2 = threading.Thread(target=lambda: second.update(rep=Store(db_url).import_campaign(camps["a2"])))
    t2.start()
    time.sleep(1.0)  # the second import is waiting for the first one's rig row (or SQLite's write lock)
    release.set()
    t.join(120)
    t2.join(120)
    a1, a2 = first["rep"], second["rep"]
    assert (a1.attempts, len(a1.runs_added), len(a1.sessions_added)) == (1, 6, 4)
    assert len(a2.runs_added) == 6 and a2.sessions_skipped == a1.sessions_added  # the same sessions, stored once
    if not db_url.endswith(".sqlite"):
        assert a2.attempts == 2
    assert len(st.list_runs()) == 12
    st.engine.dispose()


def test_an_import_that_keeps_clashing_names_the_identity(tmp_path, camps, monkeypatch):
    import stingcal.store.importing as importing

    st = Store(tmp_path / "s.sqlite")
    st.upgrade()
    said = ('duplicate key value violates unique constraint "uq_runs_rig_pk"\nDETAIL:  Key (rig_pk, test_id, '
            'run_id)=(1, TF-2, R-0001) already exists.')
    calls = []

    def clash(fn):
        calls.append(1)
        raise IntegrityError("INSERT INTO runs ...", {}, Exception(said))

    monkeypatch.setattr(st, "_tx", clash)
    monkeypatch.setattr(importing.time, "sleep", lambda s: None)
    with pytest.raises(StingcalError) as info:
        st.import_campaign(camps["a2"])
    msg = str(info.value)
    assert len(calls) == importing.IMPORT_ATTEMPTS
    assert "rig 'RIG-A', test entry 'TF-2'" in msg and "run identity (rig, test entry, run id)" in msg
    assert "nothing of it was stored" in msg and "(rig_pk, test_id, run_id)=(1, TF-2, R-0001)" in msg
    assert "run it again" not in msg


# ----------------------------------------------------------------- every command that takes a run id
def _cli(db_url: str, *args: str):
    return runner.invoke(app, [*args, "--db", db_url])


def test_every_command_that_takes_a_run_id_finds_the_right_one_or_asks(db_url, camps, tmp_path):
    st = Store(db_url)
    st.upgrade()
    done = {name: process_campaign(st, c, workers=1) for name, c in camps.items()}
    assert done["a2"]["import"]["test_id"] == "TF-2" and "test_id" not in done["b"]["import"]
    assert {r.get("test_id") for r in done["a2"]["runs"]} == {"TF-2"}
    assert all("test_id" not in r for r in done["b"]["runs"])
    a1_hash, a2_hash = _file_hash(camps["a1"], "R-0001"), _file_hash(camps["a2"], "R-0001")
    assert a1_hash != a2_hash

    # the id alone names three runs: each command asks, listing them
    for args in (["show", "run", "R-0001"], ["reduce", "R-0001"], ["audit", "R-0001", "--json"],
                 ["export", "R-0001", "--out", str(tmp_path / "x")]):
        r = _cli(db_url, *args)
        assert r.exit_code == 1, (args, r.output)
        assert "names 3 stored runs" in r.output and "--rig R --test T" in r.output, (args, r.output)
        for where in ("rig RIG-A test entry 'TF-1'", "rig RIG-A test entry 'TF-2'", "rig RIG-B no test entry"):
            assert where in r.output
    r = _cli(db_url, "show", "run", "R-0001", "--rig", "RIG-A")
    assert r.exit_code == 1 and "names 2 stored runs" in r.output
    r = _cli(db_url, "show", "run", "R-0001", "--rig", "RIG-A", "--test", "TF-9")
    assert r.exit_code == 1 and "no run 'R-0001' of rig 'RIG-A', test entry 'TF-9'" in r.output
    assert "it is stored for rig RIG-A test entry 'TF-1'" in r.output
    r = _cli(db_url, "show", "run", "R-0042")
    assert r.exit_code == 1 and "import its campaign first" in r.output

    # with the rig and test entry each finds its own run (its record's hash is the file's)
    for rig, test, h in (("RIG-A", "TF-1", a1_hash), ("RIG-A", "TF-2", a2_hash),
                         ("RIG-B", "", _file_hash(camps["b"], "R-0001"))):
        r = _cli(db_url, "show", "run", "R-0001", "--rig", rig, "--test", test, "--json")
        assert r.exit_code == 0, r.output
        d = json.loads(r.stdout)
        assert (d["rig_id"], d["test_id"], d["record_sha256"]) == (rig, test, h)
    assert json.loads(_cli(db_url, "show", "run", "R-0001", "--rig", "RIG-B", "--json").stdout)["test_id"] == ""

    # reduce: the TF-2 run, not TF-1's (their numbers differ; the TF-2 one is what process gave it)
    r = _cli(db_url, "reduce", "R-0001", "--rig", "RIG-A", "--test", "TF-2", "--json")
    assert r.exit_code == 0, r.output
    red = json.loads(r.stdout)
    mine = next(x for x in done["a2"]["runs"] if x["run_id"] == "R-0001")
    theirs = next(x for x in done["a1"]["runs"] if x["run_id"] == "R-0001")
    assert red["test_id"] == "TF-2"
    assert red["D_ftlbs_per_rad"]["value"] == pytest.approx(mine["D_ftlbs_per_rad"]["value"], rel=1e-9)
    assert mine["D_ftlbs_per_rad"]["value"] != pytest.approx(theirs["D_ftlbs_per_rad"]["value"], rel=1e-9)
    r = _cli(db_url, "reduce", "R-0001", "--rig", "RIG-A", "--test", "TF-2")
    assert r.exit_code == 0 and "R-0001 (TF-2)" in r.stdout

    # reduce --all finds each of the 18 runs once (all reduced already), whatever ids they share
    r = _cli(db_url, "reduce", "--all", "--json", "--workers", "1")
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)
    assert len(rows) == 18 and sum(x["run_id"] == "R-0001" for x in rows) == 3
    r = _cli(db_url, "reduce", "--all", "--rig", "RIG-A", "--test", "TF-1", "--json", "--workers", "1")
    assert r.exit_code == 0 and len(json.loads(r.stdout)) == 6

    # the audit log and the audit page are the TF-1 run's
    r = _cli(db_url, "audit", "R-0001", "--rig", "RIG-A", "--test", "TF-1", "--json")
    assert r.exit_code == 0, r.output
    log = json.loads(r.stdout)
    assert {e["action"] for e in log} >= {"import", "reduce"}
    assert all((e["detail"].get("record_sha256") or e["detail"].get("sha256")) == a1_hash for e in log)
    page = tmp_path / "a.html"
    r = _cli(db_url, "audit", "R-0001", "--rig", "RIG-A", "--test", "TF-1", "--out", str(page))
    assert r.exit_code == 0, r.output
    html = page.read_text()
    assert "Audit of run R-0001 (test entry TF-1)" in html
    assert re.search(r"record SHA-256</td><td>(\w+)<", html).group(1) == a1_hash

    # the listing names each run's test entry
    r = _cli(db_url, "list", "runs")
    assert r.exit_code == 0 and "test entry" in r.stdout and "TF-2" in r.stdout

    # export: one folder per rig and test entry, each record as imported, re-importable under its identity
    out = tmp_path / "exp"
    r = _cli(db_url, "export", "R-0001", "--rig", "RIG-A", "--test", "TF-2", "--out", str(out))
    assert r.exit_code == 0, r.output
    assert _file_hash(out / "RIG-A@TF-2", "R-0001") == a2_hash
    r = _cli(db_url, "export", "--all", "--out", str(tmp_path / "all"))
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "all").iterdir()) == ["RIG-A@TF-1", "RIG-A@TF-2", "RIG-B"]
    exported = json.loads((tmp_path / "all" / "RIG-A@TF-2" / "rig.json").read_text())
    assert exported["test_id"] == "TF-2" and exported["policy"] == POLICY
    again = st.import_campaign(tmp_path / "all" / "RIG-A@TF-2")  # the same rig content: nothing refused
    assert (again.test_id, again.runs_added, len(again.runs_skipped)) == ("TF-2", (), 6)

    # a tare of one test entry's runs; the id alone is refused
    with pytest.raises(AmbiguousRun):
        st.fit_tare("RIG-A", run_ids=["R-0001", "R-0002"])
    label, _ = st.fit_tare("RIG-A", run_ids=["R-0001", "R-0002"], test_id="TF-2")
    assert st.version_info(label)["run_keys"] == [RunKey("R-0001", "RIG-A", "TF-2"), RunKey("R-0002", "RIG-A", "TF-2")]

    # the rig's campaign rebuilt from the store holds one test entry: two R-0001 are never mixed
    with pytest.raises(StingcalError, match=r"2 test entries \('TF-1', 'TF-2'\): say which with --test"):
        st.stored_campaign("RIG-A")
    camp = st.stored_campaign("RIG-A", "TF-2")
    assert camp.rig.test_id == "TF-2" and len(camp.runs) == 6 and len(camp.bench) == 4
    assert {record_hash(r) for r in camp.runs} == {_file_hash(camps["a2"], f"R-000{i}") for i in range(1, 7)}
    with pytest.raises(RecordNotFound, match="no runs of test entry 'TF-3'"):
        st.stored_campaign("RIG-A", "TF-3")
    assert len(st.stored_campaign("RIG-B").runs) == 6
    r = _cli(db_url, "diagnose", "--rig", "RIG-A")
    assert r.exit_code == 1 and "say which with --test" in r.output
    st.engine.dispose()


# ----------------------------------------------------------------- a store made before the change
def _copy_rows(src: sa.Engine, dst: sa.Engine) -> None:
    """Every row of the SQLite store ``src`` into ``dst`` at the same revision (PostgreSQL: its id
    sequences moved past the copied ids)."""
    smeta, dmeta = sa.MetaData(), sa.MetaData()
    smeta.reflect(src)
    dmeta.reflect(dst)
    with src.connect() as s, dst.begin() as d:
        for table in dmeta.sorted_tables:
            if table.name == "alembic_version":
                continue
            rows = [dict(r._mapping) for r in s.execute(smeta.tables[table.name].select())]
            if rows:
                d.execute(table.insert(), rows)
            if "id" in table.c and rows:
                d.execute(sa.text(f"SELECT setval(pg_get_serial_sequence('{table.name}', 'id'), "
                                  f"(SELECT MAX(id) FROM {table.name}))"))


def _old_store(db_url: str, tmp_path: Path) -> None:
    """The shipped revision-0004 store at ``db_url``."""
    if db_url.endswith(".sqlite"):
        shutil.copy(DATA / "store_0004.sqlite", db_url)
        return
    src, dst = make_engine(tmp_path / "src.sqlite"), make_engine(db_url)
    shutil.copy(DATA / "store_0004.sqlite", tmp_path / "src.sqlite")
    upgrade(dst, "0004")
    _copy_rows(src, dst)
    src.dispose()
    dst.dispose()


def _plain(obj):
    """As the old outputs were saved (JSON, times and keys as text)."""
    return json.loads(json.dumps(obj, default=str, sort_keys=True))


def test_a_store_made_before_the_change_migrates_and_reads_the_same(db_url, tmp_path):
    old = json.loads((DATA / "store_0004.json").read_text())
    _old_store(db_url, tmp_path)
    st = Store(db_url)
    assert current_revision(st.engine) == old["revision"] == "0004"
    st.upgrade()
    assert current_revision(st.engine) == HEAD_REVISION  # every migration since, 0005 (identities) first

    runs = _plain(st.list_runs())
    assert [r.pop("test_id") for r in runs] == [""] * len(old["list_runs"])
    assert runs == old["list_runs"]
    # every field the old code showed reads the same; fields added since (a version's approval record) are new
    versions = _plain(st.list_versions())
    assert [{k: v[k] for k in was} for v, was in zip(versions, old["list_versions"])] == old["list_versions"]
    assert {k for v in versions for k in v} - {k for v in old["list_versions"] for k in v} <= {"approval"}
    for rid in old["show_run"]:
        shown = _plain(st.show_run(rid))
        assert shown.pop("test_id") == ""
        assert shown == old["show_run"][rid]
        assert _plain(st.run_log(rid)) == old["audit_log"][rid]
        assert _plain(st.audit_data(rid)["reduction"]["results"]) == old["audit_results"][rid]
    for label, info in old["version_info"].items():
        now = _plain(st.version_info(label))
        now.pop("run_keys", None)
        assert now == info
    assert st.verify() == old["verify"] == []
    # the commands read it the same
    r = _cli(db_url, "list", "runs", "--json")
    assert r.exit_code == 0 and [{k: v for k, v in x.items() if k != "test_id"} for x in json.loads(r.stdout)] \
        == old["list_runs"]
    r = _cli(db_url, "audit", "R-0008", "--json")
    assert r.exit_code == 0 and json.loads(r.stdout) == old["audit_log"]["R-0008"]
    r = _cli(db_url, "list", "runs")
    assert r.exit_code == 0 and "test entry" not in r.stdout  # no test entries: no column for them
    # its reductions are found under the new identities: a run whose latest reduction used the versions in
    # effect (as the old code looked them up) is not reduced again, and its stored result is the old one
    outs = st.reduce_many(st.run_keys(), force=False, keep_going=True, reductions=False)
    for o in outs:
        was = old["show_run"][o.run_id]
        current = (was["lookup"]["calibration"], was["lookup"]["tare"]) == (
            was["latest_reduction"]["calibration"], was["latest_reduction"]["tare"])
        assert o.status == ("skipped" if current else "reduced"), o.run_id
        if current:
            assert _plain(o.results) == old["audit_results"][o.run_id]
    assert sum(o.status == "skipped" for o in outs) == 1  # R-0008, reduced again after TARE-0002 was approved

    # another rig's B-0001 and R-0001 now go in beside the old ones; the old ids now need --rig
    new = _campaign(tmp_path / "new", 64, "VKF-NEW")
    rep = st.import_campaign(new)
    assert len(rep.runs_added) == 6 and "B-0001" in rep.sessions_added
    with pytest.raises(AmbiguousRun, match="rig VKF-NEW no test entry"):
        st.show_run("R-0001")
    assert st.show_run("R-0001", "VKF-OLD")["record_sha256"] == old["show_run"]["R-0001"]["record_sha256"]

    # and going back to store-wide ids is refused, naming what is shared, with nothing changed
    before = _plain(st.list_runs())
    with pytest.raises(StingcalError, match=r"cannot go back to revision 0004.*session B-0001 \(rig VKF-NEW, rig "
                                            r"VKF-OLD\).*run R-0001 \(rig VKF-NEW, rig VKF-OLD\)"):
        downgrade(st.engine, "0004")
    assert current_revision(st.engine) == HEAD_REVISION  # the refusal rolls back every step of the downgrade
    assert _plain(st.list_runs()) == before
    st.engine.dispose()
