"""Small numerical helpers shared by the fits (no physics here)."""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

__all__ = ["effective_dof", "jacobian"]


def jacobian(fn: Callable[[np.ndarray], np.ndarray], x: np.ndarray, *, rel: float = 1e-6, floor: float = 1e-12,
             zero_step: float | None = None, active: np.ndarray | None = None, central: bool = True,
             f0: np.ndarray | None = None, vectorized: bool = False) -> np.ndarray:
    """Finite-difference Jacobian of ``fn`` at ``x``.

    Parameters
    ----------
    rel, floor : step ``h = rel * max(|x_i|, floor)``
    zero_step : step where ``x_i == 0`` (default ``rel * floor``)
    active : boolean mask of the columns to compute (others are zero)
    central : central differences (error O(h^2)), else forward (O(h), half the calls)
    f0 : ``fn(x)`` when already known (forward differences)
    vectorized : ``fn`` takes an ``(n, k)`` array whose columns are points and returns ``(m, k)``: every
        column of the Jacobian from one call (the same steps, the same differences)
    """
    x = np.asarray(x, dtype=float)
    base = fn(x) if (f0 is None and not central) else f0
    n_out = len(base) if base is not None else len(fn(x))
    J = np.zeros((n_out, len(x)))
    cols = range(len(x)) if active is None else np.nonzero(active)[0].tolist()
    steps = rel * np.maximum(np.abs(x), floor)
    if zero_step is not None:
        steps[x == 0] = zero_step
    if vectorized:
        idx = np.asarray(cols, dtype=int)
        h = steps[idx]
        k = np.arange(len(idx))
        Xp = np.repeat(x[:, None], len(idx), axis=1)
        Xp[idx, k] += h
        if central:
            Xm = np.repeat(x[:, None], len(idx), axis=1)
            Xm[idx, k] -= h
            J[:, idx] = (fn(Xp) - fn(Xm)) / (2 * h)
        else:
            J[:, idx] = (fn(Xp) - np.asarray(base)[:, None]) / h
        return J
    for i, h in zip(cols, steps[cols].tolist()):
        xp = x.copy()
        xp[i] += h
        if central:
            xm = x.copy()
            xm[i] -= h
            J[:, i] = (fn(xp) - fn(xm)) / (2 * h)
        else:
            J[:, i] = (fn(xp) - base) / h
    return J


def effective_dof(J: np.ndarray, cov: np.ndarray, nu: np.ndarray, var: np.ndarray | None = None,
                  sources: Sequence[Sequence[str]] | None = None, negligible: float = 1e-6) -> np.ndarray:
    """Welch-Satterthwaite effective degrees of freedom of ``y = J x``, with correlated inputs.

    The formula ``nu_eff = u^4 / sum_g u_g^4 / nu_g`` holds for *independent* sources ``g`` of
    estimated variance.  Inputs that share a source (the constants of one regression share its residual
    variance, correlated or not) or are correlated with one another (a tare's parameters and the bench
    constants it was fitted with) are one source here: the connected groups of the inputs linked by a
    shared label of ``sources`` or by a correlation, each contributing ``u_g^2 = J_g C_g J_g^T`` (its
    correlations included, so a cancellation inside a group shrinks its share, never the dof), with the
    smallest dof of the members that contribute to it (a group pooling several regressions is known as
    well as its worst one: a lower bound).  Uncorrelated inputs of separate sources are groups of one,
    where this is the classical formula; the constants of one regression give exactly its dof, whatever
    ``J``.

    Parameters
    ----------
    J : (m, n) sensitivities of the ``m`` outputs to the ``n`` inputs
    cov : (n, n) the inputs' covariance
    nu : (n,) each input's dof (``inf`` or ``<= 0``: known exactly as far as its dof goes; adds nothing)
    var : (m,) the outputs' whole variance (default ``diag(J cov J^T)``); a part from exactly known
        sources (records' noise) belongs here and not in ``cov``
    sources : per input, the labels of the regressions behind it (inputs sharing one are one source)
    negligible : a member whose own share ``J_i^2 C_ii`` is below this fraction of its group's largest
        does not set the group's dof

    Returns
    -------
    (m,) effective dof (``inf`` when no finite-dof input contributes)
    """
    # deferred for start-up time: scipy.sparse, which no other helper here needs (0.6 s to import)
    from scipy.sparse.csgraph import connected_components

    J = np.atleast_2d(np.asarray(J, dtype=float))
    cov = np.asarray(cov, dtype=float)
    nu = np.asarray(nu, dtype=float)
    if var is None:
        var = np.einsum("ij,jk,ik->i", J, cov, J)
    var = np.maximum(np.asarray(var, dtype=float), 0.0)
    denom = np.zeros(J.shape[0])
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    idx = np.nonzero(np.isfinite(nu) & (nu > 0) & (sd > 0))[0]
    if len(idx):
        linked = np.abs(cov[np.ix_(idx, idx)] / np.outer(sd[idx], sd[idx])) > 1e-12
        if sources is not None:
            names = sorted({lab for i in idx.tolist() for lab in sources[i]})
            if names:
                col = {lab: j for j, lab in enumerate(names)}
                M = np.zeros((len(idx), len(names)))  # input x regression incidence
                for row, i in enumerate(idx.tolist()):
                    for lab in sources[i]:
                        M[row, col[lab]] = 1.0
                linked |= (M @ M.T) > 0
        _, group = connected_components(linked, directed=False)
        for g in np.unique(group):
            members = idx[group == g]
            Jg = J[:, members]
            u2 = np.maximum(np.einsum("ij,jk,ik->i", Jg, cov[np.ix_(members, members)], Jg), 0.0)
            own = Jg**2 * (sd[members] ** 2)[None, :]
            big = (own > 0) & (own >= negligible * own.max(axis=1, keepdims=True))
            nu_g = np.where(big, nu[members][None, :], np.inf).min(axis=1)
            ok = np.isfinite(nu_g) & (u2 > 0)
            denom += np.where(ok, u2**2 / np.where(ok, nu_g, 1.0), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(denom > 0, var**2 / np.where(denom > 0, denom, 1.0), np.inf)
