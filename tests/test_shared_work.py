"""The suite's shared work (tests/conftest.py): made once per run however many workers ask at once, a fresh
copy for every caller, and a diagnosis shared only between campaigns that are the same."""

import multiprocessing
import time
from pathlib import Path

import pytest

from conftest import computed_once, diagnosis_key, flat_pickle


def _ask(folder: str, log: str, out: str) -> None:
    def compute():
        with open(log, "a") as f:
            f.write("made\n")
        time.sleep(0.5)  # long enough that the other process asks while this one makes it
        return {"value": [1, 2, 3]}

    Path(out).write_text(repr(computed_once(Path(folder), "k", compute)))


def test_two_processes_asking_at_once_make_it_once(tmp_path):
    log = tmp_path / "log"
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_ask, args=(str(tmp_path), str(log), str(tmp_path / f"out{i}"))) for i in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(30)
    assert [p.exitcode for p in procs] == [0, 0]
    assert log.read_text() == "made\n"
    assert {(tmp_path / f"out{i}").read_text() for i in range(2)} == {"{'value': [1, 2, 3]}"}
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix == ".part") == []  # renamed, never left half


def test_each_caller_gets_its_own_copy_and_a_failure_leaves_nothing(tmp_path):
    a = computed_once(tmp_path, "k", lambda: {"x": [1]})
    a["x"].append(2)  # a caller's change is its own
    assert computed_once(tmp_path, "k", lambda: pytest.fail("made twice")) == {"x": [1]}

    def fails():
        raise ValueError("no")

    with pytest.raises(ValueError):
        computed_once(tmp_path, "j", fails)
    assert computed_once(tmp_path, "j", lambda: 5) == 5


def test_the_diagnosis_key_sees_the_campaign_not_its_folder(tmp_path):
    from stingcal.formats import load_campaign

    from conftest import small_campaign

    one = load_campaign(small_campaign(tmp_path / "a", seed=3, keep_wind=False, duration=0.5))
    two = load_campaign(small_campaign(tmp_path / "b", seed=3, keep_wind=False, duration=0.5))
    other = load_campaign(small_campaign(tmp_path / "c", seed=4, keep_wind=False, duration=0.5))
    assert str(tmp_path / "a").encode() in flat_pickle(one)  # a path's text is there to replace
    assert diagnosis_key(one) == diagnosis_key(two)
    assert diagnosis_key(one) != diagnosis_key(other)  # other records
    assert diagnosis_key(one) != diagnosis_key(one, ("sting_motion",))  # another baseline
    assert diagnosis_key(one) != diagnosis_key(one, alpha=0.05)
    assert diagnosis_key(one) != diagnosis_key(one, history={"drift": {}})
