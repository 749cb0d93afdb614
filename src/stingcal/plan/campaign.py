"""Plans from a store: the versions in effect, the sessions behind them, the rig's policy, then the plan.

The calibration in effect is the rig's newest approved calibration (by effective time) that is not
retired, else its newest version (the plan says it is a draft); a run target takes the calibration and
tare the run is reduced with (:meth:`stingcal.store.repository.Store.lookup`).  The calibration is
refitted in memory from its stored sessions with its terms (what ``bench fit`` stored: the same
sessions, the same fit), which gives the regressions the design needs.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ..calibration import CalibrationSet, calibrate
from ..errors import InputDataError, Problem, RecordNotFound
from ..formats import BenchSession, write_bench
from ..reduction import default_sting_source
from ..store.repository import Store
from .decide import check_decide, plan_decide
from .bench import BenchPlanResult, plan_bench, points_by_kind, simulate_plan, template_sessions
from .target import Target, constant_target, run_target
from .records import RecordsPlan, plan_records, records_share, simulate_records_plan
from .wind import WindPlan, plan_wind

__all__ = ["PlanInputs", "calibration_in_effect", "plan_inputs", "bench_plan", "write_templates", "wind_plan",
           "records_plan", "decide_plan"]


@dataclass
class PlanInputs:
    """What a bench plan starts from: the calibration (refitted), its sessions, the target, the full scales."""

    rig_id: str
    calibration: str
    state: str
    tare: str | None
    cs: CalibrationSet
    sessions: list[BenchSession]
    target: Target
    full_scale: dict[str, float]


def _in_effect(store: Store, rig_id: str, key: str) -> tuple[str, str]:
    """``(label, state)`` of the rig's ``key`` (``calibration`` or ``tare``) in effect now, as ``stingcal
    status`` defines it (:mod:`stingcal.store.status`: the latest approved one, else the latest; a tare fitted
    with the calibration in effect)."""
    row = store.status(rig_id)[0][key]
    if row is None:
        fit = "bench fit" if key == "calibration" else "tare fit"
        raise RecordNotFound(f"no {key} version in effect for rig {rig_id!r}: run 'stingcal {fit} --rig {rig_id}' "
                             "first")
    return row["version"], row["state"]


def calibration_in_effect(store: Store, rig_id: str) -> tuple[str, str]:
    """``(label, state)`` of the rig's calibration in effect (:func:`_in_effect`)."""
    return _in_effect(store, rig_id, "calibration")


def _default_target(store: Store, rig_id: str, test_id: str | None = None) -> tuple[str, str | None]:
    """The damping derivative of the rig's first wind run (of test entry ``test_id`` when given), with that
    run's test entry; else ``M_theta_f``."""
    for run in store.list_runs():
        if run.get("rig_id") == rig_id and run.get("condition") == "wind" and \
                test_id in (None, run.get("test_id", "")):
            return f"Cmq_plus_Cmalphadot@{run['run_id']}", run.get("test_id", "")
    return "M_theta_f", test_id


def plan_inputs(store: Store, rig_id: str, target: str | None = None, calibration: str | None = None,
                test_id: str | None = None) -> PlanInputs:
    """Read what a plan needs: ``target`` is a constant (``K_b``) or ``KEY@RUN`` (``Cmq_plus_Cmalphadot@R-0008``;
    default: the first wind run's damping derivative, else ``M_theta_f``); ``test_id``: the run's test entry
    where its id alone names several of the rig's runs (``""``: the runs of none)."""
    if not target:
        target, test_id = _default_target(store, rig_id, test_id)
    name, _, run_id = target.partition("@")
    tare = None
    if run_id:
        lk = store.lookup(run_id, calibration, rig_id=rig_id, test_id=test_id)
        cal, tare = lk.calibration, lk.tare
        state = next((v["state"] for v in store.list_versions() if v["version"] == cal), "draft")
    elif calibration:
        cal = calibration
        state = next((v["state"] for v in store.list_versions() if v["version"] == cal), "draft")
    else:
        cal, state = calibration_in_effect(store, rig_id)
    info = store.version_info(cal)
    if info["rig_id"] != rig_id:
        raise InputDataError(Problem("--calibration", cal, f"is a calibration of rig {info['rig_id']}, not {rig_id}"))
    sessions = store.bench_sessions(rig_id, info["sessions"])
    cs = calibrate(sessions, None, tuple(info["terms"]))
    if run_id:
        record, model, plane, gage = store.run_record(run_id, rig_id, test_id)
        tg = run_target(cs, store.constants(cal, tare), record, model, name, plane=plane,
                        sting=default_sting_source(gage, record))
    else:
        tg = constant_target(cs, name)
    policy = store.rig_policy(rig_id)
    return PlanInputs(rig_id, cal, state, tare, cs, sessions, tg, dict(policy.full_scale) if policy else {})


def bench_plan(store: Store, rig_id: str, *, target: str | None = None, points: int = 6, criterion: str = "A",
               calibration: str | None = None, limits: dict[str, float] | None = None, levels: int = 9,
               kinds: list[str] | None = None, simulate: int = 0, seed: int = 0, test_id: str | None = None
               ) -> tuple[BenchPlanResult, PlanInputs]:
    """A bench plan for a rig in the store (:func:`stingcal.plan.bench.plan_bench`), checked by ``simulate``
    repeats when that is not 0 (``test_id``: a ``KEY@RUN`` target's test entry, see :func:`plan_inputs`)."""
    inp = plan_inputs(store, rig_id, target, calibration, test_id)
    plan = plan_bench(inp.cs, inp.sessions, inp.target, points, criterion=criterion, full_scale=inp.full_scale,
                      limits=limits, levels=levels, kinds=kinds)
    if inp.state != "approved":
        plan.notes.append(f"{inp.calibration} is {inp.state}, not approved: the plan is for it all the same")
    if simulate:
        plan.simulation = simulate_plan(inp.cs, inp.sessions, inp.target, points_by_kind(plan.points),
                                        repeats=simulate, seed=seed)
    return plan, inp


def write_templates(plan: BenchPlanResult, inp: PlanInputs, folder: str | Path) -> list[Path]:
    """The plan's sessions to fill in, in the facility format (``folder/PLAN-KIND.csv`` and ``.json``)."""
    pooled: dict[str, Any] = {}
    for s in inp.sessions:
        pooled.setdefault(s.header.kind, s.points)
    return [write_bench(folder, s) for s in template_sessions(plan, inp.rig_id, pooled=pooled)]


def wind_plan(store: Store, rig_id: str, target_stderr: float, key: str = "Cmq_plus_Cmalphadot",
              calibration: str | None = None, tare: str | None = None) -> WindPlan:
    """Repeats per (alpha, Mach) for ``target_stderr`` [target unit] on ``key`` over the rig's wind runs, each
    run with the versions it is reduced with (:func:`stingcal.plan.wind.plan_wind`)."""
    # each run by its identity: the rig's test entries may number their runs alike
    runs = [(r["run_id"], r.get("test_id", "")) for r in store.list_runs()
            if r.get("rig_id") == rig_id and r.get("condition") == "wind"]
    if not runs:
        raise RecordNotFound(f"no wind runs stored for rig {rig_id!r}: import its campaign first")
    fits: dict[str, CalibrationSet] = {}
    targets = []
    for run_id, test_id in runs:
        lk = store.lookup(run_id, calibration, tare, rig_id=rig_id, test_id=test_id)
        if lk.calibration not in fits:
            info = store.version_info(lk.calibration)
            fits[lk.calibration] = calibrate(store.bench_sessions(rig_id, info["sessions"]), None,
                                             tuple(info["terms"]))
        record, model, plane, gage = store.run_record(run_id, rig_id, test_id)
        tg = run_target(fits[lk.calibration], store.constants(lk.calibration, lk.tare), record, model, key,
                        plane=plane, sting=default_sting_source(gage, record))
        # the run as the tables show it: with its test entry when it has one (R-0001 (TF-2))
        targets.append(replace(tg, run_id=f"{run_id} ({test_id})" if test_id else run_id))
    return plan_wind(targets, target_stderr, key)


def records_plan(store: Store, rig_id: str, target: str | None = None, runs: int = 2, seed: int = 0,
                 simulate: int = 0, test_id: str | None = None) -> RecordsPlan:
    """Vacuum records that shrink the tare records' share of ``target`` most (:func:`stingcal.plan.records.
    plan_records`): ``KEY@RUN`` (default: the first wind run's damping derivative), ``I_y`` or ``M_thetadot_f``;
    checked by ``simulate`` repeats (:func:`stingcal.plan.records.simulate_records_plan`) when that is not 0."""
    if not target:
        target, test_id = _default_target(store, rig_id, test_id)
    name, _, run_id = target.partition("@")
    if run_id:
        inp = plan_inputs(store, rig_id, target, test_id=test_id)
        tare, tg = inp.tare, inp.target
        g_tare, fixed, unit, value = dict(tg.g_tare), tg.var_bench + tg.var_run, tg.unit, tg.value
    elif name in ("I_y", "M_thetadot_f"):
        tare, g_tare = _in_effect(store, rig_id, "tare")[0], {name: 1.0}
        unit = {"I_y": "slug-ft^2", "M_thetadot_f": "ft-lb-s/rad"}[name]
    else:
        raise InputDataError(Problem("--target", repr(target), "a records plan's target is KEY@RUN "
                                     "(Cmq_plus_Cmalphadot@R-0008), I_y or M_thetadot_f"))
    info = store.version_info(tare)
    cal_label = info["calibration"]
    read = [store.run_record(k.run_id, k.rig_id, k.test_id) for k in info["run_keys"]]
    recs, models = [r[0] for r in read], [r[1] for r in read]
    plane = read[0][2]
    cal, c = store.constants(cal_label), store.constants(cal_label, tare)
    terms = tuple(t for t in info["terms"] if t != "sting_motion")
    if not run_id:
        value = c.value(name)
        v0 = records_share(recs, models, cal, g_tare, plane=plane, sting=info["sting_source"], terms=terms)
        fixed = max(c.stderr(name) ** 2 - v0, 0.0)
    plan = plan_records(recs, models, cal, c, g_tare, fixed, target=target, unit=unit, value=value, runs=runs,
                        plane=plane, sting=info["sting_source"], terms=terms, seed=seed)
    plan.notes.append(f"tare {tare} (calibration {cal_label}) refitted with its {len(recs)} records and each candidate")
    if simulate:
        plan.simulation = simulate_records_plan(recs, models, cal, c, g_tare, plan.stderr_fixed ** 2, plan.records,
                                                repeats=simulate, seed=seed, plane=plane, sting=info["sting_source"],
                                                terms=terms)
    return plan


def decide_plan(store: Store, rig_id: str, diagnosis: str, runs: int = 2, seed: int = 0, alpha: float = 0.01,
                simulate: int = 0) -> dict[str, Any]:
    """Records that decide the pairs a stored diagnosis left open (:func:`stingcal.plan.decide.plan_decide`),
    on the rig's campaign as the store holds it and the calibration the diagnosis was made against; with
    ``simulate`` each pair's records are done that many times on the simulator at H1's estimates and the
    finder rerun (``realised``: how often it decided each side).  ``alpha``: the diagnosis's level."""
    info = store.diagnosis_result(diagnosis)
    if info["rig_id"] != rig_id:
        raise InputDataError(Problem("--decide", diagnosis, f"is a diagnosis of rig {info['rig_id']}, not {rig_id}"))
    camp = store.stored_campaign(rig_id)
    constants = store.constants(info["calibration"]) if info["calibration"] else None
    plan, planned, state = plan_decide(camp, info["result"], tuple(info["baseline"]), constants=constants,
                                       alpha=alpha, runs=runs, seed=seed, label=diagnosis)
    d = plan.to_dict()
    d["calibration"], d["tare"] = info["calibration"], info["tare"]
    if simulate:
        for pair, (h, specs) in zip(d["pairs"], planned):
            pair["realised"] = check_decide(state, h, specs, simulate, seed)
            pair["realised"]["predicted_power_H1"] = pair["power_after"]["H1"]
        d["notes"].append(f"--simulate: the planned records made {simulate} times on the simulator at H1's "
                          "estimates with fresh noise, the finder rerun with them added each time")
    return d
