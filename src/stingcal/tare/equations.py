"""The tare equations over prepared records: the parameter layout and the weighted residual problem.

Each record's complex tare equation (physics.md section 4 with ``M_alpha = D = 0``) through
:func:`stingcal.effects.records.evaluate`, whitened by its demodulation covariance; the parameter
vector is ``I_y``, ``M_thetadot_f``, the terms' parameters and one damping per damper run.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import scipy.optimize

from ..constants import Constants
from ..demod import ForcedDemod, FreeDemod
from ..effects import canonical_terms, effect, record_parameters_of
from ..effects.records import evaluate, needs_gains, record_info, tare_residual
from ..numerics import jacobian
from ..quantities import RunContext
from ..reduction import demod_vector

__all__ = ["default_tare_terms"]


# --------------------------------------------------------------------------- the equations
@dataclass(frozen=True)
class _Item:
    run_id: str
    technique: str
    condition: str
    dm: ForcedDemod | FreeDemod
    ctx: RunContext
    channels: tuple[str, ...]
    damper_known: float | None
    means_V: dict[str, float] = field(default_factory=dict)
    t_record_s: float | None = None  # recorded time [POSIX s] (a stiffness trend's clock)


@dataclass(frozen=True)
class _Layout:
    """The fit's parameter vector: ``I_y``, ``M_thetadot_f``, the terms' parameters, one damping per damper."""

    params: tuple[str, ...]
    n_damp: int

    @property
    def head(self) -> int:
        return 2 + len(self.params)

    def constants(self, x: np.ndarray, c: Constants) -> tuple[Constants, dict[str, float]]:
        """The constants at ``x`` and the terms' parameter values."""
        p = {n: float(v) for n, v in zip(self.params, x[2:self.head])}
        return replace(c, I_y=float(x[0]), M_thetadot_f=float(x[1])).with_values(p), p

    def dampers(self, x: np.ndarray, items: list[_Item]) -> list[float]:
        C, j = [], self.head
        for it in items:
            if it.damper_known is not None:
                C.append(float(x[j]))
                j += 1
            else:
                C.append(0.0)
        return C


def _layout(terms: tuple[str, ...], items: list[_Item], exclude: tuple[str, ...] = ()) -> _Layout:
    names = tuple(p.name for t in terms for p in record_parameters_of(t) if p.name not in exclude)
    return _Layout(names, sum(it.damper_known is not None for it in items))


class _Problem:
    """The weighted tare problem over prepared records (phasor vectors fixed; constants may be nudged)."""

    def __init__(self, items: list[_Item], c: Constants, sting: str, terms: tuple[str, ...],
                 exclude: tuple[str, ...] = ()):
        self.items, self.c, self.sting = items, c, sting
        self.fit_terms = terms
        self.all_terms = canonical_terms(tuple(c.terms) + terms)
        self.lay = _layout(terms, items, exclude)
        self.xds, self.covs, self.infos = [], [], []
        gains = needs_gains(self.all_terms)
        for it in items:
            xd, cv = demod_vector(it.dm, list(it.channels))
            self.xds.append(xd)
            self.covs.append(cv)
            self.infos.append(record_info(it.dm, c.K_f, it.means_V, gains, it.t_record_s, c.t_stiffness_s))
        self.L_inv: list[np.ndarray] | None = None

    def residual(self, k: int, xd: np.ndarray, cx: Constants, p: dict[str, float], C_k: float) -> tuple[complex, complex]:
        it = self.items[k]
        s = complex(xd[0], xd[1]) if it.technique == "free" else complex(0.0, xd[1])
        ph = {ch: complex(xd[2 + 2 * i], xd[3 + 2 * i]) for i, ch in enumerate(it.channels)}
        ev = evaluate(s, ph, cx, it.ctx, self.all_terms, {**cx.params, **p}, self.infos[k], self.sting)
        return tare_residual(ev, cx, C_k), ev.eps

    def whitened(self, x: np.ndarray, c: Constants | None = None) -> np.ndarray:
        cx, p = self.lay.constants(x, c or self.c)
        C = self.lay.dampers(x, self.items)
        out = []
        for k in range(len(self.items)):
            e, _ = self.residual(k, self.xds[k], cx, p, C[k])
            r = np.array([e.real, e.imag])
            out.append(self.L_inv[k] @ r if self.L_inv is not None else r)
        return np.concatenate(out)

    def solve(self, x0: np.ndarray, c: Constants | None = None) -> Any:
        return scipy.optimize.least_squares(lambda z: self.whitened(z, c), x0, x_scale="jac", method="lm",
                                            xtol=1e-14, ftol=1e-14)

    def whiten_at(self, x: np.ndarray) -> None:
        """Each record's two equations whitened by their covariance from the demodulation, at ``x``."""
        cx, p = self.lay.constants(x, self.c)
        C = self.lay.dampers(x, self.items)
        L = []
        for k, cv in enumerate(self.covs):
            def e_of(v: np.ndarray, k=k) -> np.ndarray:
                e, _ = self.residual(k, v, cx, p, C[k])
                return np.array([e.real, e.imag])
            Jd = jacobian(e_of, self.xds[k], floor=1e-9)
            S = Jd @ cv @ Jd.T + np.eye(2) * 1e-30
            L.append(np.linalg.inv(np.linalg.cholesky(S)))
        self.L_inv = L


def _needs_sting(ref: str) -> bool:
    return effect(ref).requires_sting(ref.partition(":")[2])


def _nudged(c: Constants, name: str, v: float) -> Constants:
    return c.with_values({name: v})


def default_tare_terms(items: list[Any], c: Constants, sting: str) -> tuple[str, ...]:
    """The terms a tare fits unless told: ``sting_mode`` (``J_t``, which no bench session measures) when the
    sting moves and the records span more than 10 % in frequency (``J_t`` scales ``eps`` by
    ``1/(1 + k J_t s^2)``, an ``s^4`` signature that records at two or more frequencies separate from
    ``I_y``'s ``s^2``)."""
    freqs = [abs(it.dm.omega if isinstance(it.dm, ForcedDemod) else it.dm.omega_d) for it in items]
    n_d = sum(getattr(it, "damper_known", None) is not None for it in items)
    if (sting != "none" and c.dtheta_s_dM != 0.0 and freqs and max(freqs) > 1.1 * min(freqs)
            and 2 * len(items) >= 4 + n_d):
        return ("sting_mode",)
    return ()
