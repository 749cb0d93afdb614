"""Optimal bench designs: the points that shrink a target's variance most, over the loads a rig can take.

Each bench regression ``y = X b + e`` (:mod:`stingcal.session_fits`) has the coefficient covariance
``s^2 (X^T X)^-1``; the calibration's constants are functions of the stacked coefficients ``p``
(:func:`stingcal.calibration.constants_jacobian`), and a target (a constant, or a reduced derivative
through the chain from the constants, :mod:`stingcal.plan.target`) has the gradient ``h`` over ``p``.
A point not yet taken adds one row ``x`` to its kind's regressions, so the target's variance after it
is known before it is taken (``s^2`` held at the fit's residual variance):

    var(T) = sum_r s_r^2 h_r^T (X_r^T X_r + x x^T)^-1 h_r      (+ the sting deflections' cross term)

which Sherman-Morrison updates for every candidate at once.  The design is chosen greedily over a
candidate grid and improved by exchange (Fedorov's algorithm): ``criterion="A"`` minimises the
target's variance (A-optimal for the target's gradient, c-optimal), ``"D"`` maximises the
determinant of the information of the regressions the target depends on (D-optimal).

Loads are in base units with canonical column names; the range of each load column is its full
scale (the rig's policy, :class:`stingcal.formats.RigPolicy`) or, where the policy names none, the
largest load the calibration's own sessions applied.  A limit beyond full scale is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ..calibration import CalibrationSet, constants_jacobian
from ..errors import InputDataError, Problem
from ..formats import BenchSession
from ..regression_terms import TERMS

__all__ = ["LOAD_COLUMNS", "READING_COLUMNS", "Regression", "DesignProblem", "load_ranges", "check_full_scale",
           "design_problem", "candidate_grid", "choose_points", "uniform_points"]

#: the loads each session kind applies (canonical bench columns, base units), primary load first
LOAD_COLUMNS: dict[str, tuple[str, ...]] = {
    "beam": ("applied_moment_ftlb", "normal_load_lb"),
    "flexure_angle": ("applied_angle_rad",),
    "flexure_stiffness": ("applied_moment_ftlb", "normal_load_lb", "axial_load_lb"),
    "sting": ("pivot_force_lb", "pivot_moment_ftlb"),
}

#: what is read at each point (left empty in a session to fill in)
READING_COLUMNS: dict[str, tuple[str, ...]] = {
    "beam": ("beam_V",), "flexure_angle": ("flexure_V",), "flexure_stiffness": ("flexure_V",),
    "sting": ("sting_V", "z_ft", "theta_s_rad"),
}


@dataclass
class Regression:
    """One bench regression as the design sees it: its terms, residual variance and information.

    ``s2`` [response unit^2]; ``info`` is ``X^T X``; ``h`` the target's gradient over its coefficients
    [target unit / coefficient unit]; ``start`` its place in the stacked coefficient vector.
    """

    kind: str
    response: str
    terms: tuple[str, ...]
    s2: float
    info: np.ndarray
    h: np.ndarray
    start: int
    params: np.ndarray
    dof: int = 0


@dataclass
class DesignProblem:
    """The regressions of a calibration with the target's gradient, and the sting deflections' cross term.

    ``cross``: ``(i, j, s_ij)`` for two regressions of one kind that share their design (their residuals
    correlate, ``s_ij`` [unit_i unit_j]): the covariance of their coefficients is ``s_ij (X^T X)^-1``.
    ``pooled``: kind -> the calibration's pooled points (the frame the terms are built on).
    """

    regressions: list[Regression]
    cross: list[tuple[int, int, float]]
    pooled: dict[str, pd.DataFrame]
    ranges: dict[str, dict[str, tuple[float, float]]] = field(default_factory=dict)

    def variance(self, points: dict[str, pd.DataFrame] | None = None) -> float:
        """The target's variance from the bench constants [target unit^2], with ``points`` (kind -> loads of
        new points) taken too."""
        return self._variance(self._invs(points))

    def _invs(self, points: dict[str, pd.DataFrame] | None) -> list[np.ndarray]:
        infos = [r.info.copy() for r in self.regressions]
        for kind, pts in (points or {}).items():
            if len(pts):
                for i, x in self.rows(kind, pts).items():
                    infos[i] += x.T @ x
        return [np.linalg.inv(m) for m in infos]

    def effective_dof(self, points: dict[str, pd.DataFrame] | None = None) -> float:
        """Welch-Satterthwaite degrees of freedom of the predicted variance: each regression's share is
        known as well as its residual variance (``dof`` of its fit; the new points add none, the
        prediction holds ``s^2`` at the fit's).  The predicted standard error's relative uncertainty is
        about ``1 / sqrt(2 nu)``."""
        invs = self._invs(points)
        share = [r.s2 * float(r.h @ a @ r.h) for r, a in zip(self.regressions, invs)]
        for i, j, sij in self.cross:  # (the cross term split between the two)
            c = sij * float(self.regressions[i].h @ invs[i] @ self.regressions[j].h)
            share[i] += c
            share[j] += c
        total = sum(share)
        den = sum(v**2 / r.dof for v, r in zip(share, self.regressions) if r.dof > 0)
        return total**2 / den if den > 0 else math.inf

    def _variance(self, invs: list[np.ndarray]) -> float:
        total = sum(r.s2 * float(r.h @ a @ r.h) for r, a in zip(self.regressions, invs))
        for i, j, sij in self.cross:
            total += 2.0 * sij * float(self.regressions[i].h @ invs[i] @ self.regressions[j].h)
        return float(total)

    def relevant(self) -> list[int]:
        """The regressions the target depends on (a gradient not negligible against the largest's share)."""
        share = [r.s2 * float(r.h @ np.linalg.inv(r.info) @ r.h) for r in self.regressions]
        top = max(share) if share else 0.0
        return [i for i, v in enumerate(share) if top > 0 and v > 1e-9 * top]

    def rows(self, kind: str, points: pd.DataFrame) -> dict[int, np.ndarray]:
        """Design rows of ``points`` (loads of ``kind``) for each regression of that kind, built on the pooled
        frame (a term normalised over the session, a loop or a warm-up, sees the new points with the old)."""
        df = _with_readings(self, kind, points)
        both = pd.concat([self.pooled[kind], df], ignore_index=True)
        n_old = len(self.pooled[kind])
        out = {}
        for i, r in enumerate(self.regressions):
            if r.kind == kind:
                out[i] = np.column_stack([TERMS[t].build(both) for t in r.terms])[n_old:]
        return out


# --------------------------------------------------------------------------- ranges and full scale
def load_ranges(pooled: dict[str, pd.DataFrame], full_scale: dict[str, float] | None) -> dict[str, dict[str, tuple[float, float]]]:
    """Each kind's load columns and the range a new point may take [base units].

    The magnitude is the policy's full scale of the column, else the largest load of it the sessions
    applied; the sign follows the sessions: both signs when they loaded both ways, else the one they used.
    A column the sessions never varied is held where it was (its one level).
    """
    fs = full_scale or {}
    out: dict[str, dict[str, tuple[float, float]]] = {}
    for kind, df in pooled.items():
        cols = {}
        for c in LOAD_COLUMNS.get(kind, ()):
            if c not in df:
                continue
            v = df[c].to_numpy(dtype=float)
            if np.ptp(v) == 0:
                cols[c] = (float(v[0]), float(v[0]))
                continue
            mag = float(fs.get(c, np.max(np.abs(v))))
            lo = -mag if v.min() < 0 else 0.0
            hi = mag if v.max() > 0 else 0.0
            cols[c] = (lo, hi)
        out[kind] = cols
    return out


def check_full_scale(kind: str, points: pd.DataFrame, full_scale: dict[str, float] | None, where: str = "plan"
                     ) -> None:
    """Refuse a point whose load is beyond the rig's full scale (:class:`~stingcal.errors.InputDataError`
    naming the column, the load and the limit)."""
    for c, limit in (full_scale or {}).items():
        if c not in points:
            continue
        v = points[c].to_numpy(dtype=float)
        bad = np.nonzero(np.abs(v) > limit * (1 + 1e-12))[0]
        if len(bad):
            i = int(bad[0])
            raise InputDataError(Problem(where, f"{kind} point {i + 1}, column {c!r}",
                                         f"load {v[i]:g} is beyond the rig's full scale {limit:g} "
                                         f"(policy.full_scale.{c}): plan within +-{limit:g}, or raise the "
                                         "full scale in rig.json if the rig is rated for more"))


# --------------------------------------------------------------------------- the problem
def design_problem(cs: CalibrationSet, sessions: list[BenchSession], g: np.ndarray,
                   full_scale: dict[str, float] | None = None, limits: dict[str, float] | None = None
                   ) -> DesignProblem:
    """The design problem of a calibration for a target whose gradient over ``cs.names`` is ``g``.

    Parameters
    ----------
    cs : the calibration, with its fits (:func:`stingcal.calibration.calibrate` of ``sessions``)
    sessions : the bench sessions it was fitted on
    g : d target / d constant, in ``cs.names`` order [target unit / constant unit]
    full_scale : canonical load column -> full scale [base units] (the rig's policy)
    limits : canonical load column -> the largest load to plan at [base units]; beyond full scale is refused
    """
    fs = dict(full_scale or {})
    index, _, J = constants_jacobian(cs)
    h_all = J.T @ np.asarray(g, dtype=float)
    by_kind: dict[str, list[pd.DataFrame]] = {}
    for s in sessions:
        by_kind.setdefault(s.header.kind, []).append(s.points)
    pooled = {k: pd.concat(v, ignore_index=True) for k, v in by_kind.items() if k in cs.fits}
    regs: list[Regression] = []
    for kind, fl in cs.fits.items():
        for f in fl:
            X = np.column_stack([TERMS[t].build(pooled[kind]) for t in f.terms])
            start = index[(kind, f.response, f.terms[0])]
            regs.append(Regression(kind, f.response, f.terms, f.resid_std ** 2, X.T @ X,
                                   h_all[start:start + len(f.terms)], start, np.asarray(f.params, dtype=float), f.dof))
    cross = []
    sting = {r.response: i for i, r in enumerate(regs) if r.kind == "sting"}
    if "z_ft" in sting and "theta_s_rad" in sting and regs[sting["z_ft"]].terms == regs[sting["theta_s_rad"]].terms:
        fz = next(f for f in cs.fits["sting"] if f.response == "z_ft")
        ft = next(f for f in cs.fits["sting"] if f.response == "theta_s_rad")
        cross.append((sting["z_ft"], sting["theta_s_rad"], float(fz.resid @ ft.resid) / fz.dof))
    ranges = load_ranges(pooled, fs)
    known = {c for cols in ranges.values() for c in cols}
    for c, lim in (limits or {}).items():
        if c not in known:
            raise InputDataError(Problem("--limit", f"column {c!r}", f"no session of the calibration applies it; "
                                         f"the loads are {', '.join(sorted(known))}"))
        top = max(max(abs(lo), abs(hi)) for cols in ranges.values() for cc, (lo, hi) in cols.items() if cc == c)
        if abs(lim) > top * (1 + 1e-12):
            why = (f"the rig's full scale {top:g} (policy.full_scale.{c})" if c in fs else
                   f"{top:g}, the largest load the calibration's sessions applied (the rig's policy gives no "
                   f"full scale for it: add policy.full_scale.{c} to rig.json to plan beyond it)")
            raise InputDataError(Problem("--limit", f"column {c!r}", f"load {lim:g} is beyond {why}: "
                                         f"plan within +-{top:g}"))
    for cols in ranges.values():
        for c, (lo, hi) in cols.items():
            if limits and c in limits:
                lim = abs(float(limits[c]))
                cols[c] = (max(lo, -lim), min(hi, lim))
    return DesignProblem(regs, cross, pooled, ranges)


def _with_readings(prob: DesignProblem, kind: str, points: pd.DataFrame) -> pd.DataFrame:
    """Points of ``kind`` with every other column the regressions build on: a load the sessions held at one
    level at that level, ``direction`` (``load``), a time after the last point, and a reading that is a
    regressor (the flexure bridge of a stiffness session, ``applied_moment ~ flexure_V ...``) predicted from
    the current fit."""
    old = prob.pooled[kind]
    df = points.reset_index(drop=True).copy()
    for c in LOAD_COLUMNS[kind]:
        if c in old and c not in df:
            df[c] = float(old[c].iloc[0])
    if "direction" in old and "direction" not in df:
        df["direction"] = "load"
    if "time_s" in old and "time_s" not in df:
        t = old["time_s"].to_numpy(dtype=float)
        step = float(np.median(np.diff(t))) if len(t) > 1 else 30.0
        df["time_s"] = t.max() + step * (1 + np.arange(len(df)))
    regs = [r for r in prob.regressions if r.kind == kind]
    needs = {c for r in regs for t in r.terms for c in TERMS[t].columns} - set(df.columns)
    for r in regs:
        for c in sorted(needs):
            if r.response not in needs and r.response in df and any(c in TERMS[t].columns for t in r.terms):
                df[c] = _solve_reading(r, old, df, c)
                needs.discard(c)
    for c in needs:  # (no regression predicts it: held at its mean)
        df[c] = float(old[c].mean()) if c in old else 0.0
    return df


def _solve_reading(r: Regression, old: pd.DataFrame, df: pd.DataFrame, col: str) -> np.ndarray:
    """The reading ``col`` at which regression ``r`` (its response a load) gives each point's load (Newton
    iterations on the fitted regression, from a start that solves its linear part)."""
    y = df[r.response].to_numpy(dtype=float)

    def rows(v: np.ndarray) -> np.ndarray:
        trial = df.copy()
        trial[col] = v
        both = pd.concat([old, trial], ignore_index=True)
        return np.column_stack([TERMS[t].build(both) for t in r.terms])[len(old):]

    ref = float(np.max(np.abs(old[col].to_numpy(dtype=float)))) or 1.0
    v = np.zeros(len(df))
    for _ in range(50):
        h = 1e-6 * ref
        f = rows(v) @ r.params - y
        d = (rows(v + h) @ r.params - rows(v) @ r.params) / h
        step = f / np.where(d != 0, d, 1.0)
        v = v - step
        if np.max(np.abs(step)) <= 1e-13 * ref:
            break
    return v


# --------------------------------------------------------------------------- candidates and the search
def candidate_grid(prob: DesignProblem, levels: int = 9) -> dict[str, pd.DataFrame]:
    """Every kind's candidate points: each varied load column at ``levels`` levels over its range (a product
    grid), and both directions where the sessions record one."""
    out = {}
    for kind, cols in prob.ranges.items():
        if kind not in prob.pooled:
            continue
        axes = {c: (np.linspace(lo, hi, levels) if hi > lo else np.array([lo])) for c, (lo, hi) in cols.items()}
        grid = np.meshgrid(*axes.values(), indexing="ij")
        df = pd.DataFrame({c: g.ravel() for c, g in zip(axes, grid)})
        if "direction" in prob.pooled[kind]:
            df = pd.concat([df.assign(direction="load"), df.assign(direction="unload")], ignore_index=True)
        out[kind] = df
    return out


def _score_fn(prob: DesignProblem, criterion: str):
    relevant = prob.relevant()
    if criterion == "A":
        return lambda invs: prob._variance(invs)
    if criterion == "D":
        return lambda invs: float(sum(np.linalg.slogdet(invs[i])[1] for i in relevant))
    raise InputDataError(Problem("--criterion", repr(criterion), "must be 'A' (the target's variance) or 'D' "
                                 "(the determinant of the information of the regressions it depends on)"))


def choose_points(prob: DesignProblem, n: int, criterion: str = "A", levels: int = 9,
                  kinds: list[str] | None = None, exchange_passes: int = 4) -> list[tuple[str, dict]]:
    """``n`` points that minimise the criterion: greedy additions, then exchanges until none improves.

    Returns ``[(kind, {column: load, ...}), ...]`` in the order they were chosen.  Deterministic (ties go
    to the first candidate in grid order).
    """
    cands = candidate_grid(prob, levels)
    if kinds:
        unknown = [k for k in kinds if k not in cands]
        if unknown:
            raise InputDataError(Problem("--kind", ", ".join(unknown), f"the calibration has no such session; "
                                         f"it has {', '.join(cands)}"))
        cands = {k: v for k, v in cands.items() if k in kinds}
    relevant = set(prob.relevant())
    carry = sorted({prob.regressions[i].kind for i in relevant})
    cands = {k: v for k, v in cands.items() if k in carry}
    if not cands:
        raise InputDataError(Problem("--kind" if kinds else "plan", ", ".join(kinds or []) or "target",
                                     f"no session of {'these kinds' if kinds else 'the calibration'} carries the "
                                     f"target: it depends on the {', '.join(carry) or 'no'} sessions' fits"
                                     + (" (plan for those kinds)" if carry else "")))
    rows = {k: prob.rows(k, v) for k, v in cands.items()}
    score = _score_fn(prob, criterion)
    infos = [r.info.copy() for r in prob.regressions]
    chosen: list[tuple[str, int]] = []

    def total(infs: list[np.ndarray]) -> float:
        return score([np.linalg.inv(m) for m in infs])

    def best_addition(infs: list[np.ndarray]) -> tuple[float, str, int]:
        invs = [np.linalg.inv(m) for m in infs]
        best = (math.inf, "", -1)
        for k, per in rows.items():
            vals = _scores_after(prob, invs, per, criterion, relevant)
            j = int(np.argmin(vals))
            if vals[j] < best[0] - 1e-15 * abs(best[0]) if math.isfinite(best[0]) else True:
                best = (float(vals[j]), k, j)
        return best

    def add(infs: list[np.ndarray], k: str, j: int, sign: float = 1.0) -> None:
        for i, X in rows[k].items():
            infs[i] += sign * np.outer(X[j], X[j])

    for _ in range(n):
        _, k, j = best_addition(infos)
        add(infos, k, j)
        chosen.append((k, j))
    for _ in range(exchange_passes):
        improved = False
        for pos in range(len(chosen)):
            k0, j0 = chosen[pos]
            now = total(infos)
            add(infos, k0, j0, -1.0)
            val, k, j = best_addition(infos)
            if val < now * (1 - 1e-9) and (k, j) != (k0, j0):
                add(infos, k, j)
                chosen[pos] = (k, j)
                improved = True
            else:
                add(infos, k0, j0)
        if not improved:
            break
    return [(k, {c: (v.item() if hasattr(v, "item") else v) for c, v in cands[k].iloc[j].items()}) for k, j in chosen]


def _scores_after(prob: DesignProblem, invs: list[np.ndarray], per: dict[int, np.ndarray], criterion: str,
                  relevant: set[int]) -> np.ndarray:
    """The criterion after adding each candidate row (Sherman-Morrison, every candidate at once)."""
    n = next(iter(per.values())).shape[0]
    if criterion == "D":  # -log det of the information: each relevant regression's gain is log(1 + x A x)
        base = float(sum(np.linalg.slogdet(invs[i])[1] for i in relevant))
        gain = np.zeros(n)
        for i, X in per.items():
            if i in relevant:
                gain += np.log1p(np.einsum("ij,jk,ik->i", X, invs[i], X))
        return base - gain
    base = prob._variance(invs)
    drop = np.zeros(n)
    us: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for i, X in per.items():
        U = X @ invs[i]  # rows: A x (A symmetric)
        den = 1.0 + np.einsum("ij,ij->i", U, X)
        us[i] = (U, den)
        drop += prob.regressions[i].s2 * (U @ prob.regressions[i].h) ** 2 / den
    for i, j, sij in prob.cross:
        if i in us and j in us:
            (Ui, den), (Uj, _) = us[i], us[j]
            drop += 2.0 * sij * (Ui @ prob.regressions[i].h) * (Uj @ prob.regressions[j].h) / den
    return base - drop


def uniform_points(prob: DesignProblem, allocation: dict[str, int]) -> dict[str, pd.DataFrame]:
    """The comparison design: each kind's points spread evenly over the same ranges (the primary load in
    equal steps from one end to the other, every other load by a low-discrepancy sequence over its range,
    so each column varies and the points fill the box)."""
    out = {}
    for kind, n in allocation.items():
        if n <= 0:
            continue
        i = np.arange(n)
        df = {}
        for m, (c, (lo, hi)) in enumerate(prob.ranges[kind].items()):
            w = (i / (n - 1) if n > 1 else np.array([0.5])) if m == 0 else ((i + 0.5) * _GOLDEN[m - 1]) % 1.0
            df[c] = lo + (hi - lo) * w
        out[kind] = pd.DataFrame(df)
    return out


_GOLDEN = (0.6180339887498949, 0.7548776662466927)  # the golden ratio's and the plastic number's fractions
