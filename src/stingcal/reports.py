"""Human-readable summaries, plots and reports built from library objects (no physics here)."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path
from typing import Any

import numpy as np

from .formats import Campaign

__all__ = ["campaign_summary", "plot_calibration", "plot_tare"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_calibration(calset, folder: str | Path) -> list[Path]:
    """One PNG per regression: data and fit against the primary load, and studentized residuals.

    Outliers (Bonferroni 5 %) are ringed in red; returns the files written.
    """
    plt = _pyplot()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for kind, fits in calset.fits.items():
        for f in fits:
            fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True,
                                           gridspec_kw={"height_ratios": [2, 1]})
            x = f.x_load
            primary = next((t for t in f.terms if t != "const"), "")
            order = np.argsort(x)
            ax1.plot(x, f.fitted + f.resid, "o", ms=4, label="measured")
            ax1.plot(x[order], f.fitted[order], "-", lw=1, label="fit")
            ax1.set_ylabel(f.response)
            model = textwrap.fill(f"{kind}: {f.response} ~ {' + '.join(f.terms)}", 80)
            ax1.set_title(f"{model}\nn = {f.n}, residual sd = {f.resid_std:.3g}, R^2 = {f.r2:.6f}", fontsize=8)
            ax1.legend(fontsize=8)
            stud = f.diagnostics.studentized
            ax2.axhline(0, color="k", lw=0.5)
            ax2.plot(x, stud, "o", ms=4)
            out = np.isin(f.points, f.diagnostics.outliers)
            ax2.plot(x[out], stud[out], "o", ms=10, mfc="none", mec="r", label="outlier")
            ax2.set_xlabel(primary)
            ax2.set_ylabel("studentized residual")
            fig.tight_layout()
            p = folder / f"bench_{kind}_{f.response}.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            paths.append(p)
    return paths


def plot_tare(tare, path: str | Path) -> Path:
    """Per-record I_y against frequency, sting-corrected and rigid, with 2-sigma bars."""
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4))
    for fit, label, mk in [(tare, f"sting-corrected ({tare.sting_source})", "o"), (tare.rigid, "rigid sting", "s")]:
        if fit is None:
            continue
        w = [abs(r.s.imag) for r in fit.records]
        ax.errorbar(w, [r.I_y for r in fit.records], yerr=[2 * r.I_y_se for r in fit.records], fmt=mk,
                    capsize=3, label=f"{label}: I_y = {fit.I_y:.5g} slug-ft^2, p(one I_y) = {fit.p_one_I_y:.2g}")
        ax.axhline(fit.I_y, lw=0.8, ls="--")
    ax.set_xlabel("frequency [rad/s]")
    ax.set_ylabel("I_y from each record [slug-ft^2]")
    ax.set_title(f"vacuum tare: omega_nf = {tare.omega_nf:.4f} +- {tare.omega_nf_se:.2g} rad/s"
                 + (f" (rigid sting: {tare.rigid.omega_nf:.4f})" if tare.rigid else ""), fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
