"""Reduction of demodulated records to damping and stiffness derivatives.

Implements ``shared/docs/physics.md`` sections 4-6.  Per unit ``theta_f`` at
``s = i omega`` (forced) or ``s = lambda + i omega_d`` (free), with the complex
sting ratios ``eps = theta_s/theta_f`` and ``W_r = w/theta_f`` and the forcing
``B = M_b/theta_f``::

    alpha_hat = (1 + eps) - s W_r / (V cos alpha_m)
    M_alpha alpha_hat + s (1 + eps) D
        = s^2 I_y (1 + eps) + s^2 m x_cg W_r - M_theta_f_eff - s M_thetadot_f - B

``D = M_q + M_alphadot`` and ``M_alpha`` are real, so the complex equation is a
2x2 real system (:func:`solve_general`).  The paper's closed forms, eqs. (6),
(7), (11), (12), are separate functions for the special case ``Gamma`` = 0 or
180 deg.  Sting motion comes from the sting bridge (``"measured"``), from the
sting's equations of motion with ``F_Nalpha`` (``"calculated"``), or is ignored
(``"none"``, the rigid-sting assumption, for comparison).

Uncertainty: the demodulation covariance and the full covariance of the
calibration and tare constants are propagated to every output through a
numerical Jacobian of the whole reduction (first-order, central differences).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .demod import ForcedDemod, FreeDemod, demod_forced, demod_free
from .errors import FitError, InputDataError, Problem
from .formats import ModelInfo, RunRecord
from .numerics import jacobian

__all__ = [
    "CONSTANT_FIELDS",
    "Constants",
    "RunContext",
    "Reduction",
    "solve_general",
    "paper_forced",
    "paper_free",
    "sting_measured",
    "sting_calculated",
    "reduce_demod",
    "reduce_record",
    "load_constants",
    "write_constants",
    "coefficients",
]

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
class Constants:
    """Calibration and tare constants of one rig assembly, with their covariance.

    Attributes (base units; signs per physics.md section 2)
    ----------
    K_b [ft-lb/V], K_f [rad/V], K_s [ft-lb/V] : bridge constants
    d [ft] : sting-bridge station aft of the pivot
    M_theta_f [ft-lb/rad] : flexure stiffness (negative)
    dM_theta_f_dN, dM_theta_f_dA [ft-lb/rad per lb] : stiffness change with normal / axial load
    dz_dF [ft/lb], dz_dM [ft/ft-lb], dtheta_s_dF [rad/lb], dtheta_s_dM [rad/ft-lb] : sting deflection constants
    M_thetadot_f [ft-lb-s/rad] : flexure structural damping (negative)
    I_y [slug-ft^2] : model inertia about the pivot (``omega_nf^2 = -M_theta_f/I_y``)
    J_t [slug-ft^2], m_t [slug], sting_beta [s] : sting tip inertia, tip mass and damping (0 if unknown)
    cov : ndarray or None
        Covariance over ``cov_names`` (a subset of the constants; others are exact).
    """

    K_b: float
    K_f: float
    M_theta_f: float
    I_y: float
    K_s: float = 1.0
    d: float = 0.0
    dM_theta_f_dN: float = 0.0
    dM_theta_f_dA: float = 0.0
    dz_dF: float = 0.0
    dz_dM: float = 0.0
    dtheta_s_dF: float = 0.0
    dtheta_s_dM: float = 0.0
    M_thetadot_f: float = 0.0
    J_t: float = 0.0
    m_t: float = 0.0
    sting_beta: float = 0.0
    cov: np.ndarray | None = field(default=None, compare=False)
    cov_names: tuple[str, ...] = ()

    @property
    def G(self) -> np.ndarray:
        """Compliance ``[w, theta_s] = G [F_p, M_p]`` from the deflection constants (``z = -w``)."""
        return np.array([[-self.dz_dF, -self.dz_dM], [self.dtheta_s_dF, self.dtheta_s_dM]])

    @property
    def omega_nf(self) -> float:
        """``sqrt(-M_theta_f / I_y)`` [rad/s]."""
        return math.sqrt(-self.M_theta_f / self.I_y)

    def stderr(self, name: str) -> float:
        """Standard error of one constant (0 when it carries no uncertainty)."""
        if self.cov is None or name not in self.cov_names:
            return 0.0
        i = self.cov_names.index(name)
        return float(np.sqrt(self.cov[i, i]))

    def vector(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in CONSTANT_FIELDS])

    def full_cov(self) -> np.ndarray:
        """Covariance over every constant in :data:`CONSTANT_FIELDS` order."""
        names = list(CONSTANT_FIELDS)
        out = np.zeros((len(names), len(names)))
        if self.cov is not None:
            idx = [names.index(n) for n in self.cov_names]
            out[np.ix_(idx, idx)] = self.cov
        return out

    def with_vector(self, x: np.ndarray) -> "Constants":
        return replace(self, **{n: float(v) for n, v in zip(CONSTANT_FIELDS, x)})


def load_constants(path: str | Path) -> Constants:
    """Read constants from JSON: ``{"constants": {"K_b_ftlb_per_V": {"value": v, "stderr": s}, ...},
    "covariance": {"names": [...], "matrix": [[...]]}}`` (a bare number is exact)."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise InputDataError(Problem(str(path), "", f"cannot read constants: {exc}")) from exc
    by_file = {v: k for k, v in CONSTANT_FIELDS.items()}
    vals: dict[str, float] = {}
    se: dict[str, float] = {}
    problems = []
    for key, v in raw.get("constants", {}).items():
        if isinstance(v, dict) and "value" not in v:
            problems.append(Problem(str(path), f"field constants.{key}", "expected a number or {\"value\": ..., \"stderr\": ...}"))
            continue
        if key not in by_file:
            problems.append(Problem(str(path), f"field constants.{key}",
                                    f"unknown constant; expected one of {', '.join(CONSTANT_FIELDS.values())}"))
            continue
        if isinstance(v, dict):
            vals[by_file[key]] = float(v["value"])
            if v.get("stderr"):
                se[by_file[key]] = float(v["stderr"])
        else:
            vals[by_file[key]] = float(v)
    for need in ("K_b", "K_f", "M_theta_f", "I_y"):
        if need not in vals:
            problems.append(Problem(str(path), f"field constants.{CONSTANT_FIELDS[need]}", "required constant is missing"))
    if problems:
        raise InputDataError(problems)
    cov_names: tuple[str, ...] = ()
    cov = None
    if "covariance" in raw:
        cov_names = tuple(by_file.get(n, n) for n in raw["covariance"]["names"])
        cov = np.array(raw["covariance"]["matrix"], dtype=float)
    elif se:
        cov_names = tuple(se)
        cov = np.diag([se[n] ** 2 for n in cov_names])
    return Constants(**vals, cov=cov, cov_names=cov_names)


def write_constants(path: str | Path, constants: Constants, note: str = "") -> Path:
    """Write constants in the format :func:`load_constants` reads."""
    path = Path(path)
    body: dict[str, Any] = {"format": "stingcal-constants/1", "note": note,
                            "constants": {CONSTANT_FIELDS[n]: {"value": getattr(constants, n),
                                                               "stderr": constants.stderr(n)}
                                          for n in CONSTANT_FIELDS}}
    if constants.cov is not None:
        body["covariance"] = {"names": [CONSTANT_FIELDS[n] for n in constants.cov_names],
                              "matrix": np.asarray(constants.cov).tolist()}
    path.write_text(json.dumps(body, indent=2) + "\n", encoding="utf-8")
    return path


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
        h = record.header
        kw: dict[str, Any] = dict(m=model.mass_slug, x_cg=model.x_cg_ft, area=model.ref_area_ft2,
                                  length=model.ref_chord_ft if plane == "pitch" else model.ref_span_ft,
                                  normal_load=h.static_loads.normal_force_lb, axial_load=h.static_loads.axial_force_lb,
                                  F_N_alpha=h.static_loads.normal_force_slope_lb_per_rad, plane=plane)
        if h.flow is not None:
            kw.update(V=h.flow.velocity_fps, alpha_m=h.flow.alpha_m_rad, q=h.flow.q_psf)
        return cls(**kw)


# --------------------------------------------------------------------------- the equations
def solve_general(s: complex, eps: complex, W_r: complex, B: complex, c: Constants, ctx: RunContext,
                  aero: bool = True) -> tuple[float, float]:
    """``(D, M_alpha)`` from the general phasor form (physics.md section 4); no assumption on ``Gamma``.

    With ``aero=False`` (vacuum/bench without flow) ``M_alpha`` still comes out (it should be ~0;
    a bench damper shows as ``D``).
    """
    M_eff = c.M_theta_f + c.dM_theta_f_dN * ctx.normal_load + c.dM_theta_f_dA * ctx.axial_load
    Vc = ctx.V_cos
    alpha_hat = (1 + eps) - (s * W_r / Vc if math.isfinite(Vc) else 0.0)
    rhs = s**2 * c.I_y * (1 + eps) + s**2 * ctx.m * ctx.x_cg * W_r - M_eff - s * c.M_thetadot_f - B
    a1, a2 = alpha_hat, s * (1 + eps)
    # [[Re a1, Re a2], [Im a1, Im a2]] [M_alpha, D] = [Re rhs, Im rhs], by Cramer's rule
    det = a1.real * a2.imag - a2.real * a1.imag
    if det == 0:
        raise FitError("the reduction's 2x2 system is singular (no oscillation in the record?)")
    M_alpha = (rhs.real * a2.imag - a2.real * rhs.imag) / det
    D = (a1.real * rhs.imag - rhs.real * a1.imag) / det
    return float(D), float(M_alpha)


def paper_forced(omega: float, Mb_over_theta: float, gamma: float, eps: float, zeta: float, c: Constants,
                 ctx: RunContext) -> tuple[float, float]:
    """The paper's eqs. (6) and (7): ``(D, M_alpha)`` for a forced run with ``Gamma`` = 0 or 180 deg.

    ``eps = (theta_s/theta_f) cos Gamma``, ``zeta = (z/theta_f) cos Gamma`` taken as ``W_r`` (physics.md
    section 5), ``gamma`` [rad] the phase of ``M_b`` ahead of ``theta_f``.
    """
    dM = c.dM_theta_f_dN * ctx.normal_load + c.dM_theta_f_dA * ctx.axial_load
    Mt = c.M_theta_f
    M_alpha = Mt * ((omega / c.omega_nf) ** 2 - 1) + (
        Mt * eps - dM - Mb_over_theta * math.cos(gamma) - ctx.m * ctx.x_cg * omega**2 * zeta) / (1 + eps)
    Vc = ctx.V_cos
    plunge = M_alpha * zeta / Vc if math.isfinite(Vc) else 0.0
    D = (-Mb_over_theta * math.sin(gamma) / omega + plunge - c.M_thetadot_f) / (1 + eps)
    return D, M_alpha


def paper_free(lam: float, omega: float, eps: float, zeta: float, c: Constants, ctx: RunContext
               ) -> tuple[float, float]:
    """The paper's eqs. (11) and (12) (keeping ``lambda^2``): ``(D, M_alpha)`` for a free run."""
    dM = c.dM_theta_f_dN * ctx.normal_load + c.dM_theta_f_dA * ctx.axial_load
    a = c.I_y * (1 + eps) + ctx.m * ctx.x_cg * zeta
    M_alpha = (-a * (omega**2 + lam**2) - c.M_theta_f - dM) / (1 + eps)
    Vc = ctx.V_cos
    plunge = M_alpha * zeta / Vc if math.isfinite(Vc) else 0.0
    D = (2 * lam * a - c.M_thetadot_f + plunge) / (1 + eps)
    return D, M_alpha


def _pivot_moment(s: complex, B: complex, c: Constants, ctx: RunContext) -> complex:
    """``M_p / theta_f = -(M_theta_f_eff + s M_thetadot_f + B)`` (moment applied to the sting)."""
    M_eff = c.M_theta_f + c.dM_theta_f_dN * ctx.normal_load + c.dM_theta_f_dA * ctx.axial_load
    return -(M_eff + s * c.M_thetadot_f + B)


def sting_measured(s: complex, B: complex, Ms: complex, c: Constants, ctx: RunContext) -> tuple[complex, complex]:
    """``(eps, W_r)`` from the sting bridge (physics.md section 6, eqs. 13-14).

    ``Ms`` is the sting-gage moment per unit ``theta_f`` [ft-lb/rad].  The elastic tip moment is
    ``M_el = (M_p - J_t s^2 eps) / (1 + beta s)``, the elastic force ``F_el = (M_s - M_el)/d`` and
    ``[W_r, eps] = G [F_el, M_el]``; linear in ``eps``, solved exactly.
    """
    if c.d == 0:
        raise InputDataError("sting gage distance d is zero: the measured sting motion needs the bridge station")
    # the entries of G (see Constants.G) as plain floats: this runs in the Jacobian's inner loop
    G00, G01, G10, G11 = -c.dz_dF, -c.dz_dM, c.dtheta_s_dF, c.dtheta_s_dM
    Mp = _pivot_moment(s, B, c, ctx)
    damp = 1 + c.sting_beta * s
    # eps = G21 (Ms - M_el)/d + G22 M_el, M_el = (Mp - J s^2 eps)/damp
    k = G11 - G10 / c.d
    eps = (G10 * Ms / c.d + k * Mp / damp) / (1 + k * c.J_t * s**2 / damp)
    M_el = (Mp - c.J_t * s**2 * eps) / damp
    W_r = G00 * (Ms - M_el) / c.d + G01 * M_el
    return complex(eps), complex(W_r)


def sting_calculated(s: complex, B: complex, c: Constants, ctx: RunContext) -> tuple[complex, complex]:
    """``(eps, W_r)`` from the sting's equations of motion and ``F_Nalpha`` (physics.md section 6, eqs. 15-20).

    ``F_p = F_Nalpha alpha_hat - (m + m_t) s^2 W_r - m x_cg s^2 (1 + eps)``,
    ``M_p = -(M_theta_f_eff + s M_thetadot_f + B) - J_t s^2 eps``,
    ``(1 + beta s) [W_r, eps] = G [F_p, M_p]``: a 2x2 complex linear system.
    """
    G = c.G
    Vc = ctx.V_cos
    FNa = ctx.F_N_alpha
    mx = ctx.m * ctx.x_cg
    W_e = ctx.m + c.m_t
    plunge = s / Vc if math.isfinite(Vc) else 0.0
    # F_p = F0 + F_W W_r + F_e eps ;  M_p = M0 + M_e eps
    F0 = FNa - mx * s**2
    F_W = -FNa * plunge - W_e * s**2
    F_e = FNa - mx * s**2
    M0 = _pivot_moment(s, B, c, ctx)
    M_e = -c.J_t * s**2
    damp = 1 + c.sting_beta * s
    A = damp * np.eye(2, dtype=complex) - G @ np.array([[F_W, F_e], [0.0, M_e]], dtype=complex)
    W_r, eps = np.linalg.solve(A, G @ np.array([F0, M0], dtype=complex))
    return complex(eps), complex(W_r)


def coefficients(D: float, M_alpha: float, ctx: RunContext) -> tuple[float | None, float | None]:
    """Coefficients by eq. 21; ``None`` without flow.

    Pitch: ``(Cmq + Cmalphadot, Cmalpha)``.  Yaw: ``(Cnr - Cnbetadot cos alpha_m, Cnbeta cos alpha_m)``;
    yaw angle ``psi`` is nose-right positive and ``beta = -psi``, so the stiffness sign flips:
    ``Cnbeta cos alpha_m = -M_psi / (q A b)``.
    """
    if not math.isfinite(ctx.V) or ctx.q <= 0:
        return None, None
    damp = D * 2 * ctx.V / (ctx.q * ctx.area * ctx.length**2)
    stiff = M_alpha / (ctx.q * ctx.area * ctx.length)
    return damp, (stiff if ctx.plane == "pitch" else -stiff)


# --------------------------------------------------------------------------- the whole reduction
@dataclass(frozen=True)
class Reduction:
    """Result of reducing one record.

    Values in base units: ``D`` [ft-lb-s/rad], ``M_alpha`` [ft-lb/rad]; coefficients are
    ``None`` for vacuum and bench runs.  ``*_se`` are standard errors (first-order propagation
    of demodulation noise and calibration/tare covariance).  ``uncorrected`` holds the
    rigid-sting (``sting="none"``) values of D, M_alpha and the coefficients for comparison;
    ``correction`` the change the sting correction made to each.
    """

    run_id: str
    technique: str
    condition: str
    sting_source: str
    s: complex
    values: dict[str, float | None]
    stderr: dict[str, float | None]
    eps: complex
    W_r: complex
    uncorrected: dict[str, float | None]
    correction: dict[str, float | None]
    demod: ForcedDemod | FreeDemod
    notes: tuple[str, ...] = ()

    @property
    def Gamma_deg(self) -> float:
        """Sting phase ``Gamma`` [deg], positive when ``theta_s`` leads ``theta_f``."""
        return math.degrees(np.angle(self.eps)) if self.eps != 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary with units in the keys."""
        def vs(k: str) -> dict[str, float | None] | None:
            v = self.values[k]
            return None if v is None else {"value": v, "stderr": self.stderr[k]}

        pitch = "Cmq_plus_Cmalphadot" in self.values
        damp_key, stiff_key = (("Cmq_plus_Cmalphadot", "Cmalpha") if pitch
                               else ("Cnr_minus_Cnbetadot_cos_alpha", "Cnbeta_cos_alpha"))
        return {
            "run_id": self.run_id, "technique": self.technique, "condition": self.condition,
            "D_ftlbs_per_rad": vs("D"), "M_alpha_ftlb_per_rad": vs("M_alpha"),
            damp_key: vs(damp_key), stiff_key: vs(stiff_key),
            "frequency_rad_per_s": abs(self.s.imag), "decay_rate_per_s": self.s.real,
            "sting": {"source": self.sting_source, "eps_abs": abs(self.eps), "Gamma_deg": self.Gamma_deg,
                      "eps_re": self.eps.real, "eps_im": self.eps.imag,
                      "W_r_re_ft_per_rad": self.W_r.real, "W_r_im_ft_per_rad": self.W_r.imag},
            "uncorrected": self.uncorrected, "correction": self.correction, "notes": list(self.notes),
        }


def _demod_vector(dm: ForcedDemod | FreeDemod, channels: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Flatten the demodulation result (s, then Re/Im of each channel phasor) and its covariance."""
    if isinstance(dm, ForcedDemod):
        head = [0.0, dm.omega]
        head_cov = np.diag([0.0, dm.omega_se**2])
    else:
        head = [dm.lam, dm.omega_d]
        head_cov = dm.cov_s
    x = list(head)
    blocks = [head_cov]
    for ch in channels:
        a = dm.phasors[ch]
        x += [a.real, a.imag]
        blocks.append(dm.phasor_cov[ch])
    n = len(x)
    cov = np.zeros((n, n))
    i = 0
    for b in blocks:
        k = b.shape[0]
        cov[i:i + k, i:i + k] = b
        i += k
    return np.array(x), cov


def _reduce_point(xc: np.ndarray, xd: np.ndarray, channels: list[str], base: Constants, ctx: RunContext,
                  sting: str, technique: str, base_vector: np.ndarray | None = None
                  ) -> tuple[np.ndarray, complex, complex, complex]:
    """Outputs ``[D, M_alpha]`` from flat constant and demod vectors (the function the Jacobian is taken of)."""
    c = base if base_vector is not None and xc.tobytes() == base_vector.tobytes() else base.with_vector(xc)
    v = xd.tolist()  # Python floats: scalar arithmetic on them is several times faster than on numpy scalars
    s = complex(v[0], v[1]) if technique == "free" else complex(0.0, v[1])
    ph = {ch: complex(v[2 + 2 * i], v[3 + 2 * i]) for i, ch in enumerate(channels)}
    theta_f = c.K_f * ph["flexure_V"]
    B = c.K_b * ph["beam_V"] / theta_f if technique == "forced" else 0j
    if sting == "measured":
        eps, W_r = sting_measured(s, B, c.K_s * ph["sting_V"] / theta_f, c, ctx)
    elif sting == "calculated":
        eps, W_r = sting_calculated(s, B, c, ctx)
    else:
        eps, W_r = 0j, 0j
    D, M_alpha = solve_general(s, eps, W_r, B, c, ctx)
    return np.array([D, M_alpha]), s, eps, W_r


def reduce_demod(dm: ForcedDemod | FreeDemod, constants: Constants, ctx: RunContext, *, sting: str = "measured",
                 run_id: str = "", technique: str | None = None, condition: str = "wind") -> Reduction:
    """Reduce a demodulated record to derivatives and coefficients with uncertainty.

    Parameters
    ----------
    dm : ForcedDemod or FreeDemod
    constants : Constants
    ctx : RunContext
    sting : ``"measured"``, ``"calculated"`` or ``"none"``
    """
    technique = technique or ("forced" if isinstance(dm, ForcedDemod) else "free")
    if sting not in ("measured", "calculated", "none"):
        raise ValueError(f"sting must be 'measured', 'calculated' or 'none', found {sting!r}")
    channels = ["flexure_V"] + (["beam_V"] if technique == "forced" else [])
    if sting == "measured":
        if "sting_V" not in dm.phasors:
            raise InputDataError(f"run {run_id}: sting motion 'measured' needs a sting_V channel; "
                                 "use sting='calculated' (static force data) or 'none'")
        channels.append("sting_V")
    xd, cov_d = _demod_vector(dm, channels)
    xc, cov_c = constants.vector(), constants.full_cov()
    nc = len(xc)
    x = np.concatenate([xc, xd])
    cov = np.zeros((len(x), len(x)))
    cov[:nc, :nc] = cov_c
    cov[nc:, nc:] = cov_d

    def out_fn(v: np.ndarray, mode: str = sting) -> np.ndarray:
        y, *_ = _reduce_point(v[:nc], v[nc:], channels, constants, ctx, mode, technique, xc)
        c1, c2 = coefficients(y[0], y[1], ctx)
        return np.array([y[0], y[1], c1 if c1 is not None else 0.0, c2 if c2 is not None else 0.0])

    vals, s, eps, W_r = _reduce_point(xc, xd, channels, constants, ctx, sting, technique, xc)
    active = np.diag(cov) > 0
    cur = out_fn(x)
    J = jacobian(out_fn, x, rel=1e-7, floor=1e-12, zero_step=1e-9, active=active, central=False, f0=cur)
    se = np.sqrt(np.maximum(np.diag(J @ cov @ J.T), 0.0))
    raw = out_fn(x, "none")
    has_coef = coefficients(vals[0], vals[1], ctx)[0] is not None
    names = ["D", "M_alpha"] + (["Cmq_plus_Cmalphadot", "Cmalpha"] if ctx.plane == "pitch"
                                else ["Cnr_minus_Cnbetadot_cos_alpha", "Cnbeta_cos_alpha"])
    values: dict[str, float | None] = {}
    stderr: dict[str, float | None] = {}
    unc: dict[str, float | None] = {}
    corr: dict[str, float | None] = {}
    for i, n in enumerate(names):
        is_coef = i >= 2
        if is_coef and not has_coef:
            values[n] = stderr[n] = unc[n] = corr[n] = None
            continue
        values[n], stderr[n], unc[n] = float(cur[i]), float(se[i]), float(raw[i])
        corr[n] = float(cur[i] - raw[i])
    notes = []
    if isinstance(dm, FreeDemod):
        notes.append(f"sting mode in the free record: {dm.sting_mode_status}")
    if isinstance(dm, ForcedDemod) and dm.t_start > 0:
        notes.append(f"start transient skipped: fitted from t = {dm.t_start:.3f} s")
    return Reduction(run_id=run_id, technique=technique, condition=condition, sting_source=sting, s=s,
                     values=values, stderr=stderr, eps=eps, W_r=W_r, uncorrected=unc, correction=corr, demod=dm,
                     notes=tuple(notes))


def reduce_record(record: RunRecord, model: ModelInfo, constants: Constants, *, plane: str = "pitch",
                  sting: str = "measured") -> Reduction:
    """Demodulate and reduce one oscillation record (see :func:`reduce_demod`)."""
    h = record.header
    dm = demod_forced(record.t_s, record.channels) if h.technique == "forced" else demod_free(record.t_s, record.channels)
    ctx = RunContext.from_record(record, model, plane)
    red = reduce_demod(dm, constants, ctx, sting=sting, run_id=h.run_id, technique=h.technique,
                       condition=h.condition)
    if not h.static_loads_given:
        red = replace(red, notes=red.notes + ("no static_loads in the header: dM_theta_f and F_Nalpha taken as zero",))
    return red

