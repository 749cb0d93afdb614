"""The tables several commands print (reduce, show run, process, demo, plan): results, warnings, failures, plans."""

from __future__ import annotations

import sys
from typing import Any

from rich.table import Table

from .common import err, out


def _run_cell(r: dict[str, Any]) -> str:
    """A run as the tables show it: its id, with its test entry when it has one (``R-0001 (TF-2)``)."""
    return f"{r['run_id']} ({r['test_id']})" if r.get("test_id") else r["run_id"]


def _reduce_table(rows: list[dict[str, Any]]) -> Table:
    t = Table(title="reduction (sting-corrected | uncorrected); model: terms applied, ! = warnings below")
    # a coefficient's unit is 1 (dimensionless), said so in its column as every other number's unit is
    for col in ("run", "tech", "cond", "sting", "Gamma [deg]", "D [ft-lb-s/rad]", "D uncorr [ft-lb-s/rad]",
                "M_alpha [ft-lb/rad]", "M_alpha uncorr [ft-lb/rad]", "Cmq+Cmalphadot [1]", "uncorr [1]",
                "Cmalpha [1]", "uncorr [1]", "model"):
        t.add_column(col)

    def f(v: Any, fmt: str = ".4g") -> str:
        return "" if v is None else format(v["value"] if isinstance(v, dict) else v, fmt)

    def pm(v: Any) -> str:
        return "" if v is None else f"{v['value']:.4g} +- {v['stderr']:.2g}"

    for r in rows:
        dk = "Cmq_plus_Cmalphadot" if "Cmq_plus_Cmalphadot" in r else "Cnr_minus_Cnbetadot_cos_alpha"
        sk = "Cmalpha" if "Cmalpha" in r else "Cnbeta_cos_alpha"
        u = r["uncorrected"]
        n_warn = len(r.get("warnings", []))
        model = f"{len(r.get('terms', []))} terms" + (f" !{n_warn}" if n_warn else "")
        t.add_row(_run_cell(r), r["technique"], r["condition"], r["sting"]["source"], f(r["sting"]["Gamma_deg"], ".3f"),
                  pm(r["D_ftlbs_per_rad"]), f(u["D"]), pm(r["M_alpha_ftlb_per_rad"]), f(u["M_alpha"]),
                  pm(r[dk]), f(u.get(dk)), pm(r[sk]), f(u.get(sk)), model)
    return t


#: above this many runs the reduction table is printed as plain fixed-width text (rich's layout costs ms a row)
PLAIN_TABLE_ROWS = 60


def _print_reduce_table(rows: list[dict[str, Any]]) -> None:
    """The reduction table: a rich table for a few runs, plain aligned text for a campaign."""
    if len(rows) <= PLAIN_TABLE_ROWS:
        out.print(_reduce_table(rows))
        return
    head = (f"{'run':<12} {'tech':<6} {'cond':<6} {'sting':<10} {'Gamma[deg]':>10} {'D[ft-lb-s/rad]':>22} "
            f"{'damping coef [1]':>22} {'stiffness coef [1]':>22} {'model':>10}")
    lines = ["reduction (sting-corrected, value +- stderr); model: terms applied, ! = warnings below", head]
    for r in rows:
        dk = "Cmq_plus_Cmalphadot" if "Cmq_plus_Cmalphadot" in r else "Cnr_minus_Cnbetadot_cos_alpha"
        sk = "Cmalpha" if "Cmalpha" in r else "Cnbeta_cos_alpha"
        n_warn = len(r.get("warnings", []))
        model = f"{len(r.get('terms', []))} terms" + (f" !{n_warn}" if n_warn else "")

        def pm(v: Any) -> str:
            return "" if v is None else f"{v['value']:.5g} +- {v['stderr']:.2g}"

        lines.append(f"{_run_cell(r):<12} {r['technique']:<6} {r['condition']:<6} {r['sting']['source']:<10} "
                     f"{r['sting']['Gamma_deg']:>10.3f} {pm(r['D_ftlbs_per_rad']):>22} {pm(r.get(dk)):>22} "
                     f"{pm(r.get(sk)):>22} {model:>10}")
    sys.stdout.write("\n".join(lines) + "\n")


def _who(runs: list[str]) -> str:
    """The runs a message concerns: all of them when few, else how many and a sample."""
    return ", ".join(runs) if len(runs) <= 12 else f"{len(runs)} runs: {', '.join(runs[:3])} ... {runs[-1]}"


def _print_warnings(rows: list[dict[str, Any]]) -> None:
    """Each run's warnings, once per distinct text with the runs that carry it (stderr)."""
    seen: dict[str, list[str]] = {}
    for r in rows:
        for w in r.get("warnings", []):
            seen.setdefault(w, []).append(_run_cell(r))
    for w, runs in seen.items():
        err.print(f"warning ({_who(runs)}): {w}", markup=False)


def _amended_table(rows: list[dict[str, Any]], truth: dict[str, dict[str, float]] | None = None) -> Table:
    """First pass (unamended) beside amended, with each one's distance from the truth when it is known."""
    t = Table(title="first pass (unamended) | amended" + (" | truth (sample_loads/README.md)" if truth else ""))
    cols = ["run", "cond", "quantity", "unamended", "amended", "change [amended se]"]
    if truth:
        cols += ["truth", "unamended - truth [se]", "amended - truth [se]"]
    for c in cols:
        t.add_column(c)
    for r in rows:
        un = r.get("unamended") or {}
        for key in ("D_ftlbs_per_rad", "M_alpha_ftlb_per_rad", "Cmq_plus_Cmalphadot", "Cmalpha",
                    "Cnr_minus_Cnbetadot_cos_alpha", "Cnbeta_cos_alpha"):
            a, b = un.get(key), r.get(key)
            if not a or not b:
                continue
            cells = [_run_cell(r), r["condition"], key, f"{a['value']:.5g} +- {a['stderr']:.2g}",
                     f"{b['value']:.5g} +- {b['stderr']:.2g}",
                     f"{(b['value'] - a['value']) / b['stderr']:.1f}" if b["stderr"] else ""]
            if truth:
                tv = truth.get(r["run_id"], {}).get(key)
                cells += ["" if tv is None else f"{tv:.5g}",
                          "" if tv is None or not a["stderr"] else f"{(a['value'] - tv) / a['stderr']:.1f}",
                          "" if tv is None or not b["stderr"] else f"{(b['value'] - tv) / b['stderr']:.1f}"]
            t.add_row(*cells)
    return t


def _print_failures(failed: list[dict[str, Any]]) -> None:
    """The runs that could not be reduced (stored as failed), one line each, and how many (stderr)."""
    for f in failed:
        err.print(f"FAILED {_run_cell(f)}: {f['reason']}", markup=False)
    if failed:
        err.print(f"{len(failed)} run(s) could not be reduced (stored as failed with the reason); the others were "
                  "reduced", markup=False)


def print_plan(d: dict[str, Any]) -> None:
    """A bench plan (``plan bench``, ``demo``): its points, and the target's standard error before and after."""
    u = d["unit"]
    t = Table(title=f"planned bench points for {d['target']} (loads in base units; criterion {d['criterion']})")
    cols = sorted({c for p in d["points"] for c in p if c not in ("kind", "session_id", "point")})
    for c in ["session", "point", *cols]:
        t.add_column(c)
    for p in d["points"]:
        t.add_row(p["session_id"], str(p["point"]), *[("" if p.get(c) is None else
                                                       f"{p[c]:g}" if isinstance(p[c], float) else str(p[c]))
                                                      for c in cols])
    out.print(t)

    def pct(v: float | None) -> str:
        return "" if v is None else f" ({v:.3g} %)"

    out.print(f"{d['target']} = {d['value']:.6g} {u}: standard error {d['stderr_before']:.3g} {u}"
              f"{pct(d['rel_stderr_before_pct'])} now, {d['stderr_after_predicted']:.3g} {u}"
              f"{pct(d['rel_stderr_after_predicted_pct'])} predicted after these points")
    sh = d["shares"]
    out.print(f"  bench constants' share {sh['bench_before']:.3g} -> {sh['bench_after']:.3g} {u}; "
              f"what bench points cannot change (tare records, demodulation) {sh['other']:.3g} {u}")
    if "stderr_after_realised" in d:
        out.print(f"  simulated {d['repeats']} times: realised {d['stderr_after_realised']:.3g} {u} "
                  f"(+- {100 * d['realised_rel_uncertainty']:.2g} % from the repeats' number)")
    for n in d["notes"]:
        err.print(f"note: {n}")


def _print_status(rows: list[dict[str, Any]]) -> None:
    """``stingcal status``: the versions in effect, their age against the policy, what is due and why."""
    t = Table(title="status: the versions in effect and what is due")
    for c in ("rig", "version", "state", "effective from (UTC)", "age [days]", "wind runs reduced",
              "policy [days / runs]", "due"):
        t.add_column(c)
    for r in rows:
        p = r["policy"] or {}
        lim = (f"{p.get('recalibrate_after_days') or '-'} / {p.get('recalibrate_after_runs') or '-'}"
               if r["policy"] else "no policy")
        for key in ("calibration", "tare"):
            v = r[key]
            if v is None:
                t.add_row(r["rig_id"], f"(no {key})", "", "", "", "", lim, "DUE" if r["due"] else "no")
                continue
            t.add_row(r["rig_id"], v["version"], v["state"], v["effective_from"], f"{v['age_days']:.1f}",
                      str(v["runs_reduced"]), lim, "DUE" if r["due"] else "no")
    out.print(t)
    for r in rows:
        chk = r["last_check"]
        if chk:
            out.print(f"{r['rig_id']}: last check {chk['session']} against {chk['version']}: {chk['verdict']} "
                      f"(worst point {chk.get('worst_error_pct_fs', float('nan')):.3g} % FS, RMS "
                      f"{chk.get('rms_pct_fs', float('nan')):.3g} % FS)", markup=False)
        for why in r["reasons"]:
            out.print(f"{r['rig_id']}: due: {why}", markup=False)
        for note in r["notes"]:
            out.print(f"{r['rig_id']}: {note}", markup=False)

def print_history(rep: dict[str, Any], moved_only: bool = False) -> None:
    """``stingcal history`` (and the demo's year): a table per constant across the versions with the change
    test, the drift detector's verdict, the check sessions.  ``moved_only``: the tables of the constants the
    detector flagged (every constant's verdict is still printed)."""
    rig = rep["rig"]
    det = rep["detector"]
    out.print(f"rig {rig}: {len(rep['versions'])} versions; drift detector false alarms <= "
              f"{100 * det['false_alarm_per_history']:.3g} % per history over {det['constants']} constants; "
              f"change test significant at {100 * det['change_level']:.3g} % per comparison")
    for name, pts in rep["constants"].items():
        unit = rep["units"].get(name, "")
        if moved_only and not rep["drift"][name]["flagged_at"]:
            continue
        t = Table(title=f"{name} [{unit}]")
        for c in ("version", "effective from (UTC)", "state", f"value [{unit}]", f"stderr [{unit}]",
                  f"95 % interval [{unit}]", "change z [se]", "significant"):
            t.add_column(c)
        for p in pts:
            t.add_row(p["version"], p["effective_from"], p["state"], f"{p['value']:.6g}", f"{p['stderr']:.3g}",
                      f"{p['interval95'][0]:.6g} to {p['interval95'][1]:.6g}",
                      "" if p["change_z"] is None else f"{p['change_z']:+.2f}", "yes" if p["significant"] else "")
        out.print(t)
        d = rep["drift"][name]
        if d["flagged_at"]:
            per = " per day" if d["kind"] == "drift" else ""
            out.print(f"  {name}: {d['kind']} flagged at {d['flagged_at']} (alarm at {d['alarm_at']}; "
                             f"{d['statistic']:.2f} times the threshold ({d['threshold']:.2f} se step scan, "
                             f"{d['threshold_trend']:.2f} se trend); estimate {d['estimate']:.4g} {unit}{per})")
        else:
            out.print(f"  {name}: no drift or step flagged")
    for c in rep["checks"]:
        out.print(f"check {c.get('session')}: {c.get('verdict')} against {c.get('version')} ({c.get('checked_at')})")
