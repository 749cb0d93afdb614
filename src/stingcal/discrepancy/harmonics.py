"""The 2nd-harmonic test on each record channel (a bridge nonlinearity seen in the records)."""

from __future__ import annotations

import math

import numpy as np
import scipy.optimize
import scipy.stats

from ..demod import demod_forced
from ..effects.bridges import CHANNEL_KIND
from ..formats import Campaign
from .results import CATALOGUE, Finding, _covered


#: the record channels whose bridges see the model's motion (the beam reads the drive)
MOTION_CHANNELS = ("flexure_V", "sting_V")


# --------------------------------------------------------------------------- record harmonics
def _harmonic_scope(campaign: Campaign, baseline: set[str], alpha: float) -> tuple[list[Finding], list[dict]]:
    """A 2nd harmonic of the oscillation in one channel: a bridge nonlinearity seen in the records."""
    if "bridge_nonlinearity" in baseline:
        return [], [], [], []
    covered = {ch for ch, kind in CHANNEL_KIND.items() if _covered(baseline, "bridge_nonlinearity", kind)}
    tests, hits = [], {}
    for r in campaign.runs:
        if r.header.technique != "forced":
            continue
        dm = demod_forced(r.t_s, r.channels)
        t = r.t_s[r.t_s >= dm.t_start]
        w = dm.omega
        tc = t - 0.5 * (t[0] + t[-1])
        X0 = np.column_stack([np.cos(w * tc), np.sin(w * tc), np.ones_like(t), tc])
        X1 = np.column_stack([X0, np.cos(2 * w * tc), np.sin(2 * w * tc)])
        for ch, y_all in r.channels.items():
            if ch in covered:
                continue
            y = y_all[r.t_s >= dm.t_start]
            r0 = y - X0 @ np.linalg.lstsq(X0, y, rcond=None)[0]
            c1 = np.linalg.lstsq(X1, y, rcond=None)[0]
            r1 = y - X1 @ c1
            dof = len(y) - X1.shape[1]
            F = ((r0 @ r0 - r1 @ r1) / 2) / (r1 @ r1 / dof)
            p = float(scipy.stats.f.sf(F, 2, dof))
            tests.append((p, float(F), r.header.run_id, ch, math.hypot(c1[4], c1[5]) / math.hypot(c1[0], c1[1]),
                          float(math.sqrt(r0 @ r0 / len(y))), float(math.sqrt(r1 @ r1 / len(y)))))
    if not tests:
        return [], [], [], []
    bound = alpha / len(tests)
    for p, F, run, ch, ratio, rb, ra in tests:
        if p < bound:
            hits.setdefault(ch, []).append((p, F, run, ratio, rb, ra))
    findings, rejected, unexplained = [], [], []
    common = {ch: hs for ch, hs in hits.items()
              if len(hs) >= max(2, len({t[2] for t in tests if t[3] == ch}) // 2)}  # not one odd record
    # a bridge's curve puts a harmonic on its own channel only; one the motion carries (a nonlinear spring or
    # damping) is on every channel that sees the motion: the flexure's and the sting's bridges
    motion = [ch for ch in MOTION_CHANNELS if ch in common]
    if len(motion) == 1:
        # the other motion channel's tests over the same records, combined (Fisher): a harmonic the motion
        # carries is there too, if weaker; a bridge's is not
        other = next(ch for ch in MOTION_CHANNELS if ch != motion[0])
        runs = {h[2] for h in common[motion[0]]}
        ps = [t[0] for t in tests if t[3] == other and t[2] in runs]
        if ps and scipy.stats.combine_pvalues(np.maximum(ps, 1e-300), method="fisher")[1] < alpha:
            common[other] = [(t[0], t[1], t[2], t[4], t[5], t[6]) for t in tests if t[3] == other and t[2] in runs]
            motion = [ch for ch in MOTION_CHANNELS if ch in common]
    if len(motion) >= 2:
        shared = sorted(set.intersection(*[{h[2] for h in common[ch]} for ch in motion]))
        if len(shared) >= 2:
            reason = (f"a 2nd harmonic on {' and '.join(motion)} in the same records ({', '.join(shared)}): a bridge's "
                      "curve puts a harmonic on its own channel only, so this is a nonlinearity of the motion "
                      "(spring or damping), not of a bridge")
            for ch in motion:
                rejected.append({"effect": "bridge_nonlinearity", "term": f"bridge_nonlinearity:{CHANNEL_KIND[ch]}",
                                 "where": {"records": shared, "channel": ch}, "reason": reason,
                                 "p_value": min(h[0] for h in common[ch])})
            unexplained.append({"where": {"records": shared, "sessions": [], "channel": ", ".join(motion),
                                          "detail": f"2nd harmonic of the oscillation on {', '.join(motion)}"},
                                "detail": "the motion carries a 2nd harmonic that no catalogue term explains: "
                                          + reason,
                                "signature": {"records": shared, "part": "a nonlinearity of the motion",
                                              "harmonics": {ch: {"order 2": len(common[ch])} for ch in motion}},
                                "proposal": None})
            common = {ch: hs for ch, hs in common.items() if ch not in motion}
    for ch, hs in common.items():
        n_runs = len({t[2] for t in tests if t[3] == ch})
        p = min(h[0] for h in hs)
        ratios = np.array([h[3] for h in hs])
        findings.append(Finding(
            effect="bridge_nonlinearity",
            where={"records": [h[2] for h in hs], "sessions": [], "channel": ch,
                   "detail": f"2nd harmonic (2 omega) in {ch} of {len(hs)} of {n_runs} forced records"},
            explanation=CATALOGUE["bridge_nonlinearity"].explanation,
            parameters={"second_harmonic_ratio": {"value": float(ratios.mean()),
                                                  "stderr": float(ratios.std(ddof=1) / math.sqrt(len(ratios)))
                                                  if len(ratios) > 1 else 0.0, "unit": "1"}},
            statistic=max(h[1] for h in hs), p_value=p, rms_before=float(np.mean([h[4] for h in hs])),
            rms_after=float(np.mean([h[5] for h in hs])), held_out={"records_with_it": float(len(hs))},
            term=f"bridge_nonlinearity:{CHANNEL_KIND[ch]}" if ch in CHANNEL_KIND else ""))
    tested = [{"effect": "bridge_nonlinearity", "record": t[2], "channel": t[3], "F": t[1], "p_value": t[0]}
              for t in tests]
    return findings, tested, rejected, unexplained
