"""The facility formats' contents as dataclasses, in base units (ft, lb, slug, s, rad, V, Hz)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import InputDataError, Problem

if TYPE_CHECKING:
    import numpy as np
    import pandas as pd

# --------------------------------------------------------------------------- data classes
@dataclass(frozen=True)
class ModelInfo:
    """The model as the model shop measured it.

    Attributes
    ----------
    name : str
    mass_slug : float [slug]   (the paper's W)
    x_cg_ft : float [ft]       centre of gravity, positive forward of the pivot
    ref_area_ft2 : float [ft^2]
    ref_chord_ft : float [ft]  reference length for pitch coefficients
    ref_span_ft : float [ft]   reference length for yaw coefficients
    z_cg_ft : float or None [ft]  cg offset from the sting axis, positive down
    """

    name: str
    mass_slug: float
    x_cg_ft: float
    ref_area_ft2: float
    ref_chord_ft: float
    ref_span_ft: float
    z_cg_ft: float | None = None


#: a field left out of a dataclass's plain (stored, hashed) form while it holds its default: fields added
#: after stores and hashes existed keep the old content hashes (:func:`stingcal.hashing.to_plain`)
OMIT_DEFAULT = {"omit_default": True}


@dataclass(frozen=True)
class RigPolicy:
    """What the laboratory requires of a rig's calibrations (``rig.json``'s optional ``policy``).

    Attributes
    ----------
    recalibrate_after_days : float or None [day]
        A calibration (and tare) older than this is due; None: nothing is due by age.
    recalibrate_after_runs : int or None
        Due once this many runs were reduced with the version; None: nothing is due by count.
    check_tolerance_pct_fs : float [% of full scale]
        A check point fails when its error, as the load it stands for, exceeds this.
    full_scale : dict
        Canonical bench column name (``applied_moment_ftlb``, ``applied_angle_rad``, ``pivot_force_lb``...)
        to its full-scale load in base units; a column not named takes the largest load of that column
        the calibration's own sessions applied.
    """

    recalibrate_after_days: float | None = None
    recalibrate_after_runs: int | None = None
    check_tolerance_pct_fs: float = 0.25
    full_scale: dict[str, float] = field(default_factory=dict)


#: the tolerance when a rig has no policy [% of full scale] (formats sheet, "Rig policy")
DEFAULT_CHECK_TOLERANCE_PCT_FS = 0.25


@dataclass(frozen=True)
class Rig:
    """Contents of ``rig.json`` (no calibration constants).

    ``test_id`` names the campaign's test entry (runs are numbered per rig and test entry; empty: none
    named).  ``policy`` is what the laboratory requires of the rig's calibrations (None: no policy).
    Neither is part of the rig's stored content while it holds its default.
    """

    rig_id: str
    plane: str
    model: ModelInfo
    sting_gage_instrumented: bool
    description: str = ""
    test_id: str = field(default="", metadata=OMIT_DEFAULT)
    policy: RigPolicy | None = field(default=None, metadata=OMIT_DEFAULT)


@dataclass(frozen=True)
class BenchHeader:
    """Header of one bench session (``bench/NAME.json``)."""

    session_id: str
    rig_id: str
    kind: str
    started_at: datetime
    operator: str = ""
    notes: str = ""
    #: ``calibration`` (fitted) or ``check`` (predicted from the version in effect, never fitted)
    purpose: str = field(default="calibration", metadata=OMIT_DEFAULT)


class BenchSession:
    """A bench session: header plus load points.

    ``points`` has canonical base-unit columns, e.g. for ``kind="sting"``:
    ``point, pivot_force_lb, pivot_moment_ftlb, sting_V, z_ft, theta_s_rad`` and
    optionally ``time_s``, ``direction``.  It may be given as a DataFrame or as a
    mapping of column name to array; the DataFrame is built on first use (so that
    reading and checking a campaign does not import pandas).
    """

    __slots__ = ("header", "_points", "_columns", "source")

    def __init__(self, header: BenchHeader, points: "pd.DataFrame | dict[str, Any]",
                 source: Path | None = None) -> None:
        self.header = header
        self.source = source
        if isinstance(points, dict):
            self._columns: dict[str, Any] | None = dict(points)
            self._points = None
        else:
            self._columns = None
            self._points = points

    @property
    def points(self) -> "pd.DataFrame":
        """The load points as a DataFrame (canonical base-unit columns)."""
        if self._points is None:
            # deferred for start-up time: pandas
            import pandas as pd

            self._points = pd.DataFrame(self._columns)
            self._columns = None
        return self._points

    @points.setter
    def points(self, value: "pd.DataFrame") -> None:
        self._points, self._columns = value, None

    @property
    def columns(self) -> dict[str, np.ndarray]:
        """Column name -> array (float64 for numbers, object for ``direction``)."""
        # deferred for start-up time: numpy
        import numpy as np

        if self._columns is not None:
            return {k: np.asarray(v) for k, v in self._columns.items()}
        return {c: self._points[c].to_numpy() for c in self._points.columns}  # type: ignore[index]

    @property
    def n_points(self) -> int:
        """Number of load points."""
        if self._columns is not None:
            return len(next(iter(self._columns.values()))) if self._columns else 0
        return len(self._points)  # type: ignore[arg-type]

    def __repr__(self) -> str:
        return f"BenchSession({self.header.session_id!r}, {self.n_points} points, source={self.source!r})"


@dataclass(frozen=True)
class Flow:
    """Free-stream conditions of a wind-on run (base units)."""

    mach: float
    q_psf: float
    velocity_fps: float
    alpha_m_rad: float


@dataclass(frozen=True)
class StaticLoads:
    """Static loads during a run; zero when the header gives none.

    normal_force_lb : float [lb]
    axial_force_lb : float [lb]
    normal_force_slope_lb_per_rad : float [lb/rad]  (``F_Nalpha``)
    """

    normal_force_lb: float = 0.0
    axial_force_lb: float = 0.0
    normal_force_slope_lb_per_rad: float = 0.0


@dataclass(frozen=True)
class RunHeader:
    """Header of one oscillation record (``runs/NAME.json``).

    ``static_loads_given`` says whether the header had a ``static_loads`` object
    (the audit reports when loads were taken as zero).  ``model_overrides`` holds
    canonical names (``x_cg_ft``...) that replace ``rig.json``'s model fields.
    """

    run_id: str
    rig_id: str
    technique: str
    condition: str
    recorded_at: datetime
    sample_rate_hz: float
    flow: Flow | None = None
    static_loads: StaticLoads = field(default_factory=StaticLoads)
    static_loads_given: bool = False
    model_overrides: dict[str, float] = field(default_factory=dict)
    damper_ftlbs_per_rad: float | None = None
    notes: str = ""

    @classmethod
    def from_plain(cls, d: dict[str, Any]) -> "RunHeader":
        """The header from its plain JSON form (:func:`stingcal.hashing.to_plain`, as the store keeps it)."""
        flow = d.get("flow")
        stamp = datetime.fromisoformat(str(d["recorded_at"]).replace("Z", "+00:00"))
        return cls(run_id=d["run_id"], rig_id=d["rig_id"], technique=d["technique"], condition=d["condition"],
                   recorded_at=stamp, sample_rate_hz=float(d["sample_rate_hz"]),
                   flow=Flow(**flow) if flow else None, static_loads=StaticLoads(**(d.get("static_loads") or {})),
                   static_loads_given=bool(d.get("static_loads_given", False)),
                   model_overrides=dict(d.get("model_overrides") or {}),
                   damper_ftlbs_per_rad=d.get("damper_ftlbs_per_rad"), notes=d.get("notes", ""))


@dataclass
class RunRecord:
    """An oscillation record: header, time base and bridge outputs.

    ``channels`` maps ``flexure_V``, ``beam_V``, ``sting_V`` to arrays [V].
    """

    header: RunHeader
    t_s: np.ndarray
    channels: dict[str, np.ndarray]
    source: Path | None = None


@dataclass
class Campaign:
    """Everything in one campaign folder, in base units."""

    root: Path
    rig: Rig | None
    bench: list[BenchSession]
    runs: list[RunRecord]

    def model_for(self, run: RunRecord) -> ModelInfo:
        """The rig's model with the run header's overrides applied."""
        if self.rig is None:
            raise InputDataError(Problem(str(run.source), "field rig_id", "campaign has no rig.json"))
        return replace(self.rig.model, **run.header.model_overrides)

