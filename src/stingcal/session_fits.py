"""Bench session fits: one least-squares regression per session kind, with its design checks and diagnostics.

Each regression (response ~ named terms of :mod:`stingcal.regression_terms`) is checked before it is
fitted: a constant the design cannot identify is a :class:`~stingcal.errors.RankDeficientError`
naming the constant and the load to add; a weak design is a warning.  statsmodels OLS is called with
``missing='raise'``; each fit carries what a calibration engineer reads before trusting it
(studentized residuals, Cook's distance, RESET, Breusch-Pagan, VIF).  Extra terms can be tried
against the default models by an F test (:func:`compare_extensions`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import scipy.stats
from statsmodels.regression.linear_model import OLS  # not statsmodels.api: it loads tsa, graphics and formula too (0.3 s)
from statsmodels.stats.diagnostic import het_breuschpagan, linear_reset
from statsmodels.stats.outliers_influence import OLSInfluence, variance_inflation_factor

from .errors import FitError, InputDataError, Problem, RankDeficientError
from .formats import BenchSession
from .regression_terms import DEFAULT_MODELS, TERMS

__all__ = ["Diagnostics", "RegressionFit", "check_design", "fit_regression", "compare_models", "fit_kind",
           "extend_models", "compare_extensions"]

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
def _studentized_external(resid: np.ndarray, h: np.ndarray, dof: int) -> np.ndarray | None:
    """Externally studentized residuals [-]: each residual over the standard error that the fit without
    its point gives it, ``e_i / (s_(i) sqrt(1 - h_i))`` with ``s_(i)^2 = (SSE - e_i^2 / (1 - h_i)) / (dof - 1)``
    (the leave-one-out identity, Belsley, Kuh and Welsch 1980, eq. 2.13).  The numbers statsmodels'
    ``resid_studentized_external`` gets by refitting without each point in turn, without the ``n``
    refits; ``None`` where the identity does not hold numerically (a leverage of 1, ``dof < 2``), for
    the caller to refit."""
    one_minus_h = 1.0 - h
    if dof < 2 or np.any(one_minus_h <= 1e-10):
        return None
    s2 = (float(resid @ resid) - resid**2 / one_minus_h) / (dof - 1)
    if np.any(s2 <= 0):
        return None
    return resid / np.sqrt(s2 * one_minus_h)


def fit_regression(kind: str, df: pd.DataFrame, response: str, terms: tuple[str, ...], file: str = ""
                   ) -> RegressionFit:
    """OLS of ``response`` on ``terms`` with statsmodels, after :func:`check_design`."""
    warns = check_design(kind, df, terms, file)
    X = np.column_stack([TERMS[t].build(df) for t in terms])
    y = df[response].to_numpy(dtype=float)
    res = OLS(y, X, missing="raise").fit()
    n, p = X.shape
    infl = OLSInfluence(res)
    h = np.asarray(infl.hat_matrix_diag)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        stud = _studentized_external(np.asarray(res.resid), h, int(res.df_resid))
        if stud is None:  # a point the fit passes through (leverage 1), or no residual degree of freedom left
            stud = np.asarray(infl.resid_studentized_external)
        cooks = np.asarray(infl.cooks_distance[0])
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
