"""The whole workflow for one campaign, and report writing: orchestration over the store, no physics.

``process_campaign``: import -> bench fit -> tare fit -> approve both -> reduce every
run with the versions in effect at its time -> (with ``amend``: diagnose against those
versions, amend them with what is found, approve, reduce again; repeat while a new finding
is accepted, at most three rounds) -> audit and campaign reports.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

from .amend import amend as amend_versions
from .calibration import calibrate
from .constants import CONSTANT_FIELDS
from .demod import demod_forced, demod_free
from .formats import load_campaign
from .reports import audit_html, campaign_html
from .store.queries import summary_values
from .store.repository import Store

__all__ = ["process_campaign", "write_audit", "write_campaign_report", "constants_json", "MAX_AMEND_ROUNDS"]

_EXTRA_UNITS = {"zero_b": "zero_b_V", "zero_f": "zero_f_V", "zero_s": "zero_s_V"}
#: rounds of diagnose-amend-reduce that ``process --amend`` runs at most
MAX_AMEND_ROUNDS = 3


def constants_json(constants: dict[str, dict]) -> dict[str, dict]:
    """Calibration constants keyed by their unit-suffixed names, each ``{"value", "stderr"}``."""
    from .effects import parameter_file_keys

    names = {**CONSTANT_FIELDS, **_EXTRA_UNITS, **parameter_file_keys()}
    return {names.get(k, k): {"value": v["value"], "stderr": v["stderr"]} for k, v in constants.items()}


def write_audit(store: Store, run_id: str, path: str | Path, calset=None) -> Path:
    """Write the self-contained HTML audit report of a reduced run.

    ``calset``: the calibration refitted from the stored sessions (refitted here when not given).
    """
    data = store.audit_data(run_id)
    if calset is None:
        terms = tuple(t["term"] for t in data["calibration"]["terms"])
        calset = calibrate(data["bench_sessions"], terms=terms)
    rec = data["record"]
    dm = demod_forced(rec.t_s, rec.channels) if rec.header.technique == "forced" else demod_free(rec.t_s, rec.channels)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(audit_html(data, dm, calset), encoding="utf-8")
    return path


def write_campaign_report(rows: list[dict], path: str | Path, title: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(campaign_html(rows, title), encoding="utf-8")
    return path


def _reduce_all(store: Store, camp: Any, say: Callable[[str], None]) -> list[dict]:
    rows = []
    for r in camp.runs:
        red, lk = store.reduce(r.header.run_id)
        d = red.to_dict()
        flow = r.header.flow
        d.update(mach=flow.mach if flow else None, alpha_m_deg=math.degrees(flow.alpha_m_rad) if flow else None,
                 versions=f"{lk.calibration} + {lk.tare}", lookup=list(lk.explanation))
        rows.append(d)
        say(r.header.run_id)
    return rows


def _tare_json(label: str, tf: Any) -> dict[str, Any]:
    return {"version": label, "omega_nf_rad_per_s": _vs(tf.omega_nf, tf.omega_nf_se),
            "I_y_slugft2": _vs(tf.I_y, tf.I_y_se),
            "M_thetadot_f_ftlbs_per_rad": _vs(tf.M_thetadot_f, tf.M_thetadot_f_se),
            "J_t_slugft2": None if tf.J_t is None else _vs(tf.J_t, tf.J_t_se),
            "sting_source": tf.sting_source,
            "one_I_y": {"consistent": tf.one_I_y, "p_value": tf.p_one_I_y},
            "rigid_sting_omega_nf_rad_per_s": tf.rigid.omega_nf if tf.rigid else None,
            "terms": list(tf.terms), "parameters": tf.parameters(), "warnings": list(tf.warnings),
            "notes": list(tf.notes)}


def process_campaign(store: Store, folder: str | Path, reports: str | Path | None = None,
                     progress: Callable[[str], None] | None = None, amend: bool = False,
                     alpha: float = 0.01) -> dict[str, Any]:
    """Run the whole workflow on a campaign folder; returns the JSON-ready summary.

    Parameters
    ----------
    store : the store to write to (its schema must be current)
    folder : the campaign folder (validated before anything is written)
    reports : folder for the HTML reports (none written when None)
    progress : called with a label as each step or run finishes
    amend : close the loop: diagnose against the versions, amend and approve them, reduce again, while
        a new finding is accepted (at most :data:`MAX_AMEND_ROUNDS`); the run keys then hold the
        amended numbers and each run's ``unamended`` the first pass's
    alpha : the diagnoses' campaign-wide false-alarm level
    """
    say = progress or (lambda _label: None)
    camp = load_campaign(folder)
    imp = store.import_campaign(folder)
    say("imported")
    rig_id = camp.rig.rig_id
    cal_label, cs = store.fit_bench(rig_id, [s.header.session_id for s in camp.bench])
    say(f"bench fit {cal_label}")
    tare_runs = [r.header.run_id for r in camp.runs if r.header.condition in ("vacuum", "bench")]
    tare_label, tf = store.fit_tare(rig_id, cal_label, tare_runs)
    say(f"tare fit {tare_label}")
    store.approve(cal_label, f"stingcal process {folder}")
    store.approve(tare_label, f"stingcal process {folder}")
    rows = _reduce_all(store, camp, say)
    first = {"calibration": cal_label, "tare": tare_label}
    out: dict[str, Any] = {
        "campaign": str(folder),
        "import": {"rig_id": imp.rig_id, "sessions_added": list(imp.sessions_added),
                   "sessions_already_stored": list(imp.sessions_skipped), "runs_added": list(imp.runs_added),
                   "runs_already_stored": list(imp.runs_skipped)},
        "calibration": {"version": cal_label, "constants": constants_json(cs.to_dict()["constants"]),
                        "reciprocity": cs.to_dict()["reciprocity"], "warnings": list(cs.warnings),
                        "terms": list(cs.terms)},
        "tare": _tare_json(tare_label, tf),
        "runs": rows,
    }
    calsets = {cal_label: cs}  # the calibration fits behind the versions, for the audits' plots
    if amend:
        rounds, amendments = [], []
        for _ in range(MAX_AMEND_ROUNDS):
            say("diagnosing")
            res = amend_versions(store, camp, alpha, approve=True, reason=f"stingcal process --amend {folder}")
            rounds.append(res.to_dict())
            amendments += [a.to_dict() for a in res.amendments]
            say(f"diagnosis {res.record['label']}")
            if not res.amendments:
                break
            if res.calset is not None:
                calsets[res.calibration] = res.calset
                out["calibration"] = {"version": res.calibration,
                                      "constants": constants_json(res.calset.to_dict()["constants"]),
                                      "reciprocity": res.calset.to_dict()["reciprocity"],
                                      "warnings": list(res.calset.warnings), "terms": list(res.calset.terms)}
            out["tare"] = _tare_json(res.tare, res.tarefit)
        unamended = {r["run_id"]: summary_values(r) for r in rows}
        rows = _reduce_all(store, camp, say)
        for r in rows:
            r["unamended"] = unamended[r["run_id"]]
        out.update(runs=rows, amendments=amendments, diagnoses=rounds, unamended_versions=first)
    if reports is not None:
        rep = Path(reports)
        files = [str(write_campaign_report(rows, rep / "campaign.html", f"campaign {folder} (rig {rig_id})"))]
        for r, row in zip(camp.runs, rows):
            files.append(str(write_audit(store, r.header.run_id, rep / f"audit_{r.header.run_id}.html",
                                         calsets.get(row["versions"].split(" + ")[0]))))
            say(f"report {r.header.run_id}")
        out["reports"] = files
    return out


def _vs(v: float, se: float) -> dict[str, float]:
    return {"value": v, "stderr": se}
