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

from ..regression_terms import TERMS
from .base import Effect, Parameter, RecordInfo

__all__ = ["KIND_RESPONSE", "KIND_PRIMARY", "KIND_CHANNEL", "CHANNEL_KIND", "LOOP_LOAD", "bench_parameter",
           "split_qualifier",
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
    if term.startswith(("loop(", "warmup(")):
        return "1"  # shapes scaled to one: the coefficient is in the response's unit
    for power in ("^2", "^3"):
        if term.endswith(power):
            return f"({_UNIT.get(term[:-2], '')}){power}"
    return _UNIT.get(term, "")


def bench_parameter(kind: str, term: str) -> Parameter:
    """The regression coefficient of ``term`` in ``kind``'s bridge regression, as a version parameter."""
    resp = KIND_RESPONSE[kind]
    name = f"{resp}:{term}"
    unit = f"{_UNIT[resp]}/{_unit_of(term)}" if _unit_of(term) not in ("", "1") else _UNIT[resp]
    key = (name.replace(":", "_per_").replace("^2", "_squared").replace("^3", "_cubed").replace("*", "_times_")
           .replace("(", "_").replace(")", ""))
    return Parameter(name, unit, key, 1.0)


#: the load a hysteresis loop runs over in each kind's session (the first load of its grid)
LOOP_LOAD = {"beam": "applied_moment_ftlb", "flexure_angle": "applied_angle_rad",
             "flexure_stiffness": "applied_moment_ftlb", "sting": "pivot_force_lb"}


def split_qualifier(where: str) -> tuple[str, str]:
    """``"beam/loop"`` -> ``("beam", "loop")``; ``"beam"`` -> ``("beam", "")``; ``"/loop"`` -> ``("", "loop")``."""
    kind, _, shape = where.partition("/")
    return kind, shape


@dataclass(frozen=True)
class _BenchBridgeTerm(Effect):
    """A bench-regression term of one session kind (``id:KIND``) or of every kind it applies to (``id``).

    An effect with several shapes physics allows takes one as ``id:KIND/SHAPE`` (``hysteresis:beam/loop``);
    the first of :attr:`shapes_` is the default.  The finder picks the shape by the data, spending one test
    per family (Bonferroni over its shapes).
    """

    #: shape name -> the regressor it adds for a session kind (``{primary}`` the kind's primary load,
    #: ``{loop}`` the load the loop runs over)
    shapes_: tuple[tuple[str, str], ...] = ()

    def version_for(self, where: str = "") -> str:
        return "calibration"

    def check_where(self, where: str) -> str | None:
        kind, shape = split_qualifier(where)
        if kind and kind not in self.wheres:
            return f"term {self.id!r}: {kind!r} is not a session kind ({', '.join(self.wheres)})"
        if shape and shape not in dict(self.shapes_):
            return f"term {self.id!r}: no shape {shape!r} (shapes: {', '.join(n for n, _ in self.shapes_)})"
        return None

    def shapes(self) -> tuple[str, ...]:
        """The shapes physics allows for this effect, the default first."""
        return tuple(n for n, _ in self.shapes_)

    def regressor(self, kind: str, shape: str = "") -> str:
        pattern = dict(self.shapes_)[shape or self.shapes_[0][0]]
        return pattern.format(primary=KIND_PRIMARY[kind], loop=LOOP_LOAD[kind])

    def _available(self, kind: str, columns: Any, regressor: str) -> bool:
        if columns is None:
            return True
        if regressor not in TERMS or any(cn not in columns for cn in TERMS[regressor].columns):
            return False
        if "direction" in TERMS[regressor].columns and hasattr(columns, "loc"):
            return bool((columns["direction"] == "unload").any())  # needs unloading points to carry it
        return True

    def bench_terms(self, kind: str, columns: Any, where: str = "") -> tuple[str, ...]:
        want, shape = split_qualifier(where)
        if want and kind != want:
            return ()
        t = self.regressor(kind, shape)
        return (t,) if self._available(kind, columns, t) else ()

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        kind, shape = split_qualifier(where)
        return tuple(bench_parameter(k, self.regressor(k, shape)) for k in ([kind] if kind else list(self.wheres)))


@dataclass(frozen=True)
class BridgeNonlinearity(_BenchBridgeTerm):
    """``V - zero = b_1 (x + q x^2)`` (quadratic, the default) or ``b_1 (x + q3 x^3)`` (cubic): a nonlinear
    bridge curve in its load ``x``."""

    array_hooks = False  # the local slope's fixed point takes numbers (math.sqrt, a branch on q)

    def parameters(self, where: str = "") -> tuple[Parameter, ...]:
        return super().parameters(where) + self.record_parameters(where)

    def record_parameters(self, where: str = "") -> tuple[Parameter, ...]:
        """The local-slope parameters of the bridge's channel: ``q_CH`` [1/load] (quadratic) or ``q3_CH``
        [1/load^2] (cubic), and ``zero_CH`` [V]."""
        kind, shape = split_qualifier(where)
        out = []
        for k in ([kind] if kind else list(KIND_CHANNEL)):
            ch = KIND_CHANNEL.get(k)
            if ch:
                u = _LOAD_UNIT[ch]
                out.append(Parameter(f"q3_{ch}", f"1/{u}^2", f"q3_{ch}_per_{u.replace('-', '')}2", 1.0)
                           if shape == "cubic" else
                           Parameter(f"q_{ch}", f"1/{u}", f"q_{ch}_per_{u.replace('-', '')}", 1.0))
                out.append(Parameter(f"zero_{ch}", "V", f"zero_{ch}", 1.0))
        return tuple(out)

    def phasors(self, where: str, p: Mapping[str, float], s: complex, ph: dict[str, complex], info: RecordInfo,
                c: Any) -> None:
        kind, _ = split_qualifier(where)
        for k in ([kind] if kind else list(KIND_CHANNEL)):
            ch = KIND_CHANNEL.get(k)
            if ch is None or ch not in ph or ch not in info.means_V or f"zero_{ch}" not in p:
                continue
            K = getattr(c, _LOAD_CONSTANT[ch])
            m = (info.means_V[ch] - p[f"zero_{ch}"]) * K  # the mean reading in load units
            if f"q_{ch}" in p:
                q = p[f"q_{ch}"]
                x0, amp = m, abs(ph[ch]) * K
                for _ in range(3):  # mean m = x_0 + q (x_0^2 + amp^2 / 2); phasor (1 + 2 q x_0) amp
                    disc = 1 + 4 * q * (m - 0.5 * q * amp * amp)
                    x0 = (math.sqrt(disc) - 1) / (2 * q) if q and disc > 0 else m
                    amp = abs(ph[ch]) * K / (1 + 2 * q * x0)
                ph[ch] = ph[ch] / (1 + 2 * q * x0)
            elif f"q3_{ch}" in p:
                q3 = p[f"q3_{ch}"]
                x0, amp = m, abs(ph[ch]) * K
                for _ in range(3):  # mean m = x_0 + q3 (x_0^3 + 3 x_0 amp^2 / 2); phasor (1 + 3 q3 (x_0^2 + amp^2/4)) amp
                    x0 = m - q3 * (x0**3 + 1.5 * x0 * amp * amp)
                    amp = abs(ph[ch]) * K / (1 + 3 * q3 * (x0 * x0 + 0.25 * amp * amp))
                ph[ch] = ph[ch] / (1 + 3 * q3 * (x0 * x0 + 0.25 * amp * amp))


@dataclass(frozen=True)
class Hysteresis(_BenchBridgeTerm):
    """The bridge reads differently loading and unloading: an offset on the unloading points (default), or a
    loop that closes at the turning points and is widest at mid-range (``loop``)."""


@dataclass(frozen=True)
class ZeroDrift(_BenchBridgeTerm):
    """A bridge zero that moves over a session: linearly with the read time (default), or as an exponential
    warm-up over an eighth (``warmup8``) or a third (``warmup3``) of the session."""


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
        "mean reading", where="session kind", wheres=KINDS, bench_detail="curvature in {primary}",
        shapes_=(("quadratic", "{primary}^2"), ("cubic", "{primary}^3"))),
    Hysteresis(
        "hysteresis", "bridges", "bench",
        "The bridge reads differently loading and unloading (friction in the load train, gage creep). It "
        "shows as a scatter that no single line removes.", "an offset on unloading points (the 'unload' term)",
        "bench residuals split by load direction", "the constants fitted with the unload offset (or loop)",
        where="session kind", wheres=KINDS, bench_detail="load/unload difference",
        shapes_=(("offset", "unload"), ("loop", "loop({loop})"))),
    ZeroDrift(
        "zero_drift", "bridges", "bench",
        "The bridge zero drifts over a bench session (temperature). It biases the constants when the loads "
        "were not taken in a random order.", "a term linear in the read time", "bench residuals trend with "
        "time (CUSUM)", "the constants fitted with the drift term (inside a record the demodulation's trend "
        "column takes it)", where="session kind", wheres=KINDS, bench_detail="zero moving with read time",
        shapes_=(("linear", "time_s"), ("warmup8", "warmup(0.125)"), ("warmup3", "warmup(0.333333)"))),
]
