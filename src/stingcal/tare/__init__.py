"""Vacuum tare: ``I_y`` (equivalently ``omega_nf``), ``M_thetadot_f`` and the records' terms from runs
without aerodynamic load.

Each record gives, per unit ``theta_f`` at its ``s`` (physics.md section 4 with
``M_alpha = D = 0``)::

    s^2 I_y (1 + eps) + s^2 m x_cg W_r - M_theta_f_eff - s M_thetadot_f - B + K_m (1 + eps)
        - s (1 + eps) C_k = 0

a complex equation, two real ones, in the unknowns ``I_y``, ``M_thetadot_f``, the
parameters of the model terms the tare includes (:mod:`stingcal.effects`: the sting
damping ``beta``, the tip inertia ``J_t``, a channel lag, a friction moment...) and, for
a bench run with a magnetic damper, that run's damping ``C_k``.  The record's phasors,
``eps``, ``W_r`` and ``B`` come through :func:`stingcal.effects.records.evaluate`, the
same function the reduction and the finder use.  All records of one assembly are fitted
together by weighted least squares (weights from each record's demodulation covariance);
a chi-square test on per-record ``I_y`` says whether they give one ``I_y``.  The same
fit with ``sting="none"`` is what a rigid-sting reduction would have given.

Uncertainty: demodulation noise through the weighted fit, and the calibration
covariance through the Jacobian of the whole fit with respect to the bench
constants; the result's covariance is joint with the calibration constants, so
the reduction sees every correlation.

Modules: ``results`` (:class:`TareRecord`, :class:`TareFit`), ``equations`` (the weighted tare
problem), ``fit`` (:func:`fit_tare`), ``campaign`` (from records or a campaign; the constants combined).
"""

from __future__ import annotations

from ..reduction import channel_means, default_sting_source, demod_vector  # noqa: F401  (re-exported)
from .campaign import calibration_constants, combine_constants, tare_campaign, tare_from_records
from .equations import default_tare_terms
from .fit import fit_tare
from .results import TareFit, TareRecord

__all__ = ["TareRecord", "TareFit", "fit_tare", "tare_from_records", "tare_campaign", "combine_constants",
           "calibration_constants", "default_sting_source", "default_tare_terms"]
