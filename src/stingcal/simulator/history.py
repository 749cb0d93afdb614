"""A rig's history over months: calibration campaigns, check sessions and test entries, with constants
that drift, step or stay, written as campaign folders in time order with the truth beside them.

A history spec (TOML or JSON; ``sample_loads/history_year.toml`` is a complete, commented example)
holds a campaign spec's ``seed``, ``rig`` and ``truth`` (the constants at the history's ``start``),
plus:

- ``rig.policy``: the rig's calibration policy, written into every ``rig.json`` (formats sheet,
  "Rig policy");
- ``[[changes]]``: how a true constant changes, named by its truth key (``K_b_ftlb_per_V``,
  ``K_f_rad_per_V``, ``K_s_ftlb_per_V``, ``zero_b_V``, ``zero_f_V``, ``zero_s_V``, ``I_y_slugft2``,
  ``M_theta_f_ftlb_per_rad``, ``M_thetadot_f_ftlbs_per_rad``, ``dM_theta_f_dN_ftlb_per_rad_per_lb``,
  ``dM_theta_f_dA_ftlb_per_rad_per_lb``).  Each change has exactly one of

  * ``drift_per_day`` [1/day]: linear in time, ``c(t) = c0 (1 + r (t - start))``, ``t`` in days;
  * ``per_kelvin`` [1/K] (with ``reference_temperature_C``, default 20): with the temperature of the
    campaign the measurement belongs to, ``c = c0 (1 + k (T - T_ref))``;
  * ``step_at`` (ISO time) and ``step_to`` (the new value, in the key's unit) or ``step_by``
    (relative): from that time on (a flexure replaced, a bridge re-bonded).

  Changes of one constant compose: steps replace the base value in time order, then the drift and
  the temperature factors multiply it.
- ``[templates]``: what each kind of campaign holds, times as offsets from the campaign's ``start``:
  ``[[templates.calibration.bench]]`` (bench plans as in a campaign spec, ``offset_h`` [h] instead of
  ``session_id``/``started_at``), ``[[templates.calibration.runs]]`` (the tare's vacuum and damper runs,
  ``offset_h`` instead of ``run_id``/``recorded_at``), ``[[templates.test.runs]]`` (a test entry's
  wind runs), ``[templates.check.NAME]`` (a check-load session plan, ``purpose = "check"``).
- ``[[campaigns]]``: in time order, each ``name`` (its folder), ``kind`` (``calibration`` or ``test``),
  ``start`` (ISO time), optional ``temperature_C`` (default 20), ``test_id`` (a test entry: required),
  ``checks`` (names of check templates taken at the campaign's start) and ``runs`` (a test entry: how
  many of the template's wind runs it takes, default all).

Identifiers follow the formats sheet ("Identifiers across campaigns"): bench sessions are numbered per
rig through the whole history (``B-nnnn`` calibration sessions, ``C-nnnn`` check sessions), the
calibration campaigns' tare runs too (``V-nnnn``: they belong to no test entry), and each test entry's
runs start again at ``R-0001`` under its ``test_id``.

Every effect acts on every measurement it touches: a bench session is simulated with the truth at its
start, a record with the truth at its ``recorded_at`` (:func:`~stingcal.simulator.campaign.simulate_campaign`
with ``spec_at``): a drifting ``K_b`` drifts in every beam session and in every record's beam bridge.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any, Callable

from ..errors import InputDataError, Problem
from ..formats import RigPolicy
from ..model import Flexure
from .campaign import CampaignSpec, _req, _t, read_parameter_file, run_truth, simulate_campaign, spec_from_dict
from .records import Bridges

__all__ = ["HistorySpec", "Change", "load_history_spec", "history_from_dict", "simulate_history", "is_history_spec",
           "simulate_file", "history_folders", "HISTORY_TRUTH_FORMAT", "CHANGEABLE"]

HISTORY_TRUTH_FORMAT = "stingcal-history-truth/1"

#: truth keys a change may name: where each lives (bridges, flexure or the body)
CHANGEABLE = {"K_b_ftlb_per_V": ("bridges", "K_b"), "K_f_rad_per_V": ("bridges", "K_f"),
              "K_s_ftlb_per_V": ("bridges", "K_s"), "zero_b_V": ("bridges", "zero_b"),
              "zero_f_V": ("bridges", "zero_f"), "zero_s_V": ("bridges", "zero_s"),
              "M_theta_f_ftlb_per_rad": ("flexure", "M_theta_f"),
              "M_thetadot_f_ftlbs_per_rad": ("flexure", "M_thetadot_f"),
              "dM_theta_f_dN_ftlb_per_rad_per_lb": ("flexure", "dM_theta_f_dN"),
              "dM_theta_f_dA_ftlb_per_rad_per_lb": ("flexure", "dM_theta_f_dA"),
              "I_y_slugft2": ("body", "I_y")}


@dataclass(frozen=True)
class Change:
    """How one true constant changes over the history (see the module's docstring).

    ``kind``: ``drift`` (``rate`` [1/day]), ``temperature`` (``rate`` [1/K] about ``reference_C`` [degC]) or
    ``step`` (at ``at`` to ``to`` [the key's unit], or by the relative ``rate`` when ``to`` is None).
    """

    constant: str
    kind: str
    rate: float = 0.0
    at: datetime | None = None
    to: float | None = None
    reference_C: float = 20.0
    note: str = ""


@dataclass
class HistorySpec:
    """A parsed history spec: the base campaign spec (truth at ``start``), the changes, the campaigns."""

    base: CampaignSpec
    start: datetime
    policy: RigPolicy | None
    changes: list[Change]
    campaigns: list[dict[str, Any]]
    templates: dict[str, Any]
    raw: dict[str, Any]

    def value_at(self, key: str, when: datetime, temperature_C: float = 20.0) -> float:
        """The true value of constant ``key`` (a truth key of :data:`CHANGEABLE`) at ``when`` [its unit]."""
        where, attr = CHANGEABLE[key]
        v = {"bridges": self.base.bridges, "flexure": self.base.flexure}.get(where)
        value = float(getattr(v, attr)) if v is not None else float(self.base.I_y)
        mine = [c for c in self.changes if c.constant == key]
        for c in sorted((c for c in mine if c.kind == "step"), key=lambda c: c.at):
            if when >= c.at:
                value = c.to if c.to is not None else value * (1.0 + c.rate)
        factor = 1.0
        for c in mine:
            if c.kind == "drift":
                factor += c.rate * (when - self.start).total_seconds() / 86400.0
            elif c.kind == "temperature":
                factor += c.rate * (temperature_C - c.reference_C)
        return value * factor

    def truth_at(self, when: datetime, temperature_C: float = 20.0) -> CampaignSpec:
        """The base spec with every changing constant at ``when`` (and the campaign's temperature)."""
        vals = {k: self.value_at(k, when, temperature_C) for k in CHANGEABLE}
        b = Bridges(K_b=vals["K_b_ftlb_per_V"], K_f=vals["K_f_rad_per_V"], K_s=vals["K_s_ftlb_per_V"],
                    zero_b=vals["zero_b_V"], zero_f=vals["zero_f_V"], zero_s=vals["zero_s_V"])
        f = Flexure(M_theta_f=vals["M_theta_f_ftlb_per_rad"], M_thetadot_f=vals["M_thetadot_f_ftlbs_per_rad"],
                    dM_theta_f_dN=vals["dM_theta_f_dN_ftlb_per_rad_per_lb"],
                    dM_theta_f_dA=vals["dM_theta_f_dA_ftlb_per_rad_per_lb"])
        return replace(self.base, bridges=b, flexure=f, I_y=vals["I_y_slugft2"])

    def constants_at(self, when: datetime, temperature_C: float = 20.0) -> dict[str, float]:
        """Every changeable constant's true value at ``when``, keyed by its truth key."""
        return {k: self.value_at(k, when, temperature_C) for k in CHANGEABLE}


def is_history_spec(raw: dict[str, Any]) -> bool:
    """Whether a parameter file's dictionary is a history spec (it has ``campaigns``) rather than a campaign's."""
    return "campaigns" in raw


def load_history_spec(path: str | Path) -> HistorySpec:
    """Read a history spec (``.toml`` or ``.json``)."""
    return history_from_dict(read_parameter_file(path), str(path))


def _change(c: dict[str, Any], i: int, file: str) -> Change:
    where = f"changes[{i}]."
    key = _req(c, "constant", where, file)
    if key not in CHANGEABLE:
        raise InputDataError(Problem(file, f"field {where}constant", f"{key!r} cannot change: use one of "
                                     + ", ".join(CHANGEABLE)))
    kinds = [k for k in ("drift_per_day", "per_kelvin", "step_at") if k in c]
    if len(kinds) != 1:
        raise InputDataError(Problem(file, where.rstrip("."), "give exactly one of drift_per_day, per_kelvin, "
                                     f"step_at; found {kinds or 'none'}"))
    note = str(c.get("note", ""))
    if kinds[0] == "drift_per_day":
        return Change(key, "drift", rate=float(c["drift_per_day"]), note=note)
    if kinds[0] == "per_kelvin":
        return Change(key, "temperature", rate=float(c["per_kelvin"]),
                      reference_C=float(c.get("reference_temperature_C", 20.0)), note=note)
    if ("step_to" in c) == ("step_by" in c):
        raise InputDataError(Problem(file, f"field {where}step_at", "a step needs exactly one of step_to (the new "
                                     "value) or step_by (relative)"))
    return Change(key, "step", rate=float(c.get("step_by", 0.0)), at=_t(c["step_at"]),
                  to=float(c["step_to"]) if "step_to" in c else None, note=note)


def history_from_dict(raw: dict[str, Any], file: str = "<history>") -> HistorySpec:
    """Build a :class:`HistorySpec` from its dictionary form (see the module's docstring)."""
    base_raw = {k: v for k, v in raw.items() if k not in ("campaigns", "changes", "templates", "start")}
    base = spec_from_dict({**base_raw, "bench": [], "runs": []}, file)
    p = (raw.get("rig") or {}).get("policy")
    policy = None if p is None else RigPolicy(
        recalibrate_after_days=p.get("recalibrate_after_days"), recalibrate_after_runs=p.get("recalibrate_after_runs"),
        check_tolerance_pct_fs=float(p.get("check_tolerance_pct_fs", 0.25)),
        full_scale=dict(p.get("full_scale", {})))
    campaigns = list(_req(raw, "campaigns", "", file))
    if not campaigns:
        raise InputDataError(Problem(file, "field campaigns", "a history needs at least one campaign"))
    templates = raw.get("templates", {})
    last = None
    for i, c in enumerate(campaigns):
        where = f"campaigns[{i}]."
        for key in ("name", "kind", "start"):
            _req(c, key, where, file)
        if c["kind"] not in ("calibration", "test"):
            raise InputDataError(Problem(file, f"field {where}kind", f"{c['kind']!r}: expected calibration or test"))
        if c["kind"] == "test" and not c.get("test_id"):
            raise InputDataError(Problem(file, f"field {where}test_id", "a test entry needs its test_id"))
        for name in c.get("checks", []):
            if name not in templates.get("check", {}):
                raise InputDataError(Problem(file, f"field {where}checks", f"no check template {name!r} in "
                                             "[templates.check]"))
        if last is not None and _t(c["start"]) < last:
            raise InputDataError(Problem(file, f"field {where}start", "campaigns must be listed in time order"))
        last = _t(c["start"])
    start = _t(raw.get("start", campaigns[0]["start"]))
    changes = [_change(c, i, file) for i, c in enumerate(raw.get("changes", []))]
    return HistorySpec(base=base, start=start, policy=policy, changes=changes, campaigns=campaigns,
                       templates=templates, raw=raw)


def _campaign_dict(h: HistorySpec, c: dict[str, Any], counters: dict[str, int]) -> dict[str, Any]:
    """One campaign's spec dictionary: its sessions and runs with ids and times."""
    t0 = _t(c["start"])

    def at(offset_h: float) -> str:
        return (t0 + timedelta(hours=float(offset_h))).isoformat()

    def next_id(prefix: str) -> str:
        counters[prefix] = counters.get(prefix, 0) + 1
        return f"{prefix}-{counters[prefix]:04d}"

    bench, runs = [], []
    for name in c.get("checks", []):
        plan = dict(h.templates["check"][name])
        bench.append({**{k: v for k, v in plan.items() if k != "offset_h"}, "purpose": "check",
                      "session_id": next_id("C"), "started_at": at(plan.get("offset_h", 0.0))})
    tpl = h.templates.get(c["kind"], {})
    if c["kind"] == "calibration":
        for plan in tpl.get("bench", []):
            bench.append({**{k: v for k, v in plan.items() if k != "offset_h"}, "session_id": next_id("B"),
                          "started_at": at(plan.get("offset_h", 0.0))})
    template_runs = tpl.get("runs", [])
    n = int(c.get("runs", len(template_runs)))
    for j, run in enumerate(template_runs[:n], start=1):  # a test entry's runs start again at R-0001
        rid = next_id("V") if c["kind"] == "calibration" else f"R-{j:04d}"
        runs.append({**{k: v for k, v in run.items() if k != "offset_h"}, "run_id": rid,
                     "recorded_at": at(run.get("offset_h", 0.0))})
    return {**{k: v for k, v in h.raw.items() if k not in ("campaigns", "changes", "templates", "start")},
            "seed": int(h.raw.get("seed", 0)), "bench": bench, "runs": runs}


def simulate_history(spec: HistorySpec, out: str | Path, seed: int | None = None,
                     progress: Callable[[str], None] | None = None) -> Path:
    """Write the history: one campaign folder per campaign under ``out`` (named as the spec names them,
    so that sorted names are time order), and ``out/truth.json``.

    Campaign ``i`` is simulated with the seed ``seed + i`` (default: the spec's); the same spec and seed
    give the same files.  ``truth.json`` (format ``stingcal-history-truth/1``) holds the changes, and
    for every campaign its sessions and runs, each with the true constants at its time, and each run's
    true derivatives (as :func:`~stingcal.simulator.campaign.run_truth` keys them).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base_seed = int(spec.raw.get("seed", 0)) if seed is None else int(seed)
    counters: dict[str, int] = {}
    truth: dict[str, Any] = {"format": HISTORY_TRUTH_FORMAT, "rig_id": spec.base.rig.rig_id,
                             "start": spec.start.isoformat(),
                             "changes": [{"constant": c.constant, "kind": c.kind, "rate": c.rate,
                                          "at": c.at.isoformat() if c.at else None, "to": c.to,
                                          "reference_temperature_C": c.reference_C, "note": c.note}
                                         for c in spec.changes],
                             "campaigns": []}
    for i, c in enumerate(spec.campaigns):
        temp = float(c.get("temperature_C", 20.0))
        camp = spec_from_dict(_campaign_dict(spec, c, counters), f"campaigns[{i}]")
        camp = replace(camp, rig=replace(camp.rig, test_id=c.get("test_id", "") if c["kind"] == "test" else "",
                                         policy=spec.policy),
                       # an effect that follows the clock counts from the history's start, not each campaign's
                       effects=replace(camp.effects, clock_epoch=camp.effects.clock_epoch or spec.start))

        def spec_at(when: datetime, camp: CampaignSpec = camp, temp: float = temp) -> CampaignSpec:
            now = spec.truth_at(when, temp)
            return replace(camp, bridges=now.bridges, flexure=now.flexure, I_y=now.I_y)

        folder = simulate_campaign(camp, out / c["name"], seed=base_seed + i, spec_at=spec_at,
                                   progress=(lambda label, n=c["name"]: progress(f"{n}/{label}")) if progress else None)
        runs = []
        for run in camp.runs:
            when = _t(run["recorded_at"])
            derivs = run_truth(replace(spec_at(when), runs=[run]))
            runs.append({"run_id": run["run_id"], "test_id": camp.rig.test_id, "condition": run["condition"],
                         "recorded_at": when.isoformat(), "constants": spec.constants_at(when, temp),
                         "derivatives": derivs[run["run_id"]]})
        sessions = [{"session_id": p.session_id, "kind": p.kind, "purpose": p.purpose,
                     "started_at": p.started_at.isoformat(), "constants": spec.constants_at(p.started_at, temp)}
                    for p in camp.bench]
        truth["campaigns"].append({"name": c["name"], "folder": folder.name, "kind": c["kind"],
                                   "test_id": camp.rig.test_id, "start": _t(c["start"]).isoformat(),
                                   "temperature_C": temp, "sessions": sessions, "runs": runs})
    (out / "truth.json").write_text(json.dumps(truth, indent=1) + "\n", encoding="utf-8")
    return out


def history_folders(root: str | Path) -> list[Path]:
    """The campaign folders of a history written by :func:`simulate_history`, in time order (their names
    sort so: each starts with its date); a folder with no ``rig.json`` is not a campaign."""
    return sorted(p for p in Path(root).iterdir() if p.is_dir() and (p / "rig.json").is_file())


def simulate_file(path: str | Path, out: str | Path, seed: int | None = None,
                  progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Simulate what a parameter file describes: a campaign (:func:`~.campaign.simulate_campaign`) or a
    history (a file with ``campaigns``: :func:`simulate_history`).

    Returns ``{"kind": "campaign" | "history", "folders": [written campaign folders], "sessions": n,
    "runs": n}``.
    """
    raw = read_parameter_file(path)
    if not is_history_spec(raw):
        spec = spec_from_dict(raw, str(path))
        simulate_campaign(spec, out, seed=seed, progress=progress)
        return {"kind": "campaign", "folders": [str(out)], "sessions": len(spec.bench), "runs": len(spec.runs)}
    simulate_history(history_from_dict(raw, str(path)), out, seed=seed, progress=progress)
    truth = json.loads((Path(out) / "truth.json").read_text(encoding="utf-8"))
    return {"kind": "history", "folders": [str(Path(out) / c["folder"]) for c in truth["campaigns"]],
            "sessions": sum(len(c["sessions"]) for c in truth["campaigns"]),
            "runs": sum(len(c["runs"]) for c in truth["campaigns"])}
