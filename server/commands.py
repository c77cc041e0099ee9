"""The one command layer of the console: shared by the REST API and the viser console.

Every state change an operator can ask for is one of the frozen command dataclasses below
(SI units: metres, m/s, seconds). :class:`server.loop.ControlService` validates a command
the moment it is submitted and applies it at the next cycle boundary; a rejected command
changes nothing and comes back as a :class:`CommandResult` with ``accepted=False``, the
offending ``field`` and a message (for example the id of the forbidden region a desired
point falls into).

The settings a command changes live in one frozen :class:`ControlSettings`; the pure
function :func:`apply_settings_command` maps ``(settings, command) -> settings`` or raises
:class:`CommandError`. Mode commands (:class:`Start`, :class:`Hold`, :class:`EStop`,
:class:`Reset`) are validated against the supervisor mode by
:func:`server.supervisor.check_mode_command`.

Examples
--------
>>> from rads_core.config import RadsConfig
>>> s = ControlSettings.from_config(RadsConfig())
>>> s2 = apply_settings_command(s, SetDesired(0.002, -0.001), RadsConfig())
>>> s2.desired
(0.002, -0.001)
>>> try:
...     apply_settings_command(s, SetDesired(0.5, 0.0), RadsConfig())
... except CommandError as exc:
...     print(exc.field)
x
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rads_core.config import RadsConfig

__all__ = [
    "CommandError",
    "CommandResult",
    "SetDesired",
    "SetValveCompensation",
    "AddRegion",
    "RemoveRegion",
    "SetLimits",
    "SetTrajectory",
    "Start",
    "Hold",
    "EStop",
    "Reset",
    "Command",
    "SETTINGS_COMMANDS",
    "MODE_COMMANDS",
    "Trajectory",
    "ControlSettings",
    "apply_settings_command",
    "command_from_dict",
]

#: Most forbidden regions at the same time (each adds MPC constraints).
MAX_REGIONS = 16
#: Most waypoints in a scripted trajectory.
MAX_WAYPOINTS = 10_000


class CommandError(ValueError):
    """A command was rejected; ``field`` names the offending field, ``message`` says why.

    Parameters
    ----------
    field : str
        Name of the command field that is wrong (``""`` for the command as a whole).
    message : str
        Human-readable reason.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field
        self.message = message


@dataclass(frozen=True)
class CommandResult:
    """Outcome of :meth:`server.loop.ControlService.submit`.

    Attributes
    ----------
    accepted : bool
        True when the command was validated and queued for the next cycle boundary.
    command : str
        Command class name.
    message : str
        Reason for a rejection, or a short note for an accepted command.
    field : str or None
        Offending field of a rejected command.
    region_id : str or None
        Id of the region an :class:`AddRegion` created, or the region a rejection names.
    """

    accepted: bool
    command: str
    message: str = ""
    field: str | None = None
    region_id: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict."""
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------------------
# Commands (SI units)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SetDesired:
    """Hold the clinician's desired offset ``r_d = (x, y)`` [m] (eq. 25); stops a trajectory."""

    x: float
    y: float


@dataclass(frozen=True)
class SetValveCompensation:
    """Switch the valve-motion term ``r_AHV`` of the reference (eq. 25) on or off."""

    enabled: bool


@dataclass(frozen=True)
class AddRegion:
    """Add a convex forbidden region in the image plane.

    Attributes
    ----------
    vertices : sequence of (x, y)
        3..64 polygon corners [m], either orientation, convex.
    id : str or None
        Wanted id; ``None`` lets the service choose (``r1``, ``r2``, ...).
    """

    vertices: tuple[tuple[float, float], ...]
    id: str | None = None


@dataclass(frozen=True)
class RemoveRegion:
    """Remove the forbidden region with this id."""

    id: str


@dataclass(frozen=True)
class SetLimits:
    """Tighten (or restore) the tip box and tip speed limit; never beyond the config.

    Attributes
    ----------
    position_max : float or None
        Tip box half-width [m] (``None``: keep).
    speed_max : float or None
        Tip speed per axis [m/s] (``None``: keep).
    """

    position_max: float | None = None
    speed_max: float | None = None


@dataclass(frozen=True)
class SetTrajectory:
    """Script the desired offset ``r_d(t)``.

    Attributes
    ----------
    kind : {"circle", "waypoints", "none"}
        ``circle``: centre + radius at a constant tip speed, starting at angle ``phase``;
        ``waypoints``: piecewise-linear through ``(t, x, y)`` points (t relative to the
        start, strictly increasing, held after the last one unless ``repeat``);
        ``none``: stop the trajectory and hold the last desired point.
    radius : float
        Circle radius [m].
    speed : float
        Circle tip speed [m/s] (> 0).
    center : (float, float)
        Circle centre [m].
    phase : float
        Start angle [rad] (0: start at ``center + (radius, 0)``).
    clockwise : bool
        Direction of the circle.
    waypoints : sequence of (t, x, y)
        Timed waypoints [s, m, m].
    repeat : bool
        Loop the waypoints (period = last time).
    """

    kind: str
    radius: float = 0.0
    speed: float = 0.0
    center: tuple[float, float] = (0.0, 0.0)
    phase: float = 0.0
    clockwise: bool = False
    waypoints: tuple[tuple[float, float, float], ...] = ()
    repeat: bool = False


@dataclass(frozen=True)
class Start:
    """Start (or resume) tracking: from ``idle`` or ``hold``; enables the drives."""

    source: str = "operator"


@dataclass(frozen=True)
class Hold:
    """Operator hold: motors keep their position until :class:`Start`."""

    source: str = "operator"


@dataclass(frozen=True)
class EStop:
    """Emergency stop: drives disabled within one cycle; only :class:`Reset` leaves it."""

    source: str = "operator"


@dataclass(frozen=True)
class Reset:
    """Leave ``estop`` or ``fault`` to ``idle`` (drives stay disabled until Start)."""

    source: str = "operator"


Command = (
    SetDesired | SetValveCompensation | AddRegion | RemoveRegion | SetLimits | SetTrajectory
    | Start | Hold | EStop | Reset
)
SETTINGS_COMMANDS = (SetDesired, SetValveCompensation, AddRegion, RemoveRegion, SetLimits, SetTrajectory)
MODE_COMMANDS = (Start, Hold, EStop, Reset)


# --------------------------------------------------------------------------------------
# Trajectories
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A scripted desired offset ``r_d(t)``, evaluated vectorised over the MPC horizon.

    Build with :meth:`from_command`; time is relative to the start (``t_start`` of the
    settings, set when the command is applied at a cycle boundary).
    """

    kind: str
    radius: float = 0.0
    omega: float = 0.0
    center: tuple[float, float] = (0.0, 0.0)
    phase: float = 0.0
    times: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    points: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    repeat: bool = False

    @classmethod
    def from_command(cls, cmd: SetTrajectory) -> Trajectory:
        """Build from a validated :class:`SetTrajectory`."""
        if cmd.kind == "circle":
            omega = cmd.speed / cmd.radius * (-1.0 if cmd.clockwise else 1.0)
            return cls("circle", radius=cmd.radius, omega=omega,
                       center=(float(cmd.center[0]), float(cmd.center[1])), phase=cmd.phase)
        wp = np.asarray(cmd.waypoints, dtype=float).reshape(-1, 3)
        return cls("waypoints", times=wp[:, 0].copy(), points=wp[:, 1:].copy(), repeat=cmd.repeat)

    def position(self, t: ArrayLike) -> NDArray[np.float64]:
        """Desired offset at relative times ``t`` [s], shape ``t.shape + (2,)`` [m]."""
        tt: NDArray[np.float64] = np.asarray(t, dtype=float)
        if self.kind == "circle":
            ang = self.phase + self.omega * tt
            return np.stack(
                [self.center[0] + self.radius * np.cos(ang),
                 self.center[1] + self.radius * np.sin(ang)], axis=-1,
            )
        times = self.times
        if self.repeat and times[-1] > 0:
            tt = np.mod(tt, times[-1])
        return np.stack(
            [np.interp(tt, times, self.points[:, 0]), np.interp(tt, times, self.points[:, 1])],
            axis=-1,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description (SI)."""
        if self.kind == "circle":
            return {"kind": "circle", "radius": self.radius,
                    "speed": abs(self.omega) * self.radius, "center": list(self.center),
                    "phase": self.phase, "clockwise": bool(self.omega < 0)}
        return {"kind": "waypoints", "repeat": self.repeat,
                "waypoints": np.column_stack([self.times, self.points]).tolist()}


# --------------------------------------------------------------------------------------
# Settings state and validation
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ControlSettings:
    """Everything the operator commands set, frozen; replaced whole on every change.

    Attributes
    ----------
    desired : (float, float)
        Held desired offset r_d [m].
    valve_enabled : bool
        Whether the valve model r_AHV is part of the reference.
    regions : dict[str, ndarray (M, 2)]
        Forbidden convex polygons by id [m] (counter-clockwise as given by the check).
    position_max, speed_max : float
        Active tip box half-width [m] and tip speed per axis [m/s].
    trajectory : Trajectory or None
        Scripted r_d(t), or None to hold ``desired``.
    trajectory_start : float
        Loop time [s] the trajectory started (set at the cycle boundary).
    next_region : int
        Counter for automatic region ids.
    """

    desired: tuple[float, float] = (0.0, 0.0)
    valve_enabled: bool = True
    regions: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    position_max: float = 0.010
    speed_max: float = 0.020
    trajectory: Trajectory | None = None
    trajectory_start: float = 0.0
    next_region: int = 1

    @classmethod
    def from_config(cls, cfg: RadsConfig) -> ControlSettings:
        """Initial settings: r_d = 0, valve compensation on, configured limits, no region."""
        return cls(position_max=cfg.limits.position_max, speed_max=cfg.limits.speed_max)

    def desired_at(self, t: ArrayLike) -> NDArray[np.float64]:
        """r_d at absolute loop times ``t`` [s], shape ``t.shape + (2,)`` [m]."""
        t = np.asarray(t, dtype=float)
        if self.trajectory is None:
            return np.broadcast_to(np.asarray(self.desired, dtype=float), t.shape + (2,)).copy()
        return self.trajectory.position(t - self.trajectory_start)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able (SI) view."""
        return {
            "desired": list(self.desired),
            "valve_enabled": self.valve_enabled,
            "regions": {k: v.tolist() for k, v in self.regions.items()},
            "limits": {"position_max": self.position_max, "speed_max": self.speed_max},
            "trajectory": None if self.trajectory is None else self.trajectory.to_dict(),
        }


def _finite(field_name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise CommandError(field_name, f"expected a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise CommandError(field_name, f"expected a finite number, got {v!r}")
    return v


def _in_box(field_name: str, value: float, box: float) -> None:
    if abs(value) > box + 1e-12:
        raise CommandError(
            field_name,
            f"{value * 1e3:.3f} mm is outside the tip box +-{box * 1e3:.3f} mm",
        )


def _region_containing(settings: ControlSettings, x: float, y: float) -> str | None:
    from rads_core.regions import ConvexRegion

    p = np.array([x, y])
    for rid, verts in settings.regions.items():
        if bool(ConvexRegion(verts).contains(p)):
            return rid
    return None


def _check_vertices(vertices: Any) -> NDArray[np.float64]:
    try:
        arr = np.asarray(vertices, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CommandError("vertices", f"expected a list of (x, y) pairs: {exc}") from None
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise CommandError("vertices", f"expected shape (M, 2), got {arr.shape}")
    from rads_core.regions import RegionError, check_polygon

    try:
        checked = check_polygon(arr)
    except RegionError as exc:
        raise CommandError("vertices", str(exc)) from None
    return np.array(checked if checked is not None else arr, dtype=float)


def _check_trajectory(cmd: SetTrajectory, s: ControlSettings) -> None:
    if cmd.kind not in ("circle", "waypoints", "none"):
        raise CommandError("kind", f"{cmd.kind!r} is not one of circle, waypoints, none")
    if cmd.kind == "circle":
        radius = _finite("radius", cmd.radius)
        speed = _finite("speed", cmd.speed)
        _finite("phase", cmd.phase)
        if len(cmd.center) != 2:
            raise CommandError("center", f"expected (x, y), got {cmd.center!r}")
        cx, cy = _finite("center", cmd.center[0]), _finite("center", cmd.center[1])
        if radius <= 0:
            raise CommandError("radius", f"must be > 0, got {radius!r}")
        if speed <= 0:
            raise CommandError("speed", f"must be > 0, got {speed!r}")
        if speed > s.speed_max + 1e-12:
            raise CommandError(
                "speed", f"{speed * 1e3:.3f} mm/s exceeds the speed limit {s.speed_max * 1e3:.3f} mm/s"
            )
        for name, c in (("center", cx), ("center", cy)):
            if abs(c) + radius > s.position_max + 1e-12:
                raise CommandError(
                    "radius" if abs(c) <= s.position_max else name,
                    f"circle reaches {(abs(c) + radius) * 1e3:.3f} mm, outside the tip box "
                    f"+-{s.position_max * 1e3:.3f} mm",
                )
        return
    if cmd.kind == "none":
        return
    try:
        wp = np.asarray(cmd.waypoints, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CommandError("waypoints", f"expected a list of (t, x, y): {exc}") from None
    if wp.ndim != 2 or wp.shape[1] != 3 or wp.shape[0] < 1:
        raise CommandError("waypoints", f"expected shape (K >= 1, 3) of (t, x, y), got {wp.shape}")
    if wp.shape[0] > MAX_WAYPOINTS:
        raise CommandError("waypoints", f"at most {MAX_WAYPOINTS} waypoints, got {wp.shape[0]}")
    if not np.all(np.isfinite(wp)):
        raise CommandError("waypoints", "contains a non-finite value")
    if wp[0, 0] < 0:
        raise CommandError("waypoints", f"times must be >= 0, first is {wp[0, 0]!r}")
    dt = np.diff(wp[:, 0])
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0)) + 1
        raise CommandError("waypoints", f"times must increase strictly (waypoint {i})")
    out = np.abs(wp[:, 1:]) > s.position_max + 1e-12
    if np.any(out):
        i = int(np.argmax(out.any(axis=1)))
        raise CommandError("waypoints", f"waypoint {i} is outside the tip box +-{s.position_max * 1e3:.3f} mm")
    if wp.shape[0] > 1:
        v = np.abs(np.diff(wp[:, 1:], axis=0)) / dt[:, None]
        if np.any(v > s.speed_max * (1 + 1e-9)):
            i = int(np.argmax((v > s.speed_max * (1 + 1e-9)).any(axis=1)))
            raise CommandError(
                "waypoints",
                f"segment {i}->{i + 1} needs {v[i].max() * 1e3:.3f} mm/s, above the speed limit "
                f"{s.speed_max * 1e3:.3f} mm/s",
            )


def apply_settings_command(
    settings: ControlSettings, cmd: Any, cfg: RadsConfig, *, now: float = 0.0
) -> ControlSettings:
    """Validate ``cmd`` against ``settings`` and return the new settings.

    Parameters
    ----------
    settings : ControlSettings
        Current (or pending) settings; never modified.
    cmd : one of SETTINGS_COMMANDS
        The command.
    cfg : RadsConfig
        Configured limits (``SetLimits`` may never exceed ``cfg.limits``).
    now : float
        Loop time [s], the start time of a new trajectory.

    Raises
    ------
    CommandError
        When the command is invalid; ``field`` names the culprit. Nothing is changed.
    """
    rep = dataclasses.replace
    if isinstance(cmd, SetDesired):
        x, y = _finite("x", cmd.x), _finite("y", cmd.y)
        _in_box("x", x, settings.position_max)
        _in_box("y", y, settings.position_max)
        rid = _region_containing(settings, x, y)
        if rid is not None:
            raise CommandError("x", f"desired point is inside forbidden region {rid}")
        return rep(settings, desired=(x, y), trajectory=None)
    if isinstance(cmd, SetValveCompensation):
        if not isinstance(cmd.enabled, (bool, np.bool_)):
            raise CommandError("enabled", f"expected true or false, got {cmd.enabled!r}")
        return rep(settings, valve_enabled=bool(cmd.enabled))
    if isinstance(cmd, AddRegion):
        if len(settings.regions) >= MAX_REGIONS:
            raise CommandError("vertices", f"at most {MAX_REGIONS} regions at once")
        verts = _check_vertices(cmd.vertices)
        counter = settings.next_region
        if cmd.id is None:
            rid = f"r{counter}"
            while rid in settings.regions:
                counter += 1
                rid = f"r{counter}"
            counter += 1
        else:
            if not isinstance(cmd.id, str) or not cmd.id or len(cmd.id) > 64:
                raise CommandError("id", f"expected a non-empty string of <= 64 chars, got {cmd.id!r}")
            rid = cmd.id
            if rid in settings.regions:
                raise CommandError("id", f"region {rid} already exists")
        regions = dict(settings.regions)
        regions[rid] = verts
        return rep(settings, regions=regions, next_region=counter)
    if isinstance(cmd, RemoveRegion):
        if cmd.id not in settings.regions:
            known = ", ".join(sorted(settings.regions)) or "none"
            raise CommandError("id", f"no region {cmd.id!r} (known: {known})")
        regions = {k: v for k, v in settings.regions.items() if k != cmd.id}
        return rep(settings, regions=regions)
    if isinstance(cmd, SetLimits):
        pmax, vmax = settings.position_max, settings.speed_max
        if cmd.position_max is not None:
            pmax = _finite("position_max", cmd.position_max)
            if not 0 < pmax <= cfg.limits.position_max + 1e-12:
                raise CommandError(
                    "position_max",
                    f"{pmax * 1e3:.3f} mm is outside (0, {cfg.limits.position_max * 1e3:.3f}] mm "
                    "(the configured limit)",
                )
        if cmd.speed_max is not None:
            vmax = _finite("speed_max", cmd.speed_max)
            if not 0 < vmax <= cfg.limits.speed_max + 1e-12:
                raise CommandError(
                    "speed_max",
                    f"{vmax * 1e3:.3f} mm/s is outside (0, {cfg.limits.speed_max * 1e3:.3f}] mm/s "
                    "(the configured limit)",
                )
        dx, dy = settings.desired
        if max(abs(dx), abs(dy)) > pmax and settings.trajectory is None:
            raise CommandError(
                "position_max", f"the held desired point ({dx * 1e3:.3f}, {dy * 1e3:.3f}) mm "
                "would be outside the new box",
            )
        return rep(settings, position_max=min(pmax, cfg.limits.position_max),
                   speed_max=min(vmax, cfg.limits.speed_max))
    if isinstance(cmd, SetTrajectory):
        _check_trajectory(cmd, settings)
        if cmd.kind == "none":
            if settings.trajectory is None:
                return settings
            last = settings.desired_at(now)
            return rep(settings, trajectory=None, desired=(float(last[0]), float(last[1])))
        return rep(settings, trajectory=Trajectory.from_command(cmd), trajectory_start=now)
    raise CommandError("", f"not a settings command: {type(cmd).__name__}")


# --------------------------------------------------------------------------------------
# Parsing from plain dicts (REST / viser share this)
# --------------------------------------------------------------------------------------

_BY_NAME: dict[str, type] = {
    "set_desired": SetDesired,
    "set_valve_compensation": SetValveCompensation,
    "add_region": AddRegion,
    "remove_region": RemoveRegion,
    "set_limits": SetLimits,
    "set_trajectory": SetTrajectory,
    "start": Start,
    "hold": Hold,
    "estop": EStop,
    "reset": Reset,
}


def command_from_dict(data: dict[str, Any]) -> Any:
    """Build a command from ``{"type": "set_desired", "x": ..., "y": ...}`` (SI units).

    Raises
    ------
    CommandError
        Unknown type, unknown or missing field.
    """
    if not isinstance(data, dict):
        raise CommandError("", f"expected an object, got {type(data).__name__}")
    kind = data.get("type")
    cls = _BY_NAME.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise CommandError("type", f"{kind!r} is not one of {', '.join(_BY_NAME)}")
    names = {f.name for f in dataclasses.fields(cls)}
    args = {k: v for k, v in data.items() if k != "type"}
    for k in args:
        if k not in names:
            raise CommandError(k, f"unknown field for {kind} (known: {', '.join(sorted(names)) or 'none'})")
    for name, nested in (("vertices", True), ("waypoints", True), ("center", False)):
        if name in args and name in names:
            try:
                value = args[name]
                if isinstance(value, (str, bytes)):
                    raise TypeError(f"got a string {value!r}")
                args[name] = tuple(tuple(v) for v in value) if nested else tuple(value)
            except TypeError as exc:
                raise CommandError(name, f"expected a list of coordinates: {exc}") from None
    try:
        return cls(**args)
    except TypeError as exc:
        raise CommandError("", f"{kind}: {exc}") from None
