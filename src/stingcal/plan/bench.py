"""Bench plans: which points to add to which session kind, what they would buy, and a check by doing them.

:func:`plan_bench` chooses the points (:mod:`stingcal.plan.design`) and predicts the target's standard
error before and after; :func:`template_sessions` turns them into bench sessions to fill in (the
facility format, every reading empty: :func:`stingcal.formats.read_bench` refuses them until they are
read); :func:`simulate_plan` takes the planned points with the simulator on the rig's current estimates
(the same loads as the calibration's sessions, plus the planned ones, with fresh noise at each
regression's residual level), refits the calibration's regressions in memory (least squares on the
same terms, then the constants as :func:`~stingcal.calibration.calibrate` derives them), and gives the target's scatter over the
repeats.  Refitting in memory is what a scratch copy of the store would do (the store refits the same
sessions with :func:`stingcal.calibration.calibrate`), without the copy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from typing import Any

import numpy as np
import pandas as pd

from ..calibration import CalibrationSet, constants_map
from ..errors import InputDataError, Problem
from ..formats import BenchHeader, BenchSession
from ..model import Flexure, Sting
from ..regression_terms import TERMS
from ..simulator.bench import BenchPlan, simulate_bench
from ..simulator.records import Bridges
from .design import (LOAD_COLUMNS, READING_COLUMNS, DesignProblem, check_full_scale, choose_points,
                     design_problem, uniform_points)
from .target import Target

__all__ = ["BenchPlanResult", "plan_bench", "template_sessions", "simulate_plan", "points_by_kind"]


@dataclass
class BenchPlanResult:
    """A bench plan: the points, the target's standard error before and after [target unit].

    The prediction holds each regression's residual variance at its fit's, so it is known as well as
    that: ``predicted_rel_uncertainty`` is its relative standard error (about ``1/sqrt(2 nu)``, ``nu`` the
    residual degrees of freedom behind it, Welch-Satterthwaite over the regressions).
    ``stderr_bench_*`` is the bench constants' share; ``stderr_other`` what the points cannot change
    (a run target's tare records and demodulation; 0 for a constant).  ``points``: one dict per point,
    ``{"kind", "session_id", "point", <load column>: value [base unit]}``.
    """

    target: str
    unit: str
    value: float
    criterion: str
    stderr_before: float
    stderr_after_predicted: float
    stderr_bench_before: float
    stderr_bench_after: float
    stderr_other: float
    points: list[dict[str, Any]]
    ranges: dict[str, dict[str, tuple[float, float]]]
    simulation: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)
    #: the predicted bench share's own relative uncertainty, ``1/sqrt(2 nu)`` (nu: the residual dof behind it)
    predicted_rel_uncertainty: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        u = self.unit
        out = {"target": self.target, "unit": u, "value": self.value, "criterion": self.criterion,
               "stderr_before": self.stderr_before, "stderr_after_predicted": self.stderr_after_predicted,
               "rel_stderr_before_pct": _pct(self.stderr_before, self.value),
               "rel_stderr_after_predicted_pct": _pct(self.stderr_after_predicted, self.value),
               "predicted_rel_uncertainty": self.predicted_rel_uncertainty,
               "shares": {"bench_before": self.stderr_bench_before, "bench_after": self.stderr_bench_after,
                          "other": self.stderr_other, "unit": u},
               "points": self.points,
               "ranges": {k: {c: list(v) for c, v in cols.items()} for k, cols in self.ranges.items()},
               "notes": self.notes}
        if self.simulation:
            out.update(self.simulation)
        return out


def _pct(se: float, v: float) -> float | None:
    return 100.0 * se / abs(v) if v else None


def points_by_kind(points: list[dict[str, Any]]) -> dict[str, pd.DataFrame]:
    """The plan's points as one load frame per kind (base units)."""
    out: dict[str, list[dict]] = {}
    for p in points:
        out.setdefault(p["kind"], []).append({c: v for c, v in p.items() if c not in ("kind", "session_id", "point")})
    return {k: pd.DataFrame(v) for k, v in out.items()}


def plan_bench(cs: CalibrationSet, sessions: list[BenchSession], target: Target, n_points: int = 6, *,
               criterion: str = "A", full_scale: dict[str, float] | None = None,
               limits: dict[str, float] | None = None, levels: int = 9, kinds: list[str] | None = None,
               session_prefix: str = "PLAN") -> BenchPlanResult:
    """The ``n_points`` bench points that shrink ``target``'s variance most.

    Parameters
    ----------
    cs, sessions : the calibration in effect, refitted from its sessions
    target : :func:`~stingcal.plan.target.constant_target` or :func:`~stingcal.plan.target.run_target`
    criterion : ``"A"`` (the target's variance) or ``"D"`` (the information of the regressions it depends on)
    full_scale : the rig's policy full scales [base units, canonical column names]; a point is never
        planned beyond them, a ``limits`` entry beyond them is refused
    levels : levels per load column of the candidate grid
    kinds : restrict to these session kinds
    """
    if n_points < 1:
        raise InputDataError(Problem("--points", str(n_points), "plan at least one point"))
    prob = design_problem(cs, sessions, target.g, full_scale, limits)
    chosen = choose_points(prob, n_points, criterion, levels, kinds)
    count: dict[str, int] = {}
    points = []
    for kind, loads in chosen:
        count[kind] = count.get(kind, 0) + 1
        points.append({"kind": kind, "session_id": f"{session_prefix}-{kind}", "point": count[kind], **loads})
    by_kind = points_by_kind(points)
    for kind, df in by_kind.items():
        check_full_scale(kind, df, full_scale)
    v0, v1 = prob.variance(), prob.variance(by_kind)
    nu = prob.effective_dof(by_kind)
    notes = []
    if not full_scale:
        notes.append("no policy full scale: the ranges are the largest loads the calibration's sessions applied")
    return BenchPlanResult(target.name, target.unit, target.value, criterion,
                           math.sqrt(v0 + target.var_other), math.sqrt(v1 + target.var_other),
                           math.sqrt(v0), math.sqrt(v1), math.sqrt(target.var_other), points, prob.ranges,
                           notes=notes, predicted_rel_uncertainty=1.0 / math.sqrt(2.0 * nu) if nu > 0 else math.inf)


def uniform_variance(cs: CalibrationSet, sessions: list[BenchSession], target: Target, plan: BenchPlanResult,
                     full_scale: dict[str, float] | None = None) -> float:
    """The target's bench variance [unit^2] with as many points per kind as the plan, spread evenly over the
    same ranges (the comparison the benchmark makes)."""
    prob = design_problem(cs, sessions, target.g, full_scale)
    alloc = {k: len(v) for k, v in points_by_kind(plan.points).items()}
    return prob.variance(uniform_points(prob, alloc))


def template_sessions(plan: BenchPlanResult, rig_id: str, started_at: datetime | None = None,
                      pooled: dict[str, pd.DataFrame] | None = None) -> list[BenchSession]:
    """The plan's points as bench sessions to fill in: loads in the facility format, readings empty (NaN,
    written as empty cells), ``time_s`` empty too when the sessions record it (``pooled``: the kind's
    existing points, for which optional columns to carry)."""
    when = started_at or datetime.now(timezone.utc).replace(microsecond=0)
    out = []
    for kind, df in points_by_kind(plan.points).items():
        cols: dict[str, Any] = {"point": np.arange(1, len(df) + 1)}
        old = (pooled or {}).get(kind)
        if old is None or "time_s" in old:
            cols["time_s"] = np.full(len(df), np.nan)
        for c in LOAD_COLUMNS[kind]:
            if c in df:
                cols[c] = df[c].to_numpy(dtype=float)
        if "direction" in df:
            cols["direction"] = df["direction"].to_numpy(dtype=object)
        for c in READING_COLUMNS[kind]:
            cols[c] = np.full(len(df), np.nan)
        sid = next(p["session_id"] for p in plan.points if p["kind"] == kind)
        hdr = BenchHeader(session_id=sid, rig_id=rig_id,
                          kind=kind, started_at=when, operator="",
                          notes=f"planned by stingcal plan bench for {plan.target}: fill in the readings")
        out.append(BenchSession(header=hdr, points=pd.DataFrame(cols)))
    return out


# --------------------------------------------------------------------------- checking a plan by doing it
def refit_coefficients(cs: CalibrationSet, sessions: list[BenchSession], index: dict[tuple[str, str, str], int]
                       ) -> np.ndarray:
    """The stacked coefficients of ``cs``'s regressions refitted on ``sessions`` by least squares: what
    :func:`~stingcal.calibration.calibrate` fits (the same terms, the same pooled points), without its
    design checks and diagnostics (a simulated repeat needs the numbers only)."""
    by_kind: dict[str, list[pd.DataFrame]] = {}
    for s in sessions:
        by_kind.setdefault(s.header.kind, []).append(s.points)
    p = np.zeros(len(index))
    for kind, fl in cs.fits.items():
        df = pd.concat(by_kind[kind], ignore_index=True)
        for f in fl:
            X = np.column_stack([TERMS[t].build(df) for t in f.terms])
            b, *_ = np.linalg.lstsq(X, df[f.response].to_numpy(dtype=float), rcond=None)
            for t, v in zip(f.terms, b):
                p[index[(kind, f.response, t)]] = v
    return p


def estimated_rig(cs: CalibrationSet) -> tuple[Bridges, Flexure, Sting | None]:
    """The simulator's rig at the calibration's estimates (the sting's compliance made symmetric)."""
    v = cs.value
    bridges = Bridges(K_b=v("K_b", 1.0), K_f=v("K_f", 1.0), K_s=v("K_s", 1.0), zero_b=v("zero_b"),
                      zero_f=v("zero_f"), zero_s=v("zero_s"))
    flex = Flexure(M_theta_f=v("M_theta_f", -1.0), dM_theta_f_dN=v("dM_theta_f_dN"), dM_theta_f_dA=v("dM_theta_f_dA"))
    sting = None
    if "sting" in cs.fits and "dz_dF" in cs.names:
        off = 0.5 * (-v("dz_dM") + v("dtheta_s_dF"))
        G = np.array([[-v("dz_dF"), off], [off, v("dtheta_s_dM")]])
        sting = Sting(G=G, m_t=0.0, J_t=1.0, d=v("d"))
    return bridges, flex, sting


def _noise(cs: CalibrationSet, kind: str) -> dict[str, float]:
    """The simulator's noise for a kind at the fits' residual levels [V, ft, rad]."""
    sd = {f.response: f.resid_std for f in cs.fits[kind]}
    if kind == "flexure_stiffness":  # the moment's residual is the flexure reading's noise times dM/dV
        dMdV = abs(cs.value("M_theta_f") * cs.value("K_f"))
        return {"noise_V": sd["applied_moment_ftlb"] / dMdV}
    if kind == "sting":
        return {"noise_V": sd.get("sting_V", 0.0), "z_noise_ft": sd.get("z_ft", 0.0),
                "theta_noise_rad": sd.get("theta_s_rad", 0.0)}
    return {"noise_V": next(iter(sd.values()))}


def _loads3(kind: str, df: pd.DataFrame) -> tuple[tuple[float, float, float], ...]:
    cols = LOAD_COLUMNS[kind]
    arr = np.zeros((len(df), 3))
    for j, c in enumerate(cols):
        if c in df:
            arr[:, j] = df[c].to_numpy(dtype=float)
    return tuple(map(tuple, arr))


def simulate_plan(cs: CalibrationSet, sessions: list[BenchSession], target: Target,
                  points: dict[str, pd.DataFrame], repeats: int = 100, seed: int = 0,
                  truth: tuple[Bridges, Flexure, Sting | None] | None = None,
                  noise: dict[str, dict[str, float]] | None = None) -> dict[str, Any]:
    """Take the calibration's loads plus ``points`` ``repeats`` times with fresh noise, refit, and give the
    target's scatter.

    Parameters
    ----------
    truth : the rig to simulate (default: the calibration's estimates, :func:`estimated_rig`)
    noise : kind -> :class:`~stingcal.simulator.bench.BenchPlan` noise fields (default: the fits' residuals)

    Returns
    -------
    ``{"stderr_after_realised", "realised_rel_uncertainty", "stderr_bench_after_realised", "repeats",
    "seed", "realised_how"}`` [target unit]; a run target's realised standard error adds the share the
    bench cannot change (tare records, demodulation) in quadrature, as predicted: only the bench is redone.
    """
    if repeats < 2:
        raise InputDataError(Problem("--repeats", str(repeats), "a scatter needs at least 2 repeats"))
    if target.evaluate is None:
        raise InputDataError(Problem("plan", target.name, "this target cannot be re-evaluated from new constants"))
    bridges, flex, sting = truth or estimated_rig(cs)
    by_kind: dict[str, list[pd.DataFrame]] = {}
    for s in sessions:
        by_kind.setdefault(s.header.kind, []).append(s.points)
    rng = np.random.default_rng(seed)
    t0 = min(s.header.started_at for s in sessions)
    plans = []
    for kind, frames in by_kind.items():
        old = pd.concat(frames, ignore_index=True)
        new = points.get(kind, pd.DataFrame(columns=list(LOAD_COLUMNS[kind])))
        both = pd.concat([old[[c for c in LOAD_COLUMNS[kind] if c in old]], new[[c for c in new.columns
                                                                               if c in LOAD_COLUMNS[kind]]]],
                         ignore_index=True).fillna(0.0)
        dirs = ()
        if "direction" in old:
            nd = new["direction"].tolist() if "direction" in new else ["load"] * len(new)
            dirs = tuple(old["direction"].tolist() + nd)
        step = float(np.median(np.diff(old["time_s"]))) if "time_s" in old and len(old) > 1 else 0.0
        plans.append(BenchPlan(kind=kind, session_id=f"SIM-{kind}", started_at=t0 + timedelta(hours=len(plans)),
                               levels=(0.0,), loads=_loads3(kind, both), directions=dirs, read_interval_s=step,
                               **(noise or {}).get(kind, _noise(cs, kind))))
    rig_id = sessions[0].header.rig_id
    index, _, fn = constants_map(cs)
    # a kind the target does not depend on keeps its sessions as they are (its noise cannot reach the target)
    prob = design_problem(cs, sessions, target.g)
    moving = {prob.regressions[i].kind for i in prob.relevant()}
    kept = [BenchSession(header=s.header, points=s.points) for s in sessions if s.header.kind not in moving]
    values = []
    for _ in range(repeats):
        sim = kept + [simulate_bench(p, rig_id, bridges, flex, sting if p.kind == "sting" else None, rng=rng)
                      for p in plans if p.kind in moving]
        values.append(target.evaluate(dict(zip(cs.names, fn(refit_coefficients(cs, sim, index))))))
    bench = float(np.std(values, ddof=1))
    total = math.sqrt(bench**2 + target.var_other)
    return {"stderr_after_realised": total, "realised_rel_uncertainty": 1.0 / math.sqrt(2.0 * (repeats - 1)),
            "stderr_bench_after_realised": bench, "repeats": repeats, "seed": seed,
            "realised_how": "the calibration's loads and the planned ones simulated on the rig's current estimates "
                            "with fresh noise at each fit's residual level, refitted in memory"
                            + ("; the tare records' and the run's demodulation share held as predicted"
                               if target.var_other else "")}
