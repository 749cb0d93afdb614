"""A tare from records or a campaign: the records prepared, the calibration's constants, the result combined."""

from __future__ import annotations

from dataclasses import replace
from typing import Mapping

import numpy as np

from ..calibration import CalibrationSet
from ..constants import Constants
from ..demod import demod_record
from ..effects import canonical_terms, record_parameters_of
from ..effects.generic import NO_STIFFNESS_TIME, STIFFNESS_TREND
from ..errors import FitError
from ..formats import ModelInfo, RunRecord
from ..hashing import record_hash
from ..quantities import CONSTANT_FIELDS, RunContext
from ..reduction import channel_means, default_sting_source
from .equations import _Item, default_tare_terms
from .fit import fit_tare
from .results import TareFit

__all__ = ["calibration_constants", "tare_from_records", "combine_constants", "tare_campaign"]


def calibration_constants(calset: CalibrationSet | Constants) -> Constants:
    """The bench constants as a :class:`Constants` (``I_y`` unknown yet: set to 0) with their covariance,
    including the calibration's terms and the parameters the records' model reads of them."""
    if isinstance(calset, Constants):
        return calset
    terms = tuple(getattr(calset, "terms", ()))
    rec_params = [p.name for t in terms for p in record_parameters_of(t) if p.name in calset.names]
    keep = [n for n in calset.names if n in CONSTANT_FIELDS] + rec_params
    idx = [calset.names.index(n) for n in keep]
    kw = {n: calset.value(n) for n in keep if n in CONSTANT_FIELDS}
    for need in ("K_b", "K_f", "M_theta_f"):
        if need not in kw:
            raise FitError(f"the calibration has no {need}: a tare needs beam, flexure_angle and "
                           "flexure_stiffness sessions")
    dof = {n: float(calset.dof[calset.names.index(n)]) for n in keep} if calset.dof else {}
    regs = {n: tuple(calset.regressions[calset.names.index(n)]) for n in keep} if calset.regressions else {}
    return Constants(I_y=0.0, **kw, terms=terms, params={n: calset.value(n) for n in rec_params},
                     cov=calset.cov[np.ix_(idx, idx)], cov_names=tuple(keep), dof=dof, regressions=regs,
                     t_stiffness_s=getattr(calset, "t_stiffness_s", None))


def tare_from_records(records: list[RunRecord], models: list[ModelInfo], calset: CalibrationSet | Constants, *,
                      plane: str = "pitch", sting: str = "measured", terms: tuple[str, ...] | None = None,
                      given: Mapping[str, float] | None = None, given_cov: np.ndarray | None = None) -> TareFit:
    """Demodulate vacuum and bench records and fit the tare with the bench constants.

    Parameters
    ----------
    records : the assembly's vacuum and bench (magnetic-damper) records; wind runs are refused
    models : the model (mass properties) of each record, as :meth:`Campaign.model_for` gives them
    calset : the bench calibration (or constants with their covariance)
    sting : how the sting motion is taken (``measured`` needs ``sting_V``)
    terms : records terms to fit (default :func:`default_tare_terms`)
    """
    c = calibration_constants(calset)
    if STIFFNESS_TREND in (terms or ()) + tuple(c.terms) and c.t_stiffness_s is None:
        raise FitError(f"{NO_STIFFNESS_TIME}: refit the calibration from its sessions")
    items = []
    for rec, model in zip(records, models):
        h = rec.header
        if h.condition == "wind":
            raise FitError(f"run {h.run_id} is a wind run: a tare uses vacuum and bench runs only")
        dm = demod_record(rec.t_s, rec.channels, h.technique)
        chans = ("flexure_V",) + (("beam_V",) if h.technique == "forced" else ()) + (
            ("sting_V",) if sting == "measured" else ())
        if sting == "measured" and "sting_V" not in rec.channels:
            raise FitError(f"run {h.run_id} has no sting_V: use sting='calculated' or 'none'")
        ctx = RunContext.from_record(rec, model, plane)
        damper = h.damper_ftlbs_per_rad if h.condition == "bench" else None
        if h.condition == "bench" and damper is None:
            damper = 0.0
        items.append(_Item(h.run_id, h.technique, h.condition, dm, ctx, chans, damper, channel_means(rec),
                           h.recorded_at.timestamp()))
    sources = tuple((r.header.run_id, record_hash(r)) for r in records)
    return fit_tare(items, c, sting=sting, sources=sources, terms=terms, given=given, given_cov=given_cov)


def combine_constants(calset: CalibrationSet | Constants, tare: TareFit) -> Constants:
    """Calibration and tare constants in one :class:`Constants` with their joint covariance and terms."""
    c = calibration_constants(calset)
    terms = canonical_terms(tuple(c.terms) + tuple(tare.terms))
    return replace(c, I_y=tare.I_y, M_thetadot_f=tare.M_thetadot_f, terms=terms, cov=tare.cov,
                   cov_names=tare.names, dof={**c.dof, **tare.param_dof}).with_values(tare.params)


def tare_campaign(campaign, calset: CalibrationSet | Constants, sting: str | None = None,
                  terms: tuple[str, ...] | None = None) -> TareFit:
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
                             sting=sting, terms=terms)
