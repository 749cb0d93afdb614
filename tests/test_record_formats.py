"""Records in Parquet and TDMS: the same numbers as the CSV, and every rule of the formats sheet checked."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from nptdms import ChannelObject, TdmsWriter

from stingcal.calibration import calibrate
from stingcal.errors import InputDataError
from stingcal.formats import check_campaign, convert_campaign, load_campaign, read_run
from stingcal.formats.schema import _RUN_COLUMNS
from stingcal.formats.tables import _Header, _header_where, _read_checked, read_csv_table
from stingcal.reduction import reduce_record
from stingcal.tare import combine_constants, default_sting_source, tare_campaign
from conftest import small_campaign

DERIVED = ("D_ftlbs_per_rad", "M_alpha_ftlb_per_rad", "Cmq_plus_Cmalphadot", "Cmalpha")


@pytest.fixture(scope="module")
def csv_camp(tmp_path_factory):
    return small_campaign(tmp_path_factory.mktemp("fmt") / "camp", seed=5)


@pytest.fixture(scope="module")
def constants(csv_camp):
    camp = load_campaign(csv_camp)
    cs = calibrate(camp.bench)
    return combine_constants(cs, tare_campaign(camp, cs))


def _reduced(folder: Path, constants) -> dict[str, dict]:
    camp = load_campaign(folder)
    out = {}
    for r in camp.runs:
        red = reduce_record(r, camp.model_for(r), constants, plane=camp.rig.plane,
                            sting=default_sting_source(camp.rig.sting_gage_instrumented, r)).to_dict()
        out[r.header.run_id] = {k: red[k]["value"] for k in DERIVED if red.get(k) is not None} | {
            "stderr_D": red["D_ftlbs_per_rad"]["stderr"]}
    return out


def _assert_same(a: dict, b: dict, rel_stderr: float = 1e-12) -> None:
    assert a.keys() == b.keys()
    for rid in a:
        for k, v in a[rid].items():
            rel = rel_stderr if k.startswith("stderr") else 1e-12
            assert b[rid][k] == pytest.approx(v, rel=rel, abs=0.0), (rid, k)


@pytest.mark.parametrize("fmt", ["parquet", "tdms"])
def test_converted_campaign_reduces_to_the_csv_numbers(csv_camp, constants, tmp_path, fmt):
    out = tmp_path / fmt
    written = convert_campaign(csv_camp, out, fmt)
    assert written and all(p.suffix == f".{fmt}" for p in written)
    assert check_campaign(out) == []
    _assert_same(_reduced(csv_camp, constants), _reduced(out, constants))
    # the channel map is the file's, not the record's: a converted record keeps its hash
    from stingcal.hashing import record_hash

    a = read_run(next((csv_camp / "runs").glob("*.csv")))
    b = read_run(out / "runs" / f"{a.header.run_id}.{fmt}")
    assert record_hash(a) == record_hash(b)


def _daq_tdms(csv_path: Path, out_runs: Path, unit_beam: str = "mV", inc_scale: float = 1.0) -> Path:
    """Write a record the way a DAQ does: waveform timing, no time channel, the beam in millivolts."""
    rec = read_run(csv_path)
    fs = rec.header.sample_rate_hz
    out_runs.mkdir(parents=True, exist_ok=True)
    wf = {"wf_increment": inc_scale / fs, "wf_start_offset": 0.0}
    objs = [ChannelObject("Balance", "Flexure", rec.channels["flexure_V"], properties={**wf, "unit_string": "V"})]
    if "beam_V" in rec.channels:
        objs.append(ChannelObject("Balance", "Beam", rec.channels["beam_V"] * 1e3,
                                  properties={**wf, "unit_string": unit_beam}))
    if "sting_V" in rec.channels:
        objs.append(ChannelObject("Sting", "Gage", rec.channels["sting_V"], properties=wf))  # no unit_string
    path = out_runs / f"{rec.header.run_id}.tdms"
    with TdmsWriter(str(path)) as w:
        w.write_segment(objs)
    hdr = json.loads(csv_path.with_suffix(".json").read_text())
    hdr["channels"] = {"flexure_V": "Balance/Flexure", "beam_mV": "Balance/Beam", "sting_V": "Sting/Gage"}
    if "beam_V" not in rec.channels:
        del hdr["channels"]["beam_mV"]
    if "sting_V" not in rec.channels:
        del hdr["channels"]["sting_V"]
    path.with_suffix(".json").write_text(json.dumps(hdr))
    return path


def test_daq_written_tdms_with_waveform_time_and_millivolts_reduces_like_the_csv(csv_camp, constants, tmp_path):
    """Records rewritten with t = i / fs exactly (in CSV and TDMS alike): time from wf_increment, beam in mV."""
    base = tmp_path / "csv"
    shutil.copytree(csv_camp, base)
    tdms = tmp_path / "tdms"
    shutil.copytree(csv_camp, tdms, ignore=shutil.ignore_patterns("runs"))
    for p in sorted((base / "runs").glob("*.csv")):
        rec = read_run(p)
        t = np.arange(len(rec.t_s)) * (1.0 / rec.header.sample_rate_hz)
        cols = {"t_s": t, **rec.channels}
        lines = [",".join(cols)] + [",".join(repr(float(c[i])) for c in cols.values()) for i in range(len(t))]
        p.write_text("\n".join(lines) + "\n")
        _daq_tdms(p, tdms / "runs")
    assert check_campaign(tdms) == []
    rec = next(r for r in map(read_run, sorted((tdms / "runs").glob("*.tdms"))) if "beam_V" in r.channels)
    np.testing.assert_allclose(rec.channels["beam_V"], read_run(base / "runs" / f"{rec.header.run_id}.csv").channels["beam_V"],
                               rtol=1e-15)
    # the millivolt channel comes back within an ulp (x 1e3 x 1e-3), not bit for bit: the derivatives agree to
    # 1e-12, a standard error (a residual variance, with its cancellation) to about 1e-9
    _assert_same(_reduced(base, constants), _reduced(tdms, constants), rel_stderr=1e-8)


def test_tdms_unit_and_timing_disagreements_name_the_channel(csv_camp, tmp_path):
    csv_path = next(p for p in sorted((csv_camp / "runs").glob("*.csv")) if "beam_V" in read_run(p).channels)
    bad_unit = _daq_tdms(csv_path, tmp_path / "u", unit_beam="V")
    with pytest.raises(InputDataError, match=r"TDMS channel 'Balance/Beam'.*unit_string 'V' does not agree with 'beam_mV'"):
        read_run(bad_unit)
    bad_rate = _daq_tdms(csv_path, tmp_path / "r", inc_scale=1.001)
    with pytest.raises(InputDataError, match=r"wf_increment .* disagrees with sample_rate_hz"):
        read_run(bad_rate)
    hdr = json.loads(bad_unit.with_suffix(".json").read_text())
    hdr["channels"]["flexure_V"] = "Balance/Nothing"
    bad_unit.with_suffix(".json").write_text(json.dumps(hdr))
    with pytest.raises(InputDataError, match=r"TDMS channel 'Balance/Nothing'.*not in the file"):
        read_run(bad_unit)
    hdr["channels"] = {"flexure_V": "no-slash"}
    bad_unit.with_suffix(".json").write_text(json.dumps(hdr))
    with pytest.raises(InputDataError, match=r"field channels.flexure_V.*Group/Channel"):
        read_run(bad_unit)


def test_damaged_parquet_and_tdms_files_are_problems_not_tracebacks(csv_camp, tmp_path):
    out = tmp_path / "p"
    convert_campaign(csv_camp, out, "parquet")
    p = next((out / "runs").glob("*.parquet"))
    p.write_bytes(p.read_bytes()[:100])
    assert any("cannot read as Parquet" in pr.what for pr in check_campaign(out))
    t = tmp_path / "t"
    convert_campaign(csv_camp, t, "tdms")
    f = next((t / "runs").glob("*.tdms"))
    f.write_bytes(b"TDSm" + bytes(range(256)) * 4)
    assert any("cannot read as TDMS" in pr.what for pr in check_campaign(t))


def test_two_data_files_for_one_header_is_an_error(csv_camp, tmp_path):
    out = tmp_path / "two"
    convert_campaign(csv_camp, out, "parquet")
    src = next((csv_camp / "runs").glob("*.csv"))
    shutil.copy(src, out / "runs" / src.name)
    probs = check_campaign(out)
    assert any("two data files for one header" in p.what and src.stem in p.file for p in probs)


def test_parquet_nonfinite_value_and_integer_column_are_named(csv_camp, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = tmp_path / "q"
    convert_campaign(csv_camp, out, "parquet")
    p = next((out / "runs").glob("*.parquet"))
    tab = pq.read_table(p).to_pydict()
    tab["flexure_V"][7] = float("nan")
    pq.write_table(pa.table(tab), p)
    with pytest.raises(InputDataError, match=r"row 8, column 'flexure_V'.*nan is not a finite number"):
        read_run(p)
    tab["flexure_V"][7] = 0.0
    tab["t_s"] = [int(i) for i in range(len(tab["t_s"]))]
    pq.write_table(pa.table(tab), p)
    with pytest.raises(InputDataError, match=r"column 't_s'.*expected float32 or float64"):
        read_run(p)


def test_fast_csv_path_reads_the_same_values_as_the_careful_pass(csv_camp):
    """pyarrow's reader (correctly rounded) against pandas' C parser on the same files, to the last bit
    for shortest-repr numbers, and within one ulp otherwise."""
    for p in sorted((csv_camp / "runs").glob("*.csv"))[:4]:
        probs: list = []
        fast = read_csv_table(p, _RUN_COLUMNS, probs)
        names = [n.strip() for n in p.read_text().splitlines()[0].split(",")]
        careful = _read_checked(p, _Header(names, _RUN_COLUMNS, str(p), _header_where, probs), probs)
        assert not probs and fast.keys() == careful.keys()
        for k in fast:
            np.testing.assert_allclose(fast[k], careful[k], rtol=2.3e-16, atol=0)


def test_float_columns_read_from_arrow_buffers_equal_pyarrows_own_conversion():
    """The CSV reader takes float64 columns from their Arrow buffers (pyarrow's to_numpy would import pandas):
    several chunks and sliced chunks (an offset into the buffer) give pyarrow's values exactly."""
    import numpy as np
    import pyarrow as pa

    from stingcal.formats.tables import _float64_values

    rng = np.random.default_rng(3)
    a, b = rng.normal(size=1000), rng.normal(size=777)
    col = pa.chunked_array([pa.array(a).slice(13, 500), pa.array(b), pa.array(a).slice(999)])
    got = _float64_values(col)
    assert got.dtype == np.float64 and got.flags.writeable
    assert np.array_equal(got, col.to_numpy()) and len(got) == 500 + 777 + 1
