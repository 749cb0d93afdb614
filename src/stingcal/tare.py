"""Vacuum tare: ``I_y`` (equivalently ``omega_nf``) and ``M_thetadot_f`` from records without aerodynamic load.

Each record gives, per unit ``theta_f`` at its ``s`` (physics.md section 4 with
``M_alpha = D = 0``)::

    s^2 I_y (1 + eps) + s^2 m x_cg W_r - M_theta_f_eff - s M_thetadot_f - B - s (1 + eps) C_k = 0

a complex equation, two real ones, linear in the unknowns ``I_y``, ``M_thetadot_f``
and, for a bench run with a magnetic damper, that run's damping ``C_k``.  The
sting ratios ``eps`` and ``W_r`` come from the sting bridge or the sting's
equations of motion (:mod:`stingcal.reduction`) and depend weakly on
``M_thetadot_f``, so the fit iterates.  All records of one assembly are fitted
together by weighted least squares (weights from each record's demodulation
covariance); a chi-square test on per-record ``I_y`` says whether they give one
``I_y``.  The same fit with ``sting="none"`` is what a rigid-sting reduction
would have given.

Uncertainty: demodulation noise through the weighted fit, and the calibration
covariance through the Jacobian of the whole fit with respect to the bench
constants; the result's covariance is joint with the calibration constants, so
the reduction sees every correlation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import scipy.optimize
import scipy.stats

from .calibration import CalibrationSet
from .demod import ForcedDemod, FreeDemod, demod_forced, demod_free
from .errors import FitError
from .formats import ModelInfo, RunRecord
from .hashing import record_hash
from .numerics import jacobian
from .reduction import CONSTANT_FIELDS, Constants, RunContext, _demod_vector, sting_calculated, sting_measured

__all__ = ["TareRecord", "TareFit", "fit_tare", "tare_from_records", "tare_campaign", "combine_constants",
           "default_sting_source"]


@dataclass(frozen=True)
class TareRecord:
    """One record's part in a tare fit.

    ``I_y`` [slug-ft^2] and ``I_y_se`` are this record's own estimate with ``M_thetadot_f`` held at the
    joint value; ``damper_fit`` [ft-lb-s/rad] is the fitted damping of a bench damper run and
    ``damper_known`` the header's value.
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
    J_t, J_t_se : [slug-ft^2] sting-tip rotary inertia when it was fitted, else None
    names, cov : joint covariance over the calibration constants followed by ``I_y`` and ``M_thetadot_f``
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
               "one_I_y": {"consistent": self.one_I_y, "chi2": self.chi2, "dof": self.dof, "p_value": self.p_one_I_y},
               "records": [rec(r) for r in self.records],
               "sources": [{"run_id": a, "sha256": b} for a, b in self.sources]}
        if self.rigid is not None:
            out["rigid_sting"] = self.rigid.to_dict()
        return out

    @property
    def one_I_y(self) -> bool:
        """True when the records are consistent with a single ``I_y`` at the 1 % level."""
        return self.dof == 0 or self.p_one_I_y > 0.01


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


def _residual(item: _Item, xd: np.ndarray, c: Constants, I_y: float, Mtd: float, C_k: float, sting: str
              ) -> tuple[complex, complex]:
    """Complex equation residual of one record [ft-lb/rad], and its eps."""
    s = complex(xd[0], xd[1]) if item.technique == "free" else complex(0.0, xd[1])
    ph = {ch: complex(xd[2 + 2 * i], xd[3 + 2 * i]) for i, ch in enumerate(item.channels)}
    theta_f = c.K_f * ph["flexure_V"]
    B = c.K_b * ph["beam_V"] / theta_f if item.technique == "forced" else 0j
    cc = replace(c, I_y=I_y, M_thetadot_f=Mtd)
    if sting == "measured":
        eps, W_r = sting_measured(s, B, c.K_s * ph["sting_V"] / theta_f, cc, item.ctx)
    elif sting == "calculated":
        eps, W_r = sting_calculated(s, B, cc, item.ctx)
    else:
        eps, W_r = 0j, 0j
    ctx = item.ctx
    M_eff = c.M_theta_f + c.dM_theta_f_dN * ctx.normal_load + c.dM_theta_f_dA * ctx.axial_load
    e = (s**2 * I_y * (1 + eps) + s**2 * ctx.m * ctx.x_cg * W_r - M_eff - s * Mtd - B
         - s * (1 + eps) * C_k)
    return e, eps


def _split(x: np.ndarray, items: list[_Item], fit_J: bool = False) -> tuple[float, float, list[float], float | None]:
    C, j = [], 3 if fit_J else 2
    for it in items:
        if it.damper_known is not None:
            C.append(float(x[j]))
            j += 1
        else:
            C.append(0.0)
    return float(x[0]), float(x[1]), C, (float(x[2]) if fit_J else None)


def _whitened(x: np.ndarray, items: list[_Item], xds: list[np.ndarray], c: Constants, sting: str,
              L_inv: list[np.ndarray] | None, fit_J: bool = False) -> np.ndarray:
    I_y, Mtd, C, J = _split(x, items, fit_J)
    if J is not None:
        c = replace(c, J_t=J)
    out = []
    for k, (it, xd) in enumerate(zip(items, xds)):
        e, _ = _residual(it, xd, c, I_y, Mtd, C[k], sting)
        r = np.array([e.real, e.imag])
        out.append(L_inv[k] @ r if L_inv is not None else r)
    return np.concatenate(out)


def _solve(items: list[_Item], xds: list[np.ndarray], covs: list[np.ndarray], c: Constants, sting: str,
           x0: np.ndarray, fit_J: bool = False) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Weighted least squares; returns the estimate, its demodulation covariance and the whitening matrices."""
    fit = scipy.optimize.least_squares(lambda x: _whitened(x, items, xds, c, sting, None, fit_J), x0,
                                       x_scale="jac", method="lm", xtol=1e-14, ftol=1e-14)
    x = fit.x
    # whiten each record's two equations by their covariance from the demodulation
    L_inv = []
    I_y, Mtd, C, J = _split(x, items, fit_J)
    if J is not None:
        c = replace(c, J_t=J)
    for k, (it, xd, cv) in enumerate(zip(items, xds, covs)):
        def e_of(v: np.ndarray, k=k, it=it) -> np.ndarray:
            e, _ = _residual(it, v, c, I_y, Mtd, C[k], sting)
            return np.array([e.real, e.imag])
        Jd = jacobian(e_of, xd, floor=1e-9)
        S = Jd @ cv @ Jd.T + np.eye(2) * 1e-30
        L_inv.append(np.linalg.inv(np.linalg.cholesky(S)))
    fit = scipy.optimize.least_squares(lambda v: _whitened(v, items, xds, c, sting, L_inv, fit_J), x,
                                       x_scale="jac", method="lm", xtol=1e-14, ftol=1e-14)
    A = fit.jac
    cov = np.linalg.inv(A.T @ A)
    return fit.x, cov, L_inv


def fit_tare(items: list[_Item], constants: Constants, *, sting: str = "measured",
             sources: tuple[tuple[str, str], ...] = (), with_rigid: bool = True,
             fit_J_t: bool | None = None) -> TareFit:
    """Fit ``I_y`` and ``M_thetadot_f`` (and damper dampings) to prepared records (see :func:`tare_from_records`).

    ``fit_J_t``: also fit the sting-tip rotary inertia ``J_t`` [slug-ft^2], which no bench session
    measures; it scales ``eps`` by ``1/(1 + k J_t s^2)``, an ``s^4`` signature that records at two or
    more frequencies separate from ``I_y``'s ``s^2``.  Default: when the sting is flexible (and not
    taken as rigid) and the records span more than 10 % in frequency.
    """
    if not items:
        raise FitError("no vacuum or bench records to fit a tare to")
    c = constants
    xds, covs = [], []
    for it in items:
        xd, cv = _demod_vector(it.dm, list(it.channels))
        xds.append(xd)
        covs.append(cv)
    n_d = sum(it.damper_known is not None for it in items)
    if 2 * len(items) < 2 + n_d:
        raise FitError("too few records for the tare: each damper run adds an unknown damping")
    I0 = c.I_y if c.I_y > 0 else 0.3
    freqs = [abs(xd[1]) for xd in xds]
    if fit_J_t is None:
        fit_J_t = (sting != "none" and c.dtheta_s_dM != 0.0 and max(freqs) > 1.1 * min(freqs)
                   and 2 * len(items) >= 4 + n_d)
    x0 = np.concatenate([[I0, c.M_thetadot_f], [c.J_t] if fit_J_t else [],
                         [it.damper_known for it in items if it.damper_known is not None]])
    x, cov_d, L_inv = _solve(items, xds, covs, c, sting, x0, fit_J_t)
    J_fit = float(x[2]) if fit_J_t else None
    c_fit = replace(c, J_t=J_fit) if fit_J_t else c
    # calibration covariance: re-solve with each uncertain constant nudged
    cal_names = [n for n in c.cov_names] if c.cov is not None else []
    full_c = c.full_cov()
    all_names = list(CONSTANT_FIELDS)
    idx = [all_names.index(n) for n in cal_names]
    Jc = np.zeros((len(x), len(cal_names)))
    for j, name in enumerate(cal_names):
        v = getattr(c, name)
        h = 1e-6 * max(abs(v), 1e-12)
        xs = []
        for sgn in (1, -1):
            cj = replace(c, **{name: v + sgn * h})
            fit = scipy.optimize.least_squares(lambda z: _whitened(z, items, xds, cj, sting, L_inv, fit_J_t), x,
                                               x_scale="jac", method="lm", xtol=1e-14, ftol=1e-14)
            xs.append(fit.x)
        Jc[:, j] = (xs[0] - xs[1]) / (2 * h)
    C_cc = full_c[np.ix_(idx, idx)] if idx else np.zeros((0, 0))
    cov_x = cov_d + (Jc @ C_cc @ Jc.T if idx else 0.0)
    I_y, Mtd, C, _ = _split(x, items, fit_J_t)
    c = c_fit
    # joint covariance [calibration constants..., I_y, M_thetadot_f, (J_t)]
    k = len(cal_names)
    m = 3 if fit_J_t else 2
    names = tuple(cal_names) + ("I_y", "M_thetadot_f") + (("J_t",) if fit_J_t else ())
    values = np.array([getattr(c, n) for n in cal_names] + [I_y, Mtd] + ([J_fit] if fit_J_t else []))
    cov = np.zeros((k + m, k + m))
    if k:
        cov[:k, :k] = C_cc
        cov[:k, k:] = (Jc[:m] @ C_cc).T
        cov[k:, :k] = Jc[:m] @ C_cc
    cov[k:, k:] = cov_x[:m, :m]
    # per-record I_y with M_thetadot_f held at the joint value: homogeneity, with the calibration
    # covariance (a constant's error moves every record's I_y, differently at each frequency)
    def per_record(cx: Constants, Mtd_x: float) -> tuple[np.ndarray, np.ndarray, list[tuple]]:
        Is, Ise, extra = [], [], []
        for r_i, (it, xd, Li) in enumerate(zip(items, xds, L_inv)):
            has_d = it.damper_known is not None
            z0 = np.array([I_y] + ([C[r_i]] if has_d else []))

            def fun(z: np.ndarray, it=it, xd=xd, Li=Li, has_d=has_d) -> np.ndarray:
                e, _ = _residual(it, xd, cx, z[0], Mtd_x, z[1] if has_d else 0.0, sting)
                return Li @ np.array([e.real, e.imag])

            f = scipy.optimize.least_squares(fun, z0, method="lm", xtol=1e-14, ftol=1e-14)
            cz = np.linalg.inv(f.jac.T @ f.jac)
            Is.append(f.x[0])
            Ise.append(math.sqrt(cz[0, 0]))
            extra.append((f.x, cz))
        return np.array(Is), np.array(Ise), extra

    Is, Ise, extra = per_record(c, Mtd)
    recs = []
    n_damp = 0
    for r_i, (it, xd) in enumerate(zip(items, xds)):
        has_d = it.damper_known is not None
        z, _ = extra[r_i]
        _, eps = _residual(it, xd, c, z[0], Mtd, z[1] if has_d else 0.0, sting)
        s = complex(xd[0], xd[1]) if it.technique == "free" else complex(0.0, xd[1])
        d_se = None
        if has_d:
            d_se = float(math.sqrt(cov_x[m + n_damp, m + n_damp]))
            n_damp += 1
        recs.append(TareRecord(run_id=it.run_id, technique=it.technique, condition=it.condition, s=s, eps=eps,
                               I_y=float(z[0]), I_y_se=float(Ise[r_i]), damper_known=it.damper_known,
                               damper_fit=float(C[r_i]) if has_d else None, damper_se=d_se))
    # covariance of the per-record I_y: demodulation (independent) + constants and M_thetadot_f (shared)
    shared_names = cal_names + ["M_thetadot_f"]
    shared_cov = np.zeros((len(shared_names), len(shared_names)))
    if idx:
        shared_cov[:-1, :-1] = C_cc
    shared_cov[-1, -1] = cov_x[1, 1]
    Jr = np.zeros((len(Is), len(shared_names)))
    for j, name in enumerate(shared_names):
        base = Mtd if name == "M_thetadot_f" else getattr(c, name)
        h = 1e-6 * max(abs(base), 1e-12)
        outs = []
        for sgn in (1, -1):
            if name == "M_thetadot_f":
                outs.append(per_record(c, Mtd + sgn * h)[0])
            else:
                outs.append(per_record(replace(c, **{name: base + sgn * h}), Mtd)[0])
        Jr[:, j] = (outs[0] - outs[1]) / (2 * h)
    S = np.diag(Ise**2) + Jr @ shared_cov @ Jr.T
    Si = np.linalg.inv(S)
    one = np.ones(len(Is))
    mean = float(one @ Si @ Is / (one @ Si @ one))
    dev = Is - mean
    chi2 = float(dev @ Si @ dev)
    dof = len(Is) - 1
    p = float(scipy.stats.chi2.sf(chi2, dof)) if dof > 0 else 1.0
    i_I = names.index("I_y")
    I_se = math.sqrt(cov[i_I, i_I])
    # omega_nf = sqrt(-M_theta_f / I_y), with M_theta_f's covariance when it is among the constants
    g = np.zeros(len(names))
    om = math.sqrt(-c.M_theta_f / I_y)
    g[i_I] = -0.5 * om / I_y
    if "M_theta_f" in names:
        g[names.index("M_theta_f")] = -0.5 * om / c.M_theta_f
    om_se = math.sqrt(float(g @ cov @ g))
    rigid = None
    if with_rigid and sting != "none":
        rigid = fit_tare(items, constants, sting="none", sources=sources, with_rigid=False, fit_J_t=False)
    i_M = names.index("M_thetadot_f")
    return TareFit(sting_source=sting, I_y=I_y, I_y_se=I_se, M_thetadot_f=Mtd,
                   M_thetadot_f_se=math.sqrt(cov[i_M, i_M]), J_t=J_fit,
                   J_t_se=math.sqrt(cov[-1, -1]) if fit_J_t else None, omega_nf=om, omega_nf_se=om_se, names=names,
                   values=values, cov=cov, chi2=chi2, dof=dof, p_one_I_y=p, records=tuple(recs), sources=sources,
                   rigid=rigid)


def calibration_constants(calset: CalibrationSet) -> Constants:
    """The bench constants as a :class:`Constants` (``I_y`` unknown yet: set to 0) with their covariance."""
    keep = [n for n in calset.names if n in CONSTANT_FIELDS]
    idx = [calset.names.index(n) for n in keep]
    kw = {n: calset.value(n) for n in keep}
    for need in ("K_b", "K_f", "M_theta_f"):
        if need not in kw:
            raise FitError(f"the calibration has no {need}: a tare needs beam, flexure_angle and "
                           "flexure_stiffness sessions")
    return Constants(I_y=0.0, **kw, cov=calset.cov[np.ix_(idx, idx)], cov_names=tuple(keep))


def tare_from_records(records: list[RunRecord], models: list[ModelInfo], calset: CalibrationSet | Constants, *,
                      plane: str = "pitch", sting: str = "measured") -> TareFit:
    """Demodulate vacuum and bench records and fit the tare with the bench constants.

    Parameters
    ----------
    records : the assembly's vacuum and bench (magnetic-damper) records; wind runs are refused
    models : the model (mass properties) of each record, as :meth:`Campaign.model_for` gives them
    calset : the bench calibration (or constants with their covariance)
    sting : how the sting motion is taken (``measured`` needs ``sting_V``)
    """
    c = calibration_constants(calset) if isinstance(calset, CalibrationSet) else calset
    items = []
    for rec, model in zip(records, models):
        h = rec.header
        if h.condition == "wind":
            raise FitError(f"run {h.run_id} is a wind run: a tare uses vacuum and bench runs only")
        dm = demod_forced(rec.t_s, rec.channels) if h.technique == "forced" else demod_free(rec.t_s, rec.channels)
        chans = ("flexure_V",) + (("beam_V",) if h.technique == "forced" else ()) + (
            ("sting_V",) if sting == "measured" else ())
        if sting == "measured" and "sting_V" not in rec.channels:
            raise FitError(f"run {h.run_id} has no sting_V: use sting='calculated' or 'none'")
        ctx = RunContext.from_record(rec, model, plane)
        damper = h.damper_ftlbs_per_rad if h.condition == "bench" else None
        if h.condition == "bench" and damper is None:
            damper = 0.0
        items.append(_Item(h.run_id, h.technique, h.condition, dm, ctx, chans, damper))
    sources = tuple((r.header.run_id, record_hash(r)) for r in records)
    return fit_tare(items, c, sting=sting, sources=sources)


def combine_constants(calset: CalibrationSet, tare: TareFit) -> Constants:
    """Calibration and tare constants in one :class:`Constants` with their joint covariance."""
    c = calibration_constants(calset)
    names = tare.names
    extra = {"J_t": tare.J_t} if tare.J_t is not None else {}
    return replace(c, I_y=tare.I_y, M_thetadot_f=tare.M_thetadot_f, **extra, cov=tare.cov, cov_names=names)


def default_sting_source(sting_gage_instrumented: bool, record: RunRecord) -> str:
    """``measured`` when the sting bridge is instrumented and recorded, else ``calculated``."""
    return "measured" if sting_gage_instrumented and "sting_V" in record.channels else "calculated"


def tare_campaign(campaign, calset: CalibrationSet, sting: str | None = None) -> TareFit:
    """Tare from every vacuum and bench record of a campaign (one assembly)."""
    recs = [r for r in campaign.runs if r.header.condition in ("vacuum", "bench")]
    if not recs:
        raise FitError(f"{campaign.root}: no vacuum or bench runs to fit a tare to")
    if campaign.rig is None:
        raise FitError(f"{campaign.root}: no rig.json")
    if sting is None:
        srcs = {default_sting_source(campaign.rig.sting_gage_instrumented, r) for r in recs}
        sting = "measured" if srcs == {"measured"} else "calculated"
    return tare_from_records(recs, [campaign.model_for(r) for r in recs], calset, plane=campaign.rig.plane,
                             sting=sting)
