"""What a plan shrinks: a bench constant, or a reduced derivative of a wind run through the whole chain.

A target is a number with its gradient over the calibration's constants: for a constant the unit
vector; for a run's ``Cmq_plus_Cmalphadot`` (or ``D``, ``M_alpha``, ``Cmalpha``) the reduction's
derivative over every constant, the tare's included, folded back onto the bench constants through
the tare's own dependence on them.  The tare version's joint covariance holds that dependence:
its cross block is ``Jc C_cc`` (``Jc = d tare / d bench constants``, :func:`stingcal.tare.fit_tare`),
so ``Jc = C_tc C_cc^-1`` and the bench constants' total gradient is ``g_c + Jc^T g_t``.  What bench
points cannot change (the tare records' noise, the run's demodulation) is kept as ``var_other``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Mapping

import numpy as np

from ..calibration import CalibrationSet
from ..constants import Constants
from ..demod import demod_record
from ..errors import InputDataError, Problem
from ..formats import ModelInfo, RunRecord
from ..numerics import jacobian
from ..quantities import RunContext
from ..reduction import channel_means, reduce_demod

__all__ = ["Target", "constant_target", "run_target", "RUN_TARGETS"]

#: what a run target may name, with its unit
RUN_TARGETS = {"Cmq_plus_Cmalphadot": "1/rad", "Cmalpha": "1/rad", "D": "ft-lb-s/rad", "M_alpha": "ft-lb/rad",
               "Cnr_minus_Cnbetadot_cos_alpha": "1/rad", "Cnbeta_cos_alpha": "1/rad"}


@dataclass(frozen=True)
class Target:
    """A number to make more certain, with its gradient over the bench constants.

    Attributes
    ----------
    name : str              ``K_b`` or ``Cmq_plus_Cmalphadot@R-0008``
    unit : str
    value : float           at the current estimates
    g : ndarray             d target / d constant over ``CalibrationSet.names`` (the tare's dependence folded in)
    var_other : float       [unit^2] the variance bench points cannot change (tare records, demodulation)
    var_tare, var_run : float  [unit^2] of ``var_other``: the tare records' share (common to every run reduced
        with the tare) and the run's own (its demodulation: what repeating the run shrinks)
    evaluate : callable     the target from new bench constants (name -> value), everything else held
    """

    name: str
    unit: str
    value: float
    g: np.ndarray
    var_other: float = 0.0
    run_id: str | None = None
    var_tare: float = 0.0
    var_run: float = 0.0
    var_bench: float = 0.0
    #: the run's flow condition (wind runs): ``(alpha [rad], Mach)``
    condition: tuple[float, float] | None = None
    #: d target / d tare quantity (``I_y``, ``M_thetadot_f``, the tare terms' parameters) [unit / its unit]
    g_tare: Mapping[str, float] = field(default_factory=dict)
    evaluate: Callable[[Mapping[str, float]], float] | None = field(default=None, compare=False, repr=False)


def constant_target(cs: CalibrationSet, name: str) -> Target:
    """A bench constant of the calibration (``K_b``, ``M_theta_f``, ``dz_dF``...)."""
    if name not in cs.names:
        raise InputDataError(Problem("--target", repr(name), f"not a constant of the calibration; it has "
                                     f"{', '.join(cs.names)} (or name a wind run's derivative: "
                                     "Cmq_plus_Cmalphadot@RUN)"))
    g = np.zeros(len(cs.names))
    g[cs.names.index(name)] = 1.0
    return Target(name, cs.estimate(name).unit, cs.value(name), g, 0.0, None,
                  var_bench=float(cs.cov[cs.names.index(name), cs.names.index(name)]),
                  evaluate=lambda v: float(v[name]))


def run_target(cs: CalibrationSet, constants: Constants, record: RunRecord, model: ModelInfo, key: str, *,
               plane: str = "pitch", sting: str = "measured") -> Target:
    """A reduced number of one run (``key`` of :data:`RUN_TARGETS`) as a function of the bench constants.

    Parameters
    ----------
    cs : the calibration refitted from its sessions (its ``names`` order the gradient)
    constants : the calibration and tare pair the run is reduced with (their joint covariance)
    record, model : the run's record and mass properties
    """
    if key not in RUN_TARGETS:
        raise InputDataError(Problem("--target", repr(key), f"a run target is one of {', '.join(RUN_TARGETS)}"))
    h = record.header
    dm = demod_record(record.t_s, record.channels, h.technique)
    ctx = RunContext.from_header(h, model, plane)
    means = channel_means(record) if constants.terms else None
    c1 = replace(constants, stderr_scale=1.0)

    def reduce(c: Constants):
        return reduce_demod(dm, c, ctx, sting=sting, run_id=h.run_id, technique=h.technique,
                            condition=h.condition, means_V=means,
                            t_record_s=h.recorded_at.timestamp())

    red = reduce(c1)
    if red.values.get(key) is None:
        raise InputDataError(Problem(f"run {h.run_id}", f"target {key!r}", f"the run gives no {key} (a "
                                     f"{h.condition} run has no flow): name a wind run, or D"))
    names = c1.names()
    x0 = c1.vector()
    cov_names = list(c1.cov_names)
    if "I_y" not in cov_names:
        raise InputDataError(Problem("plan", "constants", "a run target needs the tare version's joint covariance"))
    k = cov_names.index("I_y")
    cal, head = cov_names[:k], cov_names[k:]
    C = np.asarray(c1.cov, dtype=float)
    C_cc = C[:k, :k]
    Jc = C[k:, :k] @ np.linalg.pinv(C_cc, rcond=1e-12)
    pos = {n: i for i, n in enumerate(names)}

    def at(x: np.ndarray) -> float:
        return float(reduce(c1.with_vector(x)).values[key])

    active = np.array([n in cov_names for n in names])
    G = jacobian(lambda x: np.array([at(x)]), x0, rel=1e-6, floor=1e-12, zero_step=1e-9, active=active)[0]
    g_cov = np.array([G[pos[n]] for n in cov_names])
    g_cal = g_cov[:k] + Jc.T @ g_cov[k:]
    var_bench = float(g_cal @ C_cc @ g_cal)
    var_const = float(g_cov @ C @ g_cov)
    se = float(red.stderr[key])
    g = np.zeros(len(cs.names))
    for i, n in enumerate(cal):
        if n in cs.names:
            g[cs.names.index(n)] = g_cal[i]
    c0 = np.array([c1.value(n) for n in cal])
    t0 = np.array([c1.value(n) for n in head])

    def evaluate(values: Mapping[str, float]) -> float:
        c = np.array([float(values.get(n, v)) for n, v in zip(cal, c0)])
        t = t0 + Jc @ (c - c0)
        x = x0.copy()
        for n, v in zip(cal + head, np.concatenate([c, t])):
            x[pos[n]] = v
        return at(x)

    flow = getattr(h, "flow", None)
    return Target(f"{key}@{h.run_id}", RUN_TARGETS[key], float(red.values[key]), g, max(se**2 - var_bench, 0.0),
                  h.run_id, max(var_const - var_bench, 0.0), max(se**2 - var_const, 0.0), var_bench,
                  None if flow is None else (float(flow.alpha_m_rad), float(flow.mach)),
                  dict(zip(head, map(float, g_cov[k:]))), evaluate)
