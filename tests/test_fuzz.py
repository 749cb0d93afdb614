"""Fuzzing the readers and the import: whatever the bytes, a message naming the file and an unchanged store.

Hypothesis draws damaged copies of one record and its header: random bytes, truncations, other
encodings, non-finite, huge and tiny numbers, duplicate and missing columns, shuffled time, extreme
header values.  Every draw must end in either a clean read or problems that name the damaged file,
never an exception; ``import`` must either store the campaign or refuse it and leave the store as it
was.  The number of examples is bounded for CI (``FUZZ_EXAMPLES``, default 40 per test).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stingcal.errors import InputDataError
from stingcal.formats import check_campaign
from stingcal.store.repository import Store
from stingcal.workflow import process_campaign
from conftest import small_campaign
from test_store import dump

N = int(os.environ.get("FUZZ_EXAMPLES", "40"))
SETTINGS = settings(max_examples=N, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                          HealthCheck.too_slow])
COUNTS: dict[str, int] = {}


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("fz")
    camp = small_campaign(root / "camp", seed=81, duration=1.0)
    return camp


NUMBERS = st.sampled_from(["nan", "inf", "-inf", "1e308", "-1e308", "1e-320", "5e-324", "0", "-0", "", "abc",
                           "1,5", "0x10", "1e999", "  ", "NaN", "+", "--1"])


def _damage_csv(text: str, data: st.DataObject) -> bytes:
    lines = text.splitlines()
    how = data.draw(st.sampled_from(["bytes", "truncate", "encoding", "value", "dup_col", "drop_col", "shuffle_t",
                                     "ragged", "empty", "header_only", "bom", "crlf_mix"]))
    COUNTS[how] = COUNTS.get(how, 0) + 1
    if how == "bytes":
        return data.draw(st.binary(min_size=0, max_size=400))
    if how == "truncate":
        raw = text.encode()
        return raw[:data.draw(st.integers(0, len(raw)))]
    if how == "encoding":
        return text.encode(data.draw(st.sampled_from(["utf-16", "utf-32", "cp1252", "utf-8-sig"])))
    if how == "value":
        i = data.draw(st.integers(1, len(lines) - 1))
        cells = lines[i].split(",")
        cells[data.draw(st.integers(0, len(cells) - 1))] = data.draw(NUMBERS)
        lines[i] = ",".join(cells)
    elif how == "dup_col":
        head = lines[0].split(",")
        j = data.draw(st.integers(0, len(head) - 1))
        lines = [",".join(r.split(",") + [r.split(",")[j]]) for r in lines]
    elif how == "drop_col":
        j = data.draw(st.integers(0, len(lines[0].split(",")) - 1))
        lines = [",".join(c for k, c in enumerate(r.split(",")) if k != j) for r in lines]
    elif how == "shuffle_t":
        body = lines[1:]
        a, b = sorted(data.draw(st.lists(st.integers(0, len(body) - 1), min_size=2, max_size=2, unique=True)))
        body[a], body[b] = body[b], body[a]
        lines = [lines[0]] + body
    elif how == "ragged":
        i = data.draw(st.integers(1, len(lines) - 1))
        lines[i] = lines[i] + ",1"
    elif how == "empty":
        return b""
    elif how == "header_only":
        lines = lines[:1]
    elif how == "bom":
        return b"\xef\xbb\xbf" + text.encode()
    elif how == "crlf_mix":
        return "\r\n".join(lines[: len(lines) // 2]).encode() + b"\n" + "\n".join(lines[len(lines) // 2:]).encode()
    return ("\n".join(lines) + "\n").encode()


HEADER_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20),
                          st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=30),
                          st.lists(st.integers(), max_size=3), st.dictionaries(st.text(max_size=5), st.integers(),
                                                                               max_size=2))


def _damage_header(hdr: dict, data: st.DataObject) -> bytes:
    how = data.draw(st.sampled_from(["value", "drop", "extra", "bytes", "not_object"]))
    COUNTS["header_" + how] = COUNTS.get("header_" + how, 0) + 1
    h = dict(hdr)
    if how == "value":
        h[data.draw(st.sampled_from(sorted(h)))] = data.draw(HEADER_VALUES)
    elif how == "drop":
        h.pop(data.draw(st.sampled_from(sorted(h))))
    elif how == "extra":
        h[data.draw(st.text(min_size=1, max_size=12))] = data.draw(HEADER_VALUES)
    elif how == "bytes":
        return data.draw(st.binary(max_size=200))
    else:
        return json.dumps(data.draw(HEADER_VALUES)).encode()
    return json.dumps(h, allow_nan=True).encode()


def _copy(base: Path, tmp: Path) -> Path:
    out = tmp / "c"
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(base, out)
    return out


@SETTINGS
@given(data=st.data())
def test_fuzzed_record_files_give_messages_not_exceptions(base, tmp_path, data):
    camp = _copy(base, tmp_path)
    target = data.draw(st.sampled_from(sorted((camp / "runs").glob("*.csv"))))
    target.write_bytes(_damage_csv(target.read_text(), data))
    probs = check_campaign(camp)  # must not raise
    for p in probs:
        assert target.name in p.file or target.with_suffix(".json").name in p.file or "rig.json" in p.file, p


@SETTINGS
@given(data=st.data())
def test_fuzzed_headers_give_messages_not_exceptions(base, tmp_path, data):
    camp = _copy(base, tmp_path)
    target = data.draw(st.sampled_from(sorted((camp / "runs").glob("*.json"))
                                       + sorted((camp / "bench").glob("*.json")) + [camp / "rig.json"]))
    try:
        hdr = json.loads(target.read_text())
    except ValueError:
        hdr = {}
    target.write_bytes(_damage_header(hdr, data))
    check_campaign(camp)  # must not raise


@settings(max_examples=max(N // 4, 5), deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data())
def test_fuzzed_campaign_import_stores_all_or_nothing_and_process_finishes(base, tmp_path, data):
    camp = _copy(base, tmp_path)
    target = data.draw(st.sampled_from(sorted((camp / "runs").glob("*.csv"))))
    target.write_bytes(_damage_csv(target.read_text(), data))
    db = tmp_path / "s.sqlite"
    for suffix in ("", "-wal", "-shm"):
        Path(f"{db}{suffix}").unlink(missing_ok=True)
    store = Store(db)
    store.upgrade()
    before = dump(store.engine)
    blocking = [p for p in check_campaign(camp) if p.kind != "signal"]
    try:
        try:
            store.import_campaign(camp, workers=1)
            assert not blocking
        except InputDataError as exc:
            assert blocking and str(exc)
            assert dump(store.engine) == before
            return
        # it went in: the whole workflow must finish, a run it cannot reduce stored as failed with its reason
        res = process_campaign(store, camp, None, workers=1)
        signal = {Path(p.file).stem for p in check_campaign(camp) if p.kind == "signal"}
        assert {f["run_id"] for f in res["failures"]} >= signal
        assert all(f["reason"] for f in res["failures"])
    finally:
        store.engine.dispose()


def test_zz_fuzz_counts_are_reported():
    """Prints what the fuzz tried (the README's reliability section quotes a run of it)."""
    print("fuzz draws by kind:", json.dumps(dict(sorted(COUNTS.items()))))
    assert not COUNTS or sum(COUNTS.values()) >= N
