"""Records plans that decide a diagnosis's open hypotheses (issue 23): the power formulas against Monte Carlo of
the tests they stand for, the raw-samples noncentrality against the simulator's closed form, the pairs read from a
diagnosis and what a rerun decided."""

from __future__ import annotations

import math
from dataclasses import replace
from datetime import datetime, timezone

import numpy as np
import pytest
import scipy.stats

from stingcal.formats import RunHeader
from stingcal.model import Body, Flexure, RigDynamics, frequency_response
from stingcal.plan.decide import _Lin, _Side, samples_noncentrality, samples_power
from stingcal.plan.hypotheses import channel_power, decided, nested_power, open_hypotheses
from stingcal.simulator.records import Bridges, Effects, simulate_record


def _proj_rss(X: np.ndarray, y: np.ndarray) -> float:
    e = y - X @ np.linalg.lstsq(X, y, rcond=None)[0]
    return float(e @ e)


def test_nested_power_is_the_f_tests_rejection_rate():
    """lambda = ||P0_perp mu1||^2 / sigma^2 of a regression with one added column: the F test at the level rejects
    at the predicted rate (Monte Carlo, 4000 draws: +-0.02)."""
    rng = np.random.default_rng(3)
    n, level = 30, 0.01
    X0 = np.column_stack([np.ones(n), np.linspace(-1, 1, n)])
    x1 = np.cos(np.linspace(0, 3, n))
    X1 = np.column_stack([X0, x1])
    beta = math.sqrt(10.0 / _proj_rss(X0, x1))  # lambda = 10: a power in the middle, where a wrong convention shows
    lam = _proj_rss(X0, beta * x1)  # sigma = 1
    crit = scipy.stats.f.isf(level, 1, n - 3)
    hits = 0
    for _ in range(4000):
        y = X1 @ np.array([0.3, -0.2, beta]) + rng.normal(size=n)
        r0, r1 = _proj_rss(X0, y), _proj_rss(X1, y)
        hits += (r0 - r1) / (r1 / (n - 3)) > crit
    assert 0.2 < nested_power(lam, 1, n - 3, level) < 0.8
    assert abs(hits / 4000 - nested_power(lam, 1, n - 3, level)) < 0.03


def test_channel_power_is_the_rate_the_rival_falls_behind_by_the_margin():
    """Two non-nested one-column models (the same effect on two channels): the rival's RSS exceeds the true one's by
    4 at the rate Phi((lambda - 4) / (2 sqrt(lambda))) (Monte Carlo)."""
    rng = np.random.default_rng(4)
    n = 40
    t = np.linspace(0, 1, n)
    base = np.ones((n, 1))
    xa, xb = np.sin(6 * t), np.sin(6 * t + 0.6)
    for beta in (0.8, 1.6):
        lam = _proj_rss(np.column_stack([base, xb]), beta * xa)
        hits = 0
        for _ in range(3000):
            y = beta * xa + rng.normal(size=n)
            hits += _proj_rss(np.column_stack([base, xb]), y) - _proj_rss(np.column_stack([base, xa]), y) > 4.0
        assert abs(hits / 3000 - channel_power(lam)) < 0.05, (beta, lam)


def test_a_pair_whose_predictions_coincide_has_the_level_as_power():
    """Identical predictions: lambda 0, the nested power is the test's level and a channel is never decided."""
    rng = np.random.default_rng(0)
    r, J = rng.normal(size=12), rng.normal(size=(12, 3))
    lin = _Lin(r, J, [np.array([2 * k, 2 * k + 1]) for k in range(5)], np.array([10, 11]))
    side = _Side(lin, lin)
    assert side.lam([0, 1, 2]) == 0.0
    assert nested_power(side.lam([0, 1, 2]), 1, 20, 2e-4) == pytest.approx(2e-4)
    assert channel_power(0.0) == 0.0
    # the linearised RSS over the chosen records' rows is the least-squares residual of those rows
    sel = np.r_[0:4, 10:12]
    assert lin.rss([0, 1]) == pytest.approx(_proj_rss(J[sel], -r[sel]))


def test_samples_noncentrality_of_a_beam_lag_is_the_sinusoids_closed_form():
    """A lag tau on the beam channel of a forced record: the samples' difference is a sinusoid of amplitude
    2 A_b sin(omega tau / 2), so lambda = N (2 A_b sin(omega tau / 2))^2 / (2 sigma^2) with
    A_b = Mb_bar / K_b from the rig's frequency response; the power is noncentral chi2's."""
    dyn = RigDynamics(body=Body(I_y=0.3, m=0.6, x_cg=0.3), flexure=Flexure(M_theta_f=-900.0, M_thetadot_f=-0.05))
    br = Bridges(K_b=2.0, K_f=0.01, K_s=1.0)
    omega = 1.1 * math.sqrt(900 / 0.3)
    fs, dur, amp, tau, sigma = 1000.0, 2.0, math.radians(1.0), 2e-6, 2e-3
    hdr = RunHeader(run_id="R-1", rig_id="X", technique="forced", condition="vacuum",
                    recorded_at=datetime(2026, 12, 1, tzinfo=timezone.utc), sample_rate_hz=fs)
    kw = dict(duration_s=dur, omega=omega, amplitude_rad=amp, steady=True, sting_gage=False)
    r0, _ = simulate_record(dyn, br, hdr, **kw)
    r1, _ = simulate_record(dyn, br, hdr, effects=Effects(channel_delay_s={"beam_V": tau}), **kw)
    A_b = amp / abs(frequency_response(dyn, omega).theta_f) / br.K_b
    n = int(round(dur * fs))
    closed = n * (2 * A_b * math.sin(omega * tau / 2)) ** 2 / (2 * sigma**2)
    lam = samples_noncentrality(r0, r1, sigma)
    assert lam == pytest.approx(closed, rel=0.02)
    assert 0.1 < samples_power(lam, 1, 1e-3) < 0.99
    assert samples_power(lam, 1, 1e-3) == pytest.approx(
        scipy.stats.ncx2.sf(scipy.stats.chi2.isf(1e-3, 1), 1, closed), abs=0.02)


def _diag() -> dict:
    return {
        "findings": [{"effect": "channel_delay", "term": "channel_delay:beam_V", "p_value": 1e-9,
                      "where": {"records": ["R-0001"], "sessions": [], "channel": "beam_V",
                                "alternatives": [{"channel": "sting_V", "rss_excess": 1.5}]},
                      "model": ["sting_motion", "channel_delay:beam_V"]}],
        "unresolved": [{"effect": "dry_friction", "term": "dry_friction", "p_value": 1e-5, "status": "unresolved: x",
                        "where": {"records": ["R-0002"], "sessions": []},
                        "model": ["sting_motion", "channel_delay:beam_V", "dry_friction"]},
                       {"effect": "hysteresis", "term": "hysteresis:beam", "where": {"sessions": ["S-1"]},
                        "model": []}],
        "candidates_tested": [
            {"effect": "channel_delay", "channel": "beam_V", "step": 1, "p_value": 1e-9},
            {"effect": "channel_delay", "channel": "sting_V", "step": 1, "p_value": 1e-8},
            {"effect": "unbalance", "channel": None, "step": 1, "p_value": 0.3},
            {"effect": "dry_friction", "channel": None, "step": 2, "p_value": 1e-5},
            {"effect": "unbalance", "channel": None, "step": 2, "p_value": 0.2},
            {"effect": "unbalance", "channel": None, "step": 3, "p_value": 0.004},
            {"effect": "amplitude_damping", "channel": None, "step": 3, "p_value": 0.01, "rejected": "negative"},
            {"effect": "gravity_pendulum", "channel": None, "step": 3, "p_value": 0.2},
            {"effect": "sting_damping", "channel": None, "step": 3, "p_value": 1e-6 * 0.5},
            {"effect": "bridge_nonlinearity", "channel": "beam_V", "p_value": 0.001}]}


def test_open_hypotheses_reads_unresolved_channels_and_near_threshold_candidates():
    hs = {h.kind + ":" + h.term: h for h in open_hypotheses(_diag(), 2e-3, ("sting_motion",))}
    assert set(hs) == {"unresolved:dry_friction", "channel:channel_delay:beam_V", "near_threshold:unbalance"}
    u = hs["unresolved:dry_friction"]
    assert u.h0 == ("sting_motion", "channel_delay:beam_V") and u.h1[-1] == "dry_friction"
    assert u.level == pytest.approx(2e-3 / 2)  # step 2 had two candidates
    ch = hs["channel:channel_delay:beam_V"]
    assert ch.rival == "channel_delay:sting_V" and ch.h0 == ("sting_motion", "channel_delay:sting_V")
    nt = hs["near_threshold:unbalance"]
    # the last step's three unrejected candidates; sting_damping passed its level (not open), the rejected one and
    # the bench entry are no hypotheses; the final model is the unresolved finding's (it keeps its place)
    assert nt.level == pytest.approx(2e-3 / 3)
    assert nt.h0 == ("sting_motion", "channel_delay:beam_V", "dry_friction")


def test_why_not_names_the_gate_a_term_stopped_at():
    from stingcal.plan.hypotheses import why_not

    d = _diag()
    assert why_not("channel_delay:beam_V", d) == "accepted, channel uncertain"
    assert why_not("dry_friction", d) == "unresolved: x"  # the leave-one-out check
    assert why_not("unbalance", d) == "lost its step to sting_damping"  # step 3: sting_damping's p is smaller
    assert why_not("channel_delay:sting_V", d) == "lost its step to channel_delay:beam_V"
    assert why_not("amplitude_damping", d) == "rejected: negative"
    assert why_not("bridge_crosstalk:sting_V", d) == "not tested"
    alone = {"findings": [], "unresolved": [],
             "candidates_tested": [{"effect": "unbalance", "step": 1, "p_value": 0.004},
                                   {"effect": "dry_friction", "step": 1, "p_value": 0.001, "rejected": "M_c = -1"}]}
    assert why_not("unbalance", alone) == "not significant"  # the rejected candidate does not take the step


def test_decided_reads_a_rerun():
    hs = {h.kind: h for h in open_hypotheses(_diag(), 2e-3, ("sting_motion",))}
    d = _diag()
    assert decided(hs["unresolved"], d) == "open"
    assert decided(hs["channel"], d) == "open"  # an alternative is still listed
    assert decided(hs["near_threshold"], d) == "H0"
    d2 = {"findings": [{"term": "dry_friction", "effect": "dry_friction", "where": {}},
                       {"term": "channel_delay:sting_V", "effect": "channel_delay", "where": {}}], "unresolved": []}
    assert decided(hs["unresolved"], d2) == "H1"
    assert decided(hs["channel"], d2) == "H0"  # the rival channel decided


def test_a_tare_records_plan_done_on_the_simulator_scatters_as_predicted():
    """A rigid-sting rig's vacuum records, the tare fitted, one record planned for M_thetadot_f; the plan done 25
    times with fresh noise and refitted: the realised scatter within 3 of its stated relative uncertainty of the
    linear-propagation prediction (the tare fit's covariance with the planned record)."""
    from datetime import timedelta

    from stingcal.constants import Constants
    from stingcal.formats import ModelInfo
    from stingcal.plan.records import plan_records, simulate_records_plan
    from stingcal.tare import tare_from_records

    dyn = RigDynamics(body=Body(I_y=0.3, m=0.6, x_cg=0.3), flexure=Flexure(M_theta_f=-900.0, M_thetadot_f=-0.05))
    br = Bridges(K_b=2.0, K_f=0.01, K_s=1.0)
    w = math.sqrt(900 / 0.3)
    model = ModelInfo(name="m", mass_slug=0.6, x_cg_ft=0.3, ref_area_ft2=0.1, ref_chord_ft=0.3, ref_span_ft=0.3)
    t0 = datetime(2026, 12, 1, 9, tzinfo=timezone.utc)
    rng = np.random.default_rng(5)
    recs = []
    for i, (tech, ratio) in enumerate((("forced", 0.8), ("forced", 0.95), ("forced", 1.1), ("free", None))):
        hdr = RunHeader(run_id=f"R-{i + 1:04d}", rig_id="X", technique=tech, condition="vacuum",
                        recorded_at=t0 + timedelta(minutes=10 * i), sample_rate_hz=500.0)
        recs.append(simulate_record(dyn, br, hdr, duration_s=1.5, omega=(ratio or 0) * w, amplitude_rad=math.radians(1),
                                    steady=True, sting_gage=False, noise_V=2e-3, rng=rng)[0])
    cal = Constants(K_b=br.K_b, K_f=br.K_f, M_theta_f=-900.0, I_y=0.0, M_thetadot_f=0.0)
    models = [model] * len(recs)
    tf = tare_from_records(recs, models, cal, sting="none", terms=())
    c = Constants(K_b=br.K_b, K_f=br.K_f, M_theta_f=-900.0, I_y=tf.I_y, M_thetadot_f=tf.M_thetadot_f)
    plan = plan_records(recs, models, cal, c, {"M_thetadot_f": 1.0}, 0.0, target="M_thetadot_f", unit="ft-lb-s/rad",
                        value=tf.M_thetadot_f, runs=1, sting="none")
    assert plan.stderr_records_after < plan.stderr_records_before
    sim = simulate_records_plan(recs, models, cal, c, {"M_thetadot_f": 1.0}, 0.0, plan.records, repeats=25, seed=1,
                                sting="none")
    ratio = sim["stderr_after_realised"] / plan.stderr_after_predicted
    # (the prediction's noise comes from each record's thousands of samples: its own uncertainty is small)
    bound = 3 * sim["realised_rel_uncertainty"]
    assert abs(ratio - 1) < bound, (ratio, bound)


def test_the_twins_noncentrality_is_what_the_records_show(tmp_path):
    """A concealed unbalance on a flexible gaged rig: the records model with it, at its estimates, reproduces its
    own noise-free twin (misfit a few % of the noncentrality), and the noncentrality the twin gives the existing records is
    the RSS difference the two models' fits to the real records show (within 4 sqrt(lambda), its scatter's 2 sd)."""
    from stingcal.concealed import baseline_for, case_spec
    from stingcal.discrepancy.records_fit import _constants, _record_items, _sting_source, _weighted_fit
    from stingcal.effects import moves
    from stingcal.formats import load_campaign
    from stingcal.plan.decide import _side, candidate_specs
    from stingcal.simulator import simulate_campaign, spec_from_dict

    simulate_campaign(spec_from_dict(case_spec("unbalance", 0.006, 7, n_runs=8, duration_s=1.5)), tmp_path, seed=7)
    camp = load_campaign(tmp_path)
    base = baseline_for("unbalance")
    c = _constants(camp, set(base))
    items, src = _record_items(camp, c), _sting_source(camp, c)
    h0, h1 = ("sting_motion",), ("sting_motion", "unbalance")
    fits = {e: _weighted_fit(items, c, e, src, moves(e)) for e in (h0, h1)}
    cands = candidate_specs(items, c, math.sqrt(-c.M_theta_f / fits[h1][0].params["I_y"]))[:2]
    side = _side(camp, items, c, src, h1, h0, fits, cands, 0)
    existing = list(range(len(items)))
    lam = side.lam(existing)
    assert side.own.rss(existing) < min(2.0, 0.05 * lam)
    observed = fits[h0][0].rss - fits[h1][0].rss
    assert lam > 20  # a size the test can tell
    assert abs(observed - (lam + 1)) < 4 * math.sqrt(lam) + 2, (observed, lam)
    assert side.lam(existing + [len(items)]) >= lam - 1e-6  # a record adds information


def test_a_stored_diagnosis_is_read_back_whole_and_a_wrong_label_or_rig_is_refused(tmp_path):
    from conftest import small_campaign
    from stingcal.errors import InputDataError, RecordNotFound
    from stingcal.plan.campaign import decide_plan
    from stingcal.store.repository import Store

    folder = small_campaign(tmp_path / "camp", keep_wind=False, duration=1.0)
    st = Store(tmp_path / "s.sqlite")
    st.upgrade()
    st.import_campaign(folder)
    rec = st.record_diagnosis("VKF-1B", None, None, ["sting_motion"], _diag())
    back = st.diagnosis_result(rec["label"])
    assert back["result"]["candidates_tested"] == _diag()["candidates_tested"]  # what the listing leaves out
    assert back["result"]["unresolved"][0]["model"] == _diag()["unresolved"][0]["model"]
    assert back["rig_id"] == "VKF-1B" and back["baseline"] == ["sting_motion"] and back["calibration"] is None
    with pytest.raises(RecordNotFound, match=r"no diagnosis 'DIAG-0042'.*DIAG-0001.*diagnose --store"):
        st.diagnosis_result("DIAG-0042")
    with pytest.raises(InputDataError, match="is a diagnosis of rig VKF-1B, not XX"):
        decide_plan(st, "XX", rec["label"])


# --------------------------------------------------------------------------- the finder's step, drawn
def _brute_loo(X, y, recs, cols, decide, stable_always=False):
    """records_scope._leave_one_out by refitting: up to six records held out in turn (spread over them), the base
    and ``decide`` fitted to the rest by least squares, the held-out rows predicted with the columns only they
    read refitted; accepted when ``decide`` predicts them better and its last coefficient agrees over the folds."""
    folds = np.unique(np.linspace(0, len(recs) - 1, min(len(recs), 6)).round().astype(int))
    gain, sizes, ses = {"": 0.0, decide: 0.0}, [], []
    for k in folds:
        out = np.zeros(len(y), bool)
        out[recs[k]] = True
        for t in ("", decide):
            A = X[:, cols[t]]
            b = np.linalg.lstsq(A[~out], y[~out], rcond=None)[0]
            e = y[out] - A[out] @ b
            only = [i for i in range(A.shape[1]) if np.any(A[out, i]) and not np.any(A[~out, i])]
            if only:
                e = e - A[out][:, only] @ np.linalg.lstsq(A[out][:, only], e, rcond=None)[0]
            gain[t] += float(e @ e)
            if t == decide:
                r = y[~out] - A[~out] @ b
                keep = [i for i in range(A.shape[1]) if np.any(A[~out, i])]
                cov = np.linalg.inv(A[~out][:, keep].T @ A[~out][:, keep]) * max(r @ r / (len(r) - len(cols[t])), 1.0)
                sizes.append(b[-1])
                ses.append(math.sqrt(cov[-1, -1]))
    ok = gain[decide] < gain[""]
    if not stable_always and len(sizes) >= 2:
        sz, se = np.array(sizes), np.array(ses)
        w = 1 / se ** 2
        mean = float(np.sum(w * sz) / np.sum(w))
        ok &= bool(np.all(np.abs(sz - mean) < 5 * se + 0.2 * abs(mean)))
    return ok


def _brute_step(X_E, y_E, X_new_by_rec, chosen, cols, level, decide, rival, signs, n_draw, rng, margin=4.0,
                loo_records=None):
    """The finder's step done by refitting, draw by draw, in a linear Gaussian model: the true side (the model of
    ``decide``) has its coefficients drawn from their posterior given the existing rows (the finder's covariance,
    inv(X'X) times the residual variance when above 1), the chosen records simulated on them with unit noise, every
    model refitted by least squares on the existing and new rows; the candidate of smallest p wins (its own
    coefficient's sign checked at 2 standard errors); decided when it is ``decide`` at p < level and (channel) the
    rival's RSS is at least ``margin`` above."""
    Xs = {t: X_E[:, c] for t, c in cols.items()}
    Xt = Xs[decide]
    bt = np.linalg.lstsq(Xt, y_E, rcond=None)[0]
    e = y_E - Xt @ bt
    dof_t = len(y_E) - Xt.shape[1]
    C = np.linalg.inv(Xt.T @ Xt) * max(e @ e / dof_t, 1.0)
    Lc = np.linalg.cholesky(C)
    Xn_all = np.vstack([X_new_by_rec[k] for k in chosen]) if chosen else np.zeros((0, X_E.shape[1]))
    hits = 0
    for _ in range(n_draw):
        beta = bt + Lc @ rng.standard_normal(len(bt))
        y_new = Xn_all[:, cols[decide]] @ beta + rng.standard_normal(len(Xn_all))
        y = np.concatenate([y_E, y_new])
        X = np.vstack([X_E, Xn_all])
        rss, est, se = {}, {}, {}
        for t, c in cols.items():
            A = X[:, c]
            b = np.linalg.lstsq(A, y, rcond=None)[0]
            r = y - A @ b
            rss[t] = float(r @ r)
            cov = np.linalg.inv(A.T @ A) * max(rss[t] / (len(y) - len(c)), 1.0)
            est[t], se[t] = b[-1], math.sqrt(cov[-1, -1])
        best = None
        for t, c in cols.items():
            if t == "":
                continue
            if t in signs and signs[t] * est[t] < -2 * se[t]:
                continue
            p_add, dof = len(c) - len(cols[""]), len(y) - len(c)
            F = ((rss[""] - rss[t]) / p_add) / (rss[t] / dof)
            p = scipy.stats.f.sf(F, p_add, dof)
            if best is None or p < best[0]:
                best = (p, t)
        ok = best is not None and best[1] == decide and best[0] < level
        if ok and rival:
            ok = not ((rival not in signs or signs[rival] * est[rival] >= -2 * se[rival])
                      and rss[rival] - rss[decide] < margin)
        if ok and loo_records is not None:
            recs, j = list(loo_records), len(y_E)
            for k in chosen:
                recs.append(np.arange(j, j + len(X_new_by_rec[k])))
                j += len(X_new_by_rec[k])
            ok = _brute_loo(X, y, recs, cols, decide)
        hits += ok
    return hits / n_draw


def _step_models(X_E, y_E, X_new_by_rec, cols, decide, signs):
    """The same step as :class:`StepModel` s: each model's residual at its fit to the existing rows, over the
    existing rows (as they are) and the candidates' rows (noise-free, simulated on ``decide``'s estimates)."""
    from stingcal.plan.decision import StepModel

    X_all = np.vstack([X_E] + X_new_by_rec)
    bt = np.linalg.lstsq(X_E[:, cols[decide]], y_E, rcond=None)[0]
    y_twin = np.concatenate([y_E] + [Xn[:, cols[decide]] @ bt for Xn in X_new_by_rec])
    models, est = {}, {}
    for t, c in cols.items():
        b = np.linalg.lstsq(X_E[:, c], y_E, rcond=None)[0]
        full = np.zeros(X_E.shape[1])
        full[c] = b
        models[t] = StepModel(t, y_twin - X_all @ full, -np.where(np.isin(np.arange(X_E.shape[1]), c), X_all, 0.0),
                              len(c), [(c[-1], signs[t])] if t in signs else [])
        est[t] = np.array([b[-1]]) if t in signs else np.zeros(0)
    n_E, sizes = len(y_E), [len(x) for x in X_new_by_rec]
    idx, j = [], n_E
    for s in sizes:
        idx.append(np.arange(j, j + s))
        j += s
    return models, est, np.arange(n_E), idx


@pytest.mark.parametrize("case", ["rival", "sign", "channel"])
def test_the_drawn_step_is_the_finder_refitted_draw_by_draw(case):
    """step_power (linearised projections, one set of draws) against refitting every model on every draw in a
    linear Gaussian model with the existing rows held as they are: a look-alike rival that steals the step, a
    term whose sign the check reads, and a channel pair whose rival must fall behind by the margin of 4."""
    from stingcal.plan.decision import step_power

    rng = np.random.default_rng(5)
    n_E = 30
    t = np.linspace(0, 1, n_E)
    base = np.column_stack([np.ones(n_E), t])
    a = np.sin(3 * t)
    b = a + 0.15 * np.cos(7 * t)  # the look-alike: nearly the same column on the existing rows
    X_E = np.column_stack([base, a, b])
    y_E = X_E[:, :3] @ np.array([0.2, -0.5, 0.9]) + rng.standard_normal(n_E)
    # two candidate records: 4 rows each, where a and b part
    X_new = [np.column_stack([np.ones(4), np.full(4, 0.5), np.full(4, 1.0), np.full(4, -0.6)]),
             np.column_stack([np.ones(4), np.full(4, 0.2), np.full(4, 0.3), np.full(4, 0.3)])]
    cols = {"": [0, 1], "a": [0, 1, 2], "b": [0, 1, 3]}
    signs = {"sign": {"a": 1, "b": -1}}.get(case, {})
    rival = "b" if case == "channel" else ""
    models, est, fixed, idx = _step_models(X_E, y_E, X_new, cols, "a", signs)
    n = 4000
    zx = np.random.default_rng(1).standard_normal((3, n))
    ze = [np.random.default_rng(2 + k).standard_normal((4, n)) for k in range(2)]
    level = 0.01
    for chosen in ([], [0], [0, 0], [0, 1]):
        got = step_power(models[""], [models["a"], models["b"]], models["a"], fixed, idx, chosen, 0, level, "a",
                         rival, z_x=zx, z_e=ze, estimates=est)
        want = _brute_step(X_E, y_E, X_new + [X_new[0]], [0, 2] if chosen == [0, 0] else chosen, cols, level, "a",
                           rival, signs, 800, np.random.default_rng(3))
        se = math.sqrt(max(want * (1 - want), 0.01) * (1 / 800 + 1 / n))
        assert abs(got - want) < 4 * se + 0.01, (case, chosen, got, want)


def test_a_look_alike_rival_caps_the_drawn_power_below_the_f_tests():
    """Where the same term on another channel fits the existing records nearly as well, the F test against the
    base alone promises more than the finder delivers (it takes the rival half the time); the drawn step says
    so, and a record where the two part restores the power."""
    from stingcal.plan.decision import step_power

    rng = np.random.default_rng(11)
    n_E = 40
    t = np.linspace(0, 1, n_E)
    a = np.sin(4 * np.pi * t)
    noise = rng.standard_normal(n_E)
    y_E = 1.5 * a + noise  # the truth: a (noncentrality 45 over these rows)
    # the rival: indistinguishable on these rows, and a shade closer to their noise (it wins the step there)
    X_E = np.column_stack([np.ones(n_E), a, a + 0.02 * noise])
    X_new = [np.column_stack([np.ones(6), np.full(6, 1.0), np.full(6, -1.0)])]
    cols = {"": [0], "a": [0, 1], "b": [0, 2]}
    models, est, fixed, idx = _step_models(X_E, y_E, X_new, cols, "a", {})
    zx = np.random.default_rng(1).standard_normal((2, 2000))
    ze = [np.random.default_rng(2).standard_normal((6, 2000))]
    alone = step_power(models[""], [models["a"]], models["a"], fixed, idx, [], 0, 0.01, "a", z_x=zx, z_e=ze)
    both = step_power(models[""], [models["a"], models["b"]], models["a"], fixed, idx, [], 0, 0.01, "a", z_x=zx,
                      z_e=ze)
    after = step_power(models[""], [models["a"], models["b"]], models["a"], fixed, idx, [0], 0, 0.01, "a", z_x=zx,
                       z_e=ze)
    # no new record: the existing records' own decision, significant, and the F test's power at it high ...
    assert alone == 1.0
    lam = _proj_rss(X_E[:, :1], y_E) - _proj_rss(X_E[:, :2], y_E) - 1.0
    assert nested_power(lam, 1, n_E - 2, 0.01) > 0.8
    # ... but the rival wins the step
    assert both == 0.0
    # a record where a and b part (2 per row over 6 rows of unit noise): a wins
    assert after > 0.8


def test_the_drawn_leave_one_out_is_the_finder_refitted_draw_by_draw():
    """step_power with the existing records' rows given draws the finder's leave-one-out check of the winner
    (held-out RSS with and without the term, its sizes' agreement over the folds, a damper's own damping
    refitted for its held-out record), against refitting it draw by draw in a linear Gaussian model. The
    existing records carry the term through one record alone (the others lean the other way): the step is
    significant, the held-out records are not better predicted with it, and a planned record settles it."""
    from stingcal.plan.decision import step_power

    rng = np.random.default_rng(9)
    n_E = 30
    t = np.linspace(0, 1, n_E)
    damper = np.zeros(n_E)
    damper[6:9] = 1.0  # a column only record 2 reads (a damper run's damping)
    a = 0.6 * np.sin(5 * t)
    a[12:15] = [1.5, 2.0, 1.5]  # record 4 shows the term large
    X_E = np.column_stack([np.ones(n_E), t, damper, a])
    lean = np.full(n_E, -0.3)
    lean[12:15] = 2.0
    y_E = X_E[:, :3] @ np.array([0.2, -0.5, 0.3]) + lean * a + rng.standard_normal(n_E)
    X_new = [np.column_stack([np.ones(3), np.full(3, 0.5), np.zeros(3), np.full(3, 1.2)])]
    cols = {"": [0, 1, 2], "a": [0, 1, 2, 3]}
    models, est, fixed, idx = _step_models(X_E, y_E, X_new, cols, "a", {})
    b = np.linalg.lstsq(X_E, y_E, rcond=None)[0]
    models["a"].own, models["a"].own_values = [3], np.array([b[3]])
    held = [np.arange(3 * k, 3 * k + 3) for k in range(10)]
    n = 1500
    zx = np.random.default_rng(1).standard_normal((4, n))
    ze = [np.random.default_rng(2).standard_normal((3, n))]
    level = 0.01
    seen = {}
    for chosen in ([], [0], [0, 0]):
        without = step_power(models[""], [models["a"]], models["a"], fixed, idx, chosen, 0, level, "a", z_x=zx,
                             z_e=ze)
        got = step_power(models[""], [models["a"]], models["a"], fixed, idx, chosen, 0, level, "a", z_x=zx, z_e=ze,
                         held=held)
        want = _brute_step(X_E, y_E, X_new + [X_new[0]], [0, 1] if chosen == [0, 0] else chosen, cols, level, "a",
                           "", {}, 300, np.random.default_rng(3), loo_records=held)
        se = math.sqrt(max(want * (1 - want), 0.01) * (1 / 300 + 1 / n))
        assert abs(got - want) < 4 * se + 0.01, (chosen, got, want, without)
        assert got <= without  # the check can only take decisions away
        seen[len(chosen)] = (without, got)
    assert seen[0] == (1.0, 0.0)  # significant on the existing records, not confirmed by their held-out ones
    assert seen[1][1] > 0.9  # the planned record, simulated on the term, confirms it


def test_the_drawn_steps_candidate_rows_are_the_models_difference_whatever_the_twin(tmp_path):
    """The drawn step reads a candidate record through each model's residual minus the true side's
    (``decide._consistent_twins``), which holds only if a residual is the model minus the data, linear in the
    data.  Then the base's corrected rows cannot depend on which record of the candidate is used: a noise-free
    twin, or one with the noise of a real record, give the same rows; and the true side's rows are zero.  Without
    the correction the two twins' rows differ by the noise (a few units of it)."""
    from stingcal.concealed import baseline_for, case_spec
    from stingcal.discrepancy.records_fit import _constants, _record_items, _sting_source, _weighted_fit
    from stingcal.effects import moves
    from stingcal.formats import load_campaign
    from stingcal.plan.decide import _consistent_twins, _lin_at, _truth, candidate_specs, simulate_specs
    from stingcal.plan.decision import StepModel
    from stingcal.simulator import simulate_campaign, spec_from_dict

    simulate_campaign(spec_from_dict(case_spec("unbalance", 0.006, 7, n_runs=8, duration_s=1.5)), tmp_path, seed=7)
    camp = load_campaign(tmp_path)
    c = _constants(camp, set(baseline_for("unbalance")))
    items, src = _record_items(camp, c), _sting_source(camp, c)
    h0, h1 = ("sting_motion",), ("sting_motion", "unbalance")
    fits = {e: _weighted_fit(items, c, e, src, moves(e)) for e in (h0, h1)}
    cands = candidate_specs(items, c, math.sqrt(-c.M_theta_f / fits[h1][0].params["I_y"]))[:2]
    truth = _truth(c, h1, fits[h1][0].params)
    model = camp.model_for(items[0].record)
    rows_of_new = None
    corrected, raw = [], []
    for rng in (None, np.random.default_rng(3)):
        runs = simulate_specs(truth, cands, model, camp.rig.rig_id, camp.rig.sting_gage_instrumented, rng)
        twins = _record_items(replace(camp, runs=runs), c, like=items[: len(cands)])
        twins = [replace(t, cov=items[0].cov, sting_pole=None) for t in twins]  # one whitening for both twins
        every = list(items) + twins
        W = list(fits[h0][1]) + [fits[h0][1][0]] * len(twins)
        models = {}
        for t, eff in (("", h0), ("unbalance", h1)):
            lin = _lin_at(every, c, eff, src, W, False, fits[eff][0].params)
            models[t] = StepModel(t, lin.r, lin.J, fits[eff][0].k)
        rows_of_new = np.concatenate(lin.idx[len(items):]).astype(int)
        raw.append(models[""].r[rows_of_new].copy())
        before = models[""].r.copy()
        _consistent_twins(models, "unbalance", rows_of_new)
        kept = np.setdiff1d(np.arange(len(before)), rows_of_new)
        assert np.array_equal(models[""].r[kept], before[kept])  # the existing records' and prior rows as they were
        assert np.allclose(models["unbalance"].r[rows_of_new], 0.0)
        corrected.append(models[""].r[rows_of_new])
    assert np.max(np.abs(raw[0] - raw[1])) > 0.5  # the noise moves the uncorrected rows ...
    assert np.allclose(corrected[0], corrected[1], atol=0.05 * np.max(np.abs(raw[0] - raw[1])))  # ... not these
