"""Fuzzing the readers and the import: whatever the bytes, a message naming the file and an unchanged store.

Hypothesis draws damaged copies of one record and its header: random bytes, truncations, other
encodings, non-finite, huge and tiny numbers, duplicate and missing columns, shuffled time, extreme
header values.  Every draw must end in either a clean read or problems that name the damaged file,
never an exception; ``import`` must either store the campaign or refuse it and leave the store as it
was.  A damage the README's format rules forbid (not UTF-8, NUL bytes, malformed CSV or JSON, a missing
or doubled column, a non-finite or malformed number, time going backwards, an unknown or missing header
field) must be reported against the damaged file; a copy whose bytes or values are unchanged must read
clean.  The number of examples is bounded for CI (``FUZZ_EXAMPLES``, default 40 per test); each test
counts its own draws, so no count depends on the order of the tests or on sharing a process.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections import Counter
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
REPORTED, CLEAN, EITHER = "reported", "clean", "either"  # what the damaged copy's check must give


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("fz")
    camp = small_campaign(root / "camp", seed=81, duration=1.0)
    return camp


FINITE = ["1e308", "-1e308", "1e-320", "5e-324", "0", "-0"]  # numbers: a record may still read (or be a signal problem)
NOT_FINITE = ["nan", "inf", "-inf", "", "abc", "1,5", "0x10", "1e999", "  ", "NaN", "+", "--1"]  # never a finite number
NUMBERS = st.sampled_from(FINITE + NOT_FINITE)
CSV_KINDS = ["bytes", "truncate", "encoding", "value", "dup_col", "drop_col", "shuffle_t", "ragged", "empty",
             "header_only", "bom", "crlf_mix"]
HEADER_KINDS = ["value", "drop", "extra", "bytes", "not_object"]
REQUIRED_COLUMNS = ("t_s", "flexure_V")  # a record's time and flexure columns (the others are optional)
# the top-level fields each header must have, by folder (rig.json's is the campaign's own)
REQUIRED_FIELDS = {"": {"format", "rig_id", "plane", "model", "sting_gage_instrumented"},
                   "bench": {"format", "session_id", "rig_id", "kind", "started_at"},
                   "runs": {"format", "run_id", "rig_id", "technique", "condition", "recorded_at", "sample_rate_hz"}}


def _damage_csv(text: str, data: st.DataObject) -> tuple[bytes, str, str]:
    """A damaged copy of a record's CSV text: ``(bytes, kind of damage, what its check must give)``."""
    lines = text.splitlines()
    how = data.draw(st.sampled_from(CSV_KINDS))
    if how == "bytes":  # never the header line of a record and its samples
        return data.draw(st.binary(min_size=0, max_size=400)), how, REPORTED
    if how == "truncate":  # cut at a line's end, a shorter record can be whole
        raw = text.encode()
        return raw[:data.draw(st.integers(0, len(raw)))], how, EITHER
    if how == "encoding":
        enc = data.draw(st.sampled_from(["utf-16", "utf-32", "cp1252", "utf-8-sig"]))
        # UTF-16 and UTF-32 are not UTF-8 (NUL bytes); the record is ASCII, so cp1252 writes the same bytes
        return text.encode(enc), how, {"utf-16": REPORTED, "utf-32": REPORTED, "cp1252": CLEAN}.get(enc, EITHER)
    expect = REPORTED
    if how == "value":
        i = data.draw(st.integers(1, len(lines) - 1))
        cells = lines[i].split(",")
        value = data.draw(NUMBERS)
        cells[data.draw(st.integers(0, len(cells) - 1))] = value
        lines[i] = ",".join(cells)
        expect = REPORTED if value in NOT_FINITE else EITHER
    elif how == "dup_col":
        head = lines[0].split(",")
        j = data.draw(st.integers(0, len(head) - 1))
        lines = [",".join(r.split(",") + [r.split(",")[j]]) for r in lines]
    elif how == "drop_col":
        j = data.draw(st.integers(0, len(lines[0].split(",")) - 1))
        expect = REPORTED if lines[0].split(",")[j] in REQUIRED_COLUMNS else EITHER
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
        return b"", how, REPORTED
    elif how == "header_only":
        lines = lines[:1]
    elif how == "bom":
        return b"\xef\xbb\xbf" + text.encode(), how, EITHER
    elif how == "crlf_mix":  # the same lines, some ending in CR LF: the same values
        raw = "\r\n".join(lines[: len(lines) // 2]).encode() + b"\n" + "\n".join(lines[len(lines) // 2:]).encode()
        return raw, how, CLEAN
    return ("\n".join(lines) + "\n").encode(), how, expect


HEADER_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20),
                          st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=30),
                          st.lists(st.integers(), max_size=3), st.dictionaries(st.text(max_size=5), st.integers(),
                                                                               max_size=2))


def _damage_header(hdr: dict, required: set[str], data: st.DataObject) -> tuple[bytes, str, str]:
    """A damaged copy of a JSON header: ``(bytes, "header_" + kind of damage, what its check must give)``."""
    how = data.draw(st.sampled_from(HEADER_KINDS))
    h = dict(hdr)
    expect = EITHER  # another value can be one the field takes
    if how == "value":
        h[data.draw(st.sampled_from(sorted(h)))] = data.draw(HEADER_VALUES)
    elif how == "drop":
        key = data.draw(st.sampled_from(sorted(h)))
        h.pop(key)
        expect = REPORTED if key in required else EITHER
    elif how == "extra":
        key = data.draw(st.text(min_size=1, max_size=12))
        # a field's name is lower-case letters and underscores: any other name is unknown
        expect = REPORTED if key not in h and not re.fullmatch(r"[a-z_]+", key) else EITHER
        h[key] = data.draw(HEADER_VALUES)
    elif how == "bytes":  # never a JSON object with every field a header needs
        return data.draw(st.binary(max_size=200)), "header_" + how, REPORTED
    else:  # JSON, but not an object with every field (a dictionary's values here are integers)
        return json.dumps(data.draw(HEADER_VALUES)).encode(), "header_" + how, REPORTED
    return json.dumps(h, allow_nan=True).encode(), "header_" + how, expect


def _copy(base: Path, tmp: Path) -> Path:
    out = tmp / "c"
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(base, out)
    return out


def _check(probs: list, target: Path, expect: str, how: str) -> None:
    """Problems name the damaged file; one the damage must give is there, none where the values are unchanged."""
    named = [p for p in probs if target.name in p.file or target.with_suffix(".json").name in p.file]
    if expect == REPORTED:
        assert named, (how, target.name, probs)
    elif expect == CLEAN:
        assert not probs, (how, probs)


def _report(what: str, counts: Counter, examples: int) -> None:
    """Prints what one fuzz test tried (the README's reliability section quotes a run of them)."""
    print(f"fuzz draws by kind ({what}):", json.dumps(dict(sorted(counts.items()))))
    assert sum(counts.values()) >= examples, counts  # every example drew a damage and was checked


def _damaged_record(base: Path, tmp: Path, data: st.DataObject, counts: Counter) -> tuple[Path, Path, str, str]:
    """A copy of the campaign with one record damaged: ``(campaign, record, kind of damage, expected check)``."""
    camp = _copy(base, tmp)
    target = data.draw(st.sampled_from(sorted((camp / "runs").glob("*.csv"))))
    raw, how, expect = _damage_csv(target.read_text(), data)
    counts[how] += 1
    target.write_bytes(raw)
    return camp, target, how, expect


def test_fuzzed_record_files_give_messages_not_exceptions(base, tmp_path):
    counts: Counter = Counter()

    @SETTINGS
    @given(data=st.data())
    def one(data):
        camp, target, how, expect = _damaged_record(base, tmp_path, data, counts)
        probs = check_campaign(camp)  # must not raise
        for p in probs:
            assert target.name in p.file or target.with_suffix(".json").name in p.file or "rig.json" in p.file, p
        _check(probs, target, expect, how)

    one()
    _report("records", counts, N)


def test_fuzzed_headers_give_messages_not_exceptions(base, tmp_path):
    counts: Counter = Counter()

    @SETTINGS
    @given(data=st.data())
    def one(data):
        camp = _copy(base, tmp_path)
        target = data.draw(st.sampled_from(sorted((camp / "runs").glob("*.json"))
                                           + sorted((camp / "bench").glob("*.json")) + [camp / "rig.json"]))
        hdr = json.loads(target.read_text())
        folder = "" if target.name == "rig.json" else target.parent.name
        raw, how, expect = _damage_header(hdr, REQUIRED_FIELDS[folder], data)
        counts[how] += 1
        target.write_bytes(raw)
        _check(check_campaign(camp), target, expect, how)  # must not raise

    one()
    _report("headers", counts, N)


def test_fuzzed_campaign_import_stores_all_or_nothing_and_process_finishes(base, tmp_path):
    counts: Counter = Counter()

    @settings(max_examples=max(N // 4, 5), deadline=None,
              suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
    @given(data=st.data())
    def one(data):
        camp, target, how, expect = _damaged_record(base, tmp_path, data, counts)
        db = tmp_path / "s.sqlite"
        for suffix in ("", "-wal", "-shm"):
            Path(f"{db}{suffix}").unlink(missing_ok=True)
        store = Store(db)
        store.upgrade()
        before = dump(store.engine)
        probs = check_campaign(camp)
        _check(probs, target, expect, how)
        blocking = [p for p in probs if p.kind != "signal"]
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

    one()
    _report("imports", counts, max(N // 4, 5))


def test_zz_fuzz_counts_are_reported(base):
    """The damages the fuzz draws, counted on their own: every kind is drawn and each draw is counted once
    with what its check must give (no other test's draws are needed: the order and the process do not matter)."""
    text = sorted((base / "runs").glob("*.csv"))[0].read_text()
    hdr = json.loads(sorted((base / "runs").glob("*.json"))[0].read_text())
    counts: Counter = Counter()
    calls = []

    @settings(max_examples=max(N, 200), deadline=None, database=None, derandomize=True)  # no I/O: milliseconds each
    @given(data=st.data())
    def one(data):
        raw, how, expect = _damage_csv(text, data) if data.draw(st.booleans()) else \
            _damage_header(hdr, REQUIRED_FIELDS["runs"], data)
        assert isinstance(raw, bytes) and expect in (REPORTED, CLEAN, EITHER)
        counts[how] += 1
        calls.append(how)

    one()
    print("fuzz draws by kind:", json.dumps(dict(sorted(counts.items()))))
    assert sum(counts.values()) == len(calls) >= max(N, 200)
    assert set(counts) == set(CSV_KINDS) | {"header_" + k for k in HEADER_KINDS}, counts
