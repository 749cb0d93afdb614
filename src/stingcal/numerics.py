"""Small numerical helpers shared by the fits (no physics here)."""

from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["jacobian"]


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
