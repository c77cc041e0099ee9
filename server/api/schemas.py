"""Pydantic models of the REST API: the edge where millimetres meet the SI core.

Every length is in millimetres and every speed in mm/s, with the unit in the field name
(``x_mm``, ``speed_mm_s``); times are seconds (``t_s``). Request models are strict: unknown
fields, wrong types (a string for a number, a number for a boolean), NaN and infinities
are rejected with 422 and a ``loc`` that names the field. Range checks that depend on the
configuration (the hardware box, the hardware speed limit, polygon convexity) are done
by the command layer (:mod:`server.commands`) and reported the same way.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "MAX_REGION_VERTICES",
    "MAX_WAYPOINTS",
    "Point2Mm",
    "Point3Mm",
    "DesiredRequest",
    "AhvRequest",
    "RegionRequest",
    "RegionOut",
    "RegionCreated",
    "LimitsRequest",
    "LimitsOut",
    "CircleTrajectory",
    "Waypoint",
    "WaypointTrajectory",
    "StopTrajectory",
    "TrajectoryRequest",
    "LoopStatsOut",
    "StateOut",
    "HealthOut",
    "CommandOut",
]

MAX_REGION_VERTICES = 32
"""Largest polygon accepted by ``POST /api/regions``."""
MAX_WAYPOINTS = 2000
"""Largest waypoint list accepted by ``POST /api/trajectory``."""

# A coordinate far beyond any sheath workspace is a client bug, not a target: reject it
# at the edge (the command layer checks the real, configured box).
_COORD_MM = 1000.0


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)


Coordinate = Annotated[float, Field(ge=-_COORD_MM, le=_COORD_MM)]
# A vertex [x_mm, y_mm]: a list (strict mode refuses JSON arrays for tuples).
Vertex = Annotated[list[Coordinate], Field(min_length=2, max_length=2)]


class Point2Mm(BaseModel):
    """A point in the image plane (sheath base frame x, y) [mm]."""

    x_mm: float
    y_mm: float


class Point3Mm(BaseModel):
    """A point in the sheath base frame [mm]; z is along the shaft."""

    x_mm: float
    y_mm: float
    z_mm: float


class DesiredRequest(_Strict):
    """``PUT /api/desired``: the clinician's desired offset r_d from the valve [mm]."""

    x_mm: Coordinate = Field(description="desired offset x [mm]")
    y_mm: Coordinate = Field(description="desired offset y [mm]")


class AhvRequest(_Strict):
    """``PUT /api/ahv``: aortic heart valve (motion) compensation on or off."""

    enabled: bool = Field(description="follow the valve motion model (true) or hold r_d only")


class RegionRequest(_Strict):
    """``POST /api/regions``: a convex forbidden polygon in the image plane [mm]."""

    vertices_mm: list[Vertex] = Field(
        min_length=3, max_length=MAX_REGION_VERTICES,
        description="polygon vertices [[x_mm, y_mm], ...] in order, 3..32, convex",
    )


class RegionOut(BaseModel):
    """A forbidden region as stored by the control loop."""

    id: str
    vertices_mm: list[tuple[float, float]]


class RegionCreated(BaseModel):
    """Answer of ``POST /api/regions``."""

    id: str
    vertices_mm: list[tuple[float, float]]


class LimitsRequest(_Strict):
    """``PUT /api/limits``: tip box half-width and tip speed per axis (never beyond config)."""

    position_max_mm: float = Field(gt=0.0, le=_COORD_MM, description="|p_x|, |p_y| <= [mm]")
    speed_max_mm_s: float = Field(gt=0.0, le=10_000.0, description="tip speed per axis [mm/s]")


class LimitsOut(BaseModel):
    """Active limits and the configured (hardware) maxima they may never exceed."""

    position_max_mm: float
    speed_max_mm_s: float
    hardware_position_max_mm: float
    hardware_speed_max_mm_s: float


class CircleTrajectory(_Strict):
    """A circle of the desired offset (the paper's circle experiments: 6 mm at 2 mm/s)."""

    kind: Literal["circle"]
    radius_mm: float = Field(gt=0.0, le=_COORD_MM, description="circle radius [mm]")
    speed_mm_s: float = Field(gt=0.0, le=10_000.0, description="speed along the circle [mm/s]")
    center_x_mm: Coordinate = Field(0.0, description="circle centre x [mm]")
    center_y_mm: Coordinate = Field(0.0, description="circle centre y [mm]")
    phase_rad: float = Field(0.0, ge=-10.0, le=10.0, description="start angle (0: centre + (radius, 0)) [rad]")
    clockwise: bool = Field(False, description="direction of travel")


class Waypoint(_Strict):
    """One timed waypoint of the desired offset."""

    t_s: float = Field(ge=0.0, le=86_400.0, description="time after the start of the trajectory [s]")
    x_mm: Coordinate
    y_mm: Coordinate


class WaypointTrajectory(_Strict):
    """Timed waypoints, linearly interpolated; times must increase."""

    kind: Literal["waypoints"]
    waypoints: list[Waypoint] = Field(min_length=1, max_length=MAX_WAYPOINTS)
    repeat: bool = Field(False, description="loop the waypoints (period = last time)")


class StopTrajectory(_Strict):
    """Stop a running trajectory (the desired offset stays where it is)."""

    kind: Literal["none"]


TrajectoryRequest = Annotated[
    CircleTrajectory | WaypointTrajectory | StopTrajectory, Field(discriminator="kind")
]


class LoopStatsOut(BaseModel):
    """Control loop statistics."""

    rate_hz: float | None = Field(description="measured cycle rate [1/s]")
    jitter_p99_ms: float | None = Field(description="99th percentile of |period - T_s| [ms]")
    overruns: int = Field(description="cycles that missed their deadline")
    cycle_p99_ms: float | None = Field(None, description="99th percentile of the cycle work [ms]")
    stages_ms: dict[str, float] = Field(default_factory=dict, description="mean time per stage [ms]")
    latency_ms: float | None = Field(None, description="frame exposure to command [ms]")


class StateOut(BaseModel):
    """``GET /api/state``: one consistent snapshot of the control loop, millimetres."""

    time_s: float = Field(description="loop clock [s]")
    cycle: int
    mode: str = Field(description="idle | tracking | hold | estop | fault")
    hold_reason: str | None = Field(None, description="cause of the current hold")
    measured_tip_mm: Point2Mm | None = Field(description="segmented tip, null when not found")
    estimated_tip_mm: Point3Mm = Field(description="EKF tip estimate, sheath base frame")
    reference_mm: Point2Mm = Field(description="reference r = valve target + r_d")
    desired_mm: Point2Mm = Field(description="desired offset r_d")
    valve_target_mm: Point2Mm | None = Field(None, description="valve model position now")
    valve_compensation: bool
    error_mm: float | None = Field(None, description="|estimated tip - reference| [mm]")
    regions: list[RegionOut]
    limits: LimitsOut
    loop: LoopStatsOut
    faults: list[str]
    transitions: list[dict[str, object]] = Field(default_factory=list)
    trajectory: str | None = Field(None, description="active trajectory kind or null")
    stage_z_mm: float | None = Field(None, description="linear stage setpoint sent this cycle [mm]")
    events: list[str] = Field(default_factory=list, description="recent notable events")
    detection: dict[str, object] | None = Field(None, description="segmentation result")
    truth: dict[str, object] | None = Field(None, description="simulator ground truth [mm]")


class HealthOut(BaseModel):
    """``GET /api/health``."""

    status: Literal["ok", "degraded"]
    mode: str
    loop_running: bool
    cycle: int
    time_s: float
    version: str


class CommandOut(BaseModel):
    """Answer of every state-changing request."""

    ok: bool
    message: str = ""
    mode: str
