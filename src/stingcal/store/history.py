"""A rig's calibration and tare history from the store: every version's constants and term parameters, its
state and its sources, handed to :func:`stingcal.history.analyse` (the change test and the drift detector).

A mixin of :class:`stingcal.store.repository.Store` over the Core tables (no ORM): it writes nothing.
"""

from __future__ import annotations

from typing import Any, Sequence

from sqlalchemy import Connection, select

from ..errors import RecordNotFound
from . import tables as t
from .catalog import _states
from .tables import version_label
from .versions import version_terms

__all__ = ["HistoryMixin", "TARE_VALUES", "history_report"]

#: a tare version's stored values -> the history's names
TARE_VALUES = {"I_y_slugft2": "I_y", "omega_nf_rad_per_s": "omega_nf", "M_thetadot_f_ftlbs_per_rad": "M_thetadot_f",
               "J_t_slugft2": "J_t"}


def _entry(d: dict[str, Any], dof: Any = None) -> dict[str, Any]:
    return {"value": d.get("value"), "stderr": d.get("stderr") or 0.0, "unit": d.get("unit", ""),
            "dof": d.get("dof", dof)}


def _values(constants: dict[str, Any], terms: list[dict], dof: dict[str, Any] | None = None) -> dict[str, dict]:
    """A version's constants and its terms' parameters as ``{NAME: {"value", "stderr", "unit", "dof"}}``."""
    out = {n: _entry(d, (dof or {}).get(n)) for n, d in constants.items() if isinstance(d, dict)}
    for term in terms:
        for n, d in (term.get("parameters") or {}).items():
            if isinstance(d, dict) and n not in out:
                out[n] = _entry(d, (dof or {}).get(n))
    return out


def rig_versions(c: Connection, rig_id: str) -> list[dict[str, Any]]:
    """Every calibration and tare version of rig ``rig_id`` in the form :func:`stingcal.history.series` reads."""
    rig_pk = c.execute(select(t.rigs.c.id).where(t.rigs.c.rig_id == rig_id)).scalar()
    if rig_pk is None:
        raise RecordNotFound(f"no rig {rig_id!r} in the store: import its campaign first")
    sessions = dict(c.execute(select(t.bench_sessions.c.id, t.bench_sessions.c.session_id)
                              .where(t.bench_sessions.c.rig_pk == rig_pk)).all())
    runs = dict(c.execute(select(t.runs.c.id, t.runs.c.run_id).where(t.runs.c.rig_pk == rig_pk)).all())
    cal_src: dict[int, list[str]] = {}
    for v, s in c.execute(select(t.calibration_sources)):
        if s in sessions:
            cal_src.setdefault(v, []).append(sessions[s])
    tare_src: dict[int, list[str]] = {}
    for v, r in c.execute(select(t.tare_sources)):
        if r in runs:
            tare_src.setdefault(v, []).append(runs[r])
    out: list[dict[str, Any]] = []
    states = _states(c, "CAL")
    for v in c.execute(select(t.calibration_versions).where(t.calibration_versions.c.rig_pk == rig_pk)):
        out.append({"version": version_label("CAL", v.id), "kind": "CAL", "effective_from": v.effective_from,
                    "state": states.get(v.id, "draft"), "sources": cal_src.get(v.id, []),
                    "made_by": (v.provenance or {}).get("kind", "fit"),
                    "values": _values(v.constants, version_terms(v))})
    states = _states(c, "TARE")
    for v in c.execute(select(t.tare_versions).where(t.tare_versions.c.rig_pk == rig_pk)):
        vals = {TARE_VALUES[k]: d for k, d in (v.values or {}).items() if k in TARE_VALUES and isinstance(d, dict)}
        out.append({"version": version_label("TARE", v.id), "kind": "TARE", "effective_from": v.effective_from,
                    "state": states.get(v.id, "draft"), "sources": tare_src.get(v.id, []),
                    "made_by": (v.provenance or {}).get("kind", "fit"),
                    "calibration": version_label("CAL", v.calibration_pk),
                    "values": _values(vals, version_terms(v), (v.covariance or {}).get("dof"))})
    return out


class HistoryMixin:
    """A rig's history (mixed into :class:`~stingcal.store.repository.Store`)."""

    def history_versions(self, rig_id: str) -> list[dict[str, Any]]:
        """Every calibration and tare version of the rig with its values, state and sources."""
        return self._read(lambda c: rig_versions(c, rig_id))


def history_report(store: Any, rig_id: str, names: Sequence[str] | None = None,
                   alpha: float | None = None) -> dict[str, Any]:
    """The rig's history as :func:`stingcal.history.analyse` gives it, with the versions listed and the check
    sessions the store holds (``store.check_results(rig_id)`` when the store has check loads; else none).

    Returns ``{"rig", "constants": {NAME: [point]}, "drift": {NAME: {"flagged_at", ...}}, "units",
    "detector", "versions": [{"version", "kind", "effective_from", "state", "made_by"}], "checks": [...]}``.
    """
    # deferred for start-up time: numpy, scipy (the detector)
    from ..history import DRIFT_ALPHA, analyse

    versions = store.history_versions(rig_id)
    rep = analyse(versions, names, DRIFT_ALPHA if alpha is None else alpha)
    checks_of = getattr(store, "check_results", None)
    checks = list(checks_of(rig_id)) if callable(checks_of) else []
    return {"rig": rig_id, **rep, "checks": [{k: (v.isoformat() if hasattr(v, "isoformat") else v)
                                              for k, v in ch.items()} for ch in checks],
            "versions": [{"version": v["version"], "kind": v["kind"], "effective_from": v["effective_from"].isoformat(),
                          "state": v["state"], "made_by": v["made_by"], "sources": sorted(v["sources"])}
                         for v in sorted(versions, key=lambda v: (v["effective_from"], v["version"]))]}
