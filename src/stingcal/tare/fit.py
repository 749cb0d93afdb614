"""The tare fit: ``I_y``, ``M_thetadot_f`` and the terms' parameters from prepared records, with the
calibration covariance carried through and the rigid-sting fit beside it."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Callable, Mapping

import numpy as np
import scipy.optimize
import scipy.stats

from ..constants import Constants
from ..effects import canonical_terms, moves, record_parameters_of, version_for
from ..errors import FitError, InputDataError, Problem
from ..numerics import effective_dof
from ..quantities import CONSTANT_FIELDS
from .equations import _Item, _needs_sting, _nudged, _Problem, default_tare_terms
from .results import TareFit, TareRecord

__all__ = ["fit_tare"]


def _fit_default_tip_inertia(items: list[_Item], c: Constants, sting: str, sources: tuple, with_rigid: bool,
                             terms: tuple[str, ...]) -> TareFit:
    """The default tare with the tip inertia ``J_t``, unless the records cannot carry it.

    Left out (``J_t`` taken as 0, and said so in the fit's notes) when the records do not determine it,
    or when they put it below zero by more than its standard error: an inertia cannot be negative, and
    a poorly determined one that strays there moves the linearised uncertainty of everything else.  The
    finder can still add ``sting_mode`` when the records (and the free records' sting poles) ask for it.
    """
    try:
        tf = fit_tare(items, c, sting=sting, sources=sources, with_rigid=with_rigid, terms=terms)
    except FitError as exc:
        note = f"sting_mode left out: {exc}; J_t taken as 0"
    else:
        J, se = tf.params["J_t"], tf.params_se["J_t"]
        if J >= -se:
            return tf
        note = (f"sting_mode left out: the records put J_t at {J:.3g} +- {se:.2g} slug-ft^2, below zero; "
                "J_t taken as 0")
    tf = fit_tare(items, c, sting=sting, sources=sources, with_rigid=with_rigid,
                  terms=tuple(t for t in terms if t != "sting_mode"))
    return replace(tf, notes=tf.notes + (note,))


def _record_solve(fun: Callable[[np.ndarray], np.ndarray], z0: np.ndarray, max_iter: int = 40
                  ) -> tuple[np.ndarray, np.ndarray]:
    """One record's ``I_y`` (and damper damping) by Gauss-Newton steps from ``z0``: 1 or 2 unknowns in the
    record's two whitened equations, from a start near the solution (the joint fit's values, or this record's
    own solution with one constant nudged by 1e-6 of itself).  Returns the solution and the Jacobian there
    (central differences).  A step that does not lower the misfit is halved; after six halvings the solve
    falls back on ``scipy.optimize.least_squares`` (Levenberg-Marquardt), whose overhead the homogeneity
    test's calls (a few dozen per record) cannot afford every time.  Its Jacobian by central differences
    also makes the per-record derivatives steadier (the one-I_y chi2 of a clean campaign the same to 2e-6
    for nudges of 1e-6 to 1e-4; 1.4e-3 apart with Levenberg-Marquardt's forward differences)."""
    z = np.asarray(z0, dtype=float).copy()
    r = fun(z)

    def jac_at(z: np.ndarray) -> np.ndarray:
        h = 1e-7 * np.maximum(np.abs(z), 1e-8)
        cols = []
        for i in range(len(z)):
            e = np.zeros(len(z))
            e[i] = h[i]
            cols.append((fun(z + e) - fun(z - e)) / (2 * h[i]))
        return np.column_stack(cols)

    for _ in range(max_iter):
        J = jac_at(z)
        step = np.linalg.lstsq(J, -r, rcond=None)[0]
        for _ in range(6):  # halve a step that does not lower the misfit
            z_new = z + step
            r_new = fun(z_new)
            if r_new @ r_new <= r @ r * (1 + 1e-12) + 1e-300:
                break
            step = 0.5 * step
        else:
            break
        z, r = z_new, r_new
        if np.all(np.abs(step) <= 1e-12 * np.maximum(np.abs(z), 1e-300)):
            return z, J  # the Jacobian a step of 1e-12 of z before: the same to that order
    f = scipy.optimize.least_squares(fun, z, method="lm", xtol=1e-14, ftol=1e-14)
    return f.x, f.jac


def fit_tare(items: list[_Item], constants: Constants, *, sting: str = "measured",
             sources: tuple[tuple[str, str], ...] = (), with_rigid: bool = True,
             fit_J_t: bool | None = None, terms: tuple[str, ...] | None = None,
             given: Mapping[str, float] | None = None, given_cov: np.ndarray | None = None) -> TareFit:
    """Fit ``I_y``, ``M_thetadot_f``, the terms' parameters and damper dampings to prepared records.

    Parameters
    ----------
    terms : records terms (tare-hosted :mod:`stingcal.effects` references) whose parameters are fitted;
        default :func:`default_tare_terms`.  ``sting_motion`` is the sting source and need not be listed.
    fit_J_t : force the ``sting_mode`` term on or off (kept for callers of the former interface)
    given, given_cov : term parameters estimated elsewhere, with their covariance (the sting of a rig
        without a sting bench, which a diagnosis fits from the records and the free records' sting
        poles): held at these values like the bench constants, their covariance carried the same way
    """
    if not items:
        raise FitError("no vacuum or bench records to fit a tare to")
    c = constants
    if given:
        g = tuple(given)
        G_cov = np.asarray(given_cov if given_cov is not None else np.zeros((len(g), len(g))), dtype=float)
        old = np.asarray(c.cov) if c.cov is not None else np.zeros((0, 0))
        cov = np.zeros((len(c.cov_names) + len(g),) * 2)
        cov[:old.shape[0], :old.shape[0]] = old
        cov[old.shape[0]:, old.shape[0]:] = G_cov
        c = replace(c.with_values(dict(given)), cov=cov, cov_names=tuple(c.cov_names) + g)
    if terms is None and fit_J_t is None:
        terms = default_tare_terms(items, c, sting)
        if "sting_mode" in terms:
            return _fit_default_tip_inertia(items, c, sting, sources, with_rigid, terms)
    elif terms is None:
        terms = default_tare_terms(items, c, sting)
    terms = tuple(t for t in terms if t != "sting_motion")
    if fit_J_t is not None:
        terms = tuple(t for t in terms if t != "sting_mode") + (("sting_mode",) if fit_J_t else ())
    bad = [t for t in terms if version_for(t) != "tare"]
    if bad:
        raise InputDataError(Problem("tare terms", ", ".join(bad), "bench-regression terms belong to the calibration "
                                     "(stingcal bench fit --with ...), not to the tare"))
    if sting == "none":  # a rigid sting: what acts through the sting's motion has nothing to act on
        terms = tuple(t for t in terms if not _needs_sting(t) and not moves((t,)))
    elif sting == "calculated":  # no sting bridge in the fit: its crosstalk and lag cannot show
        terms = tuple(t for t in terms if not t.endswith(":sting_V"))
    terms = canonical_terms(terms)
    pb = _Problem(items, c, sting, terms, exclude=tuple(given or ()))
    lay = pb.lay
    n_d = lay.n_damp
    if 2 * len(items) < lay.head + n_d:
        raise FitError(f"too few records for the tare: {len(items)} records give {2 * len(items)} equations for "
                       f"{lay.head + n_d} unknowns (I_y, M_thetadot_f, {len(lay.params)} term parameters, "
                       f"{n_d} damper dampings); add vacuum records at other frequencies")
    I0 = c.I_y if c.I_y > 0 else 0.3
    p0 = []
    for prm in (p for t in terms for p in record_parameters_of(t) if p.name in lay.params):
        known = prm.name in c.params or (prm.name in CONSTANT_FIELDS and not prm.fields and c.value(prm.name) != 0)
        p0.append(c.value(prm.name) if known else prm.start)
    x0 = np.concatenate([[I0, c.M_thetadot_f], p0, [it.damper_known for it in items if it.damper_known is not None]])
    x = pb.solve(x0).x
    pb.whiten_at(x)
    fit = pb.solve(x)
    x = fit.x
    A = fit.jac.T @ fit.jac
    if np.linalg.matrix_rank(A) < A.shape[0]:
        names_x = ["I_y", "M_thetadot_f", *lay.params] + [f"C_{it.run_id}" for it in items if it.damper_known is not None]
        norms = np.linalg.norm(fit.jac, axis=0)
        _, _, vt = np.linalg.svd(fit.jac / np.where(norms > 0, norms, 1.0), full_matrices=False)
        weak = names_x[int(np.argmax(np.abs(vt[-1])))]
        raise FitError(f"the tare records do not determine {weak} (terms {', '.join(terms) or 'none'}): "
                       "record at more frequencies, or drop the term")
    cov_d = np.linalg.inv(A)
    # calibration covariance: re-solve with each uncertain constant nudged
    cal_names = list(c.cov_names) if c.cov is not None else []
    full_names = c.names()
    full_c = c.full_cov()
    idx = [full_names.index(n) for n in cal_names]
    Jc = np.zeros((len(x), len(cal_names)))
    for j, name in enumerate(cal_names):
        v = c.value(name)
        h = 1e-6 * max(abs(v), 1e-12)
        xs = [pb.solve(x, _nudged(c, name, v + sgn * h)).x for sgn in (1, -1)]
        Jc[:, j] = (xs[0] - xs[1]) / (2 * h)
    C_cc = full_c[np.ix_(idx, idx)] if idx else np.zeros((0, 0))
    cov_x = cov_d + (Jc @ C_cc @ Jc.T if idx else 0.0)
    # effective degrees of freedom of each fitted quantity (Welch-Satterthwaite): the records' noise part
    # is known as well as the demodulation makes it, each bench constant's part as well as its regression
    # (over the constants' correlated groups: numerics.effective_dof)
    nu_c = np.array([c.dof.get(n, math.inf) for n in cal_names])
    nu_x = (effective_dof(Jc, C_cc, nu_c, np.diag(cov_x), [c.regressions.get(n, ()) for n in cal_names])
            if idx else np.full(len(x), math.inf))
    I_y, Mtd = float(x[0]), float(x[1])
    C = lay.dampers(x, items)
    cx, pfit = lay.constants(x, c)
    # joint covariance [calibration constants..., I_y, M_thetadot_f, term parameters...]
    k = len(cal_names)
    m = lay.head
    names = tuple(cal_names) + ("I_y", "M_thetadot_f") + lay.params
    values = np.array([c.value(n) for n in cal_names] + list(x[:m]))
    cov = np.zeros((k + m, k + m))
    if k:
        cov[:k, :k] = C_cc
        cov[:k, k:] = (Jc[:m] @ C_cc).T
        cov[k:, :k] = Jc[:m] @ C_cc
    cov[k:, k:] = cov_x[:m, :m]

    # per-record I_y with M_thetadot_f and the terms held at the joint values: homogeneity, with the
    # calibration covariance (a constant's error moves every record's I_y, differently at each frequency)
    def per_record(cc: Constants, pp: dict[str, float], start: list[np.ndarray] | None = None
                   ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        Is, Ise, zs = [], [], []
        for r_i, it in enumerate(items):
            has_d = it.damper_known is not None
            # from the joint values, or (a constant nudged) from the record's own solution
            z0 = np.array([I_y] + ([C[r_i]] if has_d else [])) if start is None else start[r_i]

            def fun(z: np.ndarray, r_i=r_i, has_d=has_d) -> np.ndarray:
                e, _ = pb.residual(r_i, pb.xds[r_i], replace(cc, I_y=float(z[0])), pp, z[1] if has_d else 0.0)
                return pb.L_inv[r_i] @ np.array([e.real, e.imag])

            z, jac = _record_solve(fun, z0)
            cz = np.linalg.inv(jac.T @ jac)
            Is.append(z[0])
            Ise.append(math.sqrt(cz[0, 0]))
            zs.append(z)
        return np.array(Is), np.array(Ise), zs

    Is, Ise, zs = per_record(cx, pfit)
    recs = []
    n_damp = 0
    for r_i, it in enumerate(items):
        has_d = it.damper_known is not None
        z = zs[r_i]
        _, eps = pb.residual(r_i, pb.xds[r_i], replace(cx, I_y=float(z[0])), pfit, z[1] if has_d else 0.0)
        xd = pb.xds[r_i]
        s = complex(xd[0], xd[1]) if it.technique == "free" else complex(0.0, xd[1])
        d_se = None
        if has_d:
            d_se = float(math.sqrt(cov_x[m + n_damp, m + n_damp]))
            n_damp += 1
        recs.append(TareRecord(run_id=it.run_id, technique=it.technique, condition=it.condition, s=s, eps=eps,
                               I_y=float(z[0]), I_y_se=float(Ise[r_i]), damper_known=it.damper_known,
                               damper_fit=float(C[r_i]) if has_d else None, damper_se=d_se))
    # covariance of the per-record I_y: demodulation (independent) + what they share (the constants,
    # M_thetadot_f and the terms' parameters), from the joint covariance
    shared = [n for n in names if n != "I_y"]
    sidx = [names.index(n) for n in shared]
    shared_cov = cov[np.ix_(sidx, sidx)]
    Jr = np.zeros((len(Is), len(shared)))
    for j, name in enumerate(shared):
        base = cx.value(name) if name != "M_thetadot_f" else Mtd
        if name in pfit:
            base = pfit[name]
        h = 1e-6 * max(abs(base), 1e-12)
        outs = []
        for sgn in (1, -1):
            if name in pfit:
                pp = {**pfit, name: base + sgn * h}
                outs.append(per_record(cx.with_values({name: base + sgn * h}), pp, zs)[0])
            else:
                outs.append(per_record(_nudged(cx, name, base + sgn * h), pfit, zs)[0])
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
        rigid = fit_tare(items, constants, sting="none", sources=sources, with_rigid=False,
                         terms=tuple(t for t in terms if not _needs_sting(t) and not moves((t,))))
    i_M = names.index("M_thetadot_f")
    se = {n: math.sqrt(max(cov[names.index(n), names.index(n)], 0.0)) for n in lay.params}
    J_fit = pfit.get("J_t") if "sting_mode" in terms else None
    # the sting moves when it is calibrated (the bench's compliance) or fitted from the records
    moving = sting != "none" and (c.dtheta_s_dM != 0.0 and not moves(terms))
    all_terms = (("sting_motion",) if moving else ()) + terms
    pfit = {**pfit, **dict(given or {})}
    for n in given or ():
        se[n] = c.stderr(n)
    warns = []
    for t in terms:
        for prm in record_parameters_of(t):
            if prm.sign and prm.sign * pfit[prm.name] < -2 * se[prm.name]:
                warns.append(f"{prm.name} ({t}) fitted at {pfit[prm.name]:.3g} +- {se[prm.name]:.2g} {prm.unit}, "
                             "a sign physics rules out: the records carry physics this tare leaves out "
                             "(run 'stingcal diagnose')")
    param_dof = {**{n: float(c.dof.get(n, math.inf)) for n in cal_names},
                 **{n: float(v) for n, v in zip(("I_y", "M_thetadot_f") + lay.params, nu_x[:m])}}
    return TareFit(sting_source=sting, I_y=I_y, I_y_se=I_se, M_thetadot_f=Mtd,
                   M_thetadot_f_se=math.sqrt(cov[i_M, i_M]), J_t=J_fit,
                   J_t_se=se.get("J_t") if J_fit is not None else None, omega_nf=om, omega_nf_se=om_se,
                   names=names, values=values, cov=cov, chi2=chi2, dof=dof, p_one_I_y=p, records=tuple(recs),
                   sources=sources, rigid=rigid, terms=all_terms, params=pfit, params_se=se, warnings=tuple(warns),
                   param_dof=param_dof, given=tuple(given or ()))
