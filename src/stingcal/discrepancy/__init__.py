"""Missing-physics finder: locate where a campaign's model and its recordings disagree, name the physics
left out, add it, refit, and show the improvement.

Two scopes, each a nested-model test against the physics assumed present (the *baseline*):

* **Bench sessions.** The session kind's regression (statsmodels OLS, :mod:`stingcal.calibration`) is
  extended by the terms a hypothesis adds (a quadratic term for bridge nonlinearity, an unload offset
  for hysteresis, time for zero drift, the load couplings for load-dependent stiffness and crosstalk)
  and compared by an F test.
* **Oscillation records.** The vacuum and bench records of one assembly obey the tare equation
  (physics.md section 4 with no aerodynamic load), two real equations per record, whitened by each
  record's demodulation covariance.  A hypothesis adds parameters to that equation (sting motion,
  an undeclared unbalance, a pendulum stiffness, a channel delay, sting-bridge crosstalk, sting
  damping, sting-tip inertia, dry friction); the fit's residual sum of squares before and after gives
  an F test that does not depend on the noise level being right.  A 2nd-harmonic test on each
  record channel catches a bridge nonlinearity in the records.

Deciding: forward selection, one effect at a time, the best candidate accepted only when its p value
beats a Bonferroni bound over all candidates of the step (false alarms controlled across candidates),
when it still improves the records or points held out of its fit (leave-one-out), and when its size is
stable across them; a significant but unstable term is reported as *unresolved*.  When the residual
stays above the noise and no candidate explains it, an *unexplained mismatch* is reported with where
it is largest: never a forced guess.
"""


from .finder import diagnose_campaign, misfit_strength, oracle_strength
from .records_fit import records_misfit
from .results import CATALOGUE, Diagnosis, Finding

__all__ = ["CATALOGUE", "Finding", "Diagnosis", "diagnose_campaign", "records_misfit", "oracle_strength",
           "misfit_strength"]
