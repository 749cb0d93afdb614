"""Stored versions as constants: a calibration and a tare row back to :class:`~stingcal.constants.Constants`.

A version row holds its constants, its covariance and (from migration 0003) the model terms it
includes with their fitted parameters.  Rows stored before that have ``terms`` NULL: they were fitted
with the defaults of the time (the load-dependent stiffness in the calibration; the sting motion, and
the tip inertia ``J_t`` where the tare fitted one), and read as such.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any

from ..errors import StingcalError

if TYPE_CHECKING:  # numpy, the constants and the effect catalogue load when constants are built
    from ..constants import Constants
    from .schema import CalibrationVersion, TareVersion

__all__ = ["calibration_terms", "tare_terms", "version_terms", "calibration_constants", "constants_of",
           "terms_json"]


def terms_json(parameters: dict[str, dict[str, Any]] | list[dict], terms: tuple[str, ...]) -> list[dict]:
    """``[{"term": ref, "parameters": {name: {"value", "stderr", "unit"}}}]`` for storing with a version."""
    # deferred for start-up time: numpy
    from ..effects import record_parameters_of

    if isinstance(parameters, list):
        return parameters
    out = []
    for ref in terms:
        own = {p.name for p in record_parameters_of(ref)}
        out.append({"term": ref, "parameters": {n: {k: v for k, v in d.items() if k != "term"}
                                                for n, d in parameters.items() if n in own}})
    return out


def calibration_terms(cal: CalibrationVersion) -> tuple[str, ...]:
    """The terms a calibration version includes."""
    if cal.terms is None:
        # deferred for start-up time: numpy (the effect catalogue)
        from ..effects import DEFAULT_CALIBRATION_TERMS

        return DEFAULT_CALIBRATION_TERMS
    return tuple(t["term"] for t in cal.terms)


def tare_terms(tv: TareVersion) -> tuple[str, ...]:
    """The terms a tare version includes (``sting_motion`` when its sting moves)."""
    if tv.terms is None:
        return (("sting_motion",) if tv.sting_source != "none" else ()) + (
            ("sting_mode",) if tv.values.get("J_t_slugft2") else ())
    return tuple(t["term"] for t in tv.terms)


def version_terms(v: CalibrationVersion | TareVersion | Any) -> list[dict]:
    """A version's terms with their parameters, as stored (reconstructed for rows older than 0003).

    ``v``: an ORM version or a Core row of either table (a calibration row holds ``constants``, a tare
    row ``values``)."""
    if v.terms is not None:
        return list(v.terms)
    if hasattr(v, "constants"):
        pars = {n: v.constants[n] for n in ("dM_theta_f_dN", "dM_theta_f_dA") if n in v.constants}
        return [{"term": "load_dependent_stiffness", "parameters": pars}]
    out = []
    for ref in tare_terms(v):
        pars = {"J_t": v.values["J_t_slugft2"]} if ref == "sting_mode" else {}
        out.append({"term": ref, "parameters": pars})
    return out


def calibration_constants(cal: CalibrationVersion) -> Constants:
    """The bench constants of a calibration version (``I_y`` not yet known: 0), with its terms."""
    # deferred for start-up time: numpy
    import numpy as np

    from ..constants import CONSTANT_FIELDS, Constants
    from ..effects import record_parameters_of

    names = tuple(cal.covariance["names"])
    terms = calibration_terms(cal)
    rec = {p.name for t in terms for p in record_parameters_of(t)}
    keep = [n for n in names if n in CONSTANT_FIELDS or n in rec]
    idx = [names.index(n) for n in keep]
    cov = np.array(cal.covariance["matrix"])[np.ix_(idx, idx)]
    fields = {n: cal.constants[n]["value"] for n in keep if n in CONSTANT_FIELDS}
    params = {n: cal.constants[n]["value"] for n in keep if n not in CONSTANT_FIELDS}
    dof = {n: float(cal.constants[n]["dof"]) for n in keep if cal.constants[n].get("dof")}
    # versions stored before the regressions were kept have none: their constants are grouped by correlation
    regs = {n: tuple(cal.constants[n]["regressions"]) for n in keep if cal.constants[n].get("regressions")}
    return Constants(I_y=0.0, **fields, terms=terms, params=params, cov=cov, cov_names=tuple(keep), dof=dof,
                     regressions=regs, t_stiffness_s=(getattr(cal, "diagnostics", None) or {}).get("t_stiffness_s"))


def constants_of(cal: CalibrationVersion, tv: TareVersion) -> Constants:
    """Calibration and tare constants of a version pair, with every term and the joint covariance."""
    if tv.calibration_pk != cal.id:
        raise StingcalError(f"{tv.label} was fitted with CAL-{tv.calibration_pk:04d}, not {cal.label}: "
                            "pin a matching pair or fit a tare with this calibration")
    # deferred for start-up time: numpy
    import numpy as np

    from ..effects import canonical_terms

    c = calibration_constants(cal)
    v = tv.values
    pars: dict[str, float] = {}
    for t in version_terms(tv):
        for n, d in t["parameters"].items():
            pars[n] = float(d["value"])
    if v.get("J_t_slugft2") and "J_t" not in pars:
        pars["J_t"] = v["J_t_slugft2"]["value"]
    return replace(c, I_y=v["I_y_slugft2"]["value"], M_thetadot_f=v["M_thetadot_f_ftlbs_per_rad"]["value"],
                   terms=canonical_terms(tuple(c.terms) + tare_terms(tv)), cov=np.array(tv.covariance["matrix"]),
                   cov_names=tuple(tv.covariance["names"]),
                   dof={**c.dof, **{n: float(v) for n, v in (tv.covariance.get("dof") or {}).items() if v}}
                   ).with_values(pars)
