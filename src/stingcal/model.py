"""Linear rig model: model on a cross-flexure pivot at the tip of a flexible sting.

Implements ``shared/docs/physics.md`` sections 2-3.  Coordinates are
``q = [theta_f, theta_s, w]`` with ``w = -z`` (pivot translation, positive up).
With a rigid sting the model is the single coordinate ``[theta_f]``.

Equations (per unit of each term, all small-perturbation):

Model moment about the pivot::

    I_y thetaddot_m + m x_cg wddot - M_theta_f_eff theta_f - M_thetadot_f thetadot_f
        - M_aero - C_mag thetadot_m + m g z_cg theta_m = M_b

Sting rotation and translation (``u = [w, theta_s]``, ``K = G^-1``, ``C_t = beta K``)::

    J_t thetaddot_s + (C_t udot + K u)_theta + M_theta_f_eff theta_f + M_thetadot_f thetadot_f = -M_b
    m x_cg thetaddot_m + (m + m_t) wddot + (C_t udot + K u)_w = F_Nalpha alpha

with ``theta_m = theta_f + theta_s``, ``alpha = theta_m - wdot/(V cos alpha_m)``,
``M_aero = M_alpha alpha + M_q thetadot_m + M_alphadot alphadot``.  The
magnetic damper ``C_mag`` acts on the model's absolute rate, as aerodynamic
damping does.  The sting bridge reads ``M_s = (K u)_theta + d (K u)_w``, the
elastic bending moment at a station ``d`` aft of the pivot (no damping force).

Signs (physics.md section 2): angles nose-up positive, ``w`` up, ``x_cg``
forward, ``z_cg`` down, ``F_p`` up; restoring stiffness and damping derivatives
are negative.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg

from .errors import ModelError

__all__ = [
    "G_ACCEL_FPS2",
    "Flexure",
    "Sting",
    "Body",
    "Aero",
    "RigDynamics",
    "Mode",
    "Response",
    "modes",
    "frequency_response",
    "sting_ratios",
    "locked_sting_frequencies",
]

#: standard gravity [ft/s^2]
G_ACCEL_FPS2 = 32.174


@dataclass(frozen=True)
class Flexure:
    """Cross-flexure pivot.

    Attributes
    ----------
    M_theta_f : float [ft-lb/rad]
        Flexure stiffness with no static load; negative (restoring).
    M_thetadot_f : float [ft-lb-s/rad]
        Flexure structural damping; negative (dissipative).
    dM_theta_f_dN : float [ft-lb/rad per lb]
        Change of stiffness with static normal load.
    dM_theta_f_dA : float [ft-lb/rad per lb]
        Change of stiffness with static axial load.
    """

    M_theta_f: float
    M_thetadot_f: float = 0.0
    dM_theta_f_dN: float = 0.0
    dM_theta_f_dA: float = 0.0

    def dM_theta_f(self, normal_lb: float = 0.0, axial_lb: float = 0.0) -> float:
        """``dM_theta_f(N, A)`` [ft-lb/rad], linear in the loads."""
        return self.dM_theta_f_dN * normal_lb + self.dM_theta_f_dA * axial_lb


@dataclass(frozen=True)
class Sting:
    """Flexible sting, lumped at its tip (the pivot).

    Attributes
    ----------
    G : ndarray (2, 2)
        Compliance in work-conjugate form, ``[w, theta_s] = G [F_p, M_p]``:
        ``[[ft/lb, ft/(ft-lb)], [rad/lb, rad/(ft-lb)]]``; symmetric, positive definite.
    m_t : float [slug]
        Sting-tip (balance housing) mass moving with ``w``.
    J_t : float [slug-ft^2]
        Sting-tip rotary inertia; must be positive (it carries ``theta_s``'s inertia).
    beta : float [s]
        Stiffness-proportional structural damping, ``C_t = beta K``.
    d : float [ft]
        Distance of the sting-bridge station aft of the pivot.
    """

    G: np.ndarray
    m_t: float
    J_t: float
    beta: float = 0.0
    d: float = 0.0

    def __post_init__(self) -> None:
        G = np.asarray(self.G, dtype=float)
        if G.shape != (2, 2):
            raise ModelError(f"sting compliance G must be 2x2, found shape {G.shape}")
        if not np.allclose(G, G.T, rtol=1e-12, atol=0):
            raise ModelError("sting compliance G must be symmetric (reciprocity: dtheta_s/dF_p = -dz/dM_p)")
        if np.any(np.linalg.eigvalsh(G) <= 0):
            raise ModelError("sting compliance G must be positive definite")
        if self.J_t <= 0 or self.m_t < 0:
            raise ModelError(f"sting tip needs J_t > 0 and m_t >= 0, found J_t={self.J_t}, m_t={self.m_t}")
        object.__setattr__(self, "G", G)

    @classmethod
    def cantilever(cls, L_ft: float, EI_lbft2: float, m_t: float, J_t: float, beta: float = 0.0,
                   d: float = 0.0) -> "Sting":
        """Uniform cantilever of length ``L_ft`` [ft] and bending stiffness ``EI_lbft2`` [lb-ft^2]."""
        L, EI = L_ft, EI_lbft2
        G = np.array([[L**3 / (3 * EI), L**2 / (2 * EI)], [L**2 / (2 * EI), L / EI]])
        return cls(G=G, m_t=m_t, J_t=J_t, beta=beta, d=d)

    @property
    def K(self) -> np.ndarray:
        """Stiffness ``G^-1`` ordered ``[w, theta_s]``."""
        return np.linalg.inv(self.G)

    # The paper's deflection constants (z = -w).
    @property
    def dz_dF(self) -> float:
        """``dz/dF_p`` [ft/lb] = ``-G11``."""
        return -float(self.G[0, 0])

    @property
    def dz_dM(self) -> float:
        """``dz/dM_p`` [ft/(ft-lb)] = ``-G12``."""
        return -float(self.G[0, 1])

    @property
    def dtheta_s_dF(self) -> float:
        """``dtheta_s/dF_p`` [rad/lb] = ``G21``."""
        return float(self.G[1, 0])

    @property
    def dtheta_s_dM(self) -> float:
        """``dtheta_s/dM_p`` [rad/(ft-lb)] = ``G22``."""
        return float(self.G[1, 1])


@dataclass(frozen=True)
class Body:
    """The oscillating model (with any unbalance weight).

    Attributes
    ----------
    I_y : float [slug-ft^2]  moment of inertia about the pivot axis
    m : float [slug]          mass (the paper's W)
    x_cg : float [ft]         centre of gravity forward of the pivot (``m x_cg`` is the unbalance)
    z_cg : float [ft]         centre of gravity below the sting axis (gravity pendulum ``m g z_cg``)
    """

    I_y: float
    m: float
    x_cg: float = 0.0
    z_cg: float = 0.0


@dataclass(frozen=True)
class Aero:
    """Dimensional aerodynamic derivatives about the pivot.

    Attributes
    ----------
    M_alpha : float [ft-lb/rad]        static stability; negative is stable
    M_q : float [ft-lb-s/rad]          damping due to pitch rate
    M_alphadot : float [ft-lb-s/rad]   damping due to alpha rate
    F_N_alpha : float [lb/rad]         normal-force slope, positive up
    V : float [ft/s]                   free-stream velocity
    alpha_m : float [rad]              mean angle of attack
    """

    M_alpha: float
    M_q: float
    M_alphadot: float
    F_N_alpha: float
    V: float
    alpha_m: float = 0.0

    @property
    def D(self) -> float:
        """``M_q + M_alphadot`` [ft-lb-s/rad]."""
        return self.M_q + self.M_alphadot

    @property
    def V_cos(self) -> float:
        """``V cos(alpha_m)`` [ft/s]."""
        return self.V * np.cos(self.alpha_m)

    @classmethod
    def from_coefficients(cls, Cm_alpha: float, Cmq_plus_Cmalphadot: float, q_psf: float, V_fps: float,
                          area_ft2: float, length_ft: float, F_N_alpha: float, alpha_m: float = 0.0,
                          alphadot_share: float = 0.0) -> "Aero":
        """Dimensional derivatives from coefficients by the paper's eq. 21.

        ``M_q + M_alphadot = (Cmq + Cmalphadot) q A l^2 / (2V)``, ``M_alpha = Cmalpha q A l``.
        ``alphadot_share`` is the fraction of the damping sum carried by ``M_alphadot``.
        """
        D = Cmq_plus_Cmalphadot * q_psf * area_ft2 * length_ft**2 / (2.0 * V_fps)
        return cls(M_alpha=Cm_alpha * q_psf * area_ft2 * length_ft, M_q=(1 - alphadot_share) * D,
                   M_alphadot=alphadot_share * D, F_N_alpha=F_N_alpha, V=V_fps, alpha_m=alpha_m)


@dataclass(frozen=True)
class RigDynamics:
    """Everything that sets the linear dynamics of one run.

    Attributes
    ----------
    body : Body
    flexure : Flexure
    sting : Sting or None      None is a rigid sting (one coordinate, ``theta_f``)
    aero : Aero or None        None is no aerodynamic load (vacuum or bench)
    C_mag : float [ft-lb-s/rad]  magnetic-damper damping on ``thetadot_m`` (negative dissipates)
    normal_load : float [lb]   static normal load (sets ``dM_theta_f``)
    axial_load : float [lb]    static axial load (sets ``dM_theta_f``)
    g : float [ft/s^2]         gravity acceleration (acts only through ``z_cg``)
    """

    body: Body
    flexure: Flexure
    sting: Sting | None = None
    aero: Aero | None = None
    C_mag: float = 0.0
    normal_load: float = 0.0
    axial_load: float = 0.0
    g: float = G_ACCEL_FPS2

    def __post_init__(self) -> None:
        if self.body.I_y <= 0 or self.body.m < 0:
            raise ModelError(f"model needs I_y > 0 and m >= 0, found I_y={self.body.I_y}, m={self.body.m}")

    @property
    def n_dof(self) -> int:
        """3 with a flexible sting, 1 with a rigid one."""
        return 1 if self.sting is None else 3

    @property
    def M_theta_f_eff(self) -> float:
        """``M_theta_f + dM_theta_f(N, A)`` [ft-lb/rad]."""
        return self.flexure.M_theta_f + self.flexure.dM_theta_f(self.normal_load, self.axial_load)

    @property
    def omega_nf(self) -> float:
        """Model-flexure undamped natural frequency, sting rigid, no load: ``sqrt(-M_theta_f/I_y)`` [rad/s]."""
        return float(np.sqrt(-self.flexure.M_theta_f / self.body.I_y))

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Mass, damping, stiffness and forcing vector: ``M qddot + C qdot + K q = b M_b``.

        Returns
        -------
        M, C, K : ndarray (n, n)
        b : ndarray (n,)
        """
        bd, fl = self.body, self.flexure
        a = self.aero or Aero(0.0, 0.0, 0.0, 0.0, 1.0)
        k_eff = self.M_theta_f_eff
        grav = bd.m * self.g * bd.z_cg
        rot_damp = -a.M_q - a.M_alphadot - self.C_mag  # on thetadot_m
        rot_stiff = -a.M_alpha + grav  # on theta_m
        if self.sting is None:
            M = np.array([[bd.I_y]])
            C = np.array([[-fl.M_thetadot_f + rot_damp]])
            K = np.array([[-k_eff + rot_stiff]])
            return M, C, K, np.array([1.0])
        st = self.sting
        Ks = st.K  # [w, theta_s] order
        Cs = st.beta * Ks
        Vc = a.V_cos
        mx = bd.m * bd.x_cg
        # rows: model moment, sting rotation, sting translation; columns: theta_f, theta_s, w
        M = np.array([
            [bd.I_y, bd.I_y, mx + a.M_alphadot / Vc],
            [0.0, st.J_t, 0.0],
            [mx, mx, bd.m + st.m_t],
        ])
        C = np.array([
            [-fl.M_thetadot_f + rot_damp, rot_damp, a.M_alpha / Vc],
            [fl.M_thetadot_f, Cs[1, 1], Cs[1, 0]],
            [0.0, Cs[0, 1], Cs[0, 0] + a.F_N_alpha / Vc],
        ])
        K = np.array([
            [-k_eff + rot_stiff, rot_stiff, 0.0],
            [k_eff, Ks[1, 1], Ks[1, 0]],
            [-a.F_N_alpha, Ks[0, 1] - a.F_N_alpha, Ks[0, 0]],
        ])
        return M, C, K, np.array([1.0, -1.0, 0.0])

    def state_space(self) -> tuple[np.ndarray, np.ndarray]:
        """``xdot = A x + B M_b`` with ``x = [q, qdot]``."""
        M, C, K, b = self.matrices()
        n = self.n_dof
        Minv = np.linalg.inv(M)
        A = np.zeros((2 * n, 2 * n))
        A[:n, n:] = np.eye(n)
        A[n:, :n] = -Minv @ K
        A[n:, n:] = -Minv @ C
        B = np.concatenate([np.zeros(n), Minv @ b])
        return A, B

    def sting_bridge_row(self) -> np.ndarray:
        """Row ``r`` with ``M_s = r . q`` [ft-lb]: the elastic moment at the gage station."""
        if self.sting is None:
            return np.zeros(1)
        Ks, d = self.sting.K, self.sting.d
        # (K u)_theta + d (K u)_w, u = [w, theta_s]
        return np.array([0.0, Ks[1, 1] + d * Ks[0, 1], Ks[1, 0] + d * Ks[0, 0]])

    def with_(self, **changes) -> "RigDynamics":
        """A copy with fields replaced."""
        return replace(self, **changes)


@dataclass(frozen=True)
class Mode:
    """One vibration mode (an eigenvalue with positive imaginary part).

    Attributes
    ----------
    eigenvalue : complex [1/s]   ``s = sigma + i omega_d``
    shape : ndarray complex      ``[theta_f, theta_s, w]`` (or ``[theta_f]``), largest rotation 1
    omega_n : float [rad/s]      ``|s|``
    zeta : float                 damping ratio ``-sigma/|s|``
    kind : str                   ``"model"`` (flexure-dominated) or ``"sting"``
    """

    eigenvalue: complex
    shape: np.ndarray
    omega_n: float
    zeta: float
    kind: str


def modes(dyn: RigDynamics) -> list[Mode]:
    """Natural frequencies and mode shapes, lowest frequency first.

    The mode whose shape has the largest ``|theta_f|/|theta_s|`` is the model mode.
    """
    A, _ = dyn.state_space()
    vals, vecs = scipy.linalg.eig(A)
    n = dyn.n_dof
    out: list[tuple[complex, np.ndarray]] = []
    for lam, v in zip(vals, vecs.T):
        if lam.imag <= 0:
            continue
        q = v[:n]
        ref = q[np.argmax(np.abs(q[:2]))] if n > 1 else q[0]
        out.append((complex(lam), q / ref))
    if not out:
        raise ModelError("the rig model has no oscillatory mode (overdamped or statically unstable)")
    out.sort(key=lambda p: abs(p[0]))
    if n == 1:
        scores = [1.0]
    else:
        scores = [abs(q[0]) / (abs(q[0]) + abs(q[1])) for _, q in out]
    model_idx = int(np.argmax(scores))
    return [Mode(eigenvalue=lam, shape=q, omega_n=abs(lam), zeta=-lam.real / abs(lam),
                 kind="model" if i == model_idx else "sting") for i, (lam, q) in enumerate(out)]


@dataclass(frozen=True)
class Response:
    """Complex steady-state response per unit forcing moment at one frequency.

    Attributes are complex amplitudes per ft-lb of ``M_b``: ``theta_f``, ``theta_s`` [rad],
    ``w`` [ft], ``M_s`` [ft-lb]; a physical signal is ``Re(X Mb_hat e^{i omega t})``.
    """

    omega: float
    theta_f: complex
    theta_s: complex
    w: complex
    M_s: complex


def frequency_response(dyn: RigDynamics, omega: float) -> Response:
    """Steady-state response to ``M_b = Re(e^{i omega t})`` [per ft-lb] at ``omega`` [rad/s]."""
    M, C, K, b = dyn.matrices()
    Z = K + 1j * omega * C - omega**2 * M
    x = np.linalg.solve(Z, b.astype(complex))
    if dyn.n_dof == 1:
        return Response(omega, complex(x[0]), 0j, 0j, 0j)
    Ms = complex(dyn.sting_bridge_row() @ x)
    return Response(omega, complex(x[0]), complex(x[1]), complex(x[2]), Ms)


def sting_ratios(resp: Response) -> tuple[complex, complex]:
    """``(eps, W_r) = (theta_s/theta_f, w/theta_f)`` (physics.md section 4)."""
    return resp.theta_s / resp.theta_f, resp.w / resp.theta_f


def locked_sting_frequencies(dyn: RigDynamics) -> np.ndarray:
    """Undamped natural frequencies [rad/s] of the sting carrying the model with the flexure locked.

    With ``theta_f = 0`` the model rides on the sting tip: coordinates ``[theta_s, w]``, mass
    ``[[I_y + J_t, m x_cg], [m x_cg, m + m_t]]``, stiffness ``G^-1``.  This is "the sting
    frequency" a quasi-static sting correction needs to be well above the model's.
    """
    if dyn.sting is None:
        return np.array([np.inf])
    bd, st = dyn.body, dyn.sting
    mx = bd.m * bd.x_cg
    M = np.array([[bd.I_y + st.J_t, mx], [mx, bd.m + st.m_t]])
    Ks = st.K
    K = np.array([[Ks[1, 1], Ks[1, 0]], [Ks[0, 1], Ks[0, 0]]])
    return np.sqrt(np.sort(scipy.linalg.eigvalsh(K, M)))
