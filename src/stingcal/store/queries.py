"""Read-only queries of the store through the ORM: a run, the audit log and everything an audit report needs
(the listings and the diff are :mod:`stingcal.store.catalog`'s, on the Core tables).

A mixin of :class:`stingcal.store.repository.Store`: it uses the store's transaction and row helpers
and writes nothing.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from ..errors import RecordNotFound
from .catalog import approvals, version_state
from .checks import check_row_json
from .identity import RunKey, run_label
from .schema import (AuditEntry, BenchSessionRow, CalibrationSource, CalibrationVersion, CheckResultRow, DiagnosisRow,
                     ReductionRow, RunRow, TareSource, TareVersion)
from .tables import version_label
from ..quantities import DERIVATIVE_KEYS
from .versions import version_terms

__all__ = ["StoreQueries", "state_of", "summary_values"]

#: the run quantities an audit and a campaign report compare before and after an amendment
SUMMARY_KEYS = DERIVATIVE_KEYS


def state_of(session: Session, version: CalibrationVersion | TareVersion) -> str:
    """A version's current state: its last state event (``draft`` when it has none)."""
    return version_state(session.connection(), "CAL" if isinstance(version, CalibrationVersion) else "TARE",
                         version.id)


def summary_values(results: dict[str, Any]) -> dict[str, Any]:
    """The derivatives and coefficients of a stored reduction result (``{value, stderr}`` each)."""
    out = {k: results.get(k) for k in SUMMARY_KEYS if k in results}
    if "stderr_scale" in results:  # the factor the stated standard errors carry (a failed consistency test)
        out["stderr_scale"] = results["stderr_scale"]
    return out


class StoreQueries:
    """Read-only operations (mixed into :class:`~stingcal.store.repository.Store`)."""

    def audit_log(self, entity_id: str | None = None) -> list[dict[str, Any]]:
        def work(s: Session) -> list[dict[str, Any]]:
            q = select(AuditEntry).order_by(AuditEntry.id)
            if entity_id:
                q = q.where(AuditEntry.entity_id == entity_id)
            return [{"at": e.at.isoformat(), "actor": e.actor, "action": e.action, "entity": e.entity,
                     "entity_id": e.entity_id, "detail": e.detail} for e in s.execute(q).scalars()]

        return self._tx(work)

    def run_log(self, run_id: str | RunKey, rig_id: str | None = None, test_id: str | None = None
                ) -> list[dict[str, Any]]:
        """The audit log of one run (``rig_id``/``test_id`` as :meth:`audit_data`): the entries that name
        its id and its record (an entry logged before runs were identified per test entry names the
        record's hash, so another rig's or test entry's run of the same id is never mixed in)."""
        def work(s: Session) -> list[dict[str, Any]]:
            run = self._run_row(s, run_id, rig_id, test_id)
            q = (select(AuditEntry).where(AuditEntry.entity == "run", AuditEntry.entity_id == run.run_id)
                 .order_by(AuditEntry.id))
            shared = s.execute(select(RunRow.id).where(RunRow.run_id == run.run_id, RunRow.id != run.id)).first()
            out = []
            for e in s.execute(q).scalars():
                d = e.detail or {}
                h = d.get("record_sha256") or d.get("sha256")
                if h is None:  # an old failure entry, which named no record: it is this run's if no other has the id
                    if shared is not None:
                        continue
                elif h != run.record_hash:
                    continue
                out.append({"at": e.at.isoformat(), "actor": e.actor, "action": e.action, "entity": e.entity,
                            "entity_id": e.entity_id, "detail": d})
            return out

        return self._tx(work)

    def diagnoses(self, rig_id: str | None = None) -> list[dict[str, Any]]:
        """Stored diagnoses: what each found, against which versions."""
        def work(s: Session) -> list[dict[str, Any]]:
            q = select(DiagnosisRow).order_by(DiagnosisRow.id)
            return [self._diagnosis_json(d) for d in s.execute(q).scalars()
                    if rig_id is None or d.rig.rig_id == rig_id]

        return self._tx(work)

    def diagnosis_result(self, label: str) -> dict[str, Any]:
        """One stored diagnosis whole (what a records plan reads): ``{"label", "rig_id", "calibration",
        "tare", "baseline", "result"}``, ``result`` the finder's ``Diagnosis.to_dict()`` as stored."""
        def work(s: Session) -> dict[str, Any]:
            ok = label.upper().startswith("DIAG-") and label[5:].isdigit()
            d = s.get(DiagnosisRow, int(label[5:])) if ok else None
            if d is None:
                known = [f"DIAG-{i:04d}" for i in s.execute(select(DiagnosisRow.id).order_by(DiagnosisRow.id)).scalars()]
                raise RecordNotFound(f"no diagnosis {label!r} in the store (stored: {', '.join(known[-5:]) or 'none'}; "
                                     "store one with 'stingcal diagnose --store')")
            return {"label": d.label, "rig_id": d.rig.rig_id, "calibration": version_label("CAL", d.calibration_pk),
                    "tare": version_label("TARE", d.tare_pk), "baseline": list(d.baseline), "result": d.result}

        return self._tx(work)

    @staticmethod
    def _diagnosis_json(d: DiagnosisRow) -> dict[str, Any]:
        r = d.result
        return {"label": d.label, "sha256": d.content_hash, "created_at": d.created_at.isoformat(),
                "created_by": d.created_by, "calibration": version_label("CAL", d.calibration_pk),
                "tare": version_label("TARE", d.tare_pk), "baseline": d.baseline,
                "findings": [{k: f.get(k) for k in ("effect", "term", "where", "parameters", "statistic", "p_value",
                                                    "rms_before", "rms_after")} for f in r.get("findings", [])],
                "unresolved": [{k: f.get(k) for k in ("effect", "term", "status", "statistic", "p_value")}
                               for f in r.get("unresolved", [])],
                "unexplained": r.get("unexplained", []), "residuals": r.get("residuals", {}),
                "history": r.get("history", {})}

    def _model_section(self, s: Session, run: RunRow, red: ReductionRow) -> dict[str, Any]:
        """The audit's model: every term of the versions used, which diagnosis added it, and this run's
        numbers with the versions those superseded (before) and with these (after)."""
        from ..effects import split_ref  # (the effect catalogue loads when an audit needs it)

        cal, tv = red.calibration, red.tare
        terms = []
        for v in (cal, tv):
            prov = v.provenance or {"kind": "fit"}
            added = {f["term"]: f for f in prov.get("proposals", []) + prov.get("findings", [])}
            for t in version_terms(v):
                f = added.get(t["term"])
                terms.append({"term": t["term"], "effect": split_ref(t["term"])[0], "version": v.label,
                              "parameters": t["parameters"],
                              "found_by": None if f is None else {**prov["diagnosis"], **f}})
        # before: this run's latest reduction with other versions, preferring those these superseded
        earlier = s.execute(select(ReductionRow).where(ReductionRow.run_pk == run.id, ReductionRow.id < red.id)
                            .order_by(ReductionRow.id.desc())).scalars().all()
        others = [e for e in earlier if (e.calibration_pk, e.tare_pk) != (red.calibration_pk, red.tare_pk)]
        first = next((e for e in others if e.tare_pk == tv.supersedes_pk or e.calibration_pk == cal.supersedes_pk),
                     others[-1] if others else None)
        before = None if first is None else {"calibration": first.calibration.label, "tare": first.tare.label,
                                             "values": summary_values(first.results),
                                             "warnings": first.results.get("warnings", [])}
        return {"terms": terms, "before": before,
                "after": {"calibration": cal.label, "tare": tv.label, "values": summary_values(red.results)}}

    def audit_data(self, run_id: str | RunKey, rig_id: str | None = None, test_id: str | None = None
                   ) -> dict[str, Any]:
        """Everything an audit report of a run needs: the run, the versions and their sources, the model
        terms and where they came from, the reduction."""
        def work(s: Session) -> dict[str, Any]:
            run = self._run_row(s, run_id, rig_id, test_id)
            red = s.execute(select(ReductionRow).where(ReductionRow.run_pk == run.id)
                            .order_by(ReductionRow.id.desc()).limit(1)).scalar()
            if red is None:
                how = f"{run.run_id} --rig {run.rig.rig_id}" + (f" --test {run.test_id}" if run.test_id else "")
                raise RecordNotFound(f"run {run_label(run.run_id, run.test_id)} of rig {run.rig.rig_id} has not been "
                                     f"reduced: run 'stingcal reduce {how}' first")
            cal, tv = red.calibration, red.tare
            cal_src = s.execute(select(BenchSessionRow).join(CalibrationSource)
                                .where(CalibrationSource.calibration_pk == cal.id)).scalars().all()
            tare_src = s.execute(select(RunRow).join(TareSource).where(TareSource.tare_pk == tv.id)).scalars().all()
            return {
                "run": {"run_id": run.run_id, "rig_id": run.rig.rig_id, "test_id": run.test_id,
                        "technique": run.technique,
                        "condition": run.condition, "recorded_at": run.recorded_at.isoformat(),
                        "record_sha256": run.record_hash, "source_path": run.source_path, "header": run.header},
                "calibration": {"version": cal.label, "state": state_of(s, cal),
                                "effective_from": cal.effective_from.isoformat(),
                                "created_at": cal.created_at.isoformat(), "created_by": cal.created_by,
                                "sha256": cal.content_hash, "software_version": cal.software_version,
                                "constants": cal.constants, "diagnostics": cal.diagnostics, "fit_model": cal.fit_model,
                                "terms": version_terms(cal), "provenance": cal.provenance or {"kind": "fit"},
                                "approval": approvals(s.connection(), "CAL", cal.id).get(cal.id),
                                "checks": [{k: c[k] for k in ("session", "verdict", "session_started_at", "checked_at",
                                                              "worst_point", "worst_error_pct_fs", "rms_pct_fs")}
                                           for c in map(check_row_json, s.execute(
                                               select(CheckResultRow).where(CheckResultRow.calibration_pk == cal.id)
                                               .order_by(CheckResultRow.id)).scalars())],
                                "sources": [{"session_id": b.session_id, "kind": b.kind, "sha256": b.content_hash,
                                             "source_path": b.source_path} for b in cal_src]},
                "tare": {"version": tv.label, "state": state_of(s, tv), "effective_from": tv.effective_from.isoformat(),
                         "created_at": tv.created_at.isoformat(), "sha256": tv.content_hash,
                         "sting_source": tv.sting_source, "values": tv.values, "diagnostics": tv.diagnostics,
                         "terms": version_terms(tv), "provenance": tv.provenance or {"kind": "fit"},
                         "sources": [{"run_id": r.run_id, "test_id": r.test_id, "sha256": r.record_hash}
                                     for r in tare_src]},
                "reduction": {"created_at": red.created_at.isoformat(), "created_by": red.created_by,
                              "software_version": red.software_version, "sting_source": red.sting_source,
                              "results": red.results, "lookup": red.lookup},
                "model": self._model_section(s, run, red),
                "bench_sessions": [self._bench(b) for b in cal_src],
                "record": self._record(s, run),
                "rig_model": run.rig.model,
            }

        return self._tx(work)
