"""Bench-bridge terms: nonlinearity, hysteresis, zero drift and crosstalk of the strain-gage bridges.

On the bench each adds named terms to a session kind's regression (statsmodels OLS,
:mod:`stingcal.calibration`): the bridge response's quadratic in its load, an offset on unloading
points, a trend with read time, the beam bridge's response to normal load.  The calibration version
then carries the constants fitted with them, which is how the reduction corrects for them ("through
the calibration curve"); on top of that:

* a nonlinear bridge's sensitivity at a record's mean reading is its local slope: the record's phasor is
  divided by ``1 + 2 q x_0`` (``q = b_2 / b_1`` of the bench curve ``V - zero = b_1 x + b_2 x^2``,
  ``x_0`` the record's mean load);
* sting-bridge crosstalk from the moment beam (``sting_V`` reading ``k beam_V``) is a records term: the
  phasor ``k a_beam`` is taken off ``a_sting``;
* zero drift inside a record is absorbed by the demodulation's trend column; hysteresis is a bench-load
  effect (the records' loads cycle continuously).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from .base import Effect, Parameter, RecordInfo

__all__ = ["KIND_RESPONSE", "KIND_PRIMARY", "KIND_CHANNEL", "CHANNEL_KIND", "bench_parameter",
           "BridgeNonlinearity", "Hysteresis", "ZeroDrift", "BridgeCrosstalk", "EFFECTS"]

#: session kind -> the regression the bridge terms join (the bridge output, or the applied moment)
KIND_RESPONSE = {"beam": "beam_V", "flexure_angle": "flexure_V", "flexure_stiffness": "applied_moment_ftlb",
                 "sting": "sting_V"}
#: session kind -> its primary load (the regressor a nonlinearity is quadratic in)
KIND_PRIMARY = {"beam": "applied_moment_ftlb", "flexure_angle": "applied_angle_rad", "flexure_stiffness": "flexure_V",
                "sting": "pivot_moment_ftlb"}
#: session kind -> the record channel of its bridge (flexure_stiffness: a spring, not a bridge curve)
KIND_CHANNEL = {"beam": "beam_V", "flexure_angle": "flexure_V", "sting": "sting_V"}
CHANNEL_KIND = {v: k for k, v in KIND_CHANNEL.items()}
KINDS = tuple(KIND_RESPONSE)
_UNIT = {"beam_V": "V", "flexure_V": "V", "sting_V": "V", "applied_moment_ftlb": "ft-lb", "applied_angle_rad": "rad",
         "pivot_moment_ftlb": "ft-lb", "normal_load_lb": "lb", "time_s": "s", "unload": "1"}
#: the record-side constant of each bridge: load = K (V - zero)
_LOAD_CONSTANT = {"beam_V": "K_b", "flexure_V": "K_f", "sting_V": "K_s"}
_LOAD_UNIT = {"beam_V": "ft-lb", "flexure_V": "rad", "sting_V": "ft-lb"}


def _unit_of(term: str) -> str:
    base, sq = (term[:-2], True) if term.endswith("^2") else (term, False)
    u = _UNIT.get(base, "")
    return f"({u})^2" if sq else u


def bench_parameter(kind: str, term: str) -> Parameter:
    """The regression coefficient of ``term`` in ``kind``'s bridge regression, as a version parameter."""
    resp = KIND_RESPONSE[kind]
    name = f"{resp}:{term}"
    unit = f"{_UNIT[resp]}/{_unit_of(term)}" if _unit_of(term) not in ("", "1") else _UNIT[resp]
    key = name.replace(":", "_per_").replace("^2", "_squared").replace("*", "_times_")
    return Parameter(name, unit, key, 1.0)


@dataclass(frozen=True)
class _BenchBridgeTerm(Effect):
    """A bench-regression term of one session kind (``id:KIND``) or of every kind it applies to (``id``)."""

    def version_for(self, where: str = "") -> str:
        return "calibration"

    def check_where(self, where: str) -> str | None:
        if where and where not in self.wheres:
            return f"term {self.id!r}: {where!r} is not a session kind ({', '.join(self.wheres)})"
        return None

    def _term(self, kind: str, columns: Any) -> str | None:
        raise NotImplementedError

    def bench_terms(self, kind: str, columns: Any, where: str = "") -> tuple[str, ...]:
        if where and kind != where:
            return ()
        t = self._term(kind, columns)
        return (t,) if t else ()

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        kinds = [where] if where else list(self.wheres)
        out = []
        for k in kinds:
            t = self._term(k, None)
            if t:
                out.append(bench_parameter(k, t))
        return tuple(out)


@dataclass(frozen=True)
class BridgeNonlinearity(_BenchBridgeTerm):
    """``V - zero = b_1 x + b_2 x^2``: a quadratic bridge curve; ``q = b_2/b_1`` [1/load]."""

    def _term(self, kind: str, columns: Any) -> str | None:
        return f"{KIND_PRIMARY[kind]}^2"

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        return super().parameters(where) + self.record_parameters(where)

    def record_parameters(self, where: str = "") -> tuple[Parameter, ...]:
        """The local-slope parameters of the bridge's channel: ``q_CH`` [1/load] and ``zero_CH`` [V]."""
        out = []
        for k in ([where] if where else list(KIND_CHANNEL)):
            ch = KIND_CHANNEL.get(k)
            if ch:
                out += [Parameter(f"q_{ch}", f"1/{_LOAD_UNIT[ch]}", f"q_{ch}_per_{_LOAD_UNIT[ch].replace('-', '')}", 1.0),
                        Parameter(f"zero_{ch}", "V", f"zero_{ch}", 1.0)]
        return tuple(out)

    def phasors(self, where: str, p: Mapping[str, float], s: complex, ph: dict[str, complex], info: RecordInfo,
                c: Any) -> None:
        for k in ([where] if where else list(KIND_CHANNEL)):
            ch = KIND_CHANNEL.get(k)
            if ch is None or ch not in ph or f"q_{ch}" not in p or ch not in info.means_V:
                continue
            K = getattr(c, _LOAD_CONSTANT[ch])
            q = p[f"q_{ch}"]
            m = (info.means_V[ch] - p[f"zero_{ch}"]) * K  # the mean reading in load units
            x0, amp = m, abs(ph[ch]) * K
            for _ in range(3):  # mean reading m = x_0 + q (x_0^2 + amp^2 / 2); phasor amplitude (1 + 2 q x_0) amp
                disc = 1 + 4 * q * (m - 0.5 * q * amp * amp)
                x0 = (math.sqrt(disc) - 1) / (2 * q) if q and disc > 0 else m
                amp = abs(ph[ch]) * K / (1 + 2 * q * x0)
            ph[ch] = ph[ch] / (1 + 2 * q * x0)


@dataclass(frozen=True)
class Hysteresis(_BenchBridgeTerm):
    """An offset on the unloading points of a load/unload session."""

    def _term(self, kind: str, columns: Any) -> str | None:
        if columns is None:
            return "unload"
        if "direction" not in columns:
            return None
        if hasattr(columns, "loc"):  # a session's points: it needs unloading points to carry the offset
            return "unload" if (columns["direction"] == "unload").any() else None
        return "unload"


@dataclass(frozen=True)
class ZeroDrift(_BenchBridgeTerm):
    """A bridge zero that drifts linearly with the read time of a session."""

    def _term(self, kind: str, columns: Any) -> str | None:
        if columns is None:
            return "time_s"
        return "time_s" if "time_s" in columns else None


@dataclass(frozen=True)
class BridgeCrosstalk(Effect):
    """One bridge reading another load: ``bridge_crosstalk:beam`` (the beam bridge feels normal load, a
    bench term) or ``bridge_crosstalk:sting_V`` (the sting bridge reads ``k_sting_V`` times the beam
    bridge's output, a records term)."""

    def version_for(self, where: str = "") -> str:
        return "calibration" if where == "beam" else "tare"

    def bench_terms(self, kind: str, columns: Any, where: str = "") -> tuple[str, ...]:
        if where == "beam" and kind == "beam" and (columns is None or "normal_load_lb" in columns):
            return ("normal_load_lb",)
        return ()

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        if where == "beam":
            return (bench_parameter("beam", "normal_load_lb"),)
        return (Parameter("k_sting_V", "V/V", "k_sting_V_per_beam_V", 0.01),)

    def phasors(self, where: str, p: Mapping[str, float], s: complex, ph: dict[str, complex], info: RecordInfo,
                c: Any) -> None:
        if where == "sting_V" and "sting_V" in ph and "beam_V" in ph:
            ph["sting_V"] = ph["sting_V"] - p["k_sting_V"] * ph["beam_V"]

    def requires_sting(self, where: str = "") -> bool:
        return where == "sting_V"

    def uncorrected(self, where: str, ctx: Any) -> str | None:
        if where == "beam" and ctx.F_N_alpha != 0 and ctx.q > 0:
            return ("bridge_crosstalk:beam: the beam bridge's response to the oscillating normal force "
                    "(F_Nalpha alpha) is not taken out of the record; only the bench constants carry it")
        return None


EFFECTS = [
    BridgeCrosstalk(
        "bridge_crosstalk", "bridges", "both",
        "One bridge's output picks up a fraction of another load (the beam bridge feels normal load, the "
        "sting bridge feels the forcing moment). It corrupts the constants and the sting correction.",
        "a term c x (the other load or channel) added to the bridge output", "bench residuals of one bridge "
        "ordered by another load show a slope; in records the sting phasor carries the beam's phase",
        "bench: the beam constants fitted with the normal-load term; records: k beam_V taken off sting_V",
        where="channel or session kind", wheres=("beam", "sting_V"),
        bench_detail="beam bridge responds to normal load"),
    BridgeNonlinearity(
        "bridge_nonlinearity", "bridges", "both",
        "A quadratic bridge response (gage or amplifier nonlinearity). The calibration constant depends on the "
        "load range; in the records the channel carries a second harmonic.",
        "a term k x^2 in the bridge's calibration; a 2 omega harmonic in the record channel",
        "curvature in the calibration residuals (RESET); a 2nd-harmonic line in a record's residual spectrum",
        "the constants fitted with the quadratic; each record's phasor at the curve's local slope at its "
        "mean reading", where="session kind", wheres=KINDS, bench_detail="curvature in {primary}"),
    Hysteresis(
        "hysteresis", "bridges", "bench",
        "The bridge reads differently loading and unloading (friction in the load train, gage creep). It "
        "shows as a scatter that no single line removes.", "an offset on unloading points (the 'unload' term)",
        "bench residuals split by load direction", "the constants fitted with the unload offset",
        where="session kind", wheres=KINDS, bench_detail="offset on unloading points"),
    ZeroDrift(
        "zero_drift", "bridges", "bench",
        "The bridge zero drifts over a bench session (temperature). It biases the constants when the loads "
        "were not taken in a random order.", "a term linear in the read time", "bench residuals trend with "
        "time (CUSUM)", "the constants fitted with the drift term (inside a record the demodulation's trend "
        "column takes it)", where="session kind", wheres=KINDS, bench_detail="trend with read time"),
]
