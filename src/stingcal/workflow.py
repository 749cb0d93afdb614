"""The whole workflow for one campaign, and report writing: orchestration over the store, no physics.

``process_campaign``: import -> bench fit -> tare fit -> approve both -> reduce every
run with the versions in effect at its time -> (with ``amend``: diagnose against those
versions, amend them with what is found, approve, reduce again; repeat while a new finding
is accepted, at most three rounds) -> audit and campaign reports.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from .batch import context, default_workers, pool_map
from .constants import CONSTANT_FIELDS
from .demod import demod_record
from .effects import parameter_file_keys
from .errors import InputDataError, Problem
from .formats import load_campaign, read_rig_and_bench, single_threaded_reading
from .paths import output_path
from .reports import audit_html, campaign_html
from .store.history import history_report
from .store.queries import summary_values
from .store.identity import RunKey
from .store.repository import Store

__all__ = ["process_campaign", "process_history", "demo_plan", "write_audit", "write_campaign_report",
           "constants_json", "MAX_AMEND_ROUNDS", "AUDIT_CHOICES", "flagged"]

#: ``--audits``: ``flagged`` writes an audit for each run whose result carries a warning of its own
AUDIT_CHOICES = ("all", "flagged", "none")

_EXTRA_UNITS = {"zero_b": "zero_b_V", "zero_f": "zero_f_V", "zero_s": "zero_s_V"}
#: rounds of diagnose-amend-reduce that ``process --amend`` runs at most
MAX_AMEND_ROUNDS = 3
#: audits per worker below which they are written in this process (a pool costs more than a few pages)
_MIN_POOL_AUDITS = 4


def constants_json(constants: dict[str, dict]) -> dict[str, dict]:
    """Calibration constants keyed by their unit-suffixed names, each ``{"value", "stderr"}``."""
    names = {**CONSTANT_FIELDS, **_EXTRA_UNITS, **parameter_file_keys()}
    return {names.get(k, k): {"value": v["value"], "stderr": v["stderr"]} for k, v in constants.items()}


def write_audit(store: Store, run_id: str | RunKey, path: str | Path, calset=None, assets: str | Path | None = None,
                rig_id: str | None = None, test_id: str | None = None) -> Path:
    """Write the HTML audit report of a reduced run (``rig_id``/``test_id``: which run the id names when it
    alone is ambiguous, as :meth:`Store.audit_data`).

    ``calset``: the calibration refitted from the stored sessions (refitted here when not given).
    ``assets``: a folder beside ``path`` shared by a campaign's audits (the versions' plots, made
    once); None writes one self-contained file.
    """
    # deferred for start-up time: statsmodels
    from .calibration import calibrate

    data = store.audit_data(run_id, rig_id, test_id)
    if calset is None:
        terms = tuple(t["term"] for t in data["calibration"]["terms"])
        calset = calibrate(data["bench_sessions"], terms=terms)
    rec = data["record"]
    dm = demod_record(rec.t_s, rec.channels, rec.header.technique)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    href = None if assets is None else Path(assets).relative_to(path.parent).as_posix()
    path.write_text(audit_html(data, dm, calset, assets, href or "assets"), encoding="utf-8")
    return path


def audit_name(row: dict) -> str:
    """The file name of a run's audit page: ``audit_RUN.html``, ``audit_TEST_RUN.html`` in a test entry."""
    return f"audit_{row['test_id']}_{row['run_id']}.html" if row.get("test_id") else f"audit_{row['run_id']}.html"


def write_campaign_report(rows: list[dict], path: str | Path, title: str, failures: list[dict] | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(campaign_html(rows, title, failures), encoding="utf-8")
    return path


def flagged(row: dict) -> bool:
    """Whether a reduced run carries a warning of its own (beyond its versions' warnings, which the
    campaign report states once for every run reduced with them)."""
    shared = set(row.get("version_warnings", ()))
    return any(w not in shared for w in row.get("warnings", []))


def _reduce_all(store: Store, rig: Any, runs: list[Any], say: Callable[[str], None], workers: int,
                failures: list[dict] | None = None) -> list[dict]:
    """Reduce the runs (record summaries of ``rig``'s campaign, in campaign order); rows for the JSON and the
    reports (each with the test entry, ``test_id``, when the campaign names one).

    A run that cannot be reduced is stored as failed and listed in ``failures``; the others go on."""
    results = store.reduce_many([RunKey(r.header.run_id, rig.rig_id, rig.test_id) for r in runs], workers=workers,
                                progress=say, prepared={r.header.run_id: r for r in runs}, keep_going=True,
                                force=False, reductions=False)
    rows = []
    for r, out in zip(runs, results):
        if out.status == "failed":
            if failures is not None:
                failures.append({"run_id": out.run_id, **_entry(rig), "reason": out.reason})
            continue
        lk = out.lookup
        d = dict(out.results)
        flow = r.header.flow
        d.update(_entry(rig))
        d.update(recorded_at=r.header.recorded_at.isoformat(), mach=flow.mach if flow else None,
                 alpha_m_deg=math.degrees(flow.alpha_m_rad) if flow else None,
                 versions=f"{lk.calibration} + {lk.tare}", lookup=list(lk.explanation),
                 version_warnings=list(lk.version_warnings))
        rows.append(d)
    return rows


def _entry(rig: Any) -> dict[str, str]:
    """A campaign's test entry as its rows carry it (nothing when it names none)."""
    return {"test_id": rig.test_id} if rig.test_id else {}


def _audit_one(task: tuple[Any, str, str | None]) -> str:
    """Write one audit page in a worker, through the worker's own connection to the store."""
    ctx = context()
    run_id, path, cal_label = task
    store = ctx.get("store")
    if store is None:
        store = ctx["store"] = Store(ctx["db_url"])
    calset = ctx["calsets"].get(cal_label)
    return str(write_audit(store, run_id, path, calset, assets=ctx["assets"]))


def run_audits(tasks: Sequence[tuple[Any, str, str | None]], calsets: dict[str, Any], assets: str | Path,
               workers: int, db_url: str) -> Iterator[str]:
    """Write audit pages ``(run, path, calibration label)`` (``run``: an id or a :class:`RunKey`) in ``workers``
    processes, each reading the
    store through its own connection; the written paths, in the tasks' order.

    ``calsets``: the calibration fits behind the versions (for the plots), handed to each worker once;
    ``assets``: the campaign's shared plot folder, whose versions' plots must already be there (the
    caller writes one audit of each version pair first, so that no two workers make the same plots).
    """
    ctx = {"calsets": calsets, "assets": str(assets), "db_url": db_url, "store": None}
    with pool_map(workers, len(tasks), ctx, init=single_threaded_reading) as pmap:
        yield from pmap(_audit_one, tasks)


def _write_audits(store: Store, rig_id: str, rows: list[dict], rep: Path, calsets: dict[str, Any], workers: int,
                  say: Callable[[str], None]) -> list[str]:
    """The audit pages of ``rows`` (run order kept), sharing ``rep/assets``.  The first audit of each version
    pair is written here (it makes that pair's plots in the shared folder); with more than a few left and
    ``workers`` > 1 the rest are written in worker processes."""
    tasks = [(RunKey(r["run_id"], rig_id, r.get("test_id", "")), str(output_path(rep, audit_name(r))),
              r["versions"].split(" + ")[0]) for r in rows]
    pairs = {r["versions"]: i for i, r in reversed(list(enumerate(rows)))}  # the first row of each pair
    written: dict[int, str] = {}
    for i in sorted(pairs.values()):
        rid, path, cal = tasks[i]
        written[i] = str(write_audit(store, rid, path, calsets.get(cal), assets=rep / "assets"))
        say(f"report {rid.run_id}")
    rest = [i for i in range(len(tasks)) if i not in written]
    many = workers > 1 and len(rest) >= _MIN_POOL_AUDITS * workers
    if many:
        db_url = store.engine.url.render_as_string(hide_password=False)
        outs = run_audits([tasks[i] for i in rest], calsets, rep / "assets", workers, db_url)
    else:
        outs = (str(write_audit(store, tasks[i][0], tasks[i][1], calsets.get(tasks[i][2]), assets=rep / "assets"))
                for i in rest)
    for i, path in zip(rest, outs):
        written[i] = path
        say(f"report {tasks[i][0].run_id}")
    return [written[i] for i in range(len(tasks))]


def _tare_json(label: str, tf: Any) -> dict[str, Any]:
    return {"version": label, "omega_nf_rad_per_s": _vs(tf.omega_nf, tf.omega_nf_se),
            "I_y_slugft2": _vs(tf.I_y, tf.I_y_se),
            "M_thetadot_f_ftlbs_per_rad": _vs(tf.M_thetadot_f, tf.M_thetadot_f_se),
            "J_t_slugft2": None if tf.J_t is None else _vs(tf.J_t, tf.J_t_se),
            "sting_source": tf.sting_source,
            "one_I_y": {"consistent": tf.one_I_y, "p_value": tf.p_one_I_y, "chi2": tf.chi2, "dof": tf.dof,
                        "birge_ratio": math.sqrt(max(tf.chi2 / tf.dof, 1.0)) if tf.dof else 1.0},
            "rigid_sting_omega_nf_rad_per_s": tf.rigid.omega_nf if tf.rigid else None,
            "terms": list(tf.terms), "parameters": tf.parameters(), "warnings": list(tf.warnings),
            "notes": list(tf.notes)}


def process_campaign(store: Store, folder: str | Path, reports: str | Path | None = None,
                     progress: Callable[[str], None] | None = None, amend: bool = False,
                     alpha: float = 0.01, workers: int | None = None, audits: str = "flagged",
                     on_record: Callable[[str], None] | None = None, accept_proposals: bool = False,
                     override: str | None = None) -> dict[str, Any]:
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
    workers : processes that read and reduce records (default: the machine's cores; 1: this process)
    audits : ``all``, ``flagged`` (runs whose result carries a warning of its own; see :func:`flagged`)
        or ``none``; the campaign report is always written when ``reports`` is given
    on_record : called with each record's run id as the import stores it
    override : the reason to approve the campaign's calibration although a check session fails against it
        (:meth:`~stingcal.store.repository.Store.approve`; recorded, and shown on every reduction with it);
        without it such a calibration is refused and the process stops there, its versions left as drafts

    Records are streamed: each is read, checked, hashed, packed for the store and demodulated
    in a worker, and only its summary kept, so memory does not grow with the campaign (``amend``
    loads the whole campaign for the diagnosis).  A run that cannot be reduced is stored as
    failed and listed in ``failures`` (``{run_id, reason}``); the others are reduced.  Run again
    on the same store, it reuses the stored versions and reductions: a killed process resumes.
    """
    if audits not in AUDIT_CHOICES:
        raise InputDataError(Problem("process", "--audits", f"{audits!r} is not one of {', '.join(AUDIT_CHOICES)}"))
    say = progress or (lambda _label: None)
    workers = default_workers() if workers is None else max(1, int(workers))
    if amend:  # it refits the campaign's bench sessions: refused before anything is written
        _, bench = read_rig_and_bench(Path(folder), [])
        if not [b for b in bench if b.header.purpose != "check"]:
            raise InputDataError(Problem(str(folder), "bench", "--amend refits the campaign's bench sessions and "
                                         "tare; this campaign has no calibration bench sessions (a test entry: "
                                         "process it without --amend)"))
    # the bench fit runs in the import's transaction while the workers read the records
    imp = store.import_campaign(folder, workers=workers, demodulate=True, progress=on_record, fit_bench=True)
    camp = imp.index
    say("imported")
    rig_id, test_id = camp.rig.rig_id, camp.rig.test_id
    bad = {p.file for p in imp.signal_problems}
    # a campaign fits what it holds: bench sessions into a calibration, vacuum and bench runs into a tare (with
    # the campaign's calibration, else the rig's newest); a test entry of wind runs is reduced with the
    # versions in effect.  Versions with the same content as stored ones are reused: a process run again (or
    # after a kill) adds none
    sessions = [s.header.session_id for s in camp.bench if s.header.purpose != "check"]
    cal_label, cs = (imp.calibration or store.fit_bench(rig_id, sessions, reuse=True)) if sessions else (None, None)
    if cal_label:
        say(f"bench fit {cal_label}")
    tare_runs = [r.header.run_id for r in camp.runs
                 if r.header.condition in ("vacuum", "bench") and str(r.source) not in bad]
    tare_label, tf = (store.fit_tare(rig_id, cal_label, tare_runs, reuse=True, test_id=test_id) if tare_runs
                      else (None, None))
    if tare_label:
        say(f"tare fit {tare_label}")
    for label in (cal_label, tare_label):
        if label and store.version_info(label)["state"] == "draft":
            store.approve(label, f"stingcal process {folder}", override=override if label == cal_label else None)
    if amend and not tare_label:
        raise InputDataError(Problem(str(folder), "runs", "--amend refits the campaign's tare; this campaign has no "
                                     "vacuum or bench runs (process it without --amend)"))
    failures: list[dict] = []
    rows = _reduce_all(store, camp.rig, camp.runs, say, workers, failures if not amend else None)
    first = {"calibration": cal_label, "tare": tare_label}
    out: dict[str, Any] = {
        "campaign": str(folder),
        "import": {"rig_id": imp.rig_id, **_entry(camp.rig), "sessions_added": list(imp.sessions_added),
                   "sessions_already_stored": list(imp.sessions_skipped), "runs_added": list(imp.runs_added),
                   "runs_already_stored": list(imp.runs_skipped)},
        "calibration": None if cs is None else {
            "version": cal_label, "constants": constants_json(cs.to_dict()["constants"]),
            "reciprocity": cs.to_dict()["reciprocity"], "warnings": list(cs.warnings), "terms": list(cs.terms)},
        "tare": None if tf is None else _tare_json(tare_label, tf),
        "runs": rows,
        "failures": failures,
    }
    calsets = {cal_label: cs} if cs is not None else {}  # the calibration fits behind the versions, for the plots
    if amend:
        # deferred for start-up time: statsmodels (the finder)
        from .amend import amend as amend_versions

        rounds, amendments = [], []
        full = load_campaign(folder)  # the diagnosis works on the records themselves
        for _ in range(MAX_AMEND_ROUNDS):
            say("diagnosing")
            # the finder reads no store: it is handed the rig's history across its versions
            hist = history_report(store, full.rig.rig_id) if full.rig is not None else None
            res = amend_versions(store, full, alpha, approve=True, reason=f"stingcal process --amend {folder}",
                                 accept_proposals=accept_proposals, history=hist)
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
        rows = _reduce_all(store, camp.rig, camp.runs, say, workers, failures)
        for r in rows:
            r["unamended"] = unamended.get(r["run_id"])
        out.update(runs=rows, amendments=amendments, diagnoses=rounds, unamended_versions=first)
    if reports is not None:
        rep = Path(reports)
        files = [str(write_campaign_report(rows, rep / "campaign.html", f"campaign {folder} (rig {rig_id}"
                                           + (f", test entry {camp.rig.test_id})" if camp.rig.test_id else ")"),
                                           failures))]
        chosen = [r for r in rows if audits == "all" or (audits == "flagged" and flagged(r))]
        files += _write_audits(store, rig_id, chosen, rep, calsets, workers, say)
        out["reports"] = files
    for row in rows:
        row.pop("version_warnings", None)
    return out


def process_history(store: Store, folders: Sequence[str | Path], reports: str | Path | None = None,
                    progress: Callable[[str], None] | None = None, workers: int | None = None,
                    audits: str = "none") -> list[dict[str, Any]]:
    """Process a rig's campaign folders one after another, in the order given (time order: a history's
    :func:`~stingcal.simulator.history.history_folders`): each calibration campaign's bench fit and tare as
    it comes, approved, each test entry's runs reduced with the versions in effect at their times.

    ``reports``: each campaign's ``campaign.html`` goes into ``reports/<folder name>/``.  Returns one
    summary per campaign: ``{"campaign", "test_id", "calibration", "tare"`` (the versions it made, or None),
    ``"runs"`` (reduced), ``"warned"`` (runs whose result carries a warning), ``"failures"``, ``"result"``
    (the full :func:`process_campaign` result)}.
    """
    out = []
    for folder in folders:
        folder = Path(folder)
        res = process_campaign(store, folder, None if reports is None else Path(reports) / folder.name,
                               progress=progress, workers=workers, audits=audits)
        out.append({"campaign": folder.name, "test_id": res["import"].get("test_id", ""),
                    "calibration": (res["calibration"] or {}).get("version"),
                    "tare": (res["tare"] or {}).get("version"), "runs": len(res["runs"]),
                    "warned": sum(bool(r.get("warnings")) for r in res["runs"]), "failures": res["failures"],
                    "result": res})
    return out


def _vs(v: float, se: float) -> dict[str, float]:
    return {"value": v, "stderr": se}


def demo_plan(store: Store, rig_id: str, points: int = 6) -> dict[str, Any]:
    """What the demo ends with: a bench plan for the rig's first wind run's damping derivative (else
    ``M_theta_f``), the points and what they would buy (:func:`stingcal.plan.campaign.bench_plan`)."""
    # deferred for start-up time: statsmodels (a plan refits the calibration in memory)
    from .plan.campaign import bench_plan

    plan, inp = bench_plan(store, rig_id, points=points)
    return {**plan.to_dict(), "calibration": inp.calibration, "tare": inp.tare}
