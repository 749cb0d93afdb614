"""Calibration and tare constants of one rig assembly, the model terms they include, and a run's context.

:class:`Constants` is what a reduction needs from the versioned store: the bench
constants, the tare's ``I_y`` and ``M_thetadot_f``, the sting's tip properties, and
the *terms* (effects of :mod:`stingcal.effects`, e.g. ``sting_damping`` or
``channel_delay:beam_V``) that the versions include, with the terms' own parameters
(``tau_beam_V``, ``M_c``, ...).  One covariance covers all of them jointly, so every
correlation reaches the reduction's uncertainty.

Files: ``{"constants": {"K_b_ftlb_per_V": {"value": v, "stderr": s}, ...},
"terms": [...], "parameters": {"tau_beam_V_s": {"value": v, "stderr": s}, ...},
"covariance": {"names": [...], "matrix": [[...]]}}``; names carry their units.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from . import effects
from .errors import InputDataError, Problem
from .quantities import CONSTANT_FIELDS, RunContext  # noqa: F401  (re-exported: their home is below the effects)

__all__ = ["CONSTANT_FIELDS", "Constants", "RunContext", "load_constants", "write_constants"]

_FIELD_LIST = list(CONSTANT_FIELDS)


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
    terms : tuple of str
        Model terms the versions include (:mod:`stingcal.effects` references such as
        ``"sting_damping"`` or ``"channel_delay:beam_V"``); the reduction applies every one.
    params : mapping
        The terms' own parameters that are not fields here (``tau_beam_V`` [s], ``M_c`` [ft-lb], ...).
    cov : ndarray or None
        Covariance over ``cov_names`` (fields and ``params``; the others are exact).
    dof : mapping
        Degrees of freedom of the standard errors (Welch-Satterthwaite inputs of the reduction's intervals).
    regressions : mapping
        The bench regressions behind each constant (one source of the Welch-Satterthwaite sum each).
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
    terms: tuple[str, ...] = ()
    params: Mapping[str, float] = field(default_factory=dict)
    cov: np.ndarray | None = field(default=None, compare=False)
    cov_names: tuple[str, ...] = ()
    #: degrees of freedom of each constant's standard error (the regressions' residual dof; absent:
    #: known as well as the demodulation noise, i.e. infinite); sets the reduction's t intervals
    dof: Mapping[str, float] = field(default_factory=dict, compare=False)
    #: the bench regressions behind each constant (``KIND:RESPONSE``): constants of one regression share its
    #: residual variance, so the intervals' effective dof counts them as one source
    regressions: Mapping[str, tuple[str, ...]] = field(default_factory=dict, compare=False)
    #: how much every standard error reduced with these constants is widened (>= 1) because a fit behind
    #: them failed its consistency test (the Birge ratio ``sqrt(chi2 / dof)``), and which fit that is
    stderr_scale: float = field(default=1.0, compare=False)
    stderr_scale_source: str = field(default="", compare=False)
    #: when the bench measured ``M_theta_f`` [POSIX s] (the flexure-stiffness session's mean read time; None:
    #: not known): a stiffness that changes with time (``generic:stiffness_trend``) is counted from it
    t_stiffness_s: float | None = field(default=None, compare=False)

    @property
    def G(self) -> np.ndarray:
        """Compliance ``[w, theta_s] = G [F_p, M_p]`` from the deflection constants (``z = -w``)."""
        return np.array([[-self.dz_dF, -self.dz_dM], [self.dtheta_s_dF, self.dtheta_s_dM]])

    @property
    def omega_nf(self) -> float:
        """``sqrt(-M_theta_f / I_y)`` [rad/s]."""
        return math.sqrt(-self.M_theta_f / self.I_y)

    def value(self, name: str) -> float:
        """A field or a term parameter by name."""
        return float(getattr(self, name)) if name in CONSTANT_FIELDS else float(self.params[name])

    def names(self) -> list[str]:
        """Every constant in vector order: the fields of :data:`CONSTANT_FIELDS`, then ``params``."""
        return list(CONSTANT_FIELDS) + list(self.params)

    def stderr(self, name: str) -> float:
        """Standard error of one constant (0 when it carries no uncertainty)."""
        if self.cov is None or name not in self.cov_names:
            return 0.0
        i = self.cov_names.index(name)
        return float(np.sqrt(self.cov[i, i]))

    def vector(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in CONSTANT_FIELDS] + [float(v) for v in self.params.values()])

    def full_cov(self) -> np.ndarray:
        """Covariance over :meth:`names`."""
        names = self.names()
        out = np.zeros((len(names), len(names)))
        if self.cov is not None:
            pos = {n: i for i, n in enumerate(names)}
            idx = [pos[n] for n in self.cov_names if n in pos]
            keep = [i for i, n in enumerate(self.cov_names) if n in pos]
            out[np.ix_(idx, idx)] = np.asarray(self.cov)[np.ix_(keep, keep)]
        return out

    def with_vector(self, x: np.ndarray, like: np.ndarray | None = None) -> "Constants":
        """A copy with every constant from ``x`` (:meth:`names` order).

        ``like``, this object's own :meth:`vector`, makes it set only the entries that differ (a
        finite-difference Jacobian changes one at a time: this is its inner loop).
        """
        nf = len(CONSTANT_FIELDS)
        if like is None:
            kw: dict[str, Any] = {n: float(v) for n, v in zip(CONSTANT_FIELDS, x[:nf])}
            if self.params:
                kw["params"] = {n: float(v) for n, v in zip(self.params, x[nf:])}
                kw.update(_mapped_fields(kw["params"]))
            return replace(self, **kw)
        new = object.__new__(Constants)
        new.__dict__.update(self.__dict__)
        pnames = None
        for i in np.flatnonzero(x != like).tolist():
            if i < nf:
                object.__setattr__(new, _FIELD_LIST[i], float(x[i]))
            else:
                if pnames is None:
                    pnames = list(self.params)
                    object.__setattr__(new, "params", dict(self.params))
                name = pnames[i - nf]
                new.params[name] = float(x[i])
                for f, v in _mapped_fields({name: float(x[i])}).items():
                    object.__setattr__(new, f, v)
        return new

    def with_columns(self, X: np.ndarray) -> "Constants":
        """A stand-in whose every field is a row of ``X`` (``(len(CONSTANT_FIELDS), k)``, fields in
        :data:`CONSTANT_FIELDS` order): ``k`` sets of constants evaluated at once by the array-taking
        functions of :mod:`stingcal.phasor`.  Only for constants without term parameters."""
        if self.params:
            raise ValueError("with_columns: the constants carry term parameters; evaluate them one at a time")
        new = object.__new__(Constants)
        new.__dict__.update(self.__dict__)
        new.__dict__.update(zip(_FIELD_LIST, X))
        return new

    def with_values(self, values: Mapping[str, float]) -> "Constants":
        """A copy with constants and term parameters set by name; a term parameter that stands for fields
        (a sting compliance with reciprocity, :class:`stingcal.effects.Parameter` ``fields``) sets them and
        is kept in ``params`` too, so that it can carry its own covariance."""
        fields: dict[str, float] = {}
        params = dict(self.params)
        for n, v in values.items():
            prm = effects.parameter(n)
            if prm is not None and prm.fields:
                for f, k in prm.fields:
                    fields[f] = k * float(v)
                params[n] = float(v)
            elif n in CONSTANT_FIELDS:
                fields[n] = float(v)
            else:
                params[n] = float(v)
        return replace(self, **fields, params=params)

    def with_terms(self, terms: tuple[str, ...], params: Mapping[str, float] | None = None) -> "Constants":
        """A copy that also includes ``terms`` (and their parameter values; covariance unchanged)."""
        new = tuple(self.terms) + tuple(t for t in terms if t not in self.terms)
        return replace(self, terms=new, params={**self.params, **(params or {})})


def _mapped_fields(params: Mapping[str, float]) -> dict[str, float]:
    """The fields that term parameters standing for them set (a compliance with reciprocity)."""
    out: dict[str, float] = {}
    for n, v in params.items():
        prm = effects.parameter(n)
        if prm is not None and prm.fields:
            out.update({f: k * v for f, k in prm.fields})
    return out


def _param_file_keys() -> dict[str, str]:
    """Term parameter name -> its unit-suffixed file key (from the effect definitions)."""
    return effects.parameter_file_keys()


def load_constants(path: str | Path) -> Constants:
    """Read constants from JSON: ``{"constants": {"K_b_ftlb_per_V": {"value": v, "stderr": s}, ...},
    "terms": [...], "parameters": {...}, "covariance": {"names": [...], "matrix": [[...]]},
    "flexure_stiffness_measured_at": "2026-12-01T10:15:00Z"}`` (a bare number is exact; the time, optional, is
    a stiffness trend's zero)."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputDataError(Problem(str(path), "", f"cannot read constants: {exc}")) from exc
    by_file = {v: k for k, v in CONSTANT_FIELDS.items()}
    par_by_file = {v: k for k, v in _param_file_keys().items()}
    vals: dict[str, float] = {}
    params: dict[str, float] = {}
    se: dict[str, float] = {}
    problems = []
    for section, table, into in (("constants", by_file, vals), ("parameters", par_by_file, params)):
        for key, v in (raw.get(section) or {}).items():
            if isinstance(v, dict) and "value" not in v:
                problems.append(Problem(str(path), f"field {section}.{key}",
                                        "expected a number or {\"value\": ..., \"stderr\": ...}"))
                continue
            if key not in table:
                problems.append(Problem(str(path), f"field {section}.{key}",
                                        f"unknown name; expected one of {', '.join(table)}"))
                continue
            try:
                x = float(v["value"] if isinstance(v, dict) else v)
            except (TypeError, ValueError):
                problems.append(Problem(str(path), f"field {section}.{key}", f"expected a number, found {v!r}"))
                continue
            into[table[key]] = x
            if isinstance(v, dict) and v.get("stderr"):
                se[table[key]] = float(v["stderr"])
    for need in ("K_b", "K_f", "M_theta_f", "I_y"):
        if need not in vals:
            problems.append(Problem(str(path), f"field constants.{CONSTANT_FIELDS[need]}", "required constant is missing"))
    terms = raw.get("terms", [])
    if not isinstance(terms, list) or not all(isinstance(t, str) for t in terms):
        problems.append(Problem(str(path), "field terms", f"expected a list of term names, found {terms!r}"))
        terms = []
    else:
        problems += [Problem(str(path), "field terms", msg) for msg in effects.check_terms(terms)]
    t_stiff = None
    if raw.get("flexure_stiffness_measured_at") is not None:
        try:
            when = datetime.fromisoformat(str(raw["flexure_stiffness_measured_at"]).replace("Z", "+00:00"))
            if when.tzinfo is None:
                raise ValueError("no time zone")
            t_stiff = when.timestamp()
        except ValueError as exc:
            problems.append(Problem(str(path), "field flexure_stiffness_measured_at",
                                    f"expected an ISO 8601 time with its zone (2026-12-01T10:15:00Z): {exc}"))
    if problems:
        raise InputDataError(problems)
    cov_names: tuple[str, ...] = ()
    cov = None
    if "covariance" in raw:
        all_by_file = {**by_file, **par_by_file}
        cov_names = tuple(all_by_file.get(n, n) for n in raw["covariance"]["names"])
        cov = np.array(raw["covariance"]["matrix"], dtype=float)
    elif se:
        cov_names = tuple(se)
        cov = np.diag([se[n] ** 2 for n in cov_names])
    return Constants(**vals, terms=tuple(terms), params=params, cov=cov, cov_names=cov_names, t_stiffness_s=t_stiff)


def write_constants(path: str | Path, constants: Constants, note: str = "") -> Path:
    """Write constants in the format :func:`load_constants` reads."""
    path = Path(path)
    keys = _param_file_keys()
    body: dict[str, Any] = {"format": "stingcal-constants/1", "note": note,
                            "constants": {CONSTANT_FIELDS[n]: {"value": getattr(constants, n),
                                                               "stderr": constants.stderr(n)}
                                          for n in CONSTANT_FIELDS},
                            "terms": list(constants.terms),
                            "parameters": {keys.get(n, n): {"value": float(v), "stderr": constants.stderr(n)}
                                           for n, v in constants.params.items()}}
    if constants.cov is not None:
        body["covariance"] = {"names": [CONSTANT_FIELDS.get(n) or keys.get(n, n) for n in constants.cov_names],
                              "matrix": np.asarray(constants.cov).tolist()}
    if constants.t_stiffness_s is not None:  # a stiffness trend's zero (UTC, ISO 8601)
        body["flexure_stiffness_measured_at"] = (datetime.fromtimestamp(constants.t_stiffness_s, timezone.utc)
                                                 .isoformat().replace("+00:00", "Z"))
    path.write_text(json.dumps(body, indent=2) + "\n", encoding="utf-8")
    return path
