"""Make ``store_0004.sqlite`` and what the code of its time read from it, ``store_0004.json``.

The store of a campaign processed by stingcal at schema revision 0004 (commit 097d6a6, before runs
were identified per rig and test entry), for ``tests/test_identities.py``: migrated to the newest
revision, it must read the same.  Run with the old code first on the path, from the repository root::

    git worktree add --detach /tmp/old097 097d6a6
    mkdir -p /tmp/oldpkgs && ln -s /tmp/old097/src/stingcal /tmp/oldpkgs/stingcal \\
        && ln -s /tmp/old097/migrations /tmp/oldpkgs/stingcal_migrations
    PYTHONPATH=/tmp/oldpkgs:tests python tests/data/make_store_0004.py tests/data
"""

import json
import sys
import tempfile
from pathlib import Path

from conftest import small_campaign

from stingcal.store.db import current_revision
from stingcal.store.repository import Store
from stingcal.workflow import process_campaign


def main(out: Path) -> None:
    db = out / "store_0004.sqlite"
    if db.exists():
        db.unlink()
    with tempfile.TemporaryDirectory() as tmp:
        folder = small_campaign(Path(tmp) / "camp", seed=71, rig_id="VKF-OLD", duration=1.0)
        st = Store(str(db), actor="maker")
        st.upgrade()
        assert current_revision(st.engine) == "0004"
        process_campaign(st, folder, workers=1)
        st.retire("TARE-0001", "superseded, for the test")  # a state event besides the approvals
        label, _ = st.fit_tare("VKF-OLD", "CAL-0001", reuse=False)
        st.approve(label, "refitted")
        st.reduce("R-0008")  # a second reduction of one run
        runs = st.list_runs()
        seen = {
            "revision": current_revision(st.engine),
            "list_runs": runs,
            "list_versions": st.list_versions(),
            "show_run": {r["run_id"]: st.show_run(r["run_id"]) for r in runs},
            "audit_log": {r["run_id"]: st.audit_log(r["run_id"]) for r in runs},
            "audit_results": {r["run_id"]: st.audit_data(r["run_id"])["reduction"]["results"] for r in runs},
            "version_info": {v["version"]: st.version_info(v["version"]) for v in st.list_versions()},
            "verify": st.verify(),
        }
        st.engine.dispose()
    (out / "store_0004.json").write_text(json.dumps(seen, indent=1, default=str, sort_keys=True) + "\n")
    for extra in (db.with_name(db.name + "-wal"), db.with_name(db.name + "-shm")):
        assert not extra.exists(), extra


if __name__ == "__main__":
    main(Path(sys.argv[1]))
