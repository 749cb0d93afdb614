"""Reduction of demodulated records to damping and stiffness derivatives.

Implements ``shared/docs/physics.md`` sections 4-6 with the equations of
:mod:`stingcal.phasor`: per unit ``theta_f`` the record's phasors give ``eps``,
``W_r`` and ``B``, and the complex moment equation is a 2x2 real system in
``D = M_q + M_alphadot`` and ``M_alpha``.  Sting motion comes from the sting
bridge (``"measured"``), from the sting's equations of motion with ``F_Nalpha``
(``"calculated"``), or is ignored (``"none"``, the rigid-sting assumption, for
comparison).  Every model term the constants include (:attr:`Constants.terms`,
:mod:`stingcal.effects`) is applied: a channel lag undone at the record's own
``s``, dry friction's describing function added to ``M_thetadot_f`` at the
record's amplitude, and so on; a term the reduction cannot correct for in a given
record is named in its notes.

Uncertainty: the demodulation covariance and the full covariance of the
calibration and tare constants, the terms' parameters included, are propagated to
every output through a numerical Jacobian of the whole reduction (first-order,
forward differences; without terms its columns are evaluated at once, on arrays).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import numpy as np
from scipy.special import stdtrit

from .constants import Constants, load_constants, write_constants
from .quantities import CONSTANT_FIELDS, DERIVATIVE_KEYS, RunContext
from .demod import ForcedDemod, FreeDemod, demod_record
from .effects import effect, split_ref
from .effects.base import RecordInfo
from .effects.generic import STIFFNESS_TREND
from .effects.records import acting_terms, derivatives, evaluate, needs_gains, record_info
from .errors import InputDataError
from .formats import ModelInfo, RunRecord
from .numerics import effective_dof, jacobian
from .phasor import (coefficients, paper_forced, paper_free, solve_general, sting_calculated,
                     sting_measured)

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
    "demod_vector",
    "channel_means",
]


@dataclass(frozen=True)
class Reduction:
    """Result of reducing one record.

    Values in base units: ``D`` [ft-lb-s/rad], ``M_alpha`` [ft-lb/rad]; coefficients are
    ``None`` for vacuum and bench runs.  ``*_se`` are standard errors (first-order propagation
    of demodulation noise and calibration/tare covariance).  ``uncorrected`` holds the
    rigid-sting (``sting="none"``) values of D, M_alpha and the coefficients for comparison;
    ``correction`` the change the sting correction made to each.  ``terms`` are the model terms
    applied; ``warnings`` say where the model is known to be incomplete.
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
    terms: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    #: effective degrees of freedom of each stderr (Welch-Satterthwaite) and the 95 % interval from it
    dof: dict[str, float] = field(default_factory=dict)
    ci95: dict[str, tuple[float, float]] = field(default_factory=dict)
    #: (factor, source): the standard errors above are already widened by ``factor`` (1: not widened)
    stderr_scale: tuple[float, str] = (1.0, "")

    @property
    def Gamma_deg(self) -> float:
        """Sting phase ``Gamma`` [deg], positive when ``theta_s`` leads ``theta_f``."""
        return math.degrees(np.angle(self.eps)) if self.eps != 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary with units in the keys."""
        def vs(k: str) -> dict[str, Any] | None:
            v = self.values[k]
            if v is None:
                return None
            nu = self.dof.get(k, math.inf)
            return {"value": v, "stderr": self.stderr[k], "ci95": list(self.ci95[k]) if k in self.ci95 else None,
                    "dof": nu if math.isfinite(nu) else None}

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
            "terms": list(self.terms), "warnings": list(self.warnings),
            "stderr_scale": {"factor": self.stderr_scale[0], "source": self.stderr_scale[1],
                             "method": "Birge ratio sqrt(chi2/dof) of the failed fit" if self.stderr_scale[0] > 1
                             else "none: every fit behind the versions passed its consistency test"},
        }


def scale_warning(factor: float, source: str) -> str:
    """What a reduction widened by a Birge ratio ``factor`` says (one text for every run of a version pair)."""
    return (f"standard errors and intervals widened by {factor:.3g} (the Birge ratio sqrt(chi2/dof) of "
            f"{source or 'a fit behind the versions'}): the model is known to be incomplete")


def hold_stderr(results: dict[str, Any], previous: dict[str, Any], why: str) -> dict[str, Any]:
    """A reduction's JSON with no derivative's standard error below ``previous``'s (the same run's earlier
    reduction): each one that shrank is held at the earlier one, its 95 % interval widened about its own
    value by the same factor, and a warning says why.  Used while the residual stays unexplained: an
    amendment that explains nothing cannot make a number more certain."""
    out = dict(results)
    held = []
    for k in DERIVATIVE_KEYS:
        new, old = out.get(k), previous.get(k)
        if not new or not old or new.get("stderr") is None or old.get("stderr") is None:
            continue
        if old["stderr"] > new["stderr"] > 0:
            f = old["stderr"] / new["stderr"]
            v = dict(new, stderr=old["stderr"])
            if new.get("ci95"):
                lo, hi = new["ci95"]
                v["ci95"] = [new["value"] - f * (new["value"] - lo), new["value"] + f * (hi - new["value"])]
            out[k] = v
            held.append(k)
    if held:
        out["warnings"] = [f"standard error of {', '.join(held)} held at the earlier reduction's: {why}"] + list(
            out.get("warnings", []))
        out["stderr_held"] = {"keys": held, "why": why}
    return out


def demod_vector(dm: ForcedDemod | FreeDemod, channels: list[str]) -> tuple[np.ndarray, np.ndarray]:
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


_demod_vector = demod_vector  # the name the fits used before it was public


def channel_means(record: RunRecord) -> dict[str, float]:
    """Mean reading of each channel [V] (a nonlinear bridge's local slope depends on it)."""
    return {ch: float(np.mean(v)) for ch, v in record.channels.items()}


def _reduce_point(xc: np.ndarray, xd: np.ndarray, channels: list[str], base: Constants, ctx: RunContext,
                  sting: str, technique: str, info: RecordInfo, base_vector: np.ndarray | None = None
                  ) -> tuple[np.ndarray, complex, complex, complex]:
    """Outputs ``[D, M_alpha]`` from flat constant and demod vectors (the function the Jacobian is taken of).

    ``xc`` and ``xd`` may be ``(n, k)`` arrays, a point per column (only when no term acts on the records'
    evaluation, :func:`~stingcal.effects.records.acting_terms`: the hooks take numbers); the outputs are
    then ``(2, k)``.
    """
    if xc.ndim == 2:
        c = base.with_columns(xc)
        v = list(xd)
        s = v[0] + 1j * v[1] if technique == "free" else 1j * v[1]
        ph = {ch: v[2 + 2 * i] + 1j * v[3 + 2 * i] for i, ch in enumerate(channels)}
    else:
        c = (base if base_vector is not None and xc.tobytes() == base_vector.tobytes()
             else base.with_vector(xc, base_vector))
        v = xd.tolist()  # Python floats: scalar arithmetic on them is several times faster than on numpy scalars
        s = complex(v[0], v[1]) if technique == "free" else complex(0.0, v[1])
        ph = {ch: complex(v[2 + 2 * i], v[3 + 2 * i]) for i, ch in enumerate(channels)}
    ev = evaluate(s, ph, c, ctx, c.terms, c.params, info, sting)
    D, M_alpha = derivatives(ev, c)
    return np.array([D, M_alpha]), s, ev.eps, ev.W_r


def _outputs(y: np.ndarray, ctx: RunContext) -> np.ndarray:
    """``[D, M_alpha, coefficient, coefficient]`` from ``y = [D, M_alpha]`` (a point, or ``(2, k)`` columns of
    them); the coefficients are 0 without flow."""
    c1, c2 = coefficients(y[0], y[1], ctx)
    zero = 0.0 if y.ndim == 1 else np.zeros(y.shape[1])
    return np.array([y[0], y[1], zero if c1 is None else c1, zero if c2 is None else c2])


def reduce_demod(dm: ForcedDemod | FreeDemod, constants: Constants, ctx: RunContext, *, sting: str = "measured",
                 run_id: str = "", technique: str | None = None, condition: str = "wind",
                 means_V: Mapping[str, float] | None = None, t_record_s: float | None = None) -> Reduction:
    """Reduce a demodulated record to derivatives and coefficients with uncertainty.

    Parameters
    ----------
    dm : ForcedDemod or FreeDemod
    constants : Constants (with the terms the versions include)
    ctx : RunContext
    sting : ``"measured"``, ``"calculated"`` or ``"none"``
    means_V : mean reading of each channel [V] (used by a nonlinear bridge's local slope)
    t_record_s : the record's time [POSIX s] (a stiffness trend, counted from ``constants.t_stiffness_s``)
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
    info = record_info(dm, constants.K_f, means_V, gains=needs_gains(constants.terms), t_record_s=t_record_s,
                       t_stiffness_s=constants.t_stiffness_s)
    xd, cov_d = demod_vector(dm, channels)
    xc, cov_c = constants.vector(), constants.full_cov()
    nc = len(xc)
    x = np.concatenate([xc, xd])
    cov = np.zeros((len(x), len(x)))
    cov[:nc, :nc] = cov_c
    cov[nc:, nc:] = cov_d

    def out_fn(v: np.ndarray, mode: str = sting) -> np.ndarray:
        y, *_ = _reduce_point(v[:nc], v[nc:], channels, constants, ctx, mode, technique, info, xc)
        return _outputs(y, ctx)

    vals, s, eps, W_r = _reduce_point(xc, xd, channels, constants, ctx, sting, technique, info, xc)
    active = np.diag(cov) > 0
    cur = _outputs(vals, ctx)  # out_fn(x) without evaluating the point a second time
    # with no term acting on the record every column is evaluated in one call on arrays (hooks take numbers)
    J = jacobian(out_fn, x, rel=1e-7, floor=1e-12, zero_step=1e-9, active=active, central=False, f0=cur,
                 vectorized=not acting_terms(constants.terms) and not constants.params)
    var = np.maximum(np.diag(J @ cov @ J.T), 0.0)
    # a version whose fit failed its consistency test widens every interval by its Birge ratio
    scale = max(float(constants.stderr_scale), 1.0)
    se = np.sqrt(var) * scale
    # Welch-Satterthwaite over the constants' correlated groups (the records' noise: known, infinite dof)
    nu = (effective_dof(J, cov, np.array([constants.dof.get(n, math.inf) for n in constants.names()]
                                         + [math.inf] * len(xd)), var,
                        [constants.regressions.get(n, ()) for n in constants.names()] + [()] * len(xd))
          if constants.dof else np.full(len(var), math.inf))
    raw = out_fn(x, "none")
    has_coef = coefficients(vals[0], vals[1], ctx)[0] is not None
    names = ["D", "M_alpha"] + (["Cmq_plus_Cmalphadot", "Cmalpha"] if ctx.plane == "pitch"
                                else ["Cnr_minus_Cnbetadot_cos_alpha", "Cnbeta_cos_alpha"])
    values: dict[str, float | None] = {}
    stderr: dict[str, float | None] = {}
    unc: dict[str, float | None] = {}
    corr: dict[str, float | None] = {}
    dof: dict[str, float] = {}
    ci95: dict[str, tuple[float, float]] = {}
    for i, n in enumerate(names):
        is_coef = i >= 2
        if is_coef and not has_coef:
            values[n] = stderr[n] = unc[n] = corr[n] = None
            continue
        values[n], stderr[n], unc[n] = float(cur[i]), float(se[i]), float(raw[i])
        corr[n] = float(cur[i] - raw[i])
        dof[n] = float(nu[i])
        q = 1.959963984540054 if not math.isfinite(nu[i]) else float(stdtrit(max(nu[i], 1.0), 0.975))
        ci95[n] = (float(cur[i] - q * se[i]), float(cur[i] + q * se[i]))
    notes = []
    if isinstance(dm, FreeDemod):
        notes.append(f"sting mode in the free record: {dm.sting_mode_status}")
    if isinstance(dm, ForcedDemod) and dm.t_start > 0:
        notes.append(f"start transient skipped: fitted from t = {dm.t_start:.3f} s")
    generic = [t for t in constants.terms if t.startswith("generic:")]
    if generic:
        notes.append(f"the model includes {', '.join(generic)}: generic term(s), not a named effect (what the data "
                     "showed, not a mechanism anyone has identified)")
    warnings = []
    if scale > 1.0:
        warnings.append(scale_warning(scale, constants.stderr_scale_source))
    for ref in constants.terms:
        msg = effect(ref).uncorrected(split_ref(ref)[1], ctx)
        if msg:
            warnings.append(f"not corrected: {msg}")
    if STIFFNESS_TREND in constants.terms and (t_record_s is None or constants.t_stiffness_s is None):
        warnings.append(f"not corrected: {STIFFNESS_TREND} needs the record's time and the time the bench "
                        "measured the flexure stiffness; "
                        + ("the record has none" if t_record_s is None else "the calibration has none")
                        + ", so the stiffness is taken as at the bench")
    return Reduction(run_id=run_id, technique=technique, condition=condition, sting_source=sting, s=s,
                     values=values, stderr=stderr, eps=eps, W_r=W_r, uncorrected=unc, correction=corr, demod=dm,
                     notes=tuple(notes), terms=tuple(constants.terms), warnings=tuple(warnings), dof=dof, ci95=ci95,
                     stderr_scale=(scale, constants.stderr_scale_source if scale > 1.0 else ""))


def default_sting_source(sting_gage_instrumented: bool, record: Any) -> str:
    """``measured`` when the sting bridge is instrumented and recorded, else ``calculated``.

    ``record``: a :class:`~stingcal.formats.RunRecord`, or the names of its channels."""
    names = record.channels if hasattr(record, "channels") else record
    return "measured" if sting_gage_instrumented and "sting_V" in names else "calculated"


def reduce_record(record: RunRecord, model: ModelInfo, constants: Constants, *, plane: str = "pitch",
                  sting: str = "measured") -> Reduction:
    """Demodulate and reduce one oscillation record (see :func:`reduce_demod`)."""
    from .steady import forced_record_steadiness

    h = record.header
    dm = demod_record(record.t_s, record.channels, h.technique)
    return reduce_demodulated(h, dm, channel_means(record), model, constants, plane=plane, sting=sting,
                              steadiness=forced_record_steadiness(record, dm))


def reduce_demodulated(header: Any, dm: ForcedDemod | FreeDemod, means_V: Mapping[str, float], model: ModelInfo,
                       constants: Constants, *, plane: str = "pitch", sting: str = "measured",
                       steadiness: Any = None) -> Reduction:
    """Reduce a record already demodulated: what :func:`reduce_record` does after its demodulation.

    ``header`` is the record's :class:`~stingcal.formats.RunHeader`; ``means_V`` its channel means [V]
    (:func:`channel_means`).  Kept so that a record read once (to check and hash it) is not read again.
    ``steadiness``: the record's :class:`~stingcal.steady.SteadyCheck`; a forced record that is not steady
    over its fitted span is reduced, with the signal problem named first among its warnings.
    """
    h = header
    ctx = RunContext.from_header(h, model, plane)
    red = reduce_demod(dm, constants, ctx, sting=sting, run_id=h.run_id, technique=h.technique,
                       condition=h.condition, means_V=means_V if constants.terms else None,
                       t_record_s=h.recorded_at.timestamp())
    if not h.static_loads_given:
        red = replace(red, notes=red.notes + ("no static_loads in the header: dM_theta_f and F_Nalpha taken as zero",))
    if steadiness is not None and not steadiness.steady:
        red = replace(red, warnings=(f"signal problem: {steadiness.detail}",) + red.warnings)
    return red
