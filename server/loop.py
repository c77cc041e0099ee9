"""The control loop: one object, :class:`ControlService`, owns the loop thread.

One cycle (paper Fig. 7; DESIGN.md section 1), every ``T_s = loop.period`` (0.04 s):

1. apply the queued operator commands (cycle boundary);
2. newest frame -> tip segmentation (B's ``segment_tip``, window around the estimate the
   loop had at the frame's exposure step);
3. EKF (D's ``DelayedEkf``): fuse the measurement at its exposure step
   ``j = k - round((t - t_exposure) / T_s)`` and re-propagate to now;
4. watchdogs (:class:`server.supervisor.Supervisor`);
5. reference ``r(k+i) = r_AHV(k+i) + r_d(k+i)``, i = 1..N (eq. 25): the valve model (A's
   ``ValveModel``; re-phased on ECG beats with D's ``BeatPhaseTracker`` when
   ``heart.beat_trigger``) while compensation is on, plus the held or scripted offset;
6. controller (``mpc``, ``mpc-no-preview`` or ``pid``, :mod:`server.controllers`);
7. last-line clamp (:class:`server.supervisor.SafetyClamp`): box, speed, regions;
8. hysteresis compensation (A's ``BacklashCompensator``, eq. 50) of the pulley angles
   (A's ``input_to_pulleys``), axial stage from the estimated ``p_z`` (D's
   ``stage_setpoint``: keeps the tip in the image plane) -> ``actuators.servo_jp``;
9. EKF predict with the increment actually commanded; drive following-error check;
10. publish a frozen :class:`Snapshot` (one reference assignment: readers never lock) and
    hand it to the recorder and the listeners.

``start()``/``stop()`` run the cycle in one dedicated thread with fixed-rate scheduling on
absolute deadlines ``t_0 + k T_s`` (not ``sleep(T_s)``), monitoring period jitter,
overruns and per-stage time; ``run_steps(n)`` runs the very same cycle function on a
simulated clock as fast as possible (deterministic for a seed). The loop thread never dies
of an exception: an exception in a cycle becomes the ``fault`` state with its message.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

import rads_core.kinematics as _kin
import rads_core.plant as _plant
import rads_core.segmentation as _seg
import rads_core.ultrasound as _us
from rads_core.config import RadsConfig
from rads_core.hardware import Actuators, BeatSource, DriveFault, Frame, FrameSource

from .clock import Clock
from .commands import (
    MODE_COMMANDS,
    SETTINGS_COMMANDS,
    AddRegion,
    CommandError,
    CommandResult,
    ControlSettings,
    EStop,
    Hold,
    Reset,
    Start,
    apply_settings_command,
)
from .controllers import CONTROLLERS, ControlInput, ControlOutput, make_controller
from .supervisor import Mode, Observation, SafetyClamp, Supervisor, Transition, check_mode_command

__all__ = ["ControlService", "Snapshot", "LoopStats", "Limits", "STAGES", "inflate_polygon"]

#: Timed stages of a cycle (seconds each; ``total`` is the whole cycle compute time).
STAGES = ("commands", "frame", "segmentation", "ekf", "reference", "mpc", "clamp",
          "actuate", "publish", "total")


@dataclass(frozen=True)
class Limits:
    """Active limits (SI): tip box half-width [m], tip speed per axis [m/s]."""

    position_max: float
    speed_max: float


@dataclass(frozen=True)
class LoopStats:
    """Loop timing (seconds) over the last ``loop.stats_window`` cycles.

    Attributes
    ----------
    rate : float
        Achieved cycle rate [1/s] (from the scheduled start times; nominal in simulation).
    period_p50 : float
        Median start-to-start period [s].
    jitter_p99 : float
        99th percentile of ``|actual start - deadline|`` [s] (0 in simulation).
    overruns : int
        Cycles that ended after the next deadline (real-time clock only), since start.
    cycle_p50, cycle_p99 : float
        Whole-cycle compute time percentiles [s].
    stages : dict
        Median time per stage [s] (keys :data:`STAGES`).
    stages_p99 : dict
        99th percentile per stage [s].
    stage_ms : dict
        This cycle's time per stage [ms] (what the recorder stores).
    latency : float or None
        Exposure-to-command latency of the newest frame used [s].
    cycles : int
        Cycles run.
    """

    rate: float = 0.0
    period_p50: float = 0.0
    jitter_p99: float = 0.0
    overruns: int = 0
    cycle_p50: float = 0.0
    cycle_p99: float = 0.0
    stages: Mapping[str, float] = field(default_factory=dict)
    stages_p99: Mapping[str, float] = field(default_factory=dict)
    stage_ms: Mapping[str, float] = field(default_factory=dict)
    latency: float | None = None
    cycles: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (seconds, except ``stage_ms``)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for k in ("stages", "stages_p99", "stage_ms"):
            d[k] = dict(getattr(self, k))
        return d


def _tup(a: Any) -> tuple[float, ...] | None:
    if a is None:
        return None
    return tuple(float(v) for v in np.asarray(a, dtype=float).reshape(-1))


@dataclass(frozen=True)
class Snapshot:
    """Frozen state of one cycle, published lock-free (SI units throughout).

    Attributes
    ----------
    t : float
        Loop time at the start of the cycle [s].
    cycle : int
        Cycle counter.
    mode : str
        ``idle`` | ``tracking`` | ``hold`` | ``estop`` | ``fault``.
    hold_reason : str or None
        Cause of the current hold.
    measured : (x, y) or None
        Segmented tip of the frame processed this cycle [m] (None: no new frame / not found).
    measured_t : float or None
        Exposure time of that frame [s].
    estimate : (x, y, z)
        EKF estimate of the present tip [m].
    reference : (x, y)
        Reference ``r(t) = r_AHV(t) + r_d(t)`` at this cycle [m] (eq. 25).
    desired : (x, y)
        Desired offset ``r_d(t)`` [m].
    valve : (x, y) or None
        Valve-model term ``r_AHV(t)`` [m] (None while compensation is off).
    valve_enabled : bool
        Valve compensation switch.
    regions : mapping id -> ndarray (M, 2)
        Forbidden regions [m] (as given, counter-clockwise).
    limits : Limits
        Active limits.
    trajectory : dict or None
        Active scripted trajectory (SI description).
    loop_stats : LoopStats
        Timing.
    faults : tuple of str
        Active fault / hold conditions (human-readable).
    events : tuple of str
        Recent notable events (rejections at apply time, exceptions, listener errors).
    transitions : tuple of Transition
        Recent supervisor transitions.
    frame : Frame or None
        Newest frame (not copied: treat as read-only).
    detection : Detection or None
        Segmentation result for that frame.
    truth : dict or None
        Simulation ground truth (``tip`` (3,), ``valve`` (2,), ...), None on hardware.
    command : (psi_x, psi_y, z_stage) or None
        Joint setpoint sent this cycle (None: nothing sent).
    u : (u1, u2)
        Current commanded input (configured parametrisation).
    predicted : ndarray (N, 2) or None
        Controller's predicted tip path [m].
    slack : float
        Largest MPC slack this cycle [m].
    clamped : bool
        The last-line clamp changed this cycle's command.
    clamp_counts : dict
        Clamps since start by kind (``box``, ``speed``, ``region``, ``unreachable``, ``total``).
    controller : str
        Controller name.
    qp_status : str
        Controller status text.
    nis : float or None
        EKF normalised innovation squared of the last measurement.
    gated : bool or None
        The last measurement was rejected by the EKF gate.
    """

    t: float
    cycle: int
    mode: str
    hold_reason: str | None
    measured: tuple[float, ...] | None
    measured_t: float | None
    estimate: tuple[float, ...]
    reference: tuple[float, ...]
    desired: tuple[float, ...]
    valve: tuple[float, ...] | None
    valve_enabled: bool
    regions: Mapping[str, NDArray[np.float64]]
    limits: Limits
    trajectory: dict[str, Any] | None
    loop_stats: LoopStats
    faults: tuple[str, ...]
    events: tuple[str, ...]
    transitions: tuple[Transition, ...]
    frame: Frame | None
    detection: Any
    truth: dict[str, Any] | None
    command: tuple[float, ...] | None
    u: tuple[float, ...]
    predicted: NDArray[np.float64] | None
    slack: float
    clamped: bool
    clamp_counts: Mapping[str, int]
    controller: str
    qp_status: str
    nis: float | None
    gated: bool | None

    @property
    def valve_target(self) -> tuple[float, ...] | None:
        """Alias of :attr:`valve`."""
        return self.valve

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (SI), without the image."""

        def _json(v: Any) -> Any:
            if isinstance(v, float):
                return v if math.isfinite(v) else None
            return v

        det = self.detection
        truth = None
        if self.truth:
            truth = {k: (np.asarray(v, float).tolist() if isinstance(v, (np.ndarray, list, tuple))
                         else _json(v)) for k, v in self.truth.items()}
        return {
            "t": self.t, "cycle": self.cycle, "mode": self.mode, "hold_reason": self.hold_reason,
            "measured": self.measured, "measured_t": self.measured_t,
            "estimate": self.estimate, "reference": self.reference, "desired": self.desired,
            "valve": self.valve, "valve_enabled": self.valve_enabled,
            "regions": {k: np.asarray(v).tolist() for k, v in self.regions.items()},
            "limits": dataclasses.asdict(self.limits), "trajectory": self.trajectory,
            "loop_stats": self.loop_stats.to_dict(), "faults": list(self.faults),
            "events": list(self.events),
            "transitions": [tr.to_dict() for tr in self.transitions],
            "frame_index": None if self.frame is None else self.frame.index,
            "detection": None if det is None else {
                "found": bool(det.found), "x_px": det.x_px, "y_px": det.y_px,
                "radius_px": det.radius_px, "inliers": int(det.inliers),
                "confidence": float(det.confidence), "reason": det.reason},
            "truth": truth, "command": self.command, "u": self.u,
            "slack": _json(self.slack), "clamped": self.clamped,
            "clamp_counts": dict(self.clamp_counts), "controller": self.controller,
            "qp_status": self.qp_status, "nis": None if self.nis is None else _json(self.nis),
            "gated": self.gated,
        }


def inflate_polygon(vertices: NDArray[np.float64], margin: float) -> NDArray[np.float64]:
    """Offset every edge of a convex CCW polygon outwards by ``margin`` [m].

    The result is convex with the same number of vertices (intersections of consecutive
    offset edge lines).
    """
    v = np.asarray(vertices, dtype=float)
    if margin <= 0.0:
        return v
    e = np.roll(v, -1, axis=0) - v
    n = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.linalg.norm(e, axis=1)[:, None]
    b = np.einsum("ij,ij->i", n, v) + margin
    n_prev, b_prev = np.roll(n, 1, axis=0), np.roll(b, 1)
    out = np.empty_like(v)
    for i in range(len(v)):
        A = np.array([n_prev[i], n[i]])
        out[i] = np.linalg.solve(A, np.array([b_prev[i], b[i]]))
    return out


def _expected_mode(mode: Mode, cmd: Any) -> Mode:
    """Mode after a (valid) mode command, for validating the commands queued behind it."""
    if isinstance(cmd, EStop):
        return Mode.ESTOP
    if isinstance(cmd, Start):
        return Mode.TRACKING
    if isinstance(cmd, Hold):
        return Mode.HOLD
    if isinstance(cmd, Reset):
        return Mode.IDLE
    return mode


class _Timer:
    __slots__ = ("t0", "last", "times")

    def __init__(self) -> None:
        self.t0 = self.last = time.perf_counter()
        self.times: dict[str, float] = {}

    def mark(self, stage: str) -> None:
        now = time.perf_counter()
        self.times[stage] = self.times.get(stage, 0.0) + (now - self.last)
        self.last = now


class ControlService:
    """The single owner of the control loop (thread or simulated stepping).

    Parameters
    ----------
    cfg : RadsConfig
        Effective configuration.
    actuators : Actuators
        Pulley drives and linear stage.
    frames : FrameSource
        Ultrasound frames (exposure times on ``clock``).
    clock : Clock
        :class:`server.clock.MonotonicClock` on hardware, :class:`server.clock.SimClock`
        in simulation.
    beats : BeatSource, optional
        ECG trigger for the beat re-phasing (used when ``heart.beat_trigger``).
    recorder : optional
        Session recorder (G): ``record_snapshot(snapshot)`` (or ``record(fields, frame)``)
        is called once per cycle from the loop thread; its errors are counted, never fatal.
    controller : str
        ``"mpc"``, ``"mpc-no-preview"`` or ``"pid"``.
    truth : callable, optional
        Returns the simulation ground truth dict; default ``frames.truth`` if it exists.

    Notes
    -----
    Thread-safety: :meth:`submit` and :meth:`snapshot` may be called from any thread;
    everything else runs in the loop thread (or the caller of :meth:`run_steps`).
    """

    def __init__(
        self,
        cfg: RadsConfig,
        actuators: Actuators,
        frames: FrameSource,
        *,
        clock: Clock,
        beats: BeatSource | None = None,
        recorder: Any = None,
        controller: str = "mpc",
        truth: Callable[[], dict[str, Any]] | None = None,
    ) -> None:
        from rads_core.kinematics import SheathGeometry

        if controller not in CONTROLLERS:
            raise ValueError(f"controller: {controller!r} is not one of {', '.join(CONTROLLERS)}")
        self.cfg = cfg
        self.actuators = actuators
        self.frames = frames
        self.clock = clock
        self.beats = beats
        self.recorder = recorder
        self.period = float(cfg.loop.period)
        self.geom = SheathGeometry.from_config(cfg.geometry)
        self.parametrisation = cfg.mpc.parametrisation
        self.controller_name = controller
        if truth is None:
            truth = getattr(frames, "truth", None) or getattr(actuators, "truth", None)
        self._truth = truth if callable(truth) else None
        self._listeners: list[Callable[[Snapshot], None]] = []

        # components
        self._build_components()
        self.supervisor = Supervisor(cfg.supervisor)
        sc = cfg.supervisor
        self.clamp = SafetyClamp(self.geom, self.parametrisation, self.period,
                                 speed_tolerance=sc.clamp_speed_tolerance,
                                 position_tolerance=sc.clamp_position_tolerance)

        # settings and commands
        self._settings = ControlSettings.from_config(cfg)
        self._pending = self._settings
        self._queue: collections.deque[Any] = collections.deque()
        self._cmd_lock = threading.Lock()
        self._pending_mode: Mode | None = None
        self._region_objs: list[Any] = []
        self._clamp_regions: list[NDArray[np.float64]] = []
        self._region_key: Any = None

        # loop state
        self._k = 0
        self._t_origin: float | None = None
        self._initialised = False
        self._u_cmd = np.zeros(2)
        self._a_prev = np.zeros(2)
        self._q_sent: NDArray[np.float64] | None = None
        self._last_frame_index: int | None = None
        self._last_frame_texp: float | None = None
        self._last_frame_arrival: float | None = None
        self._tracking_since = 0.0
        self._last_frame: Frame | None = None
        self._last_det: Any = None
        self._last_latency: float | None = None
        self._est_hist: collections.deque[tuple[int, NDArray[np.float64]]] = collections.deque(
            maxlen=max(cfg.ekf.history_frames, 8) + 4)
        self._miss_streak = 0
        self._hold_gated = 0  # consecutive gated measurements while held
        self._controller_limits: tuple[float, float] | None = None  # last set_limits values
        self._events: collections.deque[str] = collections.deque(maxlen=50)
        self._listener_errors = 0
        self._rng = np.random.default_rng(cfg.segmentation.seed)

        # statistics
        w = cfg.loop.stats_window
        self._stage_hist: dict[str, collections.deque[float]] = {
            s: collections.deque(maxlen=w) for s in STAGES}
        self._jitter_hist: collections.deque[float] = collections.deque(maxlen=w)
        self._start_hist: collections.deque[float] = collections.deque(maxlen=w)
        self._overruns = 0
        self._overrun_flag = False
        self._stats_cache = LoopStats()
        self._stats_every = 25

        # thread
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._snapshot: Snapshot | None = None
        self._publish_initial()

    # ------------------------------------------------------------------ components

    def _build_components(self) -> None:
        from rads_core.ekf import DelayedEkf
        from rads_core.hysteresis import BacklashCompensator
        from rads_core.valve import ValveModel

        cfg = self.cfg
        self.ekf = DelayedEkf(cfg.ekf, self.geom, self.period, self.parametrisation)
        self.controller = make_controller(self.controller_name, cfg, self.geom, self.period)
        self.backlash = BacklashCompensator.from_config(cfg.hysteresis)
        self.valve_model = ValveModel.from_config(cfg.valve)
        self.beat_tracker = None
        if cfg.heart.beat_trigger and self.beats is not None:
            from rads_core.heart import BeatPhaseTracker

            self.beat_tracker = BeatPhaseTracker(self.valve_model)

    # ------------------------------------------------------------------ public API

    def submit(self, command: Any) -> CommandResult:
        """Validate ``command`` now and queue it for the next cycle boundary (thread-safe).

        A rejected command changes nothing; the result names the offending field.
        """
        name = type(command).__name__
        with self._cmd_lock:
            try:
                if isinstance(command, SETTINGS_COMMANDS):
                    new = apply_settings_command(self._pending, command, self.cfg,
                                                 now=self.clock.now())
                    region_id = None
                    if isinstance(command, AddRegion):
                        region_id = next(k for k in new.regions if k not in self._pending.regions)
                        command = dataclasses.replace(command, id=region_id)
                    self._pending = new
                    self._queue.append(command)
                    return CommandResult(True, name, "queued for the next cycle",
                                         region_id=region_id)
                if isinstance(command, MODE_COMMANDS):
                    mode = self._pending_mode or self.supervisor.mode
                    check_mode_command(mode, command)
                    self._pending_mode = _expected_mode(mode, command)
                    self._queue.append(command)
                    return CommandResult(True, name, "queued for the next cycle")
                raise CommandError("", f"unknown command type {name}")
            except CommandError as exc:
                rid = None
                if "region " in exc.message:
                    parts = exc.message.split("region ")
                    rid = parts[-1].split()[0].strip("'\"") if parts[-1] else None
                return CommandResult(False, name, exc.message, field=exc.field or None,
                                     region_id=rid)

    def snapshot(self) -> Snapshot:
        """The last published :class:`Snapshot` (lock-free)."""
        snap = self._snapshot
        assert snap is not None
        return snap

    @property
    def settings(self) -> ControlSettings:
        """Current (applied) settings."""
        return self._settings

    @property
    def mode(self) -> Mode:
        """Current supervisor mode."""
        return self.supervisor.mode

    @property
    def running(self) -> bool:
        """Whether the loop thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def add_listener(self, fn: Callable[[Snapshot], None]) -> None:
        """Call ``fn(snapshot)`` from the loop thread after every cycle (keep it short)."""
        self._listeners.append(fn)

    def start(self) -> None:
        """Start the loop thread (fixed rate on absolute deadlines); idempotent."""
        if self.running:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="rads-control-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the loop thread and wait for it (the drives keep their last setpoint)."""
        self._stop.set()
        th = self._thread
        if th is not None and th is not threading.current_thread():
            th.join(timeout)
        self._thread = None

    def close(self) -> None:
        """Stop the loop and disable the drives."""
        self.stop()
        self._safe_disable()

    def run_steps(self, n: int) -> Snapshot:
        """Run ``n`` cycles now on the service's clock (simulated: as fast as possible).

        The same cycle function as the thread; each cycle starts at the deadline
        ``t_0 + k T_s``. Not allowed while the thread runs.
        """
        if self.running:
            raise RuntimeError("run_steps: the loop thread is running; stop() it first")
        if n < 0:
            raise ValueError(f"n: expected a non-negative number of steps, got {n}")
        for _ in range(int(n)):
            if self._t_origin is None:
                t = self.clock.now()
            else:
                t = self._t_origin + self._k * self.period
                self.clock.sleep_until(t)
                t = max(t, self.clock.now()) if not self.clock.simulated else t
            self._cycle_guarded(t, jitter=0.0)
        return self.snapshot()

    # ------------------------------------------------------------------ thread

    def _run(self) -> None:
        clock, period = self.clock, self.period
        deadline = clock.now() if self._t_origin is None else max(
            clock.now(), self._t_origin + self._k * period)
        if self._t_origin is not None:
            # resume on the original grid
            n = math.ceil((deadline - self._t_origin) / period - 1e-9)
            deadline = self._t_origin + max(n, self._k) * period
            clock.sleep_until(deadline)
        while not self._stop.is_set():
            try:
                t = clock.now()
                jitter = 0.0 if clock.simulated else abs(t - deadline)
                self._cycle_guarded(deadline if clock.simulated else t, jitter=jitter)
                deadline += period
                now = clock.now()
                if now > deadline and not clock.simulated:
                    missed = int((now - deadline) // period) + 1
                    self._overruns += 1
                    self._overrun_flag = True
                    deadline += missed * period
                    if missed >= self.cfg.supervisor.overruns_hold:
                        # one stall over several periods misses as many deadlines as that
                        # many overruns in a row (e.g. another thread holding the GIL) ([S])
                        self.supervisor.set_time(t, self._k)
                        self.supervisor.hold("overrun", f"the loop stalled for {missed} periods")
                else:
                    self._overrun_flag = False
                clock.sleep_until(deadline)
            except BaseException as exc:  # noqa: BLE001 - the loop thread must not die
                self._events.append(f"loop thread: {type(exc).__name__}: {exc}")
                if isinstance(exc, (KeyboardInterrupt, SystemExit)):
                    break
                time.sleep(period)

    # ------------------------------------------------------------------ the cycle

    def _cycle_guarded(self, t: float, jitter: float) -> None:
        timer = _Timer()
        try:
            self._cycle(t, timer)
        except Exception as exc:  # noqa: BLE001 - any exception becomes the fault state
            self._on_exception(exc, t)
            try:
                self._publish(t, timer, error=True)
            except Exception as exc2:  # noqa: BLE001
                self._events.append(f"publish failed: {type(exc2).__name__}: {exc2}")
        self._jitter_hist.append(jitter)
        self._start_hist.append(t)
        self._k += 1

    def _on_exception(self, exc: BaseException, t: float) -> None:
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" at {tb[-1].name}:{tb[-1].lineno}" if tb else ""
        msg = f"{type(exc).__name__}: {exc}{where}"
        cause = "drive" if isinstance(exc, DriveFault) else "exception"
        self._events.append(f"t={t:.3f} {cause}: {msg}")
        self.supervisor.set_time(t, self._k)
        self.supervisor.fault(cause, msg)
        self._safe_disable()

    def _safe_disable(self) -> None:
        try:
            self.actuators.disable()
        except Exception as exc:  # noqa: BLE001 - disable must never stop us
            self._events.append(f"disable failed: {type(exc).__name__}: {exc}")

    def _initialise(self, t: float) -> None:
        """First cycle: estimator at the measured joints, stage reference."""
        from rads_core.kinematics import input_from_pulleys

        self._t_origin = t
        q = np.asarray(self.actuators.measured_jp(), dtype=float)
        u0 = np.asarray(input_from_pulleys(self.geom, q[:2], self.parametrisation), dtype=float)
        if not np.all(np.isfinite(u0)):
            u0 = np.zeros(2)
        self._u_cmd = u0
        self.ekf.reset(u0)
        self._initialised = True

    def _restart_estimation(self) -> None:
        """Re-initialise EKF, controller and compensator at the current command (Start)."""
        self.ekf.reset(self._u_cmd)
        self._est_hist.clear()
        self.controller.reset()
        self._a_prev = np.zeros(2)
        self.backlash.reset()

    def _reanchor(self, z: NDArray[np.float64]) -> None:
        """Restart the EKF at the commanded input with the bias that explains ``z``.

        Used in the divergence hold: the motors are still, so the (delayed) measurement is
        the present tip; the model's error is put into the bias state.
        """
        from rads_core.kinematics import input_to_tip

        f = np.asarray(input_to_tip(self.geom, self._u_cmd, self.parametrisation), float)[:2]
        self.ekf.reset(self._u_cmd, bias=np.asarray(z, float) - f)
        self._est_hist.clear()
        self._events.append(f"estimator re-anchored on the measurement ({z[0] * 1e3:.2f}, "
                            f"{z[1] * 1e3:.2f}) mm")

    def _drain_commands(self, t: float) -> list[Transition]:
        with self._cmd_lock:
            cmds = list(self._queue)
            self._queue.clear()
        trs: list[Transition] = []
        for cmd in cmds:
            if isinstance(cmd, SETTINGS_COMMANDS):
                try:
                    self._settings = apply_settings_command(self._settings, cmd, self.cfg, now=t)
                except CommandError as exc:
                    self._events.append(f"t={t:.3f} {type(cmd).__name__} rejected at apply: {exc}")
                continue
            prev_mode, prev_reason = self.supervisor.mode, self.supervisor.hold_reason
            try:
                tr = self.supervisor.command(cmd)
            except CommandError as exc:
                self._events.append(f"t={t:.3f} {type(cmd).__name__} ignored: {exc}")
                continue
            if tr is not None:
                trs.append(tr)
                self._on_transition(tr, prev_mode, prev_reason, t)
        with self._cmd_lock:
            if not self._queue:
                self._pending = self._settings
                self._pending_mode = None
        return trs

    def _on_transition(self, tr: Transition, prev_mode: Mode, prev_reason: str | None,
                       t: float) -> None:
        """Side effects of a mode change."""
        target = Mode(tr.target)
        if target in (Mode.ESTOP, Mode.FAULT):
            self._safe_disable()
            self._q_sent = None
        elif target is Mode.TRACKING:
            if not self.actuators.enabled:
                self.actuators.enable()
            self._tracking_since = t
            if prev_mode is Mode.IDLE or (prev_mode is Mode.HOLD and prev_reason in (
                    "non_finite", "qp_failure")):
                self._restart_estimation()
            else:
                self.controller.reset()
                self._a_prev = np.zeros(2)

    def _regions(self) -> list[Any]:
        from rads_core.regions import ConvexRegion

        s = self._settings
        key = (id(s.regions), self.cfg.loop.region_margin)
        if key != self._region_key:
            m = self.cfg.loop.region_margin
            self._region_objs = [ConvexRegion(inflate_polygon(ConvexRegion(v).vertices, m))
                                 for v in s.regions.values()]
            self._clamp_regions = [np.asarray(r.vertices, float) for r in self._region_objs]
            self._region_key = key
        return self._region_objs

    def _valve_at(self, times: Any) -> NDArray[np.float64]:
        if self.beat_tracker is not None:
            return np.asarray(self.beat_tracker.position(times), dtype=float)
        return np.asarray(self.valve_model.position(times), dtype=float)

    def _cycle(self, t: float, timer: _Timer) -> None:
        input_to_pulleys = _kin.input_to_pulleys
        stage_setpoint = _plant.stage_setpoint
        segment_tip = _seg.segment_tip
        px_from_m = _us.px_from_m

        sup = self.supervisor
        sup.set_time(t, self._k)
        if not self._initialised:
            self._initialise(t)
        self._drain_commands(t)
        timer.mark("commands")
        cfg, period = self.cfg, self.period
        s = self._settings

        # --- frame
        frame = self.frames.latest()
        new = frame is not None and frame.index != self._last_frame_index
        backwards = False
        if new:
            assert frame is not None
            if self._last_frame_texp is not None and frame.t_exposure < self._last_frame_texp:
                backwards = True
            self._last_frame_index = frame.index
            self._last_frame_texp = frame.t_exposure
            self._last_frame_arrival = t
            self._last_frame = frame
        timer.mark("frame")

        # --- segmentation
        det = None
        meas: NDArray[np.float64] | None = None
        j_step: int | None = None
        if new and not backwards:
            assert frame is not None
            lag_steps = int(round((t - frame.t_exposure) / period))
            j_step = self.ekf.step - max(lag_steps, 0)
            center = None
            if cfg.loop.search_window and self._miss_streak == 0:
                p_then = self._estimate_at(j_step)
                if p_then is not None:
                    center = px_from_m(cfg.ultrasound, p_then[:2])
            image = frame.image
            us = cfg.ultrasound
            if image.size == 0:
                # position-only frames (simulator with plant.use_images = false)
                pos = getattr(frame, "position_m", None)
                det = None
                if pos is not None:
                    meas = np.asarray(pos, dtype=float).reshape(2)
            elif (image.ndim not in (2, 3) or image.shape[:2] != (us.height_px, us.width_px)
                  or (image.ndim == 3 and image.shape[2] not in (1, 3, 4))):
                # a wrong-sized frame is a bad frame, not an exception (issue 7, [S])
                from rads_core.segmentation import Detection

                det = Detection(False, reason=f"wrong frame shape {image.shape}, expected "
                                f"({us.height_px}, {us.width_px})")
            else:
                det = segment_tip(image, cfg.segmentation, cfg.ultrasound,
                                  cfg.geometry.sheath_radius, window_center_px=center,
                                  rng=self._rng)
                if det.found and det.x_m is not None and det.y_m is not None:
                    meas = np.array([det.x_m, det.y_m], dtype=float)
            if meas is not None and not np.all(np.isfinite(meas)):
                meas = None  # a NaN position is a tip not found, not a good frame ([S])
            self._last_det = det
            self._last_latency = t - frame.t_exposure
            self._miss_streak = 0 if meas is not None else self._miss_streak + 1
        timer.mark("segmentation")

        # --- EKF update
        gated: bool | None = None
        if meas is not None and j_step is not None:  # meas is finite (NaN -> None above)
            est = self.ekf.update(meas, exposure_step=max(j_step, 0))
            gated = est.reason == "gated"
            self._hold_gated = self._hold_gated + 1 if gated and sup.mode is Mode.HOLD else 0
            if gated and sup.mode is Mode.HOLD and (
                    sup.hold_reason == "divergence"
                    or self._hold_gated >= cfg.supervisor.divergence_frames):
                # in any hold the motors are still: a tip found but gated divergence_frames
                # times in a row is the estimator's error, else the hold never recovers ([S])
                self._reanchor(meas)
                self._hold_gated = 0
                gated = False
        est = self.ekf.estimate()
        self._est_hist.append((est.step, est.p.copy()))
        timer.mark("ekf")

        # --- watchdogs on the measurements
        arrival = self._last_frame_arrival
        since = arrival
        if sup.mode is Mode.TRACKING:
            since = max(arrival, self._tracking_since) if arrival is not None else self._tracking_since
        frame_age = None if since is None else t - since
        est_finite = bool(np.all(np.isfinite(est.p)) and np.all(np.isfinite(est.u)))
        obs = Observation(
            new_frame=bool(new), frame_age=frame_age, frame_backwards=backwards,
            tip_found=None if not new else meas is not None, gated=gated,
            overrun=self._overrun_flag and not self.clock.simulated, finite=est_finite,
        )
        tr = sup.observe(obs)
        if tr is not None:
            self._on_transition(tr, Mode(tr.source), None, t)

        # --- reference r = r_AHV + r_d over the horizon (eq. 25)
        if self.beat_tracker is not None and self.beats is not None:
            self.beat_tracker.observe(self.beats.last_beat())
        N = cfg.mpc.horizon
        times = t + period * np.arange(0, N + 1)
        rd = s.desired_at(times)
        valve_on = s.valve_enabled and sup.mode is Mode.TRACKING
        if s.valve_enabled:
            valve = self._valve_at(times)
        else:
            valve = np.zeros((N + 1, 2))
        ref_all = rd + (valve if valve_on else 0.0)
        if valve_on and not self.controller.preview:
            preview = rd[1:] + valve[0]
        else:
            preview = ref_all[1:]
        meas_ref = None
        if meas is not None and frame is not None:
            te = np.array([frame.t_exposure])
            meas_ref = s.desired_at(te)[0] + (self._valve_at(te)[0] if valve_on else 0.0)
        timer.mark("reference")

        # --- controller, clamp, actuation
        out: ControlOutput | None = None
        clamped = False
        q_cmd: NDArray[np.float64] | None = None
        a_applied = np.zeros(2)
        if sup.mode is Mode.TRACKING:
            # the planned/commanded tip keeps box_margin inside the box: the true tip differs
            # from the model by the estimation error (as regions keep region_margin)
            box = max(s.position_max - self.cfg.loop.box_margin, 0.5 * s.position_max)
            limits = (box, s.speed_max)
            if self._controller_limits != limits:
                self.controller.set_limits(*limits)
                self._controller_limits = limits
            out = self.controller.compute(ControlInput(
                t=t, p=est.p, u=est.u, a_prev=self._a_prev, reference=preview,
                regions=self._regions(), position_max=box, speed_max=s.speed_max,
                measured=meas, measured_reference=meas_ref,
            ))
            timer.mark("mpc")
            a = np.asarray(out.a, dtype=float)
            finite_cmd = bool(np.all(np.isfinite(a)))
            tr = sup.observe_control(qp_ok=out.ok, finite=finite_cmd)
            if tr is not None:
                self._on_transition(tr, Mode(tr.source), None, t)
            if sup.mode is Mode.TRACKING:
                # Clamp in the estimator's effective-input space: the plant realises
                # gain @ a of a commanded increment a, and the tip is f(u_est) + bias.
                gain, gain_inv = self._gain(est)
                if not finite_cmd:
                    a = np.zeros(2)
                a_eff_req = a if getattr(self.controller, "effective", False) else gain @ a
                res = self.clamp.apply(est.u + a_eff_req, est.u, est.bias,
                                       self._clamp_regions, box, s.speed_max)
                clamped = res.clamped
                a_eff = res.u - est.u
                a_applied = gain_inv @ a_eff
                u_new = self._u_cmd + a_applied
                timer.mark("clamp")
                psi = np.asarray(input_to_pulleys(self.geom, u_new, self.parametrisation), float)
                psi = np.asarray(self.backlash.apply(psi, period), dtype=float)
                # axial stage from the estimated p_z after this increment
                pz = float(_kin.input_to_tip(self.geom, est.u + a_eff, self.parametrisation)[2])
                z_stage = stage_setpoint(self.geom, pz)
                q_cmd = np.array([psi[0], psi[1], z_stage])
                if not np.all(np.isfinite(q_cmd)):
                    sup.hold("non_finite", "NaN or inf in the joint command")
                    q_cmd = None
                    a_applied = np.zeros(2)
                else:
                    self._check_following_error()
                    self.actuators.servo_jp(q_cmd)
                    self._q_sent = q_cmd
                    self._u_cmd = u_new
                    self._a_prev = a_eff.copy()
        else:
            self._a_prev = np.zeros(2)
            if sup.mode is Mode.HOLD and self.actuators.enabled:
                # the powered drives hold their setpoint: watch them (not answering, following
                # error) as in tracking (issue 7, [S])
                self._check_following_error()
            if sup.mode in (Mode.ESTOP, Mode.FAULT) and self._k % 10 == 0:
                # repeat the disable: a drive whose link was down at the fault could not be
                # told MO=0 then; tell it once the link is back (issue 7, [S])
                self._safe_disable()
        timer.mark("actuate")

        # --- predict to the next step with what was commanded
        self.ekf.predict(a_applied)
        self._publish(t, timer, est=est, meas=meas, frame=frame if new else self._last_frame,
                      det=det if new else self._last_det, ref=ref_all[0], rd=rd[0],
                      valve=valve[0] if s.valve_enabled else None, out=out, clamped=clamped,
                      q_cmd=q_cmd, gated=gated)

    @staticmethod
    def _gain(est: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The EKF's increment gain ``I + G`` and its inverse; identity when it is missing,
        non-finite, far from identity (any entry of G beyond 0.3) or ill-conditioned."""
        g = getattr(est, "gain", None)
        eye = np.eye(2)
        if g is None:
            return eye, eye
        g = np.asarray(g, dtype=float)
        if g.shape != (2, 2) or not np.all(np.isfinite(g)) or np.max(np.abs(g - eye)) > 0.3:
            return eye, eye
        det = g[0, 0] * g[1, 1] - g[0, 1] * g[1, 0]
        if not abs(det) > 1e-9:
            return eye, eye
        inv = np.array([[g[1, 1], -g[0, 1]], [-g[1, 0], g[0, 0]]]) / det
        # Frobenius condition number (>= the 2-norm one) kept small
        if float(np.sqrt((g * g).sum() * (inv * inv).sum())) > 6.0:
            return eye, eye
        return g, inv

    def _estimate_at(self, step: int) -> NDArray[np.float64] | None:
        for st, p in reversed(self._est_hist):
            if st == step:
                return p
            if st < step:
                return p
        return self._est_hist[0][1] if self._est_hist else None

    def _check_following_error(self) -> None:
        """Fault when a drive is farther than the tolerance from last cycle's setpoint."""
        if self._q_sent is None:
            return
        q = np.asarray(self.actuators.measured_jp(), dtype=float)
        err = np.abs(q - self._q_sent)
        sc = self.cfg.supervisor
        tol = np.array([sc.position_error_tolerance, sc.position_error_tolerance,
                        sc.stage_error_tolerance])
        if np.any(err > tol) or not np.all(np.isfinite(q)):
            i = int(np.argmax(err / tol)) if np.all(np.isfinite(q)) else 0
            unit = "m" if i == 2 else "rad"
            raise DriveFault(
                f"following error of joint {('psi_x', 'psi_y', 'z_stage')[i]}: "
                f"{err[i]:.4g} {unit} > tolerance {tol[i]:.4g} {unit}")

    # ------------------------------------------------------------------ publishing

    def _publish_initial(self) -> None:
        s = self._settings
        self._snapshot = Snapshot(
            t=self.clock.now(), cycle=-1, mode=self.supervisor.mode.value, hold_reason=None,
            measured=None, measured_t=None, estimate=(0.0, 0.0, self.geom.straight_length),
            reference=s.desired, desired=s.desired, valve=None, valve_enabled=s.valve_enabled,
            regions=MappingProxyType({}), limits=Limits(s.position_max, s.speed_max),
            trajectory=None, loop_stats=LoopStats(), faults=(), events=(), transitions=(),
            frame=None, detection=None, truth=None, command=None, u=(0.0, 0.0), predicted=None,
            slack=0.0, clamped=False, clamp_counts=MappingProxyType(dict(self.clamp.counts)),
            controller=self.controller_name, qp_status="", nis=None, gated=None,
        )

    def _stats(self, timer: _Timer) -> LoopStats:
        for st in STAGES:
            if st != "total":
                self._stage_hist[st].append(timer.times.get(st, 0.0))
        total = time.perf_counter() - timer.t0
        self._stage_hist["total"].append(total)
        stage_ms = {st: timer.times.get(st, 0.0) * 1e3 for st in STAGES if st != "total"}
        stage_ms["total"] = total * 1e3
        if self._k % self._stats_every == 0 or self._stats_cache.cycles == 0:
            stages = {st: float(np.median(h)) if h else 0.0 for st, h in self._stage_hist.items()}
            p99 = {st: float(np.percentile(h, 99)) if h else 0.0
                   for st, h in self._stage_hist.items()}
            starts = np.asarray(self._start_hist, dtype=float)
            per = float(np.median(np.diff(starts))) if starts.size > 1 else self.period
            jit = float(np.percentile(self._jitter_hist, 99)) if self._jitter_hist else 0.0
            self._stats_cache = LoopStats(
                rate=1.0 / per if per > 0 else 0.0, period_p50=per, jitter_p99=jit,
                overruns=self._overruns, cycle_p50=stages["total"], cycle_p99=p99["total"],
                stages=MappingProxyType(stages), stages_p99=MappingProxyType(p99),
                cycles=self._k + 1,
            )
        c = self._stats_cache
        return dataclasses.replace(c, stage_ms=MappingProxyType(stage_ms),
                                   latency=self._last_latency, overruns=self._overruns,
                                   cycles=self._k + 1)

    def _publish(self, t: float, timer: _Timer, *, error: bool = False, est: Any = None,
                 meas: Any = None, frame: Frame | None = None, det: Any = None,
                 ref: Any = None, rd: Any = None, valve: Any = None,
                 out: ControlOutput | None = None, clamped: bool = False,
                 q_cmd: Any = None, gated: bool | None = None) -> None:
        sup = self.supervisor
        s = self._settings
        prev = self._snapshot
        if est is None:
            try:
                est = self.ekf.estimate()
            except Exception:  # noqa: BLE001
                est = None
        timer.mark("publish")
        stats = self._stats(timer)
        truth = None
        if self._truth is not None:
            try:
                truth = self._truth()
            except Exception as exc:  # noqa: BLE001
                self._events.append(f"truth failed: {type(exc).__name__}: {exc}")
        faults: list[str] = []
        if sup.mode is Mode.FAULT and sup.fault_message:
            faults.append(f"fault: {sup.fault_message}")
        if sup.mode is Mode.HOLD and sup.hold_reason:
            last = sup.transitions[-1] if sup.transitions else None
            msg = last.message if last is not None and last.target == "hold" else ""
            faults.append(f"hold ({sup.hold_reason}){': ' + msg if msg else ''}")
        if sup.mode is Mode.ESTOP:
            faults.append("estop")
        snap = Snapshot(
            t=t, cycle=self._k, mode=sup.mode.value, hold_reason=sup.hold_reason,
            measured=_tup(meas), measured_t=(frame.t_exposure if (meas is not None and frame)
                                             else None),
            estimate=(_tup(est.p) or (0.0,) * 3) if est is not None
            else (prev.estimate if prev else (0.0,) * 3),
            reference=(_tup(ref) or (0.0, 0.0)) if ref is not None
            else (prev.reference if prev else (0.0, 0.0)),
            desired=(_tup(rd) or (0.0, 0.0)) if rd is not None else tuple(s.desired),
            valve=_tup(valve), valve_enabled=s.valve_enabled,
            regions=MappingProxyType(dict(s.regions)),
            limits=Limits(s.position_max, s.speed_max),
            trajectory=None if s.trajectory is None else s.trajectory.to_dict(),
            loop_stats=stats, faults=tuple(faults), events=tuple(self._events),
            transitions=tuple(sup.transitions), frame=frame, detection=det, truth=truth,
            command=_tup(q_cmd), u=_tup(self._u_cmd) or (0.0, 0.0),
            predicted=None if out is None else out.predicted,
            slack=0.0 if out is None else float(out.slack_max), clamped=bool(clamped),
            clamp_counts=MappingProxyType(dict(self.clamp.counts)),
            controller=self.controller_name,
            qp_status="" if out is None else out.status,
            nis=None if est is None or not math.isfinite(est.nis) else float(est.nis),
            gated=gated,
        )
        self._snapshot = snap
        rec = self.recorder
        if rec is not None:
            try:
                if hasattr(rec, "record_snapshot"):
                    rec.record_snapshot(snap)
                else:
                    rec.record(snap)
            except Exception as exc:  # noqa: BLE001 - recording never stops control
                self._listener_errors += 1
                self._events.append(f"recorder: {type(exc).__name__}: {exc}")
        for fn in self._listeners:
            try:
                fn(snap)
            except Exception as exc:  # noqa: BLE001
                self._listener_errors += 1
                self._events.append(f"listener: {type(exc).__name__}: {exc}")
