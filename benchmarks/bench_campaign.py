"""A whole campaign at the speed of reading it (issue 13): whole commands timed on a large campaign.

    python benchmarks/bench_campaign.py [--runs 1000] [--out /tmp/stingcal-campaign] [--memory 3000] [--pairs 0]

Builds the campaign itself: the shipped sample's bench sessions and vacuum/bench runs, plus ``--runs``
copies of its four wind records (6 s at 1 kHz, 3 channels) under new run ids.  Every command is timed as a
whole process, start-up and imports included, against a baseline timed the same way: one Python process
doing a plain ``pandas.read_csv`` of every record file.  Ratios are measured in one run of this script:

1. ``stingcal reduce --all --force`` (every run reduced again) on a store that already holds the
   import, the fits and the approvals, with ``--workers 1`` and with the default (the machine's cores);
2. ``stingcal process`` into a fresh store with its defaults (and ``--workers 1``); with ``--pairs N``, N
   more alternating (baseline, process) pairs, a ratio each;
3. the same campaign's records as Parquet and as TDMS (``stingcal convert``): reading them beside CSV,
   and their reductions against the CSV's (relative difference);
4. peak memory (maximum resident set) of ``process`` at ``--runs`` and at ``--memory`` runs;
5. the store's size: its file, and the raw records' compression (float64 bytes against stored bytes).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
SAMPLE = HERE / "sample_loads" / "paper_rig"


def build(out: Path, n: int) -> Path:
    """The sample's bench and tare, and ``n`` copies of its wind records (new ids, later times)."""
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(SAMPLE, out)
    runs = out / "runs"
    wind = []
    for j in sorted(runs.glob("*.json")):
        h = json.loads(j.read_text())
        if h["condition"] == "wind":
            wind.append((h, j.with_suffix(".csv").read_text()))
    for i in range(n):
        h, data = wind[i % len(wind)]
        h = dict(h, run_id=f"W-{i + 1:05d}", recorded_at=f"2026-12-{4 + i // 2000:02d}T{8 + (i % 2000) // 200:02d}:"
                                                                 f"{(i % 200) // 4 % 60:02d}:{i % 4 * 15:02d}Z")
        (runs / f"W-{i + 1:05d}.json").write_text(json.dumps(h))
        (runs / f"W-{i + 1:05d}.csv").write_text(data)
    return out


def timed(cmd: list[str], env: dict | None = None, ok: tuple[int, ...] = (0,)
          ) -> tuple[float, float, subprocess.CompletedProcess]:
    """Wall time [s] and peak resident memory [MB] of a whole command (a child process).

    The page cache is written back first (``os.sync``): the campaign just built (231 MB of CSV) or the
    store a previous command wrote would otherwise be flushed to disk during the timed command."""
    os.sync()
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})})
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    if p.returncode not in ok:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {p.stderr[-2000:]}")
    return wall, max(after, before) / 1024.0, p


def peak_rss(cmd: list[str]) -> float:
    """Peak resident memory [MB] of one command, measured by GNU time in a fresh process."""
    os.sync()
    p = subprocess.run(["/usr/bin/time", "-f", "%M"] + cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {p.stderr[-2000:]}")
    return int(p.stderr.strip().splitlines()[-1]) / 1024.0


BASELINE = """
import sys, glob
import pandas as pd
for f in sorted(glob.glob(sys.argv[1] + "/runs/*.csv")):
    pd.read_csv(f)
"""


SIZE = """
import json, sys
import sqlalchemy as sa
from stingcal.store.db import make_engine
e = make_engine(sys.argv[1])
with e.connect() as c:
    n, raw, stored = c.execute(sa.text("SELECT count(*), sum(raw_bytes), sum(stored_bytes) FROM records")).first()
    cols = f32 = 0
    for lay in c.execute(sa.text("SELECT layout FROM records")).scalars():
        lay = json.loads(lay) if isinstance(lay, str) else lay
        cols += len(lay)
        f32 += sum(col["dtype"] == "<f4" for col in lay)
print(json.dumps({"records": n, "raw_bytes": raw, "stored_bytes": stored, "columns": cols, "float32_columns": f32}))
"""

READ = """
import sys
from stingcal.formats import read_run, run_files
for p in run_files(sys.argv[1]):
    read_run(p)
"""

SAME = """
import json, sys
from dataclasses import replace
from stingcal.formats import read_rig, read_run, run_files
from stingcal.reduction import reduce_record
from stingcal.store.repository import Store
from stingcal.tare import default_sting_source
st = Store(sys.argv[1])
pair = st.versions_for_runs(st.run_ids())
(cal, tare), = pair.keys()
c = st.constants(cal, tare)
rig = read_rig(sys.argv[2] + "/rig.json")
def red(p):
    r = read_run(p)
    m = replace(rig.model, **r.header.model_overrides)
    d = reduce_record(r, m, c, plane=rig.plane, sting=default_sting_source(rig.sting_gage_instrumented, r)).to_dict()
    return {k: d[k]["value"] for k in ("D_ftlbs_per_rad", "M_alpha_ftlb_per_rad")}
base = {p.stem: red(p) for p in run_files(sys.argv[2])}
out = {"runs": len(base)}
for fmt, folder in (("parquet", sys.argv[3]), ("tdms", sys.argv[4])):
    worst = 0.0
    for p in run_files(folder):
        for k, v in red(p).items():
            worst = max(worst, abs(v - base[p.stem][k]) / abs(base[p.stem][k]))
    out[fmt] = worst
print(json.dumps(out))
"""


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=Path("/tmp/stingcal-campaign"))
    ap.add_argument("--memory", type=int, default=3000, help="runs of the second peak-memory measurement (0: skip)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pairs", type=int, default=0,
                    help="then time the baseline and process alternately this many times: one ratio per pair "
                         "(the machine's minute-to-minute wander cancels within a pair)")
    args = ap.parse_args()
    camp = build(args.out / "campaign", args.runs)
    n_files = len(list((camp / "runs").glob("*.csv")))
    print(f"campaign: {n_files} runs ({args.runs} wind copies), {camp}")
    exe = [sys.executable, "-m", "stingcal_cli.main"]
    base = min(timed([sys.executable, "-c", BASELINE, str(camp)])[0] for _ in range(args.repeats))
    print(f"baseline: pandas.read_csv of every record in one process: {base:.2f} s")
    db = args.out / "store.sqlite"
    results = {"runs": n_files, "baseline_s": base}
    # 2. process into a fresh store (defaults, then one worker)
    for label, extra in (("process", []), ("process --workers 1", ["--workers", "1"])):
        best = None
        for _ in range(args.repeats):
            for suf in ("", "-wal", "-shm"):
                Path(f"{db}{suf}").unlink(missing_ok=True)
            w, _, _ = timed(exe + ["process", str(camp), "--db", str(db), "--reports", str(args.out / "reports"),
                                   "--json"] + extra)
            best = w if best is None else min(best, w)
        results[label] = best
        print(f"{label}: {best:.2f} s = {best / base:.2f}x the baseline")
    ratios = []
    for _ in range(args.pairs):
        b = timed([sys.executable, "-c", BASELINE, str(camp)])[0]
        for suf in ("", "-wal", "-shm"):
            Path(f"{db}{suf}").unlink(missing_ok=True)
        w = timed(exe + ["process", str(camp), "--db", str(db), "--reports", str(args.out / "reports"), "--json"])[0]
        ratios.append(w / b)
        print(f"pair: baseline {b:.2f} s, process {w:.2f} s = {w / b:.2f}x")
    if ratios:
        results["process_pair_ratios"] = ratios
        print(f"process / baseline over {len(ratios)} pairs: {min(ratios):.2f}x to {max(ratios):.2f}x")
    # the store's size: it keeps every record's samples (issue 14)
    p = subprocess.run([sys.executable, "-c", SIZE, str(db)], capture_output=True, text=True, check=True)
    size = json.loads(p.stdout)
    csv_bytes = sum(f.stat().st_size for f in (camp / "runs").glob("*.csv"))
    size.update(csv_bytes=csv_bytes, store_file_bytes=db.stat().st_size)
    results["store"] = size
    print(f"store: {size['store_file_bytes'] / 1e6:.0f} MB file for {size['records']} records; raw records "
          f"{size['raw_bytes'] / 1e6:.0f} MB as float64 stored in {size['stored_bytes'] / 1e6:.0f} MB "
          f"({size['raw_bytes'] / size['stored_bytes']:.2f}x; the CSV files: {csv_bytes / 1e6:.0f} MB, "
          f"{csv_bytes / size['stored_bytes']:.2f}x); columns stored as float32: {size['float32_columns']} of "
          f"{size['columns']}")
    # 1. reduce --all on the store process left (imported, fitted, approved); --force: every run again
    for label, extra in (("reduce --all", ["--force"]), ("reduce --all --workers 1", ["--force", "--workers", "1"])):
        best = min(timed(exe + ["reduce", "--all", "--db", str(db), "--json"] + extra)[0] for _ in range(args.repeats))
        results[label] = best
        print(f"{label}: {best:.2f} s = {best / base:.2f}x the baseline")
    # audits: what one costs beside a reduction (process --audits all against --audits none, same campaign)
    walls = {}
    for mode in ("none", "all"):
        for suf in ("", "-wal", "-shm"):
            Path(f"{db}{suf}").unlink(missing_ok=True)
        rep = args.out / f"reports-{mode}"
        if rep.exists():
            shutil.rmtree(rep)
        walls[mode] = timed(exe + ["process", str(camp), "--db", str(db), "--reports", str(rep), "--json",
                                   "--audits", mode])[0]
    per_audit = (walls["all"] - walls["none"]) / n_files
    per_reduction = results["reduce --all --workers 1"] / n_files
    audit_bytes = sum(f.stat().st_size for f in (args.out / "reports-all").glob("audit_*.html")) / n_files
    assets = sum(f.stat().st_size for f in (args.out / "reports-all" / "assets").rglob("*") if f.is_file())
    results.update(audit_s=per_audit, audit_bytes=audit_bytes, assets_bytes=assets)
    print(f"audits: process --audits all {walls['all']:.1f} s, --audits none {walls['none']:.1f} s: "
          f"{per_audit * 1e3:.1f} ms an audit (reduce --all --workers 1: {per_reduction * 1e3:.1f} ms a run, whole "
          f"command), {audit_bytes / 1e3:.0f} kB a page, {assets / 1e3:.0f} kB of shared plots")
    # start-up: commands that compute nothing, on the shipped sample
    sample_db = args.out / "sample.sqlite"
    for suf in ("", "-wal", "-shm"):
        Path(f"{sample_db}{suf}").unlink(missing_ok=True)
    timed(exe + ["process", str(SAMPLE), "--db", str(sample_db), "--reports", str(args.out / "sample-rep")])
    for cmd in (["--help"], ["list", "versions", "--db", str(sample_db)], ["list", "runs", "--db", str(sample_db)],
                ["show", "version", "CAL-0001", "--db", str(sample_db)], ["show", "run", "R-0008", "--db", str(sample_db)],
                ["diff", "CAL-0001", "CAL-0001", "--db", str(sample_db)], ["check", str(SAMPLE)],
                ["summary", str(SAMPLE)]):
        best = min(timed(exe + cmd, ok=(0, 1))[0] for _ in range(max(args.repeats, 3)))
        results[f"startup {cmd[0]} {cmd[1] if len(cmd) > 1 and not cmd[1].startswith('-') else ''}".strip()] = best
        print(f"stingcal {' '.join(c for c in cmd if not c.startswith('/'))}: {best:.2f} s")
    # 3. the same records as Parquet and TDMS: conversion, reading, and the reductions against the CSV's
    for fmt in ("parquet", "tdms"):
        target = args.out / f"campaign-{fmt}"
        if target.exists():
            shutil.rmtree(target)
        w, _, _ = timed(exe + ["convert", str(camp), "--to", fmt, "--out", str(target)])
        results[f"convert --to {fmt}"] = w
        print(f"convert --to {fmt}: {w:.2f} s")
    for fmt, folder in (("csv", camp), ("parquet", args.out / "campaign-parquet"), ("tdms", args.out / "campaign-tdms")):
        best = min(timed([sys.executable, "-c", READ, str(folder)])[0] for _ in range(args.repeats))
        results[f"read {fmt}"] = best
        print(f"read every {fmt} record with stingcal.formats.read_run (one process): {best:.2f} s "
              f"= {best / base:.2f}x the baseline")
    p = subprocess.run([sys.executable, "-c", SAME, str(db), str(camp), str(args.out / "campaign-parquet"),
                        str(args.out / "campaign-tdms")], capture_output=True, text=True, check=True)
    same = json.loads(p.stdout)
    results["max_rel_difference_vs_csv"] = same
    print(f"reductions of the Parquet and TDMS records against the CSV's, max relative difference over "
          f"{same['runs']} runs: parquet {same['parquet']:.3g}, tdms {same['tdms']:.3g}")
    # 4. peak memory of process (defaults) at --runs and at --memory runs
    sizes = [args.runs] + ([args.memory] if args.memory else [])
    for n in sizes:
        c = camp if n == args.runs else build(args.out / f"campaign-{n}", n)
        for suf in ("", "-wal", "-shm"):
            Path(f"{db}{suf}").unlink(missing_ok=True)
        t0 = time.perf_counter()
        mb = peak_rss(exe + ["process", str(c), "--db", str(db), "--reports", str(args.out / "reports"), "--json"])
        wall = time.perf_counter() - t0
        results[f"peak_rss_mb_{n}"] = mb
        results[f"process_s_{n}"] = wall
        print(f"process on {n} wind copies: peak RSS {mb:.0f} MB (largest process: the parent or one worker), "
              f"{wall:.1f} s")
    (args.out / "bench_campaign.json").write_text(json.dumps(results, indent=1))
    print(f"results: {args.out / 'bench_campaign.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
