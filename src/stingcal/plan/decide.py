"""Records that decide a diagnosis's open hypotheses: predicted power, greedy choice, and the check.

For a pair ``(H0, H1)`` (:mod:`stingcal.plan.hypotheses`) both models are fitted to the campaign's
records with the finder's own records model (:mod:`stingcal.discrepancy.records_fit`): their
estimates are "the current estimates".  The true-hypothesis side ``T`` (H1; for a channel pair each
side in turn) is then simulated with :mod:`stingcal.simulator` at its estimates, noise-free, for the
existing records (each at its own technique, frequency, amplitude, duration and damper) and for every
candidate record (vacuum, forced at :data:`RATIOS` of ``omega_nf`` or free, at 1x and 2x the existing
amplitude and duration).  The other model ``M`` is fitted to that noise-free twin, with the finder's
whitening (each record's demodulation covariance; a candidate's from one noisy simulation of it):
the whitened residual sum of squares ``M`` leaves minus what ``T`` leaves of its own twin is the
noncentrality ``lambda`` of the finder's test.  Adding records is done in the linearisation at the
twin fits (Gauss-Newton: ``min ||r + J d||^2`` over the rows of the chosen records), so the greedy
choice costs no refit.  That noncentrality's power, :func:`~stingcal.plan.hypotheses.nested_power` or
:func:`~stingcal.plan.hypotheses.channel_power`, is reported as ``power_f_test``; the plan's power (and its
greedy choice) is the finder's step drawn (:func:`~stingcal.plan.decision.step_power`: the pair's term
against its step's rivals, fitted to the records taken with the step's whitening, linearised over the
candidates simulated on the true side), since the F test alone promised 0.99 where the finder decided
right 0.68 of the time (``benchmarks/plan/README.md``).

The finder never sees the simulator; this module (orchestration) uses both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from datetime import timedelta
from typing import Any, Callable

import numpy as np
import scipy.stats

from ..constants import CONSTANT_FIELDS, Constants
from ..demod import ForcedDemod
from ..discrepancy import diagnose_campaign
from ..discrepancy.finder import _route_level
from ..discrepancy.records_fit import (_fit_records, _layout, _own_values, _prior_of, _record_items, _residuals,
                                       _sting_source, _typical, _weighted_fit, _whitening)
from ..effects import moves, record_parameters_of
from ..errors import InputDataError, Problem, StingcalError
from ..formats import Campaign, ModelInfo, RunHeader, RunRecord
from ..model import G_ACCEL_FPS2, Body
from ..simulator.records import Bridges, Effects, simulate_record
from .decision import StepModel, step_power
from .hypotheses import Hypothesis, _step_of, channel_power, decided, nested_power, open_hypotheses, why_not
from .records import _dynamics

__all__ = ["RATIOS", "DecidePlan", "record_specs", "candidate_specs", "simulate_specs", "samples_noncentrality",
           "samples_power", "plan_decide", "check_decide"]

#: candidate forced frequencies as a ratio of omega_nf
RATIOS = (0.6, 0.8, 0.9, 1.1, 1.25, 1.5)


@dataclass
class DecidePlan:
    """Records to add to decide a diagnosis's open pairs; per record the predicted power after it.

    ``pairs``: one entry per hypothesis pair with ``power_before`` / ``power_after`` (each
    ``{"H1": P(decide H1 | H1), "H0": ...}`` and ``"min"``), ``lambda_before`` / ``lambda_after``
    (noncentrality, whitened units) and ``records`` (the planned run specs, each with ``power`` after it).
    """

    diagnosis: str
    pairs: list[dict[str, Any]]
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        first = self.pairs[0] if self.pairs else None
        return {"target": first["hypotheses"] if first else None, "diagnosis": self.diagnosis,
                "stderr_before": None, "stderr_after_predicted": None,
                "records": [dict(r, pair=p["hypotheses"]["label"]) for p in self.pairs for r in p["records"]],
                "pairs": self.pairs,
                "notes": self.notes + ["stderr fields are null for --decide: the plan's figure is the power "
                                       "(probability that the records decide the pair right)"]}


# --------------------------------------------------------------------------- record specs and simulation
def _amplitude(dm: Any, K_f: float) -> float:
    return abs(dm.phasors["flexure_V"]) * abs(K_f)


def record_specs(items: list[Any], c: Constants) -> list[dict[str, Any]]:
    """The existing vacuum and bench records as run specs (what :func:`simulate_specs` makes again)."""
    out = []
    for it in items:
        r, dm = it.record, it.dm
        forced = isinstance(dm, ForcedDemod)
        out.append({"run_id": r.header.run_id, "technique": r.header.technique, "condition": r.header.condition,
                    "frequency_hz": dm.omega / (2 * math.pi) if forced else None,
                    "amplitude_deg": math.degrees(_amplitude(dm, c.K_f)),
                    "duration_s": float(r.t_s[-1] - r.t_s[0] + 1.0 / r.header.sample_rate_hz),
                    "sample_rate_hz": r.header.sample_rate_hz, "noise_V": float(np.median(list(dm.noise_V.values()))),
                    "damper_ftlbs_per_rad": r.header.damper_ftlbs_per_rad, "recorded_at": r.header.recorded_at})
    return out


def candidate_specs(items: list[Any], c: Constants, omega_nf: float) -> list[dict[str, Any]]:
    """Vacuum records one could take: forced at each of :data:`RATIOS` of ``omega_nf`` [rad/s] (the vacuum
    mode), and free; each at the existing vacuum records' median amplitude and duration, and at twice them."""
    vac = [s for s in record_specs(items, c) if s["condition"] == "vacuum"]
    if not vac:
        raise InputDataError(Problem("plan records --decide", "records", "the campaign has no vacuum records to take "
                                     "the amplitude, duration and noise of"))
    amp = float(np.median([s["amplitude_deg"] for s in vac]))
    dur = float(np.median([s["duration_s"] for s in vac]))
    base = {"condition": "vacuum", "sample_rate_hz": float(np.median([s["sample_rate_hz"] for s in vac])),
            "noise_V": float(np.median([s["noise_V"] for s in vac])), "damper_ftlbs_per_rad": None}
    last = max(s["recorded_at"] for s in record_specs(items, c))
    f_nf = omega_nf / (2 * math.pi)
    out = []
    for scale_a, scale_d in ((1.0, 1.0), (2.0, 1.0), (1.0, 2.0)):
        for ratio in RATIOS + (None,):
            k = len(out) + 1
            out.append({**base, "run_id": f"PLAN-D{k:02d}", "technique": "free" if ratio is None else "forced",
                        "frequency_ratio": ratio, "frequency_hz": None if ratio is None else ratio * f_nf,
                        "amplitude_deg": amp * scale_a, "duration_s": dur * scale_d,
                        "recorded_at": last + timedelta(hours=1, minutes=k)})
    return out


@dataclass(frozen=True)
class _Truth:
    """A hypothesis at its estimates, as the simulator takes it."""

    c: Constants
    effects: Effects
    dx_cg: float
    mgz: float


def _truth(c: Constants, effects: tuple[str, ...], params: dict[str, float]) -> _Truth:
    """Constants and simulator switches of a records model at its fitted parameters (the finder's names)."""
    kw = {n: params[f"cal:{n}"] for n in CONSTANT_FIELDS if f"cal:{n}" in params}
    # the tip mass and inertia as the records' model has them: its fitted m_t (a nuisance of the sting-pole rows)
    # and its J_t (0 unless the sting_mode term fits it; the model floors it at 1e-6 slug-ft^2)
    kw.update(I_y=params["I_y"], M_thetadot_f=params["M_thetadot_f"], J_t=max(params.get("J_t", 0.0), 1e-6),
              m_t=params.get("m_t", c.m_t), sting_beta=params.get("sting_beta", 0.0))
    if "sting_G11" in params:  # a sting fitted from the records: Constants.G = [[-dz_dF, -dz_dM], [dth_dF, dth_dM]]
        kw.update(dz_dF=-params["sting_G11"], dz_dM=-params["sting_G12"], dtheta_s_dF=params["sting_G12"],
                  dtheta_s_dM=params["sting_G22"])
    eff = Effects(channel_delay_s={n[4:]: v for n, v in params.items() if n.startswith("tau_")},
                  crosstalk={"sting_V": {"beam_V": params["k_sting_V"]}} if "k_sting_V" in params else {},
                  coulomb_friction_ftlb=params.get("M_c", 0.0), quadratic_damping=params.get("c_2", 0.0))
    return _Truth(replace(c, **kw), eff, params.get("delta_x_cg", 0.0), params.get("m_g_z_cg", 0.0))


def simulate_specs(truth: _Truth, specs: list[dict[str, Any]], model: ModelInfo, rig_id: str, gage: bool,
                   rng: np.random.Generator | None) -> list[RunRecord]:
    """Each run spec simulated on ``truth`` (``rng`` None: noise-free)."""
    out = []
    for s in specs:
        dyn = _dynamics(truth.c, model)
        m = model.mass_slug
        dyn = dyn.with_(body=Body(I_y=truth.c.I_y, m=m, x_cg=model.x_cg_ft + truth.dx_cg,
                                  z_cg=(model.z_cg_ft or 0.0) + truth.mgz / (m * G_ACCEL_FPS2)),
                        C_mag=s.get("damper_ftlbs_per_rad") or 0.0)
        hdr = RunHeader(run_id=s["run_id"], rig_id=rig_id, technique=s["technique"], condition=s["condition"],
                        recorded_at=s["recorded_at"], sample_rate_hz=s["sample_rate_hz"],
                        damper_ftlbs_per_rad=s.get("damper_ftlbs_per_rad"), notes="planned by stingcal plan records")
        omega = 2 * math.pi * (s.get("frequency_hz") or 0.0)
        rec, _ = simulate_record(dyn, Bridges(K_b=truth.c.K_b, K_f=truth.c.K_f, K_s=truth.c.K_s), hdr,
                                 duration_s=s["duration_s"], omega=omega, amplitude_rad=math.radians(s["amplitude_deg"]),
                                 steady=True, sting_gage=gage, effects=truth.effects,
                                 noise_V=s["noise_V"] if rng is not None else 0.0, rng=rng)
        out.append(rec)
    return out


def _own_estimates(fit: Any, items: list[Any], c: Constants, h: Hypothesis) -> dict[str, dict[str, Any]]:
    """H1's own parameters (the terms H1 adds to H0) at their fit to the existing records: value and standard
    error in the parameters' units, the estimates every power of the pair is computed at."""
    return {n: v for e in set(h.h1) - set(h.h0) for n, v in _own_values(fit, e, items, _prior_of(c).names).items()}


# --------------------------------------------------------------------------- noncentrality
def samples_noncentrality(rec0: RunRecord, rec1: RunRecord, noise_V: float) -> float:
    """``||mu1 - mu0||^2 / sigma^2`` over every sample of every channel of two noise-free records of the same
    run (``noise_V`` [V] the white noise per sample): the log-likelihood ratio's noncentrality for a test on
    the raw samples with everything else known, an upper bound on what any fit of the record can see."""
    lam = 0.0
    for ch, v1 in rec1.channels.items():
        v0 = rec0.channels.get(ch)
        if v0 is not None:
            d = np.asarray(v1, dtype=float) - np.asarray(v0, dtype=float)
            lam += float(d @ d)
    return lam / noise_V**2


def samples_power(lam: float, dof: int, level: float) -> float:
    """P(chi2'(dof, lam) > chi2(dof)'s upper ``level`` point): the power of the raw-samples test."""
    crit = float(scipy.stats.chi2.isf(level, max(dof, 1)))
    return float(level) if lam <= 0 else float(scipy.stats.ncx2.sf(crit, max(dof, 1), lam))


def _rows(items: list[Any], rows: bool) -> list[np.ndarray]:
    """Indices of each item's rows in the records model's residual (its two equations, its sting-pole rows)."""
    n = len(items)
    idx = [[2 * k, 2 * k + 1] for k in range(n)]
    j = 2 * n
    if rows:
        for k, it in enumerate(items):
            if it.sting_pole is not None:
                idx[k] += [j, j + 1]
                j += 2
    return [np.array(i) for i in idx]


@dataclass
class _Lin:
    """A model linearised at its fit to a noise-free twin: residual and Jacobian over existing + candidate
    records (and the prior rows), with each record's row indices."""

    r: np.ndarray
    J: np.ndarray
    idx: list[np.ndarray]
    prior: np.ndarray

    def rss(self, chosen: list[int]) -> float:
        sel = np.concatenate([self.idx[k] for k in chosen] + [self.prior])
        A, b = self.J[sel], self.r[sel]
        d = np.linalg.lstsq(A, -b, rcond=None)[0]
        e = b + A @ d
        return float(e @ e)


def _linearise(items: list[Any], c: Constants, effects: tuple[str, ...], src: str, W: list[np.ndarray],
               rows: bool, n_existing: int, start: dict[str, float]) -> _Lin:
    fit = _fit_records(items[:n_existing], c, effects, src, W[:n_existing], rows, start)
    return _lin_at(items, c, effects, src, W, rows, fit.params)


def _lin_at(items: list[Any], c: Constants, effects: tuple[str, ...], src: str, W: list[np.ndarray], rows: bool,
            params: dict[str, float]) -> _Lin:
    """The records model ``effects`` linearised at ``params`` over ``items`` (central differences)."""
    pr = _prior_of(c)
    lay = _layout(effects, items, pr.names, rows)
    names = [n for n, _, _ in lay]
    x = np.array([params.get(n, 0.0) for n in names])
    sd = dict(zip(pr.names, pr.sd))
    scale = np.array([sd[n[4:]] if n.startswith("cal:") and sd.get(n[4:], 0) > 0 else max(abs(v), _typical(n))
                      for n, v in zip(names, x)])

    def f(v: np.ndarray) -> np.ndarray:
        return _residuals(v, items, c, effects, src, W, sting_rows=rows)

    r = f(x)
    J = np.empty((len(r), len(x)))
    for i in range(len(x)):
        h = 1e-5 * scale[i]
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        J[:, i] = (f(xp) - f(xm)) / (2 * h)
    idx = _rows(items, rows)
    n_rec = max(int(i.max()) for i in idx) + 1 if idx else 0
    return _Lin(r, J, idx, np.arange(n_rec, len(r)))


def _cand_twins(campaign: Campaign, c: Constants, truth: _Truth, cands: list[dict[str, Any]], seed: int,
                model: ModelInfo, cache: dict | None = None) -> tuple[list[Any], list[Any]]:
    """The candidate records simulated on ``truth``: once with noise (their demodulation covariance) and noise-free
    (each with its noisy twin's covariance).  ``cache``: one plan's twins by truth (each simulated once)."""
    cache = {} if cache is None else cache
    key = repr(truth)
    if key not in cache:
        gage = bool(campaign.rig.sting_gage_instrumented) if campaign.rig else True
        rig_id = campaign.rig.rig_id if campaign.rig else ""
        noisy = _record_items(replace(campaign, runs=simulate_specs(truth, cands, model, rig_id, gage,
                                                                    np.random.default_rng([seed, 7]))), c)
        clean = _record_items(replace(campaign, runs=simulate_specs(truth, cands, model, rig_id, gage, None)), c,
                              like=noisy)
        clean = [replace(b, cov=a.cov, sting_pole=b.sting_pole if a.sting_pole is not None else None, sting_L=a.sting_L)
                 for a, b in zip(noisy, clean)]
        cache[key] = (noisy, clean)
    return cache[key]


@dataclass
class _Side:
    """One true-hypothesis side of a pair: the test model's and the truth's linearisations over its twin."""

    test: _Lin
    own: _Lin

    def lam(self, chosen: list[int]) -> float:
        return max(self.test.rss(chosen) - self.own.rss(chosen), 0.0)


def _side(campaign: Campaign, items: list[Any], c: Constants, src: str, true_eff: tuple[str, ...],
          test_eff: tuple[str, ...], fits: dict, cands: list[dict[str, Any]], seed: int,
          cache: dict | None = None) -> _Side:
    """Simulate the twin of ``true_eff`` at its estimates and linearise both models over it."""
    f_true, _ = fits[true_eff]
    f_test, W_test = fits[test_eff]
    truth = _truth(c, true_eff, f_true.params)
    model = campaign.model_for(items[0].record)
    gage = bool(campaign.rig.sting_gage_instrumented) if campaign.rig else True
    rig_id = campaign.rig.rig_id if campaign.rig else ""
    twin_runs = simulate_specs(truth, record_specs(items, c), model, rig_id, gage, None)
    cand_noisy, cand_clean = _cand_twins(campaign, c, truth, cands, seed, model, cache)
    twin = _record_items(replace(campaign, runs=twin_runs), c, like=items)
    noisy_all = list(items) + cand_noisy
    clean_all = [replace(b, cov=a.cov, sting_pole=b.sting_pole if a.sting_pole is not None else None, sting_L=a.sting_L)
                 for a, b in zip(list(items), twin)] + cand_clean
    out = []
    for eff, fit in ((test_eff, f_test), (true_eff, f_true)):
        rows = moves(eff)
        W = _whitening(noisy_all, c, test_eff, src, _x_for(f_test, test_eff, noisy_all, c, rows), rows)
        out.append(_linearise(clean_all, c, eff, src, W, rows, len(items), fit.params))
    return _Side(*out)


def _x_for(fit: Any, effects: tuple[str, ...], items: list[Any], c: Constants, rows: bool) -> np.ndarray:
    names = [n for n, _, _ in _layout(effects, items, _prior_of(c).names, rows)]
    return np.array([fit.params.get(n, 0.0) for n in names])


# --------------------------------------------------------------------------- the finder's step, drawn
#: draws of the finder's step decision per power (its Monte Carlo error at 0.8: 0.02)
N_DRAWS = 400
#: rivals of a pair's term drawn beside it: the step's other candidates of smallest p value
N_RIVALS = 3


def _rivals(diag: dict[str, Any], h: Hypothesis) -> list[str]:
    """The other candidates of the term's step (smallest p first, at most :data:`N_RIVALS`; a channel pair's
    rival channel always), as the finder names them."""
    tested = list(diag.get("candidates_tested") or [])
    step, _ = _step_of(tested, h.term)
    here = sorted((t for t in tested if t.get("step") == step), key=lambda t: t.get("p_value", 1.0))
    out = [h.rival] if h.rival else []
    for t in here:
        term = t["effect"] + (f":{t['channel']}" if t.get("channel") else "")
        if term not in out and term != h.term and len(out) < N_RIVALS + bool(h.rival):
            out.append(term)
    return out


@dataclass
class _Step:
    """A pair's step of the finder, linearised per true side (:func:`stingcal.plan.decision.step_power`)."""

    sides: dict[str, tuple[StepModel, list[StepModel], StepModel, np.ndarray, list[np.ndarray], int,
                           dict[str, np.ndarray], list[np.ndarray]]]
    z_x: np.ndarray
    z_e: list[np.ndarray]

    def power(self, side: str, h: Hypothesis, chosen: list[int]) -> float:
        base, cands, truth, fixed, idx, n_prior, est, held = self.sides[side]
        mine, other = (h.term, h.rival) if side == "H1" else (h.rival, h.term)
        return step_power(base, cands, truth, fixed, idx, chosen, n_prior, h.level, mine,
                          other if h.kind == "channel" else "", z_x=self.z_x, z_e=self.z_e, estimates=est,
                          held=held, stable_always=moves((mine,)))


def _consistent_twins(models: dict[str, StepModel], t_true: str, rows: np.ndarray) -> None:
    """Make the candidates' rows those of records the true side's model reproduces at its estimates.

    The twins are simulated, and the simulator is not the records' model: it needs a reciprocal sting compliance
    (the bench's ``dz/dM`` and ``dtheta_s/dF`` differ by their noise, and the records' model uses both), a tip
    inertia above zero, quantised samples.  On a precise rig that difference alone can leave the true side ten
    noise units from its own twin, which the drawn step would read as evidence against the truth (it halved the
    drawn power of planned records whose rerun decided right).  So the true side's residual on the candidates'
    rows, its own misfit of its own twin, is taken off every model's residual there; the existing records' rows
    are left as they are.  This holds to first order in the data: the sting-pole rows are linear in the
    measured pole, the tare rows (``phasor_rhs``) only locally, through a data Jacobian that depends a little on
    each model's parameters (on an unbalance case a data shift of ten times the noise moved the corrected rows
    by 0.013, against a model difference of 3.4).
    """
    offset = models[t_true].r[rows].copy()
    for m in models.values():
        m.r = m.r.copy()
        m.r[rows] -= offset


def _step(campaign: Campaign, items: list[Any], c: Constants, src: str, h: Hypothesis, diag: dict[str, Any],
          fits: dict, cands: list[dict[str, Any]], sides: tuple[str, ...], seed: int, cache: dict | None = None
          ) -> _Step:
    """Fit the step's base, the pair's term and its rivals to the existing records with the base's whitening (the
    finder's step), simulate the candidates on each true side at its estimates and linearise every model there."""
    base = tuple(e for e in h.h1 if e != h.term)
    if base not in fits:
        fits[base] = _weighted_fit(items, c, base, src, moves(base))
    f_base, W_E = fits[base]
    rows = moves(base)
    terms = [h.term] + [t for t in _rivals(diag, h) if t not in base]
    step_fits = {}
    for t in terms:
        try:
            step_fits[t] = _fit_records(items, c, base + (t,), src, W_E, rows, f_base.params, max_nfev=500)
        except (np.linalg.LinAlgError, ArithmeticError, ValueError, StingcalError):
            if t in (h.term, h.rival):
                raise
    pr = _prior_of(c)
    out = {}
    for side in sides:
        t_true = h.term if side == "H1" else h.rival
        # the true side's twins at its estimates (the same as the noncentrality's, simulated once)
        eff_true = h.h1 if side == "H1" else h.h0
        noisy, clean = _cand_twins(campaign, c, _truth(c, eff_true, fits[eff_true][0].params), cands, seed,
                                   campaign.model_for(items[0].record), cache)
        W = list(W_E) + _whitening(noisy, c, base, src, _x_for(f_base, base, noisy, c, rows), rows)
        every = list(items) + clean
        models: dict[str, StepModel] = {}
        for t, fit in [("", f_base)] + list(step_fits.items()):
            eff = base + ((t,) if t else ())
            lin = _lin_at(every, c, eff, src, W, rows, fit.params)
            names = [n for n, _, _ in _layout(eff, every, pr.names, rows)]
            signs = [(names.index(p.name), p.sign) for p in record_parameters_of(t) if t and p.sign] if t else []
            own = [p.name for p in record_parameters_of(t)] if t else []
            models[t] = StepModel(t, lin.r, lin.J, fit.k, signs, [names.index(n) for n in own],
                                  np.array([fit.params[n] for n in own]))
        n_ex = len(items)
        _consistent_twins(models, t_true, np.concatenate(lin.idx[n_ex:]).astype(int))
        fixed = np.concatenate([lin.idx[k] for k in range(n_ex)] + [lin.prior]).astype(int)
        est = {t: np.array([fit.params[p.name] for p in record_parameters_of(t) if p.sign])
               for t, fit in step_fits.items()}
        out[side] = (models[""], [models[t] for t in step_fits], models[t_true], fixed, lin.idx[n_ex:],
                     len(lin.prior), est, lin.idx[:n_ex])
    rng = np.random.default_rng([seed, 13])
    n_par = max(m.J.shape[1] for s in out.values() for m in [s[2]])
    z_e = [rng.standard_normal((len(i), N_DRAWS)) for i in next(iter(out.values()))[4]]
    return _Step(out, rng.standard_normal((n_par, N_DRAWS)), z_e)


# --------------------------------------------------------------------------- the plan
def _power(h: Hypothesis, lam: float, p: int, dof: int) -> float:
    return channel_power(lam) if h.kind == "channel" else nested_power(lam, p, dof, h.level)


def plan_decide(campaign: Campaign, diag: dict[str, Any], baseline: tuple[str, ...], *, constants: Constants | None = None,
                alpha: float = 0.01, runs: int = 2, seed: int = 0, label: str = "", max_pairs: int = 4,
                only: set[str] | None = None
                ) -> tuple[DecidePlan, list[tuple[Hypothesis, list[dict[str, Any]]]], dict[str, Any]]:
    """Plan ``runs`` records per open pair of a diagnosis (greedy for the largest power; each pair on its own).

    ``only``: plan just the pairs that hold one of these terms (a pair's plan does not depend on the others).

    Returns the plan, the pairs with their planned specs, and the state :func:`check_decide` needs.
    """
    from ..discrepancy.records_fit import _constants  # the finder's bench constants with the baseline's terms

    if runs < 1:
        raise InputDataError(Problem("--runs", str(runs), "plan at least one record"))
    c = constants if constants is not None else _constants(campaign, set(baseline))
    if c is None or campaign.rig is None:
        raise InputDataError(Problem(str(campaign.root), "bench sessions / rig.json", "a records plan needs the "
                                     "rig and its bench constants"))
    route = _route_level(campaign, alpha)
    hyps = [h for h in open_hypotheses(diag, route, tuple(baseline))
            if only is None or {h.term, h.rival} & set(only)][:max_pairs]
    items = _record_items(campaign, c)
    src = _sting_source(campaign, c)
    fits: dict[tuple[str, ...], Any] = {}
    cands: list[dict[str, Any]] = []
    twins: dict = {}  # the candidates simulated per truth, once per plan
    pairs, planned = [], []
    for h in hyps:
        for eff in (h.h0, h.h1):
            if eff not in fits:
                fits[eff] = _weighted_fit(items, c, eff, src, moves(eff))
        if not cands:
            p1 = fits[h.h1][0].params
            cands = candidate_specs(items, c, math.sqrt(-p1.get("cal:M_theta_f", c.M_theta_f) / p1["I_y"]))
        sides = {"H1": _side(campaign, items, c, src, h.h1, h.h0, fits, cands, seed, twins)}
        if h.kind == "channel":
            sides["H0"] = _side(campaign, items, c, src, h.h0, h.h1, fits, cands, seed, twins)
        f1 = fits[h.h1][0]
        p = max(f1.k - fits[h.h0][0].k, 1)
        n_ex = len(items)

        # the existing records' noncentrality at the estimates is what they showed (the observed RSS difference),
        # whose mean is lambda + p: an effect's squared estimate overstates its square by its variance, so every
        # lambda of a nested pair is scaled by (lambda_E - p) / lambda_E (at most the level when lambda_E <= p)
        shrink = {s: 1.0 if h.kind == "channel" else max(sd.lam(list(range(n_ex))) - p, 0.0)
                  / max(sd.lam(list(range(n_ex))), 1e-300) for s, sd in sides.items()}

        def lam_of(s: str, chosen: list[int]) -> float:
            return shrink[s] * sides[s].lam(chosen)

        step = _step(campaign, items, c, src, h, diag, fits, cands, tuple(sides), seed, twins)

        def f_test(chosen: list[int]) -> dict[str, float]:
            extra = sum(len(sides["H1"].own.idx[k]) for k in chosen if k >= n_ex)
            dof = f1.n - f1.k + extra
            out = {s: _power(h, lam_of(s, chosen), p, dof) for s in sides}
            if h.kind != "channel":
                out["H0"] = 1.0 - h.level
            out["min"] = min(out.values())
            return out

        def powers(chosen: list[int]) -> dict[str, float]:
            # the finder's step drawn (decision.step_power): its winner, its sign check, its channel margin, the
            # existing records as they are; H0 of a nested pair: accepted at the finder's own level
            new = [k - n_ex for k in chosen if k >= n_ex]
            out = {s: step.power(s, h, new) for s in sides}
            if h.kind != "channel":
                out["H0"] = 1.0 - h.level
            out["min"] = min(out.values())
            return out

        chosen = list(range(n_ex))
        before, lam0 = powers(chosen), {s: lam_of(s, chosen) for s in sides}
        recs = []
        for _ in range(runs):
            best = max(range(len(cands)), key=lambda k: (powers(chosen + [n_ex + k])["min"],
                                                        min(lam_of(s, chosen + [n_ex + k]) for s in sides)))
            chosen.append(n_ex + best)
            pw = powers(chosen)
            spec = dict(cands[best], run_id=f"PLAN-D{len(recs) + 1:02d}",
                        recorded_at=cands[best]["recorded_at"] + timedelta(minutes=30 * len(recs)))
            recs.append({**{k: v for k, v in spec.items() if k != "recorded_at"},
                         "recorded_at": spec["recorded_at"].isoformat(), "power": pw["min"], "power_if": pw,
                         "power_f_test": f_test(chosen),
                         "lambda": {s: lam_of(s, chosen) for s in sides}})
            planned_spec = spec
            recs[-1]["_spec"] = planned_spec
        after = powers(chosen)
        model = campaign.model_for(items[0].record)
        t0, t1 = (_truth(c, e, fits[e][0].params) for e in (h.h0, h.h1))
        for r in recs:
            sp = r["_spec"]
            a, b = (simulate_specs(t, [sp], model, campaign.rig.rig_id, campaign.rig.sting_gage_instrumented,
                                   None)[0] for t in (t0, t1))
            r["lambda_samples"] = samples_noncentrality(a, b, sp["noise_V"])
        pairs.append({"hypotheses": h.to_dict(), "power_before": before, "power_after": after,
                      "power_f_test_before": f_test(list(range(n_ex))), "power_f_test_after": f_test(chosen),
                      "lambda_before": lam0, "lambda_after": {s: lam_of(s, chosen) for s in sides},
                      "lambda_scale": shrink,
                      "numerator_dof": p, "records": recs, "estimates": _own_estimates(f1, items, c, h)})
        planned.append((h, [r.pop("_spec") for r in recs]))
    notes = ["lambda is the finder's whitened RSS (1 = the records' noise) the test model leaves of noise-free "
             "records simulated at the other's estimates; records added in the linearisation at those fits; for a "
             "nested pair scaled by (lambda_E - p) / lambda_E (lambda_E the existing records': the estimate's "
             "square overstates the effect's by its variance)",
             "candidates are vacuum records (forced at ratios of omega_nf, free) at 1x and 2x the existing "
             "amplitude and duration; damper records and the unbalance weight are not varied",
             "lambda_samples: the record's raw samples between the two models at their estimates, nothing refitted: "
             "an upper bound on what any fit of the record can see, not a prediction (the finder fits the "
             "demodulated phasors with every nuisance parameter free)",
             "power: the finder's step drawn N_DRAWS times in the linearisation at each model's fit to the records "
             "taken (decision.step_power): the new records' noise and the true side's parameters' scatter about "
             "their estimates; the candidate of smallest p wins (the term against its step's rivals), its sign "
             "checked, a channel named when the rival falls behind by 4; power_f_test is the F test alone at the "
             "scaled lambda. The leave-one-out check of the winner is drawn too (held-out records improved, sizes "
             "stable); not drawn: the steps before and after the pair's and the Wald test of the winner's size"]
    if not hyps:
        notes.append("the diagnosis leaves no records-scope pair open (no unresolved finding, no uncertain "
                     "channel, no candidate just below threshold): nothing to plan")
    state = {"campaign": campaign, "baseline": tuple(baseline), "alpha": alpha, "constants": constants,
             "fits": fits, "c": c, "items": items}
    return DecidePlan(label, pairs, notes), planned, state


def check_decide(state: dict[str, Any], h: Hypothesis, specs: list[dict[str, Any]], repeats: int, seed: int = 0,
                 make: Callable[[list[dict[str, Any]], np.random.Generator], list[RunRecord]] | None = None
                 ) -> dict[str, Any]:
    """Do the planned records ``repeats`` times with fresh noise and rerun the diagnosis with them added.

    ``make(specs, rng)`` makes the records (default: the simulator at H1's estimates); returns the counts of
    what was decided (``"H1"``, ``"H0"``, ``"open"``) and the rate of H1.
    """
    camp: Campaign = state["campaign"]
    if make is None:
        truth = _truth(state["c"], h.h1, state["fits"][h.h1][0].params)
        model = camp.model_for(state["items"][0].record)

        def make(sp: list[dict[str, Any]], rng: np.random.Generator) -> list[RunRecord]:
            return simulate_specs(truth, sp, model, camp.rig.rig_id, camp.rig.sting_gage_instrumented, rng)

    counts = {"H1": 0, "H0": 0, "open": 0}
    gates: dict[str, dict[str, int]] = {}
    for i in range(repeats):
        new = make(specs, np.random.default_rng([seed, 11, i]))
        d = diagnose_campaign(replace(camp, runs=list(camp.runs) + new), state["baseline"], state["alpha"],
                              constants=state["constants"]).to_dict()
        counts[decided(h, d)] += 1
        for t in filter(None, (h.term, h.rival)):
            g = gates.setdefault(t, {})
            w = why_not(t, d)
            g[w] = g.get(w, 0) + 1
    return {"repeats": repeats, "decided": counts, "decided_H1_rate": counts["H1"] / max(repeats, 1),
            "gates": gates}
