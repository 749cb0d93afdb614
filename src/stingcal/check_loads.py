"""Check loads: a check session's readings predicted from a calibration, with prediction intervals and verdicts.

A check-load session (formats sheet, "Check-load sessions") is never fitted: each point's reading is
predicted by the calibration's own regression of that session kind (the same response, the same
terms, :mod:`stingcal.regression_terms`, built from the check session's points), and compared with
what was read.  For a point with design row ``x0`` the prediction's standard error is

    se = sqrt(x0' Cov x0 + s^2)

``Cov`` the regression coefficients' covariance (the block the calibration's joint covariance of its
constants was derived from by the delta method) and ``s^2`` the reading noise the calibration's own
fit estimated (its residual variance); the 95 % and 99.7 % prediction intervals take the t
distribution of the fit's residual degrees of freedom ``dof``.  A point's error is converted to the
load it stands for (the load the reading indicates minus the load applied) and to % of the column's
full scale.

Verdicts (formats sheet, "Rig policy"): a point *fails* when its error exceeds the tolerance in % of
full scale; it is *inconsistent* when its reading is outside its 99.7 % interval.  A session fails when
a point fails; it is *inconsistent* when its errors together fail a test at 1 %: the points of one
session share the coefficients' error, so the test uses their joint covariance
``C = X0 Cov X0' + s^2 I`` and ``e' C^-1 e / n``, which for a correct calibration is F(n, dof)
distributed exactly (normal readings), so that a correct calibration's ten-point check is called
inconsistent 1 % of the time, not the 3 % ten separate 99.7 % intervals would give.

Pure functions over arrays and dataclasses; the store (:mod:`stingcal.store.checks`) finds the
version, its fit and the rig's policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd
import scipy.linalg
import scipy.stats

from .errors import InputDataError, Problem
from .formats.types import DEFAULT_CHECK_TOLERANCE_PCT_FS
from .regression_terms import TERMS
from .session_fits import RegressionFit

__all__ = ["CHECK_RESPONSE", "CHECK_LOAD", "INCONSISTENT_ALPHA", "CheckModel", "PointCheck", "SessionCheck",
           "check_model", "check_session", "full_scale_of", "unit_suffix"]

#: session kind -> the regression a check predicts (the calibration's bridge regression of that kind)
CHECK_RESPONSE = {"beam": "beam_V", "flexure_angle": "flexure_V", "flexure_stiffness": "applied_moment_ftlb",
                  "sting": "sting_V"}
#: session kind -> its main load: the error is converted to it, and to % of its full scale
CHECK_LOAD = {"beam": "applied_moment_ftlb", "flexure_angle": "applied_angle_rad",
              "flexure_stiffness": "applied_moment_ftlb", "sting": "pivot_moment_ftlb"}
#: the level of the whole-session test that calls a session inconsistent
INCONSISTENT_ALPHA = 0.01
#: the two-sided coverage of the wide prediction interval (a point outside it is inconsistent)
WIDE = 0.997
_UNIT_NAMES = {"V": "V", "ftlb": "ft-lb", "rad": "rad", "lb": "lb", "ft": "ft"}


def unit_suffix(column: str) -> str:
    """The unit suffix of a canonical column name (``beam_V`` -> ``V``, ``applied_moment_ftlb`` -> ``ftlb``)."""
    return column.rsplit("_", 1)[-1]


def _unit(column: str) -> str:
    return _UNIT_NAMES.get(unit_suffix(column), unit_suffix(column))


@dataclass(frozen=True)
class CheckModel:
    """One calibration regression as it predicts a check session of its kind.

    Attributes
    ----------
    kind : str             the session kind
    response : str         the regression's response column (the reading predicted; ``flexure_stiffness``: the
                           applied moment the flexure reading indicates)
    terms : tuple          the regression's terms (:data:`stingcal.regression_terms.TERMS`)
    params : ndarray       coefficients [response unit / term unit]
    cov : ndarray          their covariance
    resid_var : float      the fit's residual variance s^2 [response unit^2] (the reading noise)
    dof : int              the fit's residual degrees of freedom
    full_scale : float     full scale of the main load [load unit] (:data:`CHECK_LOAD`)
    tolerance_pct_fs : float  a point fails beyond this [% of full scale]
    """

    kind: str
    response: str
    terms: tuple[str, ...]
    params: np.ndarray
    cov: np.ndarray
    resid_var: float
    dof: int
    full_scale: float
    tolerance_pct_fs: float = DEFAULT_CHECK_TOLERANCE_PCT_FS

    @property
    def load(self) -> str:
        return CHECK_LOAD[self.kind]

    def with_coefficient(self, term: str, delta: float) -> CheckModel:
        """The same model with one coefficient moved by ``delta`` [response unit / term unit] (a version off)."""
        p = np.array(self.params, dtype=float)
        p[self.terms.index(term)] += delta
        return replace(self, params=p)


def check_model(fit: RegressionFit, full_scale: float, tolerance_pct_fs: float = DEFAULT_CHECK_TOLERANCE_PCT_FS
                ) -> CheckModel:
    """The :class:`CheckModel` of a calibration's regression ``fit`` (its coefficients, covariance and
    residual variance, statsmodels' OLS estimates)."""
    if not full_scale > 0:
        raise InputDataError(Problem(fit.kind, f"full scale of {CHECK_LOAD[fit.kind]}",
                                     f"{full_scale!r} is not positive: give it in the rig's policy (full_scale)"))
    return CheckModel(kind=fit.kind, response=fit.response, terms=tuple(fit.terms), params=np.asarray(fit.params),
                      cov=np.asarray(fit.cov), resid_var=float(fit.resid_std) ** 2, dof=int(fit.dof),
                      full_scale=float(full_scale), tolerance_pct_fs=float(tolerance_pct_fs))


def full_scale_of(column: str, policy_full_scale: dict[str, float] | None, calibration_points: list[pd.DataFrame]
                  ) -> float:
    """A column's full scale [its base unit]: the policy's, else the largest ``|load|`` of that column the
    calibration's own sessions applied (formats sheet, "Rig policy"; ``calibration_points``: those of the
    check's kind, so that a beam is judged on the beam's range, not on the flexure-stiffness session's
    moments about the pivot)."""
    if policy_full_scale and policy_full_scale.get(column):
        return float(policy_full_scale[column])
    loads = [np.abs(df[column].to_numpy(dtype=float)) for df in calibration_points if column in df]
    return float(max((x.max() for x in loads if len(x)), default=0.0))


@dataclass(frozen=True)
class PointCheck:
    """One check point against its prediction (units: ``response`` for the reading, ``load`` for the load).

    ``error = reading - prediction``; ``error_load`` the load the reading indicates minus the load applied;
    ``z = error / stderr``; ``verdict`` ``pass``, ``inconsistent`` (outside the 99.7 % interval) or ``fail``
    (beyond the tolerance).
    """

    point: int
    applied: float
    reading: float
    prediction: float
    stderr: float
    pi95: tuple[float, float]
    pi997: tuple[float, float]
    error: float
    z: float
    error_load: float
    error_pct_fs: float
    verdict: str


@dataclass(frozen=True)
class SessionCheck:
    """A check session against one calibration: each point, the worst, the RMS and the whole-session test.

    ``statistic`` is ``e' C^-1 e / n`` (F(n, dof) for a correct calibration), ``p_value`` its upper tail;
    ``verdict``: ``fail`` (a point beyond the tolerance), ``inconsistent`` (``p_value`` below
    :data:`INCONSISTENT_ALPHA`) or ``pass``.
    """

    session_id: str
    kind: str
    response: str
    load: str
    full_scale: float
    tolerance_pct_fs: float
    points: tuple[PointCheck, ...]
    statistic: float
    p_value: float
    n: int
    dof: int
    verdict: str
    notes: tuple[str, ...] = field(default=())

    @property
    def worst(self) -> PointCheck:
        return max(self.points, key=lambda p: abs(p.error_pct_fs))

    @property
    def rms_pct_fs(self) -> float:
        return float(np.sqrt(np.mean([p.error_pct_fs ** 2 for p in self.points])))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form; number keys carry their unit: the reading's suffix (``_V``, ``_ftlb``...) on the
        reading, prediction, standard error and intervals, the load's on the applied load and its error."""
        r, ld = unit_suffix(self.response), unit_suffix(self.load)
        pts = [{"point": p.point, "verdict": p.verdict, "error_pct_fs": p.error_pct_fs, "z": p.z,
                f"applied_{ld}": p.applied, f"reading_{r}": p.reading, f"prediction_{r}": p.prediction,
                f"stderr_{r}": p.stderr, f"pi95_{r}": list(p.pi95), f"pi997_{r}": list(p.pi997),
                f"error_{r}": p.error, f"error_load_{ld}": p.error_load} for p in self.points]
        w = self.worst
        return {"session": self.session_id, "kind": self.kind, "response": self.response,
                "response_unit": _unit(self.response), "load": self.load, "load_unit": _unit(self.load),
                f"full_scale_{ld}": self.full_scale, "tolerance_pct_fs": self.tolerance_pct_fs,
                "verdict": self.verdict, "worst_point": w.point, "worst_error_pct_fs": w.error_pct_fs,
                "rms_pct_fs": self.rms_pct_fs, "joint_test": {"statistic": self.statistic, "p_value": self.p_value,
                                                              "distribution": f"F({self.n}, {self.dof})",
                                                              "alpha": INCONSISTENT_ALPHA},
                "points": pts, "notes": list(self.notes)}


def _design(model: CheckModel, df: pd.DataFrame, where: str) -> np.ndarray:
    for t in model.terms:
        missing = [c for c in TERMS[t].columns if c not in df]
        if missing:
            raise InputDataError(Problem(where, f"column {missing[0]!r}",
                                         f"the calibration's {model.kind} regression has term {t!r}, which needs "
                                         "this column: record it in the check session"))
    return np.column_stack([TERMS[t].build(df) for t in model.terms])


def _sensitivity(model: CheckModel, df: pd.DataFrame, where: str) -> np.ndarray:
    """d(prediction)/d(main load) at each point [response unit / load unit], by a central difference."""
    x = df[model.load].to_numpy(dtype=float)
    h = 1e-6 * max(float(np.max(np.abs(x))), model.full_scale, 1e-300)
    up, down = df.copy(), df.copy()
    up[model.load], down[model.load] = x + h, x - h
    return (_design(model, up, where) - _design(model, down, where)) @ model.params / (2 * h)


def check_session(model: CheckModel, points: pd.DataFrame, session_id: str = "") -> SessionCheck:
    """Predict every point of a check session from ``model`` and judge it.

    Parameters
    ----------
    model : the calibration's regression of the session's kind (:func:`check_model`)
    points : the check session's points (base units, canonical columns as the bench sessions'; ``point``
        numbers them)
    session_id : for messages and the result

    Returns
    -------
    SessionCheck
        With each :class:`PointCheck`: reading and prediction [response unit], the intervals, ``z``, the error
        as the load it stands for [load unit] and in % of full scale, and the verdicts.
    """
    where = session_id or model.kind
    for c in (model.response, model.load):
        if c not in points:
            raise InputDataError(Problem(where, f"column {c!r}", f"a {model.kind} check session needs it"))
    if len(points) == 0:
        raise InputDataError(Problem(where, "points", "the check session has no points"))
    X0 = _design(model, points, where)
    y = points[model.response].to_numpy(dtype=float)
    if not np.isfinite(X0).all() or not np.isfinite(y).all():
        raise InputDataError(Problem(where, "points", "a check point holds a value that is not finite: fix or "
                                     "remove it (nothing is dropped silently)"))
    pred = X0 @ model.params
    C = X0 @ model.cov @ X0.T + model.resid_var * np.eye(len(y))
    se = np.sqrt(np.diag(C))
    e = y - pred
    q95 = float(scipy.stats.t.ppf(0.975, model.dof))
    qw = float(scipy.stats.t.ppf(0.5 + WIDE / 2, model.dof))
    z = e / se
    notes: list[str] = []
    if model.response == model.load:
        # the regression gives the load from the reading: the load indicated is the prediction
        err_load = -e
        notes.append(f"the {model.kind} regression predicts {model.response} from the bridge reading (as the "
                     "calibration fitted it): 'reading' is the load applied, 'prediction' the load the bridge "
                     "indicates")
    else:
        sens = _sensitivity(model, points, where)
        if np.any(np.abs(sens) < 1e-12 * np.max(np.abs(sens))):
            notes.append("a point's reading does not vary with the main load: its error as load is undefined")
        with np.errstate(divide="ignore", invalid="ignore"):
            err_load = e / sens
    pct = 100.0 * err_load / model.full_scale
    n = len(y)
    try:
        w = scipy.linalg.cho_solve(scipy.linalg.cho_factor(C), e)
    except np.linalg.LinAlgError:  # a model without reading noise: its singular C, as far as it goes
        w = np.linalg.pinv(C, hermitian=True) @ e
    stat = float(e @ w) / n
    p = float(scipy.stats.f.sf(stat, n, model.dof))
    pts = []
    for i in range(n):
        verdict = ("fail" if not abs(pct[i]) <= model.tolerance_pct_fs
                   else "inconsistent" if abs(z[i]) > qw else "pass")
        pts.append(PointCheck(point=int(points["point"].iloc[i]) if "point" in points else i + 1,
                              applied=float(points[model.load].iloc[i]), reading=float(y[i]),
                              prediction=float(pred[i]), stderr=float(se[i]),
                              pi95=(float(pred[i] - q95 * se[i]), float(pred[i] + q95 * se[i])),
                              pi997=(float(pred[i] - qw * se[i]), float(pred[i] + qw * se[i])),
                              error=float(e[i]), z=float(z[i]), error_load=float(err_load[i]),
                              error_pct_fs=float(pct[i]), verdict=verdict))
    verdict = ("fail" if any(pt.verdict == "fail" for pt in pts)
               else "inconsistent" if p < INCONSISTENT_ALPHA else "pass")
    if verdict == "pass" and any(pt.verdict == "inconsistent" for pt in pts):
        notes.append(f"a point is outside its 99.7 % interval but the session's errors together pass the "
                     f"{100 * INCONSISTENT_ALPHA:g} % test (p = {p:.3g})")
    return SessionCheck(session_id=session_id, kind=model.kind, response=model.response, load=model.load,
                        full_scale=model.full_scale, tolerance_pct_fs=model.tolerance_pct_fs, points=tuple(pts),
                        statistic=stat, p_value=p, n=n, dof=model.dof, verdict=verdict, notes=tuple(notes))

