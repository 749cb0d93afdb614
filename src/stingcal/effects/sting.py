"""Sting terms: the sting's motion itself (the paper's effect), its structural damping and its tip inertia.

The sting ratios ``eps`` and ``W_r`` come from :func:`stingcal.phasor.sting_measured` (the sting
bridge) or :func:`stingcal.phasor.sting_calculated` (the sting's equations of motion); both read
``sting_beta`` (``C_t = beta K``) and ``J_t`` from the constants, so these terms need no hook of their
own: including them means fitting the field, and the reduction uses it wherever the sting moves.
"""

from __future__ import annotations

from dataclasses import dataclass

from .base import Effect, Parameter

__all__ = ["RECORDS_PARAMETERS", "StingMotion", "StingDamping", "StingMode", "EFFECTS"]


#: the sting's own parameters when no bench session measured them (``sting_motion:records``): the
#: compliance with reciprocity (``[w, theta_s] = G [F_p, M_p]``, ``G12 = G21``, physics.md section 3),
#: the tip mass and the tip inertia
RECORDS_PARAMETERS = (
    Parameter("sting_G11", "ft/lb", "sting_G11_ft_per_lb", 1e-4, sign=1, fields=(("dz_dF", -1.0),), start=1e-4),
    Parameter("sting_G12", "ft/ft-lb", "sting_G12_ft_per_ftlb", 5e-5, fields=(("dz_dM", -1.0), ("dtheta_s_dF", 1.0)),
              start=5e-5),
    Parameter("sting_G22", "rad/ft-lb", "sting_G22_rad_per_ftlb", 5e-5, sign=1, fields=(("dtheta_s_dM", 1.0),),
              start=5e-5),
    Parameter("m_t", "slug", "sting_tip_mass_slug", 0.3, sign=1, start=0.3),
    Parameter("J_t", "slug-ft^2", "sting_tip_inertia_slugft2", 0.01, sign=1, start=0.01),
)


@dataclass(frozen=True)
class StingMotion(Effect):
    """The sting bends and plunges: ``eps`` and ``W_r`` from the sting bridge or the sting's equations.

    ``sting_motion`` takes the sting's compliance from its bench session; ``sting_motion:records`` fits it
    (with reciprocity), the tip mass and the tip inertia from the oscillation records, for a rig whose
    sting has no bench session or no gage; the reduction then uses the calculated form.
    """

    def check_where(self, where: str) -> str | None:
        if where not in ("", "records"):
            return f"term 'sting_motion' takes no qualifier or 'records' (sting_motion:records), found {where!r}"
        return None

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        return RECORDS_PARAMETERS if where == "records" else ()


@dataclass(frozen=True)
class StingDamping(Effect):
    """Stiffness-proportional sting damping ``C_t = beta K``, ``beta`` [s] (a field of the constants)."""

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        return (Parameter("sting_beta", "s", "sting_beta_s", 1e-4, sign=1),)


@dataclass(frozen=True)
class StingMode(Effect):
    """The sting tip's rotary inertia ``J_t`` [slug-ft^2] (a field of the constants)."""

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        return (Parameter("J_t", "slug-ft^2", "sting_tip_inertia_slugft2", 0.01, sign=1),)


EFFECTS = [
    StingMotion(
        "sting_motion", "sting", "records",
        "The sting bends and plunges under the oscillating loads, so the model's angle is not the flexure "
        "angle and the plunge adds moments. Ignoring it reads too much dynamic stability and too little "
        "static stability (the paper's effect), worst with unbalance and lifting configurations.",
        "eps = theta_s/theta_f and W_r = w/theta_f from the sting bridge (or the sting's equations of motion) "
        "in the general phasor reduction", "the inertia I_y fitted per record drifts with frequency; a vacuum "
        "run shows aerodynamic-looking damping and stiffness",
        "the sting correction itself: measured (sting bridge) or calculated (F_Nalpha and the sting's "
        "equations of motion); with sting_motion:records the compliance, tip mass and tip inertia come from "
        "the records, and the calculated form is used", wheres=("records",)),
    StingMode(
        "sting_mode", "sting", "records",
        "A sting mode near the model frequency: the sting's own inertia matters and the quasi-static sting "
        "formulas (the paper's eqs. 6, 7, 11, 12) fail because Gamma is neither 0 nor 180 deg.",
        "the sting-tip rotary inertia J_t in the sting equations (dynamic rather than quasi-static sting)",
        "after the sting correction the records' I_y still drifts, growing as omega^4",
        "J_t in the sting equations of the measured and calculated forms", needs_sting=True),
    StingDamping(
        "sting_damping", "sting", "records",
        "The sting's own structural damping. The sting bridge reads only the elastic moment, so the measured "
        "sting phase lags; on the paper's rig 1 % sting damping moves the damping sum by 2 to 5 %. The decay "
        "of the sting mode in free records measures it.", "stiffness-proportional sting damping C_t = beta K "
        "in the sting equations (elastic moment = M_p / (1 + beta s))", "vacuum runs show a damping residual "
        "whose sign changes across frequency; the tare's M_thetadot_f disagrees between forced and free",
        "the elastic-moment relation with beta in the measured form (physics.md section 6), and (1 + beta s) "
        "in the calculated form", needs_sting=True),
]
