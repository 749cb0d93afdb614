"""The finder's step decision, drawn: what planned records make it decide, in the linearisation at the estimates.

The F test alone (:func:`~stingcal.plan.hypotheses.nested_power`) leaves out three things the finder does
at a step (:func:`stingcal.discrepancy.records_scope._records_scope`): it takes the candidate of smallest p
value (a lag on ``beam_V`` has to beat the same lag on ``sting_V``, dry friction has to beat
velocity-squared damping), it drops a candidate fitted with the sign physics rules out by more than two
standard errors, and it only names a channel when the rival channel falls behind by the margin of 4.  It
also decides with the records it already has: their residuals are what they are, only the new records'
noise is to come.

:func:`step_power` draws that decision.  Each model of the step (the step's base, the term, its rivals)
is linearised at its fit to the existing records (``r`` its whitened residual over the existing rows, the
prior rows and every candidate record's rows, the candidates' rows being those of noise-free records
simulated on the true side at its estimates; ``J`` its Jacobian).  A planned record's rows get, per draw,
white noise plus the scatter of the true side's parameters about their estimates (their covariance from
the existing records), pushed through the true side's Jacobian: the predictive distribution of the new
record given the existing ones.  Each model's RSS is then a projection, the F test and its p value
those of the finder, and the decision that of the finder's step.  With the existing records' rows given
(``held``), the finder's leave-one-out check of the step's winner is drawn too (:func:`_held_out`: up to six
records held out in turn, the base and the term refitted on the rest, the held-out record predicted with
its own damper refitted; accepted when the term predicts the held-out records better and its sizes agree
across the folds).  Not drawn: the steps before and after, and the finder's Wald test of the winner's own
size (``records_scope._size_unresolved``; in this linearisation the F test and the Wald test agree, so it
only acts where the records' model is far from linear).  The held-out records are taken in the order the
finder will see them on the assumption that planned records are appended after the existing ones, and
every column only the held-out record reads is refitted (the finder refits its damper's damping).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.stats

from ..discrepancy.records_scope import CHANNEL_MARGIN, loo_folds
from ..effects.base import SIGN_SIGMAS

__all__ = ["StepModel", "step_power"]


@dataclass
class StepModel:
    """One model of the finder's step, linearised at its fit to the existing records.

    ``r`` [whitened] its residual over every row (existing, prior, candidates'), ``J`` its Jacobian
    [whitened per parameter unit], ``k`` its parameter count as the finder counts it (calibration
    constants cancel), ``term`` the candidate it adds to the base ("" for the base), ``signs``: column
    index and physical sign (+1/-1) of each own parameter the finder's admissibility check reads.
    """

    term: str
    r: np.ndarray
    J: np.ndarray
    k: int
    signs: list[tuple[int, int]] = field(default_factory=list)
    #: column index of each own parameter of the term, and its value at the fit (the leave-one-out check's sizes)
    own: list[int] = field(default_factory=list)
    own_values: np.ndarray = field(default_factory=lambda: np.zeros(0))


def _basis(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal basis of ``A``'s columns (rank-revealing), its singular values and right vectors."""
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    keep = s > s[0] * 1e-10 if s.size else np.zeros(0, bool)
    return U[:, keep], s[keep], Vt[keep]


def _draws(models: list[StepModel], sel: np.ndarray, n_old: int, B_noise: np.ndarray, n_fixed: int,
           ) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Per model the RSS of each draw (columns of ``B_noise``, the perturbation of the rows of ``sel`` after its
    first ``n_old``), and per model the own parameters' steps and standard errors (rows: its ``signs``);
    ``n_fixed`` rows (the prior's) do not count in the degrees of freedom."""
    rss, vals, ses = [], [], []
    pos = np.arange(n_old, len(sel))
    for m in models:
        A = m.J[sel]
        b = np.repeat(m.r[sel][:, None], B_noise.shape[1], axis=1)
        b[pos] += B_noise
        Q, s, Vt = _basis(A)
        proj = Q.T @ b
        e2 = np.maximum((b * b).sum(axis=0) - (proj * proj).sum(axis=0), 0.0)
        rss.append(e2)
        if m.signs:
            cols = [i for i, _ in m.signs]
            # d = -pinv(A) b: the linearised parameter step from the fit to the existing records
            P = (Vt.T[cols] / s) @ Q.T
            d = -(P @ b)
            cov_diag = ((Vt.T[cols] / s) ** 2).sum(axis=1)
            dof = max(len(sel) - n_fixed - m.k, 1)
            scale = np.maximum(e2 / dof, 1.0)
            vals.append(d)
            ses.append(np.sqrt(cov_diag[:, None] * scale[None, :]))
        else:
            vals.append(np.zeros((0, b.shape[1])))
            ses.append(np.zeros((0, b.shape[1])))
    return np.array(rss), vals, ses


def _held_out(base: StepModel, term: StepModel, sel: np.ndarray, n_fixed: int, B: np.ndarray, recs: list[np.ndarray],
              n_prior: int, stable_always: bool) -> np.ndarray:
    """Per draw, whether the finder's leave-one-out check accepts ``term`` over ``base``.

    ``recs``: each record's positions in ``sel`` (the existing records in order, then the new ones); ``B`` the
    draws' perturbation of the rows after the first ``n_fixed``.  As ``records_scope._leave_one_out``: the folds
    spread over the records; per fold both models fitted to the other rows, the held-out record's rows
    predicted with the columns only it reads (its damper's damping) refitted; accepted when the term's summed
    held-out RSS is the smaller and (unless ``stable_always``, an effect that moves the sting) its own
    parameters' fold values agree within 5 of their standard errors plus 20 % of their weighted mean.
    """
    n_draw = B.shape[1]
    if len(recs) < 3:  # a fold needs two records to fit on: no fold, no held-out record improved
        return np.zeros(n_draw, bool)
    folds = loo_folds(len(recs))
    gain = {}
    sizes, ses = [], []
    for m in (base, term):
        A = m.J[sel]
        b = np.repeat(m.r[sel][:, None], n_draw, axis=1)
        b[n_fixed:] += B
        total = np.zeros(n_draw)
        for k in folds:
            out = np.zeros(len(sel), bool)
            out[recs[k]] = True
            Q, s, Vt = _basis(A[~out])
            P = Vt.T / s
            coef = -(P @ (Q.T @ b[~out]))
            e = b[out] + A[out] @ coef
            only = np.flatnonzero(np.any(A[out] != 0, axis=0) & ~np.any(A[~out] != 0, axis=0))
            if only.size:  # the held-out record's own nuisance (a damper's damping) refitted, the rest fixed
                Qn = _basis(A[out][:, only])[0]
                e = e - Qn @ (Qn.T @ e)
            total += (e * e).sum(axis=0)
            if m is term and m.own and not stable_always:
                rest = b[~out] + A[~out] @ coef
                dof = max(int((~out).sum()) - n_prior - m.k, 1)
                scale = np.maximum((rest * rest).sum(axis=0) / dof, 1.0)
                sizes.append(m.own_values[:, None] + coef[m.own])
                ses.append(np.sqrt((P[m.own] ** 2).sum(axis=1)[:, None] * scale[None, :]))
        gain[m is term] = total
    ok = gain[True] < gain[False]
    if sizes:
        sz, se = np.concatenate(sizes), np.concatenate(ses)
        good = np.isfinite(sz) & np.isfinite(se) & (se > 0)
        w = np.where(good, 1.0 / np.where(good, se, 1.0) ** 2, 0.0)
        mean = (w * np.where(good, sz, 0.0)).sum(axis=0) / np.maximum(w.sum(axis=0), 1e-300)
        stable = np.all(~good | (np.abs(sz - mean) < 5 * se + 0.2 * np.abs(mean)), axis=0)
        if sz.shape[0] >= 2:
            stable &= good.sum(axis=0) >= 2
        ok &= stable
    return ok


def step_power(base: StepModel, cands: list[StepModel], truth: StepModel, fixed: np.ndarray, idx: list[np.ndarray],
               chosen: list[int], n_prior: int, level: float, decide: str, rival: str = "",
               margin: float = CHANNEL_MARGIN, z_x: np.ndarray | None = None, z_e: list[np.ndarray] | None = None,
               estimates: dict[str, np.ndarray] | None = None, held: list[np.ndarray] | None = None,
               stable_always: bool = False) -> float:
    """The fraction of draws in which the finder's step, with the records ``chosen`` added, decides ``decide``.

    Parameters
    ----------
    base, cands : the step's base model and its candidates (each ``base + (term,)``)
    truth : the true side's model (one of ``cands``): its Jacobian and the existing rows' covariance give the
        scatter of its parameters about the estimates
    fixed : rows always in the fit (existing records' and prior rows); ``idx[k]``: candidate record ``k``'s rows
    chosen : candidate records added (indices into ``idx``)
    n_prior : how many of ``fixed`` are prior rows (the finder's ``n`` leaves them out)
    level : the step's test level (alpha over the routes and the step's candidates)
    decide : the term the decision is for (a nested pair's H1 term, or a channel pair's true channel)
    rival : a channel pair's other channel: ``decide`` must also beat it by ``margin`` in RSS
    z_x, z_e : standard normal draws (``z_x`` parameters x draws; ``z_e[k]`` record ``k``'s rows x draws), the same
        for every choice so that choices compare without Monte Carlo noise between them
    estimates : per candidate term, the own parameters' values at the fit to the existing records (same order as
        its ``signs``); the draw's estimate is this plus the linearised step
    held : the existing records' rows (each a subset of ``fixed``, in the records' order): the finder's
        leave-one-out check of ``decide`` drawn as well (None: not drawn); ``stable_always`` skips its size
        agreement (the finder does, for an effect that moves the sting)

    Returns
    -------
    float : the fraction of draws decided for ``decide``
    """
    new = np.concatenate([idx[k] for k in chosen]).astype(int) if chosen else np.zeros(0, int)
    sel = np.concatenate([fixed, new]).astype(int)  # a record chosen twice: its rows twice, its noise drawn anew
    n_draw = z_x.shape[1]
    noise = []
    for j, k in enumerate(chosen):
        again = chosen[:j].count(k)
        # a repeat of a record: the same draws paired with other columns (independent of the first copy's)
        noise.append(np.roll(z_e[k], 7919 * again % max(n_draw, 1) + again, axis=1) if again else z_e[k])
    if new.size:
        Q, s, Vt = _basis(truth.J[fixed])
        dof_t = max(len(fixed) - n_prior - truth.k, 1)
        rss_t = float(truth.r[fixed] @ truth.r[fixed])
        # the true side's parameters scatter about their estimates with the existing records' covariance
        # (the finder's: inv(J'J) times the residual variance when above 1), seen through the new rows
        L = truth.J[new] @ (Vt.T / s) * math.sqrt(max(rss_t / dof_t, 1.0))
        B = L @ z_x[: L.shape[1]] + np.concatenate(noise)
    else:
        B = np.zeros((0, n_draw))
    models = [base] + cands
    rss, vals, ses = _draws(models, sel, len(fixed), B, n_prior)
    n = len(sel) - n_prior
    p_vals, ok = [], []
    for j, m in enumerate(cands, start=1):
        p_add = max(m.k - base.k, 1)
        dof = max(n - m.k, 1)
        F = ((rss[0] - rss[j]) / p_add) / np.maximum(rss[j] / dof, 1e-300)
        p_vals.append(scipy.stats.f.sf(F, p_add, dof))
        good = np.ones(n_draw, bool)
        est = (estimates or {}).get(m.term)
        for i, (_, sign) in enumerate(m.signs):
            v = (est[i] if est is not None else 0.0) + vals[j][i]
            good &= ~(sign * v < -SIGN_SIGMAS * ses[j][i])  # effects.base.inadmissible's sign rule
        ok.append(good)
    P = np.where(np.array(ok), np.array(p_vals), np.inf)
    win = np.argmin(P, axis=0)
    terms = [m.term for m in cands]
    if decide not in terms:
        return 0.0
    d = terms.index(decide)
    hit = (win == d) & (P[d] < level)
    if rival:
        others = [j for j, m in enumerate(cands) if m.term.partition(":")[0] == decide.partition(":")[0] and j != d]
        for j in others:
            # the finder lists a rival channel (the channel then uncertain) when it is admissible and within
            # the margin
            hit &= ~(np.array(ok)[j] & (rss[j + 1] - rss[d + 1] < margin))
    if held is not None and hit.any():
        pos = {int(r): i for i, r in enumerate(fixed)}
        recs = [np.array([pos[int(r)] for r in rows]) for rows in held]
        j = len(fixed)
        for k in chosen:
            recs.append(np.arange(j, j + len(idx[k])))
            j += len(idx[k])
        hit &= _held_out(base, cands[d], sel, len(fixed), B, recs, n_prior, stable_always)
    return float(hit.mean())
