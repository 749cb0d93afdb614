"""Bench calibration: known-load sessions fitted by least squares (statsmodels) to the rig's constants.

One regression per session kind (physics.md section 7), with an explicit design
matrix built from a list of named terms, so that extra terms (quadratic,
load/unload, drift with time, interaction) can be added and compared:

=====================  ===================================================  =============================
kind                   regression (response ~ terms)                        constants
=====================  ===================================================  =============================
``beam``               ``beam_V ~ 1 + M``                                   ``K_b = 1/slope``, zero
``flexure_angle``      ``flexure_V ~ 1 + theta``                            ``K_f = 1/slope``, zero
``flexure_stiffness``  ``M ~ V + N V + A V + 1 + N + A``                    ``M_theta_f = -b_V / K_f``,
                                                                            ``dM_theta_f_dN = -b_NV / K_f``,
                                                                            ``dM_theta_f_dA = -b_AV / K_f``
``sting`` (bridge)     ``sting_V ~ 1 + M_p + F_p``                          ``K_s = 1/b_M``, ``d = b_F/b_M``
``sting`` (deflection) ``z ~ 1 + F_p + M_p`` and ``theta_s ~ 1 + F_p + M_p``  the four deflection constants
=====================  ===================================================  =============================

The bridge output is the response where it is the noisy quantity (beam, flexure
angle, sting bridge); the flexure-stiffness fit follows the physics sheet's form
``M_applied = -(M_theta_f + dM_theta_f(N, A)) theta_f`` with ``theta_f = K_f (V - zero)``
expanded into terms linear in the coefficients.  Constants derived from several
regressions (``M_theta_f`` needs ``K_f``) get their full covariance by the delta
method over the stacked, independent regression coefficients.

Before any fit the design is checked: a constant the design cannot identify is a
:class:`~stingcal.errors.RankDeficientError` naming the constant and the load to
add; a weak design is a warning.  statsmodels is called with ``missing='raise'``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pandas as pd
import scipy.stats
from statsmodels.regression.linear_model import OLS  # not statsmodels.api: it loads tsa, graphics and formula too (0.3 s)
from statsmodels.stats.diagnostic import het_breuschpagan, linear_reset
from statsmodels.stats.outliers_influence import OLSInfluence, variance_inflation_factor

from .errors import FitError, InputDataError, Problem, RankDeficientError
from .formats import BenchSession
from .hashing import session_hash
from .numerics import jacobian

__all__ = [
    "Term",
    "TERMS",
    "DEFAULT_MODELS",
    "Diagnostics",
    "RegressionFit",
    "Estimate",
    "CalibrationSet",
    "check_design",
    "fit_regression",
    "fit_kind",
    "calibrate",
    "compare_models",
    "extend_models",
    "compare_extensions",
]


@dataclass(frozen=True)
class Term:
    """One named column of a design matrix.

    Attributes
    ----------
    name : str            e.g. ``"applied_moment_ftlb"`` or ``"normal_load_lb*flexure_V"``
    columns : tuple       the session columns it needs
    build : callable      ``DataFrame -> ndarray``
    """

    name: str
    columns: tuple[str, ...]
    build: Callable[[pd.DataFrame], np.ndarray]


def _col(name: str) -> Term:
    return Term(name, (name,), lambda df, n=name: df[n].to_numpy(dtype=float))


def _prod(a: str, b: str) -> Term:
    return Term(f"{a}*{b}", (a, b), lambda df: df[a].to_numpy(dtype=float) * df[b].to_numpy(dtype=float))


def _square(a: str) -> Term:
    return Term(f"{a}^2", (a,), lambda df: df[a].to_numpy(dtype=float) ** 2)


def _cube(a: str) -> Term:
    return Term(f"{a}^3", (a,), lambda df: df[a].to_numpy(dtype=float) ** 3)


def _loop(a: str) -> Term:
    """A hysteresis loop that closes at the load cycle's turning points: ``+-(1 - u^2)`` on unloading /
    loading points, ``u`` the load over the half range about the range's centre (largest at mid-range)."""
    def build(df: pd.DataFrame) -> np.ndarray:
        x = df[a].to_numpy(dtype=float)
        centre, half = 0.5 * (x.max() + x.min()), max(0.5 * (x.max() - x.min()), 1e-300)
        sgn = np.where((df["direction"] == "unload").to_numpy(), 1.0, -1.0)
        return sgn * (1.0 - ((x - centre) / half) ** 2)
    return Term(f"loop({a})", (a, "direction"), build)


def _warmup(fraction: float) -> Term:
    """A zero that warms up exponentially over the session: ``1 - e^{-(t - t_0)/tau}``, ``tau`` a fraction of
    the session's length."""
    def build(df: pd.DataFrame) -> np.ndarray:
        t = df["time_s"].to_numpy(dtype=float)
        tau = max(fraction * float(np.ptp(t)), 1e-300)
        return 1.0 - np.exp(-(t - t.min()) / tau)
    return Term(f"warmup({fraction:g})", ("time_s",), build)


CONST = Term("const", (), lambda df: np.ones(len(df)))
UNLOAD = Term("unload", ("direction",), lambda df: (df["direction"] == "unload").to_numpy(dtype=float))
DRIFT = Term("time_s", ("time_s",), lambda df: df["time_s"].to_numpy(dtype=float))

#: every named term a model may use
TERMS: dict[str, Term] = {t.name: t for t in [
    CONST, UNLOAD, DRIFT,
    _col("applied_moment_ftlb"), _col("applied_angle_rad"), _col("flexure_V"), _col("normal_load_lb"),
    _col("axial_load_lb"), _col("pivot_force_lb"), _col("pivot_moment_ftlb"),
    _prod("normal_load_lb", "flexure_V"), _prod("axial_load_lb", "flexure_V"),
    _prod("pivot_force_lb", "pivot_moment_ftlb"), _prod("normal_load_lb", "axial_load_lb"),
    _square("applied_moment_ftlb"), _square("applied_angle_rad"), _square("flexure_V"),
    _square("pivot_force_lb"), _square("pivot_moment_ftlb"),
    _cube("applied_moment_ftlb"), _cube("applied_angle_rad"), _cube("flexure_V"), _cube("pivot_moment_ftlb"),
    _loop("applied_moment_ftlb"), _loop("applied_angle_rad"), _loop("pivot_force_lb"),
    _warmup(1 / 8), _warmup(1 / 3),
]}

#: kind -> list of (response, terms): the physics sheet's models without any catalogue term
BASE_MODELS: dict[str, list[tuple[str, tuple[str, ...]]]] = {
    "beam": [("beam_V", ("const", "applied_moment_ftlb"))],
    "flexure_angle": [("flexure_V", ("const", "applied_angle_rad"))],
    "flexure_stiffness": [("applied_moment_ftlb", ("flexure_V", "const"))],
    "sting": [("sting_V", ("const", "pivot_moment_ftlb", "pivot_force_lb")),
              ("z_ft", ("const", "pivot_force_lb", "pivot_moment_ftlb")),
              ("theta_s_rad", ("const", "pivot_force_lb", "pivot_moment_ftlb"))],
}

#: kind -> list of (response, default terms); the physics sheet's models with the default calibration
#: terms (:data:`stingcal.effects.DEFAULT_CALIBRATION_TERMS`: the load-dependent stiffness)
DEFAULT_MODELS: dict[str, list[tuple[str, tuple[str, ...]]]] = {
    "beam": [("beam_V", ("const", "applied_moment_ftlb"))],
    "flexure_angle": [("flexure_V", ("const", "applied_angle_rad"))],
    "flexure_stiffness": [("applied_moment_ftlb", ("flexure_V", "normal_load_lb*flexure_V",
                                                   "axial_load_lb*flexure_V", "const", "normal_load_lb",
                                                   "axial_load_lb"))],
    "sting": [("sting_V", ("const", "pivot_moment_ftlb", "pivot_force_lb")),
              ("z_ft", ("const", "pivot_force_lb", "pivot_moment_ftlb")),
              ("theta_s_rad", ("const", "pivot_force_lb", "pivot_moment_ftlb"))],
}

# what each term identifies and which load to vary to identify it (for design messages)
_IDENTIFIES: dict[str, tuple[str, str]] = {
    "applied_moment_ftlb": ("K_b" , "apply moments of several sizes (and both signs) on the beam"),
    "applied_angle_rad": ("K_f", "set several flexure angles"),
    "flexure_V": ("M_theta_f", "apply several moments about the pivot"),
    "normal_load_lb*flexure_V": ("dM_theta_f_dN", "repeat the moments at two or more normal loads"),
    "axial_load_lb*flexure_V": ("dM_theta_f_dA", "repeat the moments at two or more axial loads"),
    "normal_load_lb": ("dM_theta_f_dN (static deflection under normal load)", "vary the normal load"),
    "axial_load_lb": ("dM_theta_f_dA (static deflection under axial load)", "vary the axial load"),
    "pivot_moment_ftlb": ("K_s, dz/dM, dtheta_s/dM", "apply several moments at the pivot"),
    "pivot_force_lb": ("d, dz/dF, dtheta_s/dF", "apply several forces at the pivot"),
}


@dataclass(frozen=True)
class Diagnostics:
    """What a calibration engineer reads before trusting a fit.

    Attributes
    ----------
    rank, condition_number : design rank and 2-norm condition number of the column-scaled design
    studentized : ndarray    externally studentized residuals
    outliers : list[int]     ``point`` numbers whose residual is significant at 5 % (Bonferroni over points)
    cooks : ndarray          Cook's distance; ``influential`` lists points with D > 4/n
    reset_F, reset_p : float Ramsey RESET test for missing curvature (None when the design cannot carry it)
    bp_stat, bp_p : float    Breusch-Pagan test for heteroscedasticity (None likewise)
    vif : dict               variance inflation factor per term (multi-input designs)
    """

    rank: int
    condition_number: float
    studentized: np.ndarray
    outliers: list[int]
    cooks: np.ndarray
    influential: list[int]
    reset_F: float | None
    reset_p: float | None
    bp_stat: float | None
    bp_p: float | None
    vif: dict[str, float]


@dataclass(frozen=True)
class RegressionFit:
    """One least-squares fit of one response on named terms (statsmodels OLS).

    ``params`` and ``cov`` are in term order [response unit / term unit]; ``press`` is the
    prediction sum of squares (leave-one-out), ``resid_std`` the residual standard deviation.
    """

    kind: str
    response: str
    terms: tuple[str, ...]
    params: np.ndarray
    cov: np.ndarray
    stderr: np.ndarray
    ci95: np.ndarray
    resid_std: float
    press: float
    r2: float
    n: int
    dof: int
    x_load: np.ndarray
    fitted: np.ndarray
    resid: np.ndarray
    points: np.ndarray
    diagnostics: Diagnostics
    warnings: tuple[str, ...]
    result: object = field(repr=False, compare=False, default=None)

    def param(self, term: str) -> float:
        return float(self.params[self.terms.index(term)])


@dataclass(frozen=True)
class Estimate:
    """A constant with its uncertainty: ``value``, ``stderr``, 95 % interval, ``unit``."""

    name: str
    value: float
    stderr: float
    ci95: tuple[float, float]
    unit: str
    #: residual degrees of freedom of the regression(s) behind it (the fewest): how well its stderr is known
    dof: float = math.inf


# --------------------------------------------------------------------------- design checks
def check_design(kind: str, df: pd.DataFrame, terms: tuple[str, ...], file: str = "") -> list[str]:
    """Check a design before fitting; raise on a defect, return warnings for weak points.

    Raises
    ------
    RankDeficientError
        Too few points, a load that never varies, or collinear loads: names the constant and the load to add.
    """
    where = file or kind
    n, p = len(df), len(terms)
    for t in terms:
        missing = [c for c in TERMS[t].columns if c not in df]
        if missing:
            raise InputDataError(Problem(where, f"column {missing[0]!r}",
                                         f"term {t!r} of the {kind} model needs this column"))
    if n < p + 2:
        raise RankDeficientError(f"{where}: {kind} fit has {n} points for {p} terms ({', '.join(terms)}); "
                                 f"it needs at least {p + 2}: take more load points")
    for c in {c for t in terms for c in TERMS[t].columns if c != "direction"}:
        v = df[c].to_numpy(dtype=float)
        if not np.isfinite(v).all():
            i = int(np.argmax(~np.isfinite(v)))
            pt = df["point"].iloc[i] if "point" in df else i + 1
            raise InputDataError(Problem(where, f"point {pt}, column {c!r}",
                                         f"value {v[i]!r} is not finite: fix or remove the point (nothing is dropped silently)"))
    X = np.column_stack([TERMS[t].build(df) for t in terms])
    warns: list[str] = []
    for j, t in enumerate(terms):
        if t == "const":
            continue
        x = X[:, j]
        levels = len(np.unique(np.round(x, 12)))
        const, how = _IDENTIFIES.get(t, (t, f"vary {t}"))
        if levels < 2:
            raise RankDeficientError(f"{where}: the {kind} design cannot identify {const}: {t} never varies "
                                     f"(all {x[0]:g}); {how}")
        if levels < 3 and not t.endswith("^2"):
            warns.append(f"{t} has only {levels} levels: no check for curvature in it is possible")
        base = TERMS[t].columns[0]
        if t in _IDENTIFIES and "*" not in t and base in df:
            v = df[base].to_numpy(dtype=float)
            if (v >= 0).all() or (v <= 0).all():
                warns.append(f"{base} takes one sign only: the zero and the slope are correlated; "
                             "load both ways where the rig allows")
    scale = np.sqrt((X**2).mean(axis=0))
    Xs = X / np.where(scale > 0, scale, 1.0)
    rank = np.linalg.matrix_rank(Xs)
    if rank < p:
        # find the first term that lies in the span of the ones before it
        for j in range(1, p):
            if np.linalg.matrix_rank(Xs[:, : j + 1]) <= j:
                const, how = _IDENTIFIES.get(terms[j], (terms[j], f"vary {terms[j]} independently"))
                raise RankDeficientError(f"{where}: the {kind} design cannot identify {const}: {terms[j]} is "
                                         f"collinear with {', '.join(terms[:j])}; {how} independently of the others")
    # near-collinearity: a term almost fully explained by the others (VIF = 1 / (1 - R^2))
    for j, t in enumerate(terms):
        if t == "const" or p < 3:
            continue
        others = np.delete(Xs, j, axis=1)
        coef, *_ = np.linalg.lstsq(others, Xs[:, j], rcond=None)
        resid = Xs[:, j] - others @ coef
        tss = float(np.sum((Xs[:, j] - Xs[:, j].mean()) ** 2)) if "const" in terms else float(Xs[:, j] @ Xs[:, j])
        vif = tss / max(float(resid @ resid), 1e-300)
        if vif > 1e6:
            const, how = _IDENTIFIES.get(t, (t, f"vary {t} independently"))
            raise RankDeficientError(f"{where}: the {kind} design cannot separate {const}: {t} is almost a linear "
                                     f"combination of the other terms (variance inflation {vif:.2g}); {how} "
                                     "independently of them (a drift term needs the load order randomised in time)")
        if vif > 30:
            warns.append(f"{t} is strongly collinear with the other terms (variance inflation {vif:.3g})")
    cond = float(np.linalg.cond(Xs))
    if cond > 1e8:
        raise RankDeficientError(f"{where}: the {kind} design is nearly singular (condition number {cond:.2g}); "
                                 "spread the loads more widely")
    if cond > 1e3:
        warns.append(f"design condition number {cond:.3g}: weak separation between terms")
    return warns


# --------------------------------------------------------------------------- one regression
def fit_regression(kind: str, df: pd.DataFrame, response: str, terms: tuple[str, ...], file: str = ""
                   ) -> RegressionFit:
    """OLS of ``response`` on ``terms`` with statsmodels, after :func:`check_design`."""
    warns = check_design(kind, df, terms, file)
    X = np.column_stack([TERMS[t].build(df) for t in terms])
    y = df[response].to_numpy(dtype=float)
    res = OLS(y, X, missing="raise").fit()
    n, p = X.shape
    infl = OLSInfluence(res)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        stud = np.asarray(infl.resid_studentized_external)
        cooks = np.asarray(infl.cooks_distance[0])
    h = np.asarray(infl.hat_matrix_diag)
    points = df["point"].to_numpy() if "point" in df else np.arange(1, n + 1)
    crit = scipy.stats.t.isf(0.025 / n, max(res.df_resid - 1, 1))
    outliers = [int(points[i]) for i in np.nonzero(np.abs(stud) > crit)[0]]
    influential = [int(points[i]) for i in np.nonzero(cooks > 4.0 / n)[0]]
    reset_F = reset_p = bp = bp_p = None
    if res.df_resid >= 4:
        try:
            rr = linear_reset(res, power=2, use_f=True)
            reset_F, reset_p = float(rr.fvalue), float(rr.pvalue)
        except (ValueError, np.linalg.LinAlgError):
            pass
        if p >= 2:
            try:
                lm, lm_p, _, _ = het_breuschpagan(res.resid, X)
                bp, bp_p = float(lm), float(lm_p)
            except (ValueError, np.linalg.LinAlgError):
                pass
    vif = {}
    if sum(t != "const" for t in terms) >= 2:
        for j, t in enumerate(terms):
            if t != "const":
                vif[t] = float(variance_inflation_factor(X, j))
    press = float(np.sum((res.resid / (1 - h)) ** 2))
    scale = np.sqrt((X**2).mean(axis=0))
    cond = float(np.linalg.cond(X / np.where(scale > 0, scale, 1.0)))
    diag = Diagnostics(rank=int(np.linalg.matrix_rank(X)), condition_number=cond, studentized=stud,
                       outliers=outliers, cooks=cooks, influential=influential, reset_F=reset_F,
                       reset_p=reset_p, bp_stat=bp, bp_p=bp_p, vif=vif)
    if outliers:
        warns.append(f"outlying points (studentized residual beyond {crit:.2f}): {outliers}")
    if reset_p is not None and reset_p < 0.01:
        warns.append(f"RESET test finds missing curvature (p = {reset_p:.2g}): try a quadratic or interaction term")
    if bp_p is not None and bp_p < 0.01:
        warns.append(f"residual scatter changes with the loads (Breusch-Pagan p = {bp_p:.2g})")
    primary = next((t for t in terms if t != "const"), terms[0])
    return RegressionFit(kind=kind, response=response, terms=tuple(terms), params=np.asarray(res.params),
                         cov=np.asarray(res.cov_params()), stderr=np.asarray(res.bse),
                         ci95=np.asarray(res.conf_int(0.05)), resid_std=float(np.sqrt(res.scale)), press=press,
                         r2=float(res.rsquared), n=n, dof=int(res.df_resid), x_load=TERMS[primary].build(df),
                         fitted=np.asarray(res.fittedvalues), resid=np.asarray(res.resid), points=points,
                         diagnostics=diag, warnings=tuple(warns), result=res)


def compare_models(kind: str, df: pd.DataFrame, response: str, base: tuple[str, ...], extended: tuple[str, ...]
                   ) -> tuple[float, float]:
    """F test of ``extended`` terms against the nested ``base`` model: ``(F, p)``."""
    b = fit_regression(kind, df, response, base)
    e = fit_regression(kind, df, response, extended)
    F, p, _ = e.result.compare_f_test(b.result)
    return float(F), float(p)


def _pool(sessions: list[BenchSession]) -> tuple[pd.DataFrame, str]:
    df = pd.concat([s.points for s in sessions], ignore_index=True)
    file = ", ".join(str(s.source or s.header.session_id) for s in sessions)
    return df, file


def fit_kind(kind: str, sessions: list[BenchSession],
             models: dict[str, list[tuple[str, tuple[str, ...]]]] | None = None) -> list[RegressionFit]:
    """Fit every regression of one session kind on the pooled points of ``sessions``."""
    spec = (models or {}).get(kind, DEFAULT_MODELS[kind])
    df, file = _pool(sessions)
    return [fit_regression(kind, df, response, terms, file) for response, terms in spec]


# --------------------------------------------------------------------------- the calibration set
_UNITS = {"K_b": "ft-lb/V", "zero_b": "V", "K_f": "rad/V", "zero_f": "V", "M_theta_f": "ft-lb/rad",
          "dM_theta_f_dN": "ft-lb/rad/lb", "dM_theta_f_dA": "ft-lb/rad/lb", "K_s": "ft-lb/V", "d": "ft",
          "zero_s": "V", "dz_dF": "ft/lb", "dz_dM": "ft/ft-lb", "dtheta_s_dF": "rad/lb", "dtheta_s_dM": "rad/ft-lb"}


def _unit(name: str) -> str:
    if name in _UNITS:
        return _UNITS[name]
    from .effects import parameter

    p = parameter(name)
    return p.unit if p is not None else ""


@dataclass(frozen=True)
class CalibrationSet:
    """Bench constants with their full covariance, the fits behind them and their sources.

    Attributes
    ----------
    names : tuple          constant names in ``cov`` order (see ``estimates`` for units)
    values : ndarray
    cov : ndarray          full covariance (constants from several regressions are correlated)
    fits : dict            kind -> list of RegressionFit
    sources : list         ``(session_id, kind, sha256)`` of every session used
    reciprocity : Estimate or None   ``dtheta_s/dF + dz/dM`` (0 by reciprocity), with its interval
    warnings : tuple
    """

    names: tuple[str, ...]
    values: np.ndarray
    cov: np.ndarray
    fits: dict[str, list[RegressionFit]]
    sources: list[tuple[str, str, str]]
    reciprocity: Estimate | None
    warnings: tuple[str, ...]
    dof: tuple[int, ...] = ()
    #: the bench terms the calibration includes, and the regressions it fitted
    terms: tuple[str, ...] = ()
    models: dict[str, list[tuple[str, tuple[str, ...]]]] = field(default_factory=dict)

    def estimate(self, name: str) -> Estimate:
        """The constant with its 95 % interval from the t distribution of its regression's residual dof."""
        i = self.names.index(name)
        v, se = float(self.values[i]), float(np.sqrt(self.cov[i, i]))
        q = float(scipy.stats.t.ppf(0.975, self.dof[i])) if self.dof else 1.96
        return Estimate(name, v, se, (v - q * se, v + q * se), _unit(name),
                        float(self.dof[i]) if self.dof else math.inf)

    @property
    def estimates(self) -> dict[str, Estimate]:
        return {n: self.estimate(n) for n in self.names}

    def value(self, name: str, default: float = 0.0) -> float:
        return float(self.values[self.names.index(name)]) if name in self.names else default

    def term_parameters(self) -> list[dict]:
        """Each term the calibration includes with its parameters: ``[{"term", "parameters": {name:
        {"value", "stderr", "unit"}}}]`` (the load-dependent stiffness's are ``dM_theta_f_dN/dA``)."""
        from .effects import parameters_of

        out = []
        for ref in self.terms:
            names = (["dM_theta_f_dN", "dM_theta_f_dA"] if ref == "load_dependent_stiffness"
                     else [p.name for p in parameters_of(ref)])
            pars = {n: {"value": self.value(n), "stderr": self.estimate(n).stderr, "unit": _unit(n)}
                    for n in names if n in self.names}
            out.append({"term": ref, "parameters": pars})
        return out

    def to_dict(self) -> dict:
        """JSON-ready form: constants with stderr, 95 % interval and unit; each fit's statistics."""
        def est(e: Estimate) -> dict:
            return {"value": e.value, "stderr": e.stderr, "ci95": list(e.ci95), "unit": e.unit,
                    "dof": e.dof if math.isfinite(e.dof) else None}

        fits = []
        for kind, fl in self.fits.items():
            for f in fl:
                d = f.diagnostics
                fits.append({
                    "kind": kind, "response": f.response, "n": f.n, "dof": f.dof, "r2": f.r2,
                    "resid_std": f.resid_std, "press": f.press,
                    "terms": {t: {"value": float(v), "stderr": float(se)} for t, v, se in zip(f.terms, f.params, f.stderr)},
                    "diagnostics": {"condition_number": d.condition_number, "outliers": d.outliers,
                                    "influential": d.influential, "reset_p": d.reset_p,
                                    "breusch_pagan_p": d.bp_p, "vif": d.vif,
                                    "max_abs_studentized": float(np.max(np.abs(d.studentized)))},
                    "warnings": list(f.warnings)})
        return {"constants": {n: est(e) for n, e in self.estimates.items()},
                "terms": self.term_parameters(),
                "covariance": {"names": list(self.names), "matrix": self.cov.tolist()},
                "reciprocity": None if self.reciprocity is None else {"name": self.reciprocity.name,
                                                                      **est(self.reciprocity)},
                "fits": fits, "sources": [{"session_id": s, "kind": k, "sha256": h} for s, k, h in self.sources],
                "warnings": list(self.warnings)}


def _stack(fits: dict[str, list[RegressionFit]]) -> tuple[dict[tuple[str, str, str], int], np.ndarray, np.ndarray]:
    """Index of every (kind, response, term) in one stacked parameter vector, and its block covariance.

    The deflection regressions of one sting session share their design, so their coefficients are
    correlated through the residual cross-covariance (a multivariate regression): that block is filled.
    """
    index: dict[tuple[str, str, str], int] = {}
    vals: list[float] = []
    blocks: list[tuple[int, RegressionFit]] = []
    for kind, fl in fits.items():
        for f in fl:
            start = len(vals)
            for t, v in zip(f.terms, f.params):
                index[(kind, f.response, t)] = len(vals)
                vals.append(float(v))
            blocks.append((start, f))
    n = len(vals)
    cov = np.zeros((n, n))
    for start, f in blocks:
        k = len(f.terms)
        cov[start:start + k, start:start + k] = f.cov
    sting = {f.response: (s, f) for s, f in blocks if f.kind == "sting"}
    if "z_ft" in sting and "theta_s_rad" in sting and sting["z_ft"][1].terms == sting["theta_s_rad"][1].terms:
        (sz, fz), (st, ft) = sting["z_ft"], sting["theta_s_rad"]
        k = len(fz.terms)
        s_zt = float(fz.resid @ ft.resid) / fz.dof
        XtX_inv = fz.cov / fz.resid_std**2
        cov[sz:sz + k, st:st + k] = s_zt * XtX_inv
        cov[st:st + k, sz:sz + k] = s_zt * XtX_inv
    return index, np.array(vals), cov


def _derive(fits: dict[str, list[RegressionFit]], refs: tuple[str, ...] = ()
            ) -> tuple[tuple[str, ...], Callable[[np.ndarray], np.ndarray], dict[tuple[str, str, str], int],
                       np.ndarray, np.ndarray]:
    from .effects.bridges import KIND_CHANNEL, KIND_PRIMARY

    index, p, cov = _stack(fits)
    coefs = term_coefficients(refs, fits)
    # a nonlinear bridge's curve V - zero = b1 x (1 + q x): q and the zero of its record channel
    curves = [(kind, resp, t) for _, kind, resp, t in coefs
              if kind in KIND_CHANNEL and t in (f"{KIND_PRIMARY[kind]}^2", f"{KIND_PRIMARY[kind]}^3")]

    def qname(kind: str, t: str) -> str:
        return f"{'q3' if t.endswith('^3') else 'q'}_{KIND_CHANNEL[kind]}"

    def g(key: tuple[str, str, str], v: np.ndarray) -> float:
        # a term the model leaves out contributes nothing (e.g. no load-dependent stiffness terms)
        return float(v[index[key]]) if key in index else 0.0

    names: list[str] = []
    if "beam" in fits:
        names += ["K_b", "zero_b"]
    if "flexure_angle" in fits:
        names += ["K_f", "zero_f"]
    if "flexure_stiffness" in fits:
        names += ["M_theta_f", "dM_theta_f_dN", "dM_theta_f_dA"]
    if "sting" in fits:
        resp = {f.response for f in fits["sting"]}
        if "sting_V" in resp:
            names += ["K_s", "d", "zero_s"]
        if {"z_ft", "theta_s_rad"} <= resp:
            names += ["dz_dF", "dz_dM", "dtheta_s_dF", "dtheta_s_dM"]
    names += [c[0] for c in coefs]
    for kind, _, t in curves:
        names += [qname(kind, t), f"zero_{KIND_CHANNEL[kind]}"]

    def fn(v: np.ndarray) -> np.ndarray:
        out: dict[str, float] = {}
        if "beam" in fits:
            out["K_b"] = 1.0 / g(("beam", "beam_V", "applied_moment_ftlb"), v)
            out["zero_b"] = g(("beam", "beam_V", "const"), v)
        if "flexure_angle" in fits:
            out["K_f"] = 1.0 / g(("flexure_angle", "flexure_V", "applied_angle_rad"), v)
            out["zero_f"] = g(("flexure_angle", "flexure_V", "const"), v)
        if "flexure_stiffness" in fits:
            K_f = out["K_f"]
            key = ("flexure_stiffness", "applied_moment_ftlb")
            out["M_theta_f"] = -g(key + ("flexure_V",), v) / K_f
            out["dM_theta_f_dN"] = -g(key + ("normal_load_lb*flexure_V",), v) / K_f
            out["dM_theta_f_dA"] = -g(key + ("axial_load_lb*flexure_V",), v) / K_f
        if "K_s" in names:
            bM = g(("sting", "sting_V", "pivot_moment_ftlb"), v)
            out["K_s"] = 1.0 / bM
            out["d"] = g(("sting", "sting_V", "pivot_force_lb"), v) / bM
            out["zero_s"] = g(("sting", "sting_V", "const"), v)
        if "dz_dF" in names:
            out["dz_dF"] = g(("sting", "z_ft", "pivot_force_lb"), v)
            out["dz_dM"] = g(("sting", "z_ft", "pivot_moment_ftlb"), v)
            out["dtheta_s_dF"] = g(("sting", "theta_s_rad", "pivot_force_lb"), v)
            out["dtheta_s_dM"] = g(("sting", "theta_s_rad", "pivot_moment_ftlb"), v)
        for name, kind, resp, t in coefs:
            out[name] = g((kind, resp, t), v)
        for kind, resp, t in curves:
            ch = KIND_CHANNEL[kind]
            out[qname(kind, t)] = g((kind, resp, t), v) / g((kind, resp, KIND_PRIMARY[kind]), v)
            out[f"zero_{ch}"] = g((kind, resp, "const"), v)
        return np.array([out[n] for n in names])

    return tuple(names), fn, index, p, cov


def calibrate(sessions: list[BenchSession],
              models: dict[str, list[tuple[str, tuple[str, ...]]]] | None = None,
              terms: tuple[str, ...] | None = None) -> CalibrationSet:
    """Fit every bench session kind present and combine them into one calibration set.

    ``flexure_stiffness`` needs a ``flexure_angle`` session (its constants are per ``K_f``).
    Several sessions of one kind are pooled into one regression.

    Parameters
    ----------
    models : the regressions per kind (default: those of ``terms``)
    terms : the bench terms (:mod:`stingcal.effects` references: ``hysteresis:beam``,
        ``bridge_nonlinearity:flexure_angle``...) the calibration includes; default
        :data:`stingcal.effects.DEFAULT_CALIBRATION_TERMS`.  Their coefficients join the constants and
        the covariance (named ``RESPONSE:REGRESSOR``, e.g. ``beam_V:unload`` [V]).
    """
    from .effects import DEFAULT_CALIBRATION_TERMS, canonical_terms, version_for

    if not sessions:
        raise FitError("no bench sessions to calibrate from")
    refs = canonical_terms(DEFAULT_CALIBRATION_TERMS if terms is None else tuple(terms))
    bad = [t for t in refs if version_for(t) != "calibration"]
    if bad:
        raise InputDataError(Problem("calibration terms", ", ".join(bad), "records terms belong to the tare "
                                     "(stingcal tare fit --with ...), not to the calibration"))
    by_kind: dict[str, list[BenchSession]] = {}
    for s in sessions:
        by_kind.setdefault(s.header.kind, []).append(s)
    if "flexure_stiffness" in by_kind and "flexure_angle" not in by_kind:
        raise FitError("flexure_stiffness sessions give M_theta_f in volts: a flexure_angle session (K_f) is needed too")
    if models is None:
        columns = {k: set().union(*(set(x.points.columns) for x in ss)) for k, ss in by_kind.items()}
        models = models_for_terms(refs, columns)
    fits = {kind: fit_kind(kind, ss, models) for kind, ss in by_kind.items()}
    names, fn, _, p, cov_p = _derive(fits, refs)
    values = fn(p)
    J = jacobian(fn, p, rel=1e-7)
    cov = J @ cov_p @ J.T
    dof_of = {f"{k}:{f.response}": f.dof for k, fl in fits.items() for f in fl}
    source_of = {"K_b": ["beam:beam_V"], "zero_b": ["beam:beam_V"], "K_f": ["flexure_angle:flexure_V"],
                 "zero_f": ["flexure_angle:flexure_V"], "K_s": ["sting:sting_V"], "d": ["sting:sting_V"],
                 "zero_s": ["sting:sting_V"], "dz_dF": ["sting:z_ft"], "dz_dM": ["sting:z_ft"],
                 "dtheta_s_dF": ["sting:theta_s_rad"], "dtheta_s_dM": ["sting:theta_s_rad"]}
    for n in ("M_theta_f", "dM_theta_f_dN", "dM_theta_f_dA"):
        source_of[n] = ["flexure_stiffness:applied_moment_ftlb", "flexure_angle:flexure_V"]
    for name, kind, resp, _ in term_coefficients(refs, fits):
        source_of[name] = [f"{kind}:{resp}"]
    for kind, ch in (("beam", "beam_V"), ("flexure_angle", "flexure_V"), ("sting", "sting_V")):
        source_of[f"q_{ch}"] = source_of[f"q3_{ch}"] = source_of[f"zero_{ch}"] = [f"{kind}:{ch}"]
    dof = tuple(min(dof_of[k] for k in source_of[n]) for n in names)
    reciprocity = None
    if "dz_dF" in names:
        i, j = names.index("dtheta_s_dF"), names.index("dz_dM")
        v = float(values[i] + values[j])
        se = float(math.sqrt(max(cov[i, i] + cov[j, j] + 2 * cov[i, j], 0.0)))
        q = float(scipy.stats.t.ppf(0.975, min(dof[i], dof[j])))
        reciprocity = Estimate("dtheta_s_dF + dz_dM", v, se, (v - q * se, v + q * se), "rad/lb")
    warns = [f"{f.kind} ({f.response}): {w}" for fl in fits.values() for f in fl for w in f.warnings]
    if reciprocity is not None and not (reciprocity.ci95[0] <= 0.0 <= reciprocity.ci95[1]):
        warns.append(f"reciprocity check fails: dtheta_s/dF + dz/dM = {reciprocity.value:.3g} +- {reciprocity.stderr:.2g}"
                     " rad/lb (should be 0): check the dial gage and inclinometer signs and zeros")
    sources = [(s.header.session_id, s.header.kind, session_hash(s)) for s in sessions]
    return CalibrationSet(names=names, values=values, cov=cov, fits=fits, sources=sources,
                          reciprocity=reciprocity, warnings=tuple(warns), dof=dof, terms=refs,
                          models={k: [(r, tuple(t)) for r, t in regs] for k, regs in models.items() if k in fits})


def models_for_terms(refs: tuple[str, ...], columns: dict[str, set[str]] | None = None
                     ) -> dict[str, list[tuple[str, tuple[str, ...]]]]:
    """The regressions for a calibration that includes the bench terms ``refs`` (:mod:`stingcal.effects`).

    Each term's extra regressors join its session kind's bridge regression (the bridge output, or
    the applied moment of a stiffness session); ``columns`` (kind -> the columns its sessions have)
    keeps a term off a kind whose sessions cannot carry it (no ``direction``, no ``time_s``).
    """
    from .effects import effect, split_ref
    from .effects.bridges import KIND_RESPONSE

    out = {k: [(r, tuple(t)) for r, t in regs] for k, regs in BASE_MODELS.items()}
    for ref in refs:
        e, (_, where) = effect(ref), split_ref(ref)
        for kind in out:
            cols = None if columns is None else columns.get(kind, set())
            add = e.bench_terms(kind, cols, where)
            out[kind] = [(r, t + tuple(a for a in add if a not in t)) if r == KIND_RESPONSE[kind] else (r, t)
                         for r, t in out[kind]]
    return out


def term_coefficients(refs: tuple[str, ...], fits: dict[str, list["RegressionFit"]]) -> list[tuple[str, str, str, str]]:
    """``(name, kind, response, regressor)`` of every bench term's coefficient present in ``fits``."""
    from .effects import effect, split_ref
    from .effects.bridges import KIND_RESPONSE, bench_parameter

    out = []
    for ref in refs:
        e, (_, where) = effect(ref), split_ref(ref)
        if e.version_for(where) != "calibration" or e.id == "load_dependent_stiffness":
            continue  # (its coefficients are dM_theta_f_dN and dM_theta_f_dA)
        for kind, fl in fits.items():
            for f in fl:
                if f.response != KIND_RESPONSE.get(kind):
                    continue
                for t in e.bench_terms(kind, None, where):
                    if t in f.terms:
                        name = bench_parameter(kind, t).name
                        if name not in [o[0] for o in out]:
                            out.append((name, kind, f.response, t))
    return out


def extend_models(extra: dict[str, list[str]]) -> dict[str, list[tuple[str, tuple[str, ...]]]]:
    """Default models with ``extra`` terms appended to every regression of a kind, e.g. ``{"beam": ["unload"]}``."""
    out = {}
    for kind, regs in DEFAULT_MODELS.items():
        add = tuple(t for t in extra.get(kind, ()))
        for t in add:
            if t not in TERMS:
                raise InputDataError(Problem("--add", f"term {t!r}", f"unknown term; known: {', '.join(TERMS)}"))
        out[kind] = [(resp, terms + tuple(t for t in add if t not in terms)) for resp, terms in regs]
    return out


def compare_extensions(sessions: list[BenchSession], extra: dict[str, list[str]]) -> list[dict]:
    """F test of each extended regression against the default one: which extra physics the data support."""
    rows = []
    by_kind: dict[str, list[BenchSession]] = {}
    for s in sessions:
        by_kind.setdefault(s.header.kind, []).append(s)
    ext = extend_models(extra)
    for kind, add in extra.items():
        if kind not in by_kind:
            raise FitError(f"--add {kind}:...: the campaign has no {kind} session")
        df, _ = _pool(by_kind[kind])
        for (resp, base), (_, terms) in zip(DEFAULT_MODELS[kind], ext[kind]):
            F, p = compare_models(kind, df, resp, base, terms)
            fit = fit_regression(kind, df, resp, terms)
            rows.append({"kind": kind, "response": resp, "added": list(add), "F": F, "p_value": p,
                         "coefficients": {t: {"value": fit.param(t), "stderr": float(fit.stderr[fit.terms.index(t)])}
                                          for t in add}})
    return rows
