"""Human-readable summaries, plots and reports built from library objects (no physics here)."""

from __future__ import annotations

import base64
import html
import math
import tempfile
import textwrap
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .formats import Campaign
from .svgplot import svg_campaign, svg_record

__all__ = ["campaign_summary", "plot_calibration", "plot_tare", "audit_html",
           "campaign_html", "plot_diagnosis"]


def _pyplot():
    # deferred for start-up time: matplotlib
    import matplotlib

    matplotlib.use("Agg")
    # deferred for start-up time: matplotlib
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path, dpi: int) -> Path:
    """Lay out, write and close one figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return Path(path)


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
            paths.append(_save(plt, fig, folder / f"bench_{kind}_{f.response}.png", 110))
    return paths


def plot_tare(tare, path: str | Path) -> Path:
    """Per-record I_y against frequency, sting-corrected and rigid, with 2-sigma bars.

    ``tare`` is a :class:`~stingcal.tare.TareFit` or its ``to_dict()`` form (as stored in a tare version).
    """
    d = tare if isinstance(tare, dict) else tare.to_dict()
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4))
    rigid = d.get("rigid_sting")
    for fit, label, mk in [(d, f"sting-corrected ({d.get('sting_source', '')})", "o"), (rigid, "rigid sting", "s")]:
        if not fit:
            continue
        recs = fit["records"]
        w = [r["frequency_rad_per_s"] for r in recs]
        ax.errorbar(w, [r["I_y_slugft2"]["value"] for r in recs], yerr=[2 * r["I_y_slugft2"]["stderr"] for r in recs],
                    fmt=mk, capsize=3, label=f"{label}: I_y = {fit['I_y_slugft2']['value']:.5g} slug-ft^2, "
                                             f"p(one I_y) = {fit['one_I_y']['p_value']:.2g}")
        ax.axhline(fit["I_y_slugft2"]["value"], lw=0.8, ls="--")
    ax.set_xlabel("frequency [rad/s]")
    ax.set_ylabel("I_y from each record [slug-ft^2]")
    om = d["omega_nf_rad_per_s"]
    ax.set_title(f"vacuum tare: omega_nf = {om['value']:.4f} +- {om['stderr']:.2g} rad/s"
                 + (f" (rigid sting: {rigid['omega_nf_rad_per_s']['value']:.4f})" if rigid else ""), fontsize=9)
    ax.legend(fontsize=7)
    return _save(plt, fig, path, 110)


def _coef_keys(rows: list[dict]) -> tuple[str, str, str, str]:
    """(damping key, stiffness key, their axis labels) of the rows' plane."""
    if any("Cnbeta_cos_alpha" in r for r in rows):
        return ("Cnr_minus_Cnbetadot_cos_alpha", "Cnbeta_cos_alpha", "Cnr - Cnbetadot cos(alpha_m) [1/rad]",
                "Cnbeta cos(alpha_m) [1/rad]")
    return "Cmq_plus_Cmalphadot", "Cmalpha", "Cmq + Cmalphadot [1/rad]", "Cmalpha [1/rad]"


def plot_diagnosis(diagnosis, campaign, folder: str | Path) -> list[Path]:
    """Residuals before and after the accepted model: per record, per bench session, and spectra.

    Returns the PNG files written into ``folder``.
    """
    # deferred for start-up time: statsmodels (the session fits), which a campaign summary does not need
    from .regression_terms import DEFAULT_MODELS
    from .session_fits import fit_regression

    plt = _pyplot()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    res = diagnosis.residuals
    if res.get("records"):
        fig, ax = plt.subplots(figsize=(8, 3.5))
        x = np.arange(len(res["records"]))
        ax.bar(x - 0.2, np.sqrt(res["per_record_start"]), 0.4, label="baseline model")
        ax.bar(x + 0.2, np.sqrt(res["per_record_end"]), 0.4, label="with the accepted effects")
        ax.axhline(math.sqrt(2), color="k", lw=0.8, ls="--", label="noise (2 equations a record)")
        ax.set_yscale("log")
        ax.set_xticks(x, res["records"], rotation=45, fontsize=7)
        ax.set_ylabel("whitened residual a record")
        ax.set_title("oscillation records: tare-equation residual, before and after " +
                     ", ".join(res.get("effects", [])), fontsize=9)
        ax.legend(fontsize=7)
        paths.append(_save(plt, fig, folder / "diagnose_records.png", 100))
    sessions = {s.header.session_id: s for s in campaign.bench}
    for f in diagnosis.findings + diagnosis.unresolved:
        if f.where.get("sessions"):
            s = sessions[f.where["sessions"][0]]
            kind, response = s.header.kind, f.where["channel"]
            base = dict(DEFAULT_MODELS[kind])[response]
            if kind == "flexure_stiffness" and f.effect == "load_dependent_stiffness":
                base = ("flexure_V", "const")
            extra = [t for t in f.parameters if t not in base]
            b = fit_regression(kind, s.points, response, tuple(base))
            e = fit_regression(kind, s.points, response, tuple(base) + tuple(extra))
            order_by = "time_s" if f.effect == "zero_drift" and "time_s" in s.points else None
            xs = s.points[order_by].to_numpy() if order_by else b.x_load
            fig, ax = plt.subplots(figsize=(7, 3.5))
            ax.plot(xs, b.resid, "o", ms=4, label="baseline model")
            ax.plot(xs, e.resid, "s", ms=3, label=f"with {f.effect}")
            ax.axhline(0, color="k", lw=0.5)
            ax.set_xlabel(order_by or next(t for t in b.terms if t != "const"))
            ax.set_ylabel(f"residual of {response}")
            ax.set_title(f"{s.header.session_id}: {f.effect} (F = {f.statistic:.3g}, p = {f.p_value:.2g})", fontsize=9)
            ax.legend(fontsize=7)
            paths.append(_save(plt, fig, folder / f"diagnose_{s.header.session_id}_{f.effect}.png", 100))
        elif f.effect == "bridge_nonlinearity" and f.where.get("records"):
            run = next(r for r in campaign.runs if r.header.run_id == f.where["records"][0])
            y = run.channels[f.where["channel"]]
            t = run.t_s
            tc = t - t.mean()
            spec = np.abs(np.fft.rfft((y - y.mean()) * np.hanning(len(y))))
            w0 = 2 * math.pi * np.fft.rfftfreq(len(y), t[1] - t[0])[np.argmax(spec)]
            X0 = np.column_stack([np.cos(w0 * tc), np.sin(w0 * tc), np.ones_like(t), tc])
            X1 = np.column_stack([X0, np.cos(2 * w0 * tc), np.sin(2 * w0 * tc)])
            f_hz = np.fft.rfftfreq(len(y), t[1] - t[0])
            fig, ax = plt.subplots(figsize=(7, 3.5))
            for X, label in ((X0, "residual of the baseline model"), (X1, "with the 2nd harmonic")):
                r_ = y - X @ np.linalg.lstsq(X, y, rcond=None)[0]
                ax.semilogy(f_hz, np.abs(np.fft.rfft(r_ * np.hanning(len(r_)))) + 1e-12, lw=0.8, label=label)
            ax.axvline(2 * w0 / (2 * math.pi), color="r", lw=0.6, ls=":", label="2 x oscillation frequency")
            ax.set_xlim(0, 6 * w0 / (2 * math.pi))
            ax.set_xlabel("frequency [Hz]")
            ax.set_ylabel("residual spectrum [V]")
            ax.set_title(f"{run.header.run_id} {f.where['channel']}: residual spectrum", fontsize=9)
            ax.legend(fontsize=7)
            paths.append(_save(plt, fig, folder / f"diagnose_{run.header.run_id}_spectrum.png", 100))
    return paths


# --------------------------------------------------------------------------- HTML
_CSS = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:0.6em 0}td,th{border:1px solid #bbb;padding:3px 8px;"
        "font-size:13px;text-align:right}th{background:#eee}td.l,th.l{text-align:left}"
        "code{font-size:12px}.warn{color:#a40}img{max-width:100%}h2{border-bottom:1px solid #999}")


def _img(path: Path) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(Path(path).stem)}" src="data:image/png;base64,{data}">'


def _table(header: list[str], rows: list[list[Any]]) -> str:
    th = "".join(f'<th class="l">{html.escape(str(h))}</th>' if i == 0 else f"<th>{html.escape(str(h))}</th>"
                 for i, h in enumerate(header))
    body = "".join("<tr>" + "".join(f'<td class="l">{html.escape(_fmt(c))}</td>' if i == 0 else
                                    f"<td>{html.escape(_fmt(c))}</td>" for i, c in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{body}</table>"


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, dict) and "value" in v:
        return f"{v['value']:.6g} ± {v['stderr']:.2g}"
    return str(v)


def audit_html(data: dict, demod, calset=None, assets: str | Path | None = None, assets_href: str = "assets") -> str:
    """An HTML audit of one run: what was used, from which sessions, with what uncertainty.

    Parameters
    ----------
    data : :meth:`Store.audit_data` output
    demod : the record's demodulation (for the demodulated-signal plot, drawn as inline SVG)
    calset : the calibration refitted from the stored sessions (plots and the reproduction check)
    assets : a folder shared by the audits of a campaign: the calibration's and the tare's plots
        are written there once per version (``assets/CAL-0001/...``) and linked as
        ``assets_href/...``; None (one audit on its own) embeds them, so the file stands alone
    """
    with tempfile.TemporaryDirectory() as tmp:
        return _audit_html(data, demod, calset, Path(tmp), None if assets is None else Path(assets), assets_href)


def _version_plots(label: str, make, tmp: Path, assets: Path | None, href: str) -> list[str]:
    """Image tags for a version's plots: made once into ``assets/label/`` and linked, or embedded."""
    if assets is None:
        return [_img(p) for p in make(tmp / label)]
    folder = assets / label
    done = folder / ".complete"
    if not done.exists():
        make(folder)
        done.write_text("", encoding="utf-8")
    return [f'<img alt="{html.escape(p.stem)}" src="{html.escape(href)}/{html.escape(label)}/{html.escape(p.name)}">'
            for p in sorted(folder.glob("*.png"))]


def _audit_html(data: dict, demod, calset, tmp: Path, assets: Path | None = None, href: str = "assets") -> str:
    run, cal, tare, red = data["run"], data["calibration"], data["tare"], data["reduction"]
    res = red["results"]
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>audit {html.escape(run['run_id'])}</title>"
             f"<style>{_CSS}</style></head><body>",
             f"<h1>Audit of run {html.escape(run['run_id'])}"
             + (f" (test entry {html.escape(run['test_id'])})" if run.get("test_id") else "") + "</h1>",
             _table(["field", "value"], [["rig", run["rig_id"]],
                                         *([["test entry", run["test_id"]]] if run.get("test_id") else []),
                                         ["technique", run["technique"]],
                                         ["condition", run["condition"]], ["recorded at (UTC)", run["recorded_at"]],
                                         ["record file", run["source_path"]], ["record SHA-256", run["record_sha256"]],
                                         ["reduced at", red["created_at"]], ["reduced by", red["created_by"]],
                                         ["software (reduction)", red["software_version"]],
                                         ["software (this report)", __version__]]),
             _warnings_html(res.get("warnings", [])),
             "<h2>Versions used and why</h2><ul>" +
             "".join(f"<li>{html.escape(line)}</li>" for line in red["lookup"]["explanation"]) + "</ul>",
             "<h2>Result</h2>",
             _table(["quantity", "sting-corrected", "uncorrected (rigid sting)", "change from the correction"],
                    [[k, res.get(n), res["uncorrected"].get(u), res["correction"].get(u)] for k, n, u in [
                        ("D = M_q + M_alphadot [ft-lb-s/rad]", "D_ftlbs_per_rad", "D"),
                        ("M_alpha [ft-lb/rad]", "M_alpha_ftlb_per_rad", "M_alpha"),
                        ("Cmq + Cmalphadot [1/rad]", "Cmq_plus_Cmalphadot", "Cmq_plus_Cmalphadot"),
                        ("Cmalpha [1/rad]", "Cmalpha", "Cmalpha")] if n in res]),
             "<h2>Sting correction</h2>",
             _table(["quantity", "value"], [["sting motion from", res["sting"]["source"]],
                                            ["|eps| = |theta_s/theta_f|", res["sting"]["eps_abs"]],
                                            ["Gamma (theta_s phase ahead of theta_f) [deg]", res["sting"]["Gamma_deg"]],
                                            ["W_r = w/theta_f, real [ft/rad]", res["sting"]["W_r_re_ft_per_rad"]],
                                            ["W_r, imaginary [ft/rad]", res["sting"]["W_r_im_ft_per_rad"]],
                                            ["frequency [rad/s]", res["frequency_rad_per_s"]],
                                            ["decay rate [1/s]", res["decay_rate_per_s"]]]),
             "".join(f"<p>note: {html.escape(n)}</p>" for n in res.get("notes", []))]
    parts.append(_model_html(data.get("model"), res))
    s_ = complex(demod.lam, demod.omega_d) if hasattr(demod, "lam") else complex(0.0, demod.omega)
    parts.append(f"<h2>Demodulated signals</h2><p>s = {s_.real:.4g} + i {s_.imag:.5g} 1/s</p>"
                 + svg_record(data["record"], demod))
    parts.append(f"<h2>Calibration {html.escape(cal['version'])} ({html.escape(cal['state'])})</h2>")
    parts.append(_table(["field", "value"], [["effective from", cal["effective_from"]], ["created", cal["created_at"]],
                                             ["created by", cal["created_by"]], ["SHA-256", cal["sha256"]],
                                             ["software", cal["software_version"]],
                                             ["approved", _approval_text(cal.get("approval"))]]))
    if (cal.get("approval") or {}).get("override"):
        parts.append(f'<p class="warn">approved over a failing check-load session: '
                     f'{html.escape(cal["approval"]["override"])}</p>')
    if cal.get("checks"):
        parts.append("<h3>Check-load sessions against it</h3>" + _table(
            ["session", "verdict", "recorded (UTC)", "worst point", "worst error [% FS]", "RMS [% FS]"],
            [[c["session"], c["verdict"], c["session_started_at"], c["worst_point"], f"{c['worst_error_pct_fs']:+.3g}",
              f"{c['rms_pct_fs']:.3g}"] for c in cal["checks"]]))
    parts.append(_table(["constant", "value ± stderr", "95 % interval", "unit"],
                        [[n, e, f"[{e['ci95'][0]:.6g}, {e['ci95'][1]:.6g}]", e["unit"]]
                         for n, e in cal["constants"].items()]))
    parts.append("<h3>Source sessions</h3>" + _table(["session", "kind", "SHA-256", "file"],
                                                     [[s["session_id"], s["kind"], s["sha256"], s["source_path"]]
                                                      for s in cal["sources"]]))
    parts.append("<h3>Fit statistics</h3>" + _table(
        ["kind", "response", "n", "resid sd", "PRESS", "cond", "RESET p", "BP p", "outliers"],
        [[f["kind"], f["response"], f["n"], f["resid_std"], f["press"], f["diagnostics"]["condition_number"],
          f["diagnostics"]["reset_p"], f["diagnostics"]["breusch_pagan_p"],
          ", ".join(map(str, f["diagnostics"]["outliers"]))] for f in cal["diagnostics"]["fits"]]))
    rec = cal["diagnostics"].get("reciprocity")
    if rec:
        parts.append(f"<p>reciprocity check dtheta_s/dF + dz/dM = {rec['value']:.3g} ± {rec['stderr']:.2g} rad/lb "
                     f"(95 % interval [{rec['ci95'][0]:.3g}, {rec['ci95'][1]:.3g}], 0 expected)</p>")
    parts += [f'<p class="warn">warning: {html.escape(w)}</p>' for w in cal["diagnostics"].get("warnings", [])]
    if calset is not None:
        same = all(abs(calset.estimate(n).value - e["value"]) <= 1e-9 * max(abs(e["value"]), 1e-300)
                   for n, e in cal["constants"].items())
        parts.append(f"<p>refit from the stored session points: constants {'reproduced' if same else 'NOT reproduced'}"
                     "</p>")
        parts += _version_plots(cal["version"], lambda folder: plot_calibration(calset, folder), tmp, assets, href)
    parts.append(f"<h2>Tare {html.escape(tare['version'])} ({html.escape(tare['state'])}), "
                 f"sting motion {html.escape(tare['sting_source'])}</h2>")
    tv = tare["values"]
    parts.append(_table(["quantity", "value ± stderr"],
                        [["omega_nf [rad/s]", tv["omega_nf_rad_per_s"]], ["I_y [slug-ft^2]", tv["I_y_slugft2"]],
                         ["M_thetadot_f [ft-lb-s/rad]", tv["M_thetadot_f_ftlbs_per_rad"]],
                         ["J_t sting tip [slug-ft^2]", tv.get("J_t_slugft2")],
                         ["effective from", tare["effective_from"]], ["SHA-256", tare["sha256"]]]))
    one = tare["diagnostics"]["one_I_y"]
    parts.append(f"<p>records {'consistent' if one['consistent'] else '<b>not consistent</b>'} with one I_y: "
                 f"chi2 = {one['chi2']:.3g} on {one['dof']} dof, p = {one['p_value']:.3g}</p>")
    sources = [[s["run_id"] + (f" ({s['test_id']})" if s.get("test_id") else ""), s["sha256"]] for s in tare["sources"]]
    parts.append("<h3>Source runs</h3>" + _table(["run", "SHA-256"], sources))
    tare_plot = {**tv, **tare["diagnostics"], "sting_source": tare["sting_source"]}
    parts += _version_plots(tare["version"], lambda folder: [plot_tare(tare_plot, folder / "tare.png")], tmp, assets,
                            href)
    parts.append("</body></html>")
    return "\n".join(parts)


def _approval_text(approval: dict | None) -> str:
    """When and by whom a version was approved, and why ("not approved" for a draft)."""
    if not approval:
        return "not approved"
    return f"{approval['at']} by {approval['by']}" + (f": {approval['reason']}" if approval.get("reason") else "")


def _warnings_html(warnings: list[str]) -> str:
    if not warnings:
        return "<p>model: no known incompleteness (one-I_y test passed; no unexplained residual known)</p>"
    return ('<div class="warn"><h2>Warnings: the model is known to be incomplete</h2><ul>' +
            "".join(f"<li>{html.escape(w)}</li>" for w in warnings) + "</ul></div>")


def _pars(pars: dict[str, Any]) -> str:
    return "; ".join(f"{n} = {p['value']:.6g} ± {p.get('stderr', 0.0):.2g} {p.get('unit', '')}".strip()
                     for n, p in (pars or {}).items())


def _found_by(f: dict[str, Any]) -> str:
    """Who added a term: a diagnosis's finding (its F test) or its proposal for an unexplained residual."""
    head = f"{f['label']} (sha256 {f['sha256'][:12]}…, {f['created_at']}): "
    rms = (f" residual RMS {f['rms_before']:.3g} → {f['rms_after']:.3g}"
           if f.get("rms_before") is not None and f.get("rms_after") is not None else "")
    if "proposal" in f:
        return head + f"proposed for an unexplained residual ({f['proposal']}), accepted with --accept-proposals;" + rms
    return head + f"F = {f['statistic']:.3g}, p = {f['p_value']:.2g}," + rms


def _model_html(model: dict | None, res: dict) -> str:
    """The audit's model section: every term applied, who found it, this run's numbers before and after."""
    if not model:
        return ""
    rows = []
    for t in model["terms"]:
        f = t.get("found_by")
        found = "" if f is None else _found_by(f)
        pars = _pars(t["parameters"]) or ("(the sting correction itself)" if t["term"] == "sting_motion" else "")
        term = t["term"] + (" (generic term, not a named effect)" if t["term"].startswith("generic:") else "")
        rows.append([term, t["version"], pars, found or "plain fit (default term)"])
    parts = ["<h2>Model</h2><p>Every term the versions include; the reduction applied each "
             f"({', '.join(res.get('terms', [])) or 'none'}).</p>",
             _table(["term", "version", "parameters", "found by"], rows)]
    before, after = model.get("before"), model["after"]
    if before:
        keys = [k for k in after["values"] if after["values"].get(k)]
        parts.append(f"<h3>This run before and after ({before['calibration']} + {before['tare']} → "
                     f"{after['calibration']} + {after['tare']})</h3>")
        body = []
        for k in keys:
            a, b = before["values"].get(k), after["values"][k]
            change = (b["value"] - a["value"]) / b["stderr"] if a and b.get("stderr") else None
            body.append([k, a, b, change])
        parts.append(_table(["quantity", "before", "after", "change [after's stderr]"], body))
        if before.get("warnings"):
            parts.append("<p>before, the run carried: " + html.escape("; ".join(before["warnings"])) + "</p>")
    return "".join(parts)


def campaign_html(rows: list[dict], title: str, failures: list[dict] | None = None) -> str:
    """All runs with their coefficients against alpha_m and Mach, sting-corrected beside uncorrected.

    A warning every run of a version pair carries (``row["version_warnings"]``) is stated once above
    the table; each row lists the warnings of its own.  ``failures``: runs that could not be reduced
    (``{run_id, reason}``), listed first.
    """
    dk, sk, _, _ = _coef_keys(rows)
    amended = any(r.get("unamended") for r in rows)
    head = ["run", "technique", "condition", "Mach", "alpha_m [deg]", "Gamma [deg]", "D [ft-lb-s/rad]"]
    head += ([f"{dk} amended", "first pass", f"{sk} amended", "first pass"] if amended else
             [f"{dk} corrected", "uncorrected", f"{sk} corrected", "uncorrected"])
    head += ["versions", "terms", "warnings of its own"]
    shared: dict[str, dict[str, list[str]]] = {}
    body = []
    for r in rows:
        own_shared = list(r.get("version_warnings", []))
        for w in own_shared:
            shared.setdefault(r.get("versions", ""), {}).setdefault(w, []).append(r["run_id"])
        own = [w for w in r.get("warnings", []) if w not in own_shared]
        un = r.get("unamended") or {}
        pair = ([r.get(dk), un.get(dk), r.get(sk), un.get(sk)] if amended else
                [r.get(dk), r["uncorrected"].get(dk), r.get(sk), r["uncorrected"].get(sk)])
        body.append([r["run_id"], r["technique"], r["condition"], r.get("mach"), r.get("alpha_m_deg"),
                     r["sting"]["Gamma_deg"], r.get("D_ftlbs_per_rad"), *pair, r.get("versions", ""),
                     ", ".join(r.get("terms", [])), "; ".join(own) or ("see above" if own_shared else "none")])
    parts = []
    if failures:
        parts.append(f'<div class="warn"><h2>{len(failures)} run(s) could not be reduced</h2><ul>' +
                     "".join(f"<li>{html.escape(f['run_id'])}: {html.escape(f['reason'])}</li>" for f in failures)
                     + "</ul><p>Each is stored as failed with this reason; the runs below were reduced.</p></div>")
    for versions, warns in shared.items():
        parts.append(f'<div class="warn"><h2>Every run reduced with {html.escape(versions)} carries</h2><ul>' +
                     "".join(f"<li>{html.escape(w)} ({len(ids)} runs)</li>" for w, ids in warns.items()) +
                     "</ul></div>")
    flagged = [r["run_id"] for r in rows if any(w not in r.get("version_warnings", []) for w in r.get("warnings", []))]
    if flagged:
        parts.append(f'<p class="warn">{len(flagged)} run(s) carry warnings of their own (an audit of each is '
                     f'written): {html.escape(", ".join(flagged))}</p>')
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>{''.join(parts)}{_table(head, body)}"
            f"{svg_campaign(rows, *_coef_keys(rows))}"
            "<p>Cmalpha from oscillation against the slope of static Cm: this campaign holds no static "
            "pitching-moment data, so that comparison is not made.</p></body></html>")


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
        "bench": [{"session_id": s.header.session_id, "kind": s.header.kind, "points": s.n_points,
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
