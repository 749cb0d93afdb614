"""The named quantities the physics shares: the constants' fields and a run's context.

:data:`CONSTANT_FIELDS` names every field of :class:`stingcal.constants.Constants` with its
unit-suffixed file key; :class:`RunContext` holds the per-run quantities a reduction takes as exact.
Their home is here, below both the effect catalogue (:mod:`stingcal.effects`, whose parameters may
stand for constants' fields) and the constants (which include the catalogue's terms), so that neither
imports the other's upper half.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .formats import ModelInfo, RunRecord

__all__ = ["CONSTANT_FIELDS", "DERIVATIVE_KEYS", "RunContext"]

#: the derivatives and coefficients a reduction states with a standard error (its JSON keys, units in them)
DERIVATIVE_KEYS = ("D_ftlbs_per_rad", "M_alpha_ftlb_per_rad", "Cmq_plus_Cmalphadot", "Cmalpha",
                   "Cnr_minus_Cnbetadot_cos_alpha", "Cnbeta_cos_alpha")

#: constant -> unit name used in files (``K_b_ftlb_per_V`` ...)
CONSTANT_FIELDS: dict[str, str] = {
    "K_b": "K_b_ftlb_per_V",
    "K_f": "K_f_rad_per_V",
    "K_s": "K_s_ftlb_per_V",
    "d": "sting_gage_distance_ft",
    "M_theta_f": "M_theta_f_ftlb_per_rad",
    "dM_theta_f_dN": "dM_theta_f_dN_ftlb_per_rad_per_lb",
    "dM_theta_f_dA": "dM_theta_f_dA_ftlb_per_rad_per_lb",
    "dz_dF": "dz_dF_ft_per_lb",
    "dz_dM": "dz_dM_ft_per_ftlb",
    "dtheta_s_dF": "dtheta_s_dF_rad_per_lb",
    "dtheta_s_dM": "dtheta_s_dM_rad_per_ftlb",
    "M_thetadot_f": "M_thetadot_f_ftlbs_per_rad",
    "I_y": "I_y_slugft2",
    "J_t": "sting_tip_inertia_slugft2",
    "m_t": "sting_tip_mass_slug",
    "sting_beta": "sting_beta_s",
}


@dataclass(frozen=True)
class RunContext:
    """Per-run quantities taken as exact: model mass properties, flow, static loads.

    m [slug], x_cg [ft], V [ft/s] (``inf`` without flow), alpha_m [rad], q [psf],
    area [ft^2], length [ft] (chord for pitch, span for yaw), normal_load [lb],
    axial_load [lb], F_N_alpha [lb/rad], plane ``pitch``/``yaw``.
    """

    m: float
    x_cg: float
    V: float = math.inf
    alpha_m: float = 0.0
    q: float = 0.0
    area: float = 1.0
    length: float = 1.0
    normal_load: float = 0.0
    axial_load: float = 0.0
    F_N_alpha: float = 0.0
    plane: str = "pitch"

    @property
    def V_cos(self) -> float:
        return self.V * math.cos(self.alpha_m)

    @classmethod
    def from_record(cls, record: RunRecord, model: ModelInfo, plane: str = "pitch") -> "RunContext":
        return cls.from_header(record.header, model, plane)

    @classmethod
    def from_header(cls, h: Any, model: ModelInfo, plane: str = "pitch") -> "RunContext":
        """From a :class:`~stingcal.formats.RunHeader` (flow and static loads) and the model."""
        kw: dict[str, Any] = dict(m=model.mass_slug, x_cg=model.x_cg_ft, area=model.ref_area_ft2,
                                  length=model.ref_chord_ft if plane == "pitch" else model.ref_span_ft,
                                  normal_load=h.static_loads.normal_force_lb, axial_load=h.static_loads.axial_force_lb,
                                  F_N_alpha=h.static_loads.normal_force_slope_lb_per_rad, plane=plane)
        if h.flow is not None:
            kw.update(V=h.flow.velocity_fps, alpha_m=h.flow.alpha_m_rad, q=h.flow.q_psf)
        return cls(**kw)
