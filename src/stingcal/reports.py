"""Human-readable summaries and reports built from library objects (no physics here)."""

from __future__ import annotations

import math
from typing import Any

from .formats import Campaign

__all__ = ["campaign_summary"]


def campaign_summary(campaign: Campaign) -> dict[str, Any]:
    """What a campaign folder holds, as plain data (JSON-ready, units in the key names)."""
    rig = campaign.rig
    out: dict[str, Any] = {
        "campaign": str(campaign.root),
        "rig": None if rig is None else {
            "rig_id": rig.rig_id, "plane": rig.plane, "model": rig.model.name,
            "mass_slug": rig.model.mass_slug, "x_cg_ft": rig.model.x_cg_ft,
            "unbalance_slugft": rig.model.mass_slug * rig.model.x_cg_ft,
            "sting_gage_instrumented": rig.sting_gage_instrumented},
        "bench": [{"session_id": s.header.session_id, "kind": s.header.kind, "points": len(s.points),
                   "started_at": s.header.started_at.isoformat()} for s in campaign.bench],
        "runs": [],
    }
    for r in campaign.runs:
        h = r.header
        out["runs"].append({
            "run_id": h.run_id, "technique": h.technique, "condition": h.condition,
            "recorded_at": h.recorded_at.isoformat(), "samples": len(r.t_s),
            "duration_s": float(r.t_s[-1] - r.t_s[0]), "channels": sorted(r.channels),
            "mach": h.flow.mach if h.flow else None,
            "alpha_m_deg": math.degrees(h.flow.alpha_m_rad) if h.flow else None})
    return out
