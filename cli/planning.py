"""What to measure next: ``plan bench``, ``plan wind`` and ``plan records`` (a tare target, or ``--decide DIAG``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from stingcal.errors import InputDataError, Problem

from .common import DB_HELP, TEST_HELP, _store, app, domain_errors, emit_json, err, out
from .tables import print_plan

plan_app = typer.Typer(help="What to measure next: bench points, wind repeats, records (for a tare target or to "
                       "decide a diagnosis's open hypotheses).", no_args_is_help=True,
                       rich_markup_mode=None)
app.add_typer(plan_app, name="plan")


def _parse_limits(limits: list[str]) -> dict[str, float]:
    """``COLUMN=VALUE`` pairs (canonical bench columns, base units)."""
    out_: dict[str, float] = {}
    for item in limits:
        col, sep, val = item.partition("=")
        try:
            out_[col.strip()] = float(val)
        except ValueError:
            sep = ""
        if not sep:
            raise InputDataError(Problem("--limit", repr(item), "expected COLUMN=VALUE in base units, e.g. "
                                         "applied_moment_ftlb=15"))
    return out_


@plan_app.command("bench")
@domain_errors
def plan_bench(rig: str = typer.Option(..., help="the rig in the store"),
               target: str = typer.Option(None, help="a constant (K_b, M_theta_f, dz_dF...) or KEY@RUN "
                                                     "(Cmq_plus_Cmalphadot@R-0008; default: the first wind run's)"),
               points: int = typer.Option(6, "--points", help="how many points to add"),
               criterion: str = typer.Option("A", help="A: the target's variance; D: the determinant of the "
                                                       "information of the regressions it depends on"),
               calibration: str = typer.Option(None, help="plan for this calibration (default: the one in effect)"),
               limits: list[str] = typer.Option([], "--limit", help="COLUMN=VALUE: the largest load to plan at "
                                                "[base units]; beyond the policy's full scale is refused"),
               kinds: list[str] = typer.Option([], "--kind", help="only these session kinds"),
               levels: int = typer.Option(9, help="levels per load in the candidate grid"),
               simulate: bool = typer.Option(False, "--simulate", help="check the plan by simulating it"),
               repeats: int = typer.Option(100, help="--simulate: how many times"),
               seed: int = typer.Option(0, help="--simulate: the noise's seed"),
               out_dir: Path = typer.Option(None, "--out", help="write the planned sessions to fill in here"),
               test: str = typer.Option(None, "--test", help=TEST_HELP),
               db: str = typer.Option(None, "--db", help=DB_HELP),
               as_json: bool = typer.Option(False, "--json")) -> None:
    """The bench points that shrink a target's standard error most, as sessions to fill in."""
    # deferred for start-up time: numpy, statsmodels
    from stingcal.plan.campaign import bench_plan, write_templates

    st = _store(db)
    plan, inp = bench_plan(st, rig, target=target, points=points, criterion=criterion, calibration=calibration,
                           limits=_parse_limits(limits), levels=levels, kinds=kinds or None,
                           simulate=repeats if simulate else 0, seed=seed, test_id=test)
    d = plan.to_dict()
    d["calibration"], d["tare"] = inp.calibration, inp.tare
    if out_dir:
        d["sessions_written"] = [str(p) for p in write_templates(plan, inp, out_dir)]
    if as_json:
        emit_json(d)
        return
    print_plan(d)
    for p in d.get("sessions_written", []):
        err.print(f"session to fill in: {p} (readings empty: 'stingcal check' refuses it until they are read)")


@plan_app.command("wind")
@domain_errors
def plan_wind(rig: str = typer.Option(..., help="the rig in the store"),
              target_stderr: float = typer.Option(..., "--target-stderr", help="the standard error wanted on the "
                                                  "mean of each condition [the target's unit, 1/rad for "
                                                  "Cmq_plus_Cmalphadot]"),
              target: str = typer.Option("Cmq_plus_Cmalphadot", help="the reduced number"),
              calibration: str = typer.Option(None, help="pin the calibration (with --tare)"),
              tare: str = typer.Option(None, help="pin the tare (with --calibration)"),
              db: str = typer.Option(None, "--db", help=DB_HELP),
              as_json: bool = typer.Option(False, "--json")) -> None:
    """Repeats per alpha and Mach for a target uncertainty, and what repeats cannot shrink (the versions' share)."""
    # deferred for start-up time: numpy, statsmodels
    from stingcal.plan.campaign import wind_plan

    d = wind_plan(_store(db), rig, target_stderr, target, calibration, tare).to_dict()
    if as_json:
        emit_json(d)
        return
    u = d["unit"]
    t = Table(title=f"repeats for a standard error of {d['target_stderr']:.3g} {u} on {d['target']} "
                    f"(each condition's mean; shares in {u})")
    for c in ("alpha [deg]", "Mach", "runs", "repeats needed", "to add", f"stderr now [{u}]", f"after [{u}]",
              f"bench [{u}]", f"tare [{u}]", f"per run [{u}]"):
        t.add_column(c)
    for p in d["points"]:
        t.add_row(f"{p['alpha_deg']:g}", f"{p['mach']:g}", ", ".join(p["runs"]),
                  "unreachable" if p["repeats_needed"] is None else str(p["repeats_needed"]),
                  "" if p["repeats_to_add"] is None else str(p["repeats_to_add"]), f"{p['stderr_now']:.3g}",
                  f"{p['stderr_after']:.3g}", f"{p['stderr_bench']:.3g}", f"{p['stderr_tare']:.3g}",
                  f"{p['stderr_per_run']:.3g}")
    out.print(t)
    err.print("bench and tare shares are common to every repeat (the versions'): repeats cannot shrink them")
    for n in d["notes"]:
        err.print(f"note: {n}")


@plan_app.command("records")
@domain_errors
def plan_records(rig: str = typer.Option(..., help="the rig in the store"),
                 target: str = typer.Option(None, help="KEY@RUN (Cmq_plus_Cmalphadot@R-0008; default: the first "
                                                       "wind run's), I_y or M_thetadot_f"),
                 runs: int = typer.Option(2, "--runs", help="how many records to add (with --decide: per pair)"),
                 decide: str = typer.Option(None, "--decide", help="DIAG-nnnn: records that decide the hypotheses "
                                            "this stored diagnosis left open (unresolved findings, uncertain "
                                            "channels, effects just below threshold), by predicted power"),
                 alpha: float = typer.Option(0.01, help="--decide: the diagnosis's campaign-wide level"),
                 simulate: bool = typer.Option(False, "--simulate", help="check the plan on the simulator at the "
                                               "estimates: the tare refitted (a target), or the finder rerun "
                                               "with the records added (--decide)"),
                 repeats: int = typer.Option(100, help="--simulate: how many times (each reruns the finder: "
                                             "seconds each)"),
                 seed: int = typer.Option(0, help="the candidates' simulated noise"),
                 out_file: Path = typer.Option(None, "--out", help="write the run list here (CSV)"),
                 test: str = typer.Option(None, "--test", help=TEST_HELP),
                 db: str = typer.Option(None, "--db", help=DB_HELP),
                 as_json: bool = typer.Option(False, "--json")) -> None:
    """Vacuum records that shrink the tare's share of a target's standard error most, with the predicted gain;
    with --decide, the records that tell apart a diagnosis's open hypotheses, with the predicted power."""
    # deferred for start-up time: numpy, scipy
    from stingcal.plan.campaign import decide_plan, records_plan

    if decide:
        if target:
            raise InputDataError(Problem("--target", target, "--decide plans for the diagnosis's hypotheses, not "
                                         "a target: give one of them"))
        _plan_decide(decide_plan(_store(db), rig, decide, runs, seed, alpha, repeats if simulate else 0),
                     out_file, as_json)
        return

    d = records_plan(_store(db), rig, target, runs, seed, repeats if simulate else 0, test_id=test).to_dict()
    cols = ("run_id", "technique", "condition", "frequency_ratio", "frequency_hz", "amplitude_deg", "duration_s",
            "sample_rate_hz", "stderr_after_predicted")
    if out_file:
        import csv

        with open(out_file, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow([f"{c}_{d['unit']}" if c == "stderr_after_predicted" else c for c in cols])
            for r in d["records"]:
                w.writerow(["" if r.get(c) is None else r[c] for c in cols])
        d["run_list"] = str(out_file)
    if as_json:
        emit_json(d)
        return
    u = d["unit"]
    t = Table(title=f"vacuum records to add for {d['target']} (frequency as a ratio of omega_nf)")
    for c in ("run", "technique", "ratio", "frequency [Hz]", "amplitude [deg]", "duration [s]",
              f"stderr after [{u}]"):
        t.add_column(c)
    for r in d["records"]:
        t.add_row(r["run_id"], r["technique"], "" if r["frequency_ratio"] is None else f"{r['frequency_ratio']:g}",
                  "" if r["frequency_hz"] is None else f"{r['frequency_hz']:.4g}", f"{r['amplitude_deg']:.3g}",
                  f"{r['duration_s']:.3g}", f"{r['stderr_after_predicted']:.3g}")
    out.print(t)
    sh = d["shares"]
    out.print(f"{d['target']}: standard error {d['stderr_before']:.3g} {u} now, {d['stderr_after_predicted']:.3g} {u} "
              f"predicted; the tare records' share {sh['tare_records_before']:.3g} -> {sh['tare_records_after']:.3g} "
              f"{u}, what records cannot change {sh['fixed']:.3g} {u}")
    if "stderr_after_realised" in d:
        out.print(f"simulated {d['simulation']['repeats']} times: {d['stderr_after_realised']:.3g} {u} realised "
                  f"(+-{100 * d['realised_rel_uncertainty']:.0f} %) beside {d['stderr_after_predicted']:.3g} {u} "
                  "predicted")
    for n in d["notes"]:
        err.print(f"note: {n}")


def _plan_decide(d: dict[str, Any], out_file: Path | None, as_json: bool) -> None:
    """Print (or write) a --decide plan: per pair its records with the predicted power [probability, 0-1]."""
    cols = ("pair", "run_id", "technique", "condition", "frequency_ratio", "frequency_hz", "amplitude_deg",
            "duration_s", "sample_rate_hz", "power")
    if out_file:
        import csv

        with open(out_file, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for r in d["records"]:
                w.writerow(["" if r.get(c) is None else r[c] for c in cols])
        d["run_list"] = str(out_file)
    if as_json:
        emit_json(d)
        return
    for p in d["pairs"]:
        h = p["hypotheses"]
        t = Table(title=f"{d['diagnosis']}: {h['label']} ({h['kind']}; level {h['level']:.3g}): records to add "
                        "(frequency as a ratio of omega_nf)")
        for c in ("run", "technique", "ratio", "frequency [Hz]", "amplitude [deg]", "duration [s]",
                  "power after [0-1]", "lambda after [whitened]"):
            t.add_column(c)
        for r in p["records"]:
            t.add_row(r["run_id"], r["technique"], "" if r["frequency_ratio"] is None else f"{r['frequency_ratio']:g}",
                      "" if r["frequency_hz"] is None else f"{r['frequency_hz']:.4g}", f"{r['amplitude_deg']:.3g}",
                      f"{r['duration_s']:.3g}", f"{r['power']:.2f}",
                      ", ".join(f"{k} {v:.3g}" for k, v in r["lambda"].items()))
        out.print(t)
        out.print(f"power (probability of deciding it right) {p['power_before']['min']:.2f} with the records taken, "
                  f"{p['power_after']['min']:.2f} with these; if H1 is true {p['power_after']['H1']:.2f}, if H0 "
                  f"{p['power_after']['H0']:.2f}")
        if "realised" in p:
            r = p["realised"]
            out.print(f"simulated {r['repeats']} times at H1's estimates: decided H1 {r['decided']['H1']}, H0 "
                      f"{r['decided']['H0']}, open {r['decided']['open']} (rate {r['decided_H1_rate']:.2f} beside "
                      f"the predicted {p['power_after']['H1']:.2f})")
    if not d["pairs"]:
        out.print(f"{d['diagnosis']}: nothing open to decide")
    for n in d["notes"]:
        err.print(f"note: {n}")
