"""What a tare fit returns: each record's share of it, and the fit with its one-``I_y`` test."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..effects import moves, record_parameters_of

__all__ = ["TareRecord", "TareFit"]


@dataclass(frozen=True)
class TareRecord:
    """One record's part in a tare fit.

    ``I_y`` [slug-ft^2] and ``I_y_se`` are this record's own estimate with ``M_thetadot_f`` and the terms
    held at the joint values; ``damper_fit`` [ft-lb-s/rad] is the fitted damping of a bench damper run
    and ``damper_known`` the header's value.
    """

    run_id: str
    technique: str
    condition: str
    s: complex
    eps: complex
    I_y: float
    I_y_se: float
    damper_known: float | None
    damper_fit: float | None
    damper_se: float | None


@dataclass(frozen=True)
class TareFit:
    """Result of a tare fit.

    Attributes
    ----------
    sting_source : ``"measured"``, ``"calculated"`` or ``"none"``
    I_y, I_y_se : [slug-ft^2];  M_thetadot_f, M_thetadot_f_se : [ft-lb-s/rad];  omega_nf, omega_nf_se : [rad/s]
    J_t, J_t_se : [slug-ft^2] sting-tip rotary inertia when it was fitted (the ``sting_mode`` term), else None
    terms : the model terms of the tare (``sting_motion`` when the sting moves, then the fitted ones)
    params, params_se : the fitted terms' parameters by name (base units, see :mod:`stingcal.effects`)
    names, cov : joint covariance over the calibration constants, ``I_y``, ``M_thetadot_f`` and the
        terms' parameters
    chi2, dof, p_one_I_y : homogeneity of the per-record ``I_y`` (small p: the records do not give one ``I_y``)
    records : per-record results;  sources : ``(run_id, sha256)``
    rigid : the same fit with the sting taken as rigid (``None`` when this fit is the rigid one)
    """

    sting_source: str
    I_y: float
    I_y_se: float
    M_thetadot_f: float
    M_thetadot_f_se: float
    omega_nf: float
    omega_nf_se: float
    names: tuple[str, ...]
    values: np.ndarray
    cov: np.ndarray
    chi2: float
    dof: int
    p_one_I_y: float
    records: tuple[TareRecord, ...]
    sources: tuple[tuple[str, str], ...]
    J_t: float | None = None
    J_t_se: float | None = None
    rigid: "TareFit | None" = None
    terms: tuple[str, ...] = ()
    params: dict[str, float] = field(default_factory=dict)
    params_se: dict[str, float] = field(default_factory=dict)
    #: what the fit knows is wrong with its own model (a parameter fitted with the sign physics rules out)
    warnings: tuple[str, ...] = ()
    #: what it decided on its own (a default term left out, and why)
    notes: tuple[str, ...] = ()
    #: effective degrees of freedom of every quantity in ``names`` (infinite: demodulation noise only)
    param_dof: dict[str, float] = field(default_factory=dict)
    #: term parameters held at values estimated elsewhere (a diagnosis's), not fitted here
    given: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        """JSON-ready form with units in the keys."""
        def rec(r: TareRecord) -> dict:
            return {"run_id": r.run_id, "technique": r.technique, "condition": r.condition,
                    "frequency_rad_per_s": abs(r.s.imag), "decay_rate_per_s": r.s.real,
                    "I_y_slugft2": {"value": r.I_y, "stderr": r.I_y_se},
                    "eps_abs": abs(r.eps), "Gamma_deg": math.degrees(np.angle(r.eps)) if r.eps else 0.0,
                    "damper_known_ftlbs_per_rad": r.damper_known,
                    "damper_fit_ftlbs_per_rad": None if r.damper_fit is None else
                    {"value": r.damper_fit, "stderr": r.damper_se}}

        out = {"sting_source": self.sting_source,
               "omega_nf_rad_per_s": {"value": self.omega_nf, "stderr": self.omega_nf_se},
               "I_y_slugft2": {"value": self.I_y, "stderr": self.I_y_se},
               "M_thetadot_f_ftlbs_per_rad": {"value": self.M_thetadot_f, "stderr": self.M_thetadot_f_se},
               "J_t_slugft2": None if self.J_t is None else {"value": self.J_t, "stderr": self.J_t_se},
               "terms": list(self.terms),
               "parameters": self.parameters(),
               "one_I_y": {"consistent": self.one_I_y, "chi2": self.chi2, "dof": self.dof, "p_value": self.p_one_I_y},
               "warnings": list(self.warnings), "notes": list(self.notes),
               "records": [rec(r) for r in self.records],
               "sources": [{"run_id": a, "sha256": b} for a, b in self.sources]}
        if self.rigid is not None:
            out["rigid_sting"] = self.rigid.to_dict()
        return out

    def parameters(self) -> dict[str, dict[str, Any]]:
        """The fitted terms' parameters: ``{name: {"value", "stderr", "unit", "term"}}``."""
        out = {}
        for ref in self.terms:
            for p in record_parameters_of(ref):
                if p.name in self.params:
                    out[p.name] = {"value": self.params[p.name], "stderr": self.params_se[p.name], "unit": p.unit,
                                   "term": ref, **({"given": True} if p.name in self.given else {})}
        return out

    @property
    def one_I_y(self) -> bool:
        """True when the records are consistent with a single ``I_y`` at the 1 % level."""
        return self.dof == 0 or self.p_one_I_y > 0.01
