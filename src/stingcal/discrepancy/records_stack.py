"""The records' tare rows evaluated as one array: the records of one technique, channels and flow stacked a
record per row, a parameter vector per column (the records' fit's finite-difference Jacobian in one
evaluation), each entry by the same elementwise operations as the record alone, so that stacking changes
no digit of a fit.  The items are :mod:`~stingcal.discrepancy.records_fit`'s (``run_id``, ``technique``,
``xd``, ``channels``, ``ctx``, ``info``, ``damper``)."""

from __future__ import annotations

import functools
from dataclasses import replace
from typing import Any

import numpy as np

from ..effects.base import RecordInfo
from ..effects.records import evaluate, tare_residual

__all__: list[str] = []


#: each record's ``s`` and channel phasors, by its demodulation vector's identity (the vector, small, is
#: kept so that its id is not reused; the record and its samples are not)
_PHASORS: dict[int, tuple[np.ndarray, str, tuple[str, ...], complex, dict[str, complex]]] = {}


def _phasors(it: Any) -> tuple[complex, dict[str, complex]]:
    """A record's ``s`` [1/s] and channel phasors [V] from its demodulation vector (``evaluate`` copies the
    dict before a term changes it)."""
    hit = _PHASORS.get(id(it.xd))
    if hit is None or hit[0] is not it.xd or hit[1] != it.technique or hit[2] != it.channels:
        if len(_PHASORS) > 4096:
            _PHASORS.clear()
        s = complex(it.xd[0], it.xd[1]) if it.technique == "free" else complex(0.0, it.xd[1])
        ph = {ch: complex(it.xd[2 + 2 * i], it.xd[3 + 2 * i]) for i, ch in enumerate(it.channels)}
        hit = _PHASORS[id(it.xd)] = (it.xd, it.technique, it.channels, s, ph)
    return hit[3], hit[4]


def _column(values: list[Any], dtype: Any = None) -> np.ndarray:
    """One value per record as a column (a record per row), to broadcast against a parameter vector per column."""
    return np.array(values, dtype=dtype)[:, None]


#: the run context's fields that may differ between records evaluated together (:func:`_tare_rows_stacked`)
_CTX_ARRAYS = ("m", "x_cg", "q", "area", "length", "normal_load", "axial_load", "F_N_alpha")


#: :func:`_tare_rows_stacked`'s groups of records and their arrays, by the records' and weights' identities
#: (both kept, so that their ids are not reused)
_GROUPS: dict[tuple, tuple[list[Any], list[tuple]]] = {}


def _groups(items: list[Any], whiten: list[np.ndarray] | None) -> list[tuple]:
    """The records of one technique, channels and flow: their indices, ``s``, phasors, run context with a
    record per row, damper runs and stacked weights (what :func:`_tare_rows_stacked` evaluates as one)."""
    keep = list(items) + list(whiten or [])
    key = (tuple(map(id, items)), tuple(map(id, whiten)) if whiten is not None else None)
    hit = _GROUPS.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], keep)):
        return hit[1]
    by: dict[tuple, list[int]] = {}
    for k, it in enumerate(items):
        # the channels whose means the record carries are part of the group (a term's hook asks for them)
        means = tuple(sorted(it.info.means_V)) if it.info is not None else ()
        by.setdefault((it.technique, it.channels, it.ctx.V, it.ctx.alpha_m, it.ctx.plane, means), []).append(k)
    out = []
    for ks in by.values():
        its = [items[k] for k in ks]
        one = [_phasors(it) for it in its]
        s = _column([sk for sk, _ in one])
        ph = {ch: _column([phk[ch] for _, phk in one]) for ch in its[0].channels}
        ctx = replace(its[0].ctx, **{f: _column([getattr(it.ctx, f) for it in its]) for f in _CTX_ARRAYS})
        damped = [(j, f"C_{it.run_id}") for j, it in enumerate(its) if it.damper is not None]
        W = np.stack([whiten[k] for k in ks]) if whiten is not None else None
        out.append((ks, s, ph, ctx, damped, W, _stacked_info([it.info or RecordInfo() for it in its])))
    if len(_GROUPS) > 256:
        _GROUPS.clear()
    _GROUPS[key] = (keep, out)
    return out


def _stacked_info(infos: list[RecordInfo]) -> RecordInfo:
    """The records' :class:`RecordInfo` as one, each field a column with a record per row (the terms' hooks
    broadcast it against a parameter vector per column, as they do a record's number)."""
    col = functools.partial(_column, dtype=float)
    return RecordInfo(relay_gains=(col([i.relay_gains[0] for i in infos]), col([i.relay_gains[1] for i in infos])),
                      square_gains=(col([i.square_gains[0] for i in infos]),
                                    col([i.square_gains[1] for i in infos])),
                      means_V={ch: col([i.means_V[ch] for i in infos]) for ch in infos[0].means_V},
                      amplitude_rad=col([i.amplitude_rad for i in infos]),
                      omega_rad_per_s=col([i.omega_rad_per_s for i in infos]),
                      hours_since_stiffness=col([i.hours_since_stiffness for i in infos]))


def _tare_rows_stacked(items: list[Any], cc: Any, terms: tuple[str, ...], pp: dict[str, Any], p: dict[str, Any],
                       src: str, whiten: list[np.ndarray] | None, n: int) -> list[np.ndarray]:
    """The tare rows of :func:`_residuals` for a matrix of parameter vectors (``n`` of them) and terms whose
    hooks take arrays: the records of one technique, channels and flow evaluated as one array (a record per
    row, a parameter vector per column; their :class:`RecordInfo` stacked the same way), each entry by the
    same elementwise operations as the record alone.  Returns each record's whitened 2 x n rows, in the records' order."""
    rows: list[np.ndarray] = [np.empty(0)] * len(items)
    for ks, s, ph, ctx, damped, W, info in _groups(items, whiten):
        C_k = np.zeros((len(ks), n))
        for j, name in damped:
            C_k[j] = p[name]
        e = np.broadcast_to(tare_residual(evaluate(s, ph, cc, ctx, terms, pp, info, src), cc, C_k), (len(ks), n))
        r = np.stack([e.real, e.imag], axis=1)  # records x 2 x n
        if W is not None:
            r = W @ r
        for j, k in enumerate(ks):
            rows[k] = r[j]
    return rows


def _batch_jacobian(fun_many: Any, z: np.ndarray) -> np.ndarray:
    """scipy's two-point Jacobian of ``fun_many`` at ``z`` (its steps, ``sqrt(eps) max(1, |z|)`` signed as
    ``z``), every column from one call on the matrix of ``z`` and its ``len(z)`` steps."""
    sign = np.where(z >= 0, 1.0, -1.0)
    h = np.finfo(float).eps ** 0.5 * sign * np.maximum(1.0, np.abs(z))
    h = (z + h) - z
    Z = np.repeat(z[:, None], len(z) + 1, axis=1)
    Z[np.arange(len(z)), np.arange(1, len(z) + 1)] += h
    R = fun_many(Z)
    return (R[:, 1:] - R[:, :1]) / h
