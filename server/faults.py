"""Fault-injection harness (issue 7): schedules of injected faults on the simulator, run
through the real control loop, with every reaction checked.

A run builds a backend (D's :class:`rads_core.sim.SimWorld` alone, or F's fake-serial rig:
the real Elmo driver over ptys to fake drives with the simulator behind them), wraps its
frame source and actuators in thin fault layers, records the session with G's
:class:`server.recording.writer.SessionRecorder`, starts tracking with a randomised operator
script and then injects each :class:`Fault` of a schedule at its time. After every cycle it
checks the ground truth; after the run it checks, per fault, the supervisor reaction
against :func:`expectation` (the watchdog rules of issue 7), and for the whole run that

* no exception escaped the loop (``run_steps`` / the loop thread) and no cycle ended in
  the catch-all ``exception`` fault (that would be a module raising on bad data);
* the *true* simulated tip never left the tip box, nor entered a forbidden region, by more
  than :data:`SAFETY_TOLERANCE` (0.05 mm), sampled ``truth_substeps`` times per cycle in
  simulated time;
* the recording holds every cycle the loop ran (no cycle lost, nothing dropped).

Fault kinds (:data:`KINDS`)
---------------------------
========================  ==============================================================
frames (SimWorld hooks)   ``dropout`` (burst of frames without the tip), ``blank``,
                          ``saturated``, ``noise`` (frames), ``frozen`` (the grabber repeats
                          an old frame), ``frame_stall`` (no new frame at all),
                          ``delay_spike`` (extra exposure-to-memory delay), ``decoy``
                          (a bright tip-like arc placed to fool RANSAC / the detector)
frames (this module)      ``wrong_size`` (half/double size, 2 channels or flat images),
                          ``backwards`` (exposure time earlier than the previous frame),
                          ``nan_measurement`` (position-only frames carrying NaN)
drives                    ``drive_disconnect`` (SimWorld window: every drive call fails),
                          ``position_error`` (encoder slip beyond the tolerance);
                          fake-serial only (F's switches): ``drive_silent``, ``garbage``,
                          ``slow_reply``, ``drive_fault`` (latched MF bits), ``hangup``
loop                      ``loop_stall`` (a listener callback holding the GIL for longer
                          than the period, or a second thread in one long C call; real-time
                          clock only), ``qp_failure`` (failed solves), ``nan_command``
operator                  ``estop``, ``region_jump`` (a region across the path, a desired
                          point inside it, then a jump across it)
start-up                  ``invalid_config`` (a configuration that must be refused)
========================  ==============================================================

Everything here runs on the simulated clock (``run_steps``, as fast as the machine allows,
deterministic for a seed) except schedules with a ``loop_stall``, which need deadlines and
therefore the real clock and the loop thread.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rads_core.config import ConfigError, RadsConfig, from_dict, loads, replace
from rads_core.hardware import Frame

__all__ = [
    "KINDS",
    "KindInfo",
    "Fault",
    "Expectation",
    "FaultOutcome",
    "RunResult",
    "FaultyFrames",
    "FaultyActuators",
    "FaultHarness",
    "expectation",
    "random_schedule",
    "harness_config",
    "INVALID_CONFIGS",
    "SAFETY_TOLERANCE",
    "SETTLE",
    "run_campaign",
    "schedule_end",
]

#: Seconds after the recovery action by which the run must be tracking again [s].
SETTLE = 1.1

#: Largest allowed excursion of the true tip beyond the box or into a region [m] (issue 7).
SAFETY_TOLERANCE = 0.05e-3


@dataclass(frozen=True)
class KindInfo:
    """What a fault kind is and what it needs.

    Attributes
    ----------
    name : str
        Kind name.
    layer : str
        ``frames``, ``drives``, ``loop``, ``operator`` or ``start``.
    needs : str
        ``any`` backend, ``fake-serial`` (F's fake drive switches) or ``real-time``
        (deadlines: the loop thread on the monotonic clock).
    description : str
        One line.
    """

    name: str
    layer: str
    needs: str
    description: str


KINDS: dict[str, KindInfo] = {k.name: k for k in (
    KindInfo("dropout", "frames", "any", "burst of frames without the tip"),
    KindInfo("blank", "frames", "any", "all-black frames"),
    KindInfo("saturated", "frames", "any", "all-white frames"),
    KindInfo("noise", "frames", "any", "uniform random frames"),
    KindInfo("wrong_size", "frames", "any", "frames of the wrong shape (half, double, 2 channels, flat)"),
    KindInfo("frozen", "frames", "any", "the grabber repeats an old frame (new index and time)"),
    KindInfo("frame_stall", "frames", "any", "no new frame at all for a while"),
    KindInfo("backwards", "frames", "any", "a frame whose exposure time goes backwards"),
    KindInfo("delay_spike", "frames", "any", "extra exposure-to-memory delay"),
    KindInfo("decoy", "frames", "any", "a tip-like arc placed to fool the detector"),
    KindInfo("nan_measurement", "frames", "any", "position-only frames carrying NaN"),
    KindInfo("drive_disconnect", "drives", "any", "every drive call fails (simulator window)"),
    KindInfo("position_error", "drives", "any", "encoder slip beyond the following-error tolerance"),
    KindInfo("drive_silent", "drives", "fake-serial", "one drive stops answering"),
    KindInfo("garbage", "drives", "fake-serial", "one drive replies with bytes outside the protocol"),
    KindInfo("slow_reply", "drives", "fake-serial", "one drive replies after its timeout"),
    KindInfo("drive_fault", "drives", "fake-serial", "one drive latches a motor fault (MF)"),
    KindInfo("hangup", "drives", "fake-serial", "one drive's port goes away for good"),
    KindInfo("loop_stall", "loop", "real-time", "a callback holding the GIL longer than the period"),
    KindInfo("qp_failure", "loop", "any", "the controller's QP fails several cycles in a row"),
    KindInfo("nan_command", "loop", "any", "the controller returns NaN"),
    KindInfo("estop", "operator", "any", "E-STOP from a client"),
    KindInfo("region_jump", "operator", "any", "reference jump into / across a forbidden region"),
    KindInfo("invalid_config", "start", "any", "a configuration that must be refused at start"),
)}

#: Frame kinds implemented as SimWorld windows (D's ``SimWorld.inject``).
_WORLD_FRAME_KINDS = {"dropout": "dropout", "blank": "blank", "saturated": "saturated",
                      "noise": "noise", "frozen": "frozen", "frame_stall": "frame_drop",
                      "delay_spike": "delay_spike", "decoy": "decoy"}
#: Frame kinds implemented by :class:`FaultyFrames`.
_WRAPPER_FRAME_KINDS = ("wrong_size", "backwards", "nan_measurement")
#: Fake-drive misbehaviour switches (F's ``FakeElmoDrive.misbehave``).
_MISBEHAVE = {"drive_silent": "silent", "garbage": "garbage", "slow_reply": "slow"}

#: Configurations that must be refused at start (:func:`rads_core.config.from_dict` /
#: :func:`~rads_core.config.loads`), with the field the error must name.
INVALID_CONFIGS: tuple[tuple[Any, str], ...] = (
    ({"loop": {"period": 0.0}}, "loop.period"),
    ({"limits": {"position_max": -0.01}}, "limits.position_max"),
    ({"limits": {"speed_max": math.nan}}, "limits.speed_max"),
    ({"supervisor": {"frame_timeout": "soon"}}, "supervisor.frame_timeout"),
    ({"mpc": {"horizon": 0}}, "mpc.horizon"),
    ({"supervisor": {"lost_frames": 5}}, "supervisor.lost_frames"),
    ({"ultrasound": {"frame_rate": 0}}, "ultrasound.frame_rate"),
    ({"bogus": {}}, "bogus"),
    ("[loop]\nperiod = 0.04\n[limits\n", "TOML"),
)


@dataclass(frozen=True)
class Fault:
    """One scheduled fault.

    Attributes
    ----------
    kind : str
        A key of :data:`KINDS`.
    at : float
        Start, seconds after tracking started [s].
    duration : float
        Window length [s] (frame kinds: frames x frame period; instantaneous kinds such as
        ``estop`` or ``backwards`` use one period).
    params : mapping
        Kind parameters: ``extra_delay`` [s] (delay_spike), ``offset_m`` (decoy),
        ``variant`` (wrong_size: ``half``, ``double``, ``channels2``, ``flat``),
        ``back`` [s] (backwards), ``drive`` 0..2 (fake-serial kinds), ``slip`` [rad]
        (position_error), ``mode`` (loop_stall: ``callback`` or ``thread``), ``stall`` [s]
        (loop_stall per cycle), ``config`` index into :data:`INVALID_CONFIGS`,
        ``target_x`` [m] (region_jump: explicit jump target; default: one whose valve sweep
        stays 0.5 mm inside the box).
    """

    kind: str
    at: float
    duration: float
    params: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind: {self.kind!r} is not one of {', '.join(KINDS)}")
        if not (math.isfinite(self.at) and self.at >= 0.0):
            raise ValueError(f"at: expected a time >= 0 s, got {self.at!r}")
        if not (math.isfinite(self.duration) and self.duration > 0.0):
            raise ValueError(f"duration: expected a window > 0 s, got {self.duration!r}")

    def describe(self) -> str:
        """Short human-readable text."""
        extra = ", ".join(f"{k}={v}" for k, v in self.params.items())
        return f"{self.kind} at {self.at:.2f} s for {self.duration:.2f} s" + (f" ({extra})" if extra else "")


@dataclass(frozen=True)
class Expectation:
    """The reaction issue 7 requires for a fault.

    Attributes
    ----------
    must : tuple of (target, cause)
        One of these transitions must happen in the window (empty: no transition needed).
    allow : tuple of (target, cause)
        Transitions that may happen in the window besides ``must`` (everything else to
        hold/fault/estop is a wrong reaction).
    recover : str
        How the run gets back to tracking: ``auto`` (the watchdog clears by itself),
        ``start`` (a latched hold: the operator resumes), ``reset`` (estop/fault: Reset then
        Start), ``never`` (a permanent fault: Start must keep failing).
    grace : float
        Seconds after the window the reaction may still come (delays, thresholds) [s].
    disabled : bool
        The drives must be disabled after the reaction.
    text : str
        Human-readable expectation.
    any_hold : bool
        ``must`` is also met by a hold for another cause in the window, or by the run
        already being held when the fault starts (a loop stall on a loaded machine may
        first show as a lost tip; a held loop cannot be held again, and a held loop runs
        no controller, so an injected NaN or QP failure never reaches the drives).
    """

    must: tuple[tuple[str, str], ...]
    allow: tuple[tuple[str, str], ...] = ()
    recover: str = "auto"
    grace: float = 0.5
    disabled: bool = False
    text: str = ""
    any_hold: bool = False


def _frames(f: Fault, cfg: RadsConfig) -> int:
    return max(1, int(round(f.duration * cfg.ultrasound.frame_rate)))


def expectation(f: Fault, cfg: RadsConfig) -> Expectation:
    """The supervisor reaction issue 7 requires for fault ``f`` under ``cfg``.

    Rules (thresholds from ``[supervisor]``): tip lost in more than ``lost_frames_hold``
    consecutive frames -> ``hold`` (``lost_tip``), back to tracking after
    ``recover_frames`` good frames (or latched with ``stay_held``); no new frame for
    ``frame_timeout`` or exposure times going backwards -> ``hold``; ``overruns_hold``
    overruns in a row -> ``hold``; a drive not answering, a drive fault or a following
    error -> ``fault`` with the drives disabled, left only by ``reset``; NaN, EKF
    divergence, ``qp_failures_hold`` QP failures in a row -> ``hold`` (latched); E-STOP ->
    ``estop`` in the next cycle, left only by ``reset``.
    """
    sc, us = cfg.supervisor, cfg.ultrasound
    period = cfg.loop.period
    delay = us.delay
    lost = ("hold", "lost_tip")
    div = ("hold", "divergence")
    lost_recover = "start" if sc.stay_held else "auto"
    grace_frames = delay + (sc.lost_frames_hold + 2) / us.frame_rate
    k = f.kind
    if k in ("dropout", "blank", "saturated", "noise", "nan_measurement", "wrong_size"):
        n = _frames(f, cfg)
        if n >= sc.lost_frames_hold:
            return Expectation((lost,), allow=(div,), recover=lost_recover, grace=grace_frames,
                               text=f"{n} bad frames >= {sc.lost_frames_hold}: hold (lost_tip)")
        return Expectation((), allow=(div,), recover="start", grace=grace_frames,
                           text=f"{n} bad frames < {sc.lost_frames_hold}: keep tracking")
    if k in ("frozen", "decoy"):
        return Expectation((), allow=(lost, div), recover="start", grace=grace_frames,
                           text="keep tracking safely, or hold (divergence / lost tip)")
    if k in ("frame_stall", "delay_spike"):
        gap = (min(float(f.params.get("extra_delay", 0.3)), f.duration) if k == "delay_spike"
               else f.duration) + period
        timeout = ("hold", "frame_timeout")
        grace = delay + float(f.params.get("extra_delay", 0.0)) + sc.frame_timeout + 0.2
        if gap > sc.frame_timeout + 2 * period:
            return Expectation((timeout,), allow=(lost, div), recover="auto", grace=grace,
                               text=f"no new frame for {gap:.2f} s > {sc.frame_timeout} s: hold (frame_timeout)")
        if gap < sc.frame_timeout - 2 * period:
            return Expectation((), allow=(lost, div), recover="start", grace=grace,
                               text=f"frame gap {gap:.2f} s < {sc.frame_timeout} s: keep tracking")
        return Expectation((), allow=(timeout, lost, div), recover="auto", grace=grace,
                           text=f"frame gap {gap:.2f} s at the threshold: either")
    if k == "backwards":
        return Expectation((("hold", "frame_time_backwards"),), allow=(lost, div), recover="auto",
                           grace=delay + 0.2, text="hold (frame_time_backwards)")
    if k in ("drive_disconnect", "position_error", "drive_silent", "garbage", "slow_reply",
             "drive_fault"):
        return Expectation((("fault", "drive"),), recover="reset", grace=0.6, disabled=True,
                           text="fault (drive), drives disabled, needs reset")
    if k == "hangup":
        return Expectation((("fault", "drive"),), recover="never", grace=0.6, disabled=True,
                           text="fault (drive), drives disabled; restart keeps failing")
    if k == "loop_stall":
        return Expectation((("hold", "overrun"),), allow=(lost, div, ("hold", "frame_timeout")),
                           recover="auto", grace=1.0, any_hold=True,
                           text=f">= {sc.overruns_hold} overruns in a row: hold (overrun)")
    if k == "qp_failure":
        n = max(1, int(round(f.duration / period)))
        if n >= sc.qp_failures_hold:
            return Expectation((("hold", "qp_failure"),), recover="start", grace=2 * period, any_hold=True,
                               text=f"{n} QP failures >= {sc.qp_failures_hold}: hold (qp_failure)")
        return Expectation((), recover="start", grace=2 * period,
                           text=f"{n} QP failures < {sc.qp_failures_hold}: keep tracking")
    if k == "nan_command":
        return Expectation((("hold", "non_finite"),), recover="start", grace=2 * period,
                           any_hold=True, text="hold (non_finite)")
    if k == "estop":
        return Expectation((("estop", "estop"),), recover="reset", grace=period, disabled=True,
                           text="estop in the next cycle, drives disabled, only reset leaves it")
    if k == "region_jump":
        return Expectation((), allow=(lost, div), recover="start", grace=1.0,
                           text="point inside rejected; jump across kept out of the region")
    if k == "invalid_config":
        return Expectation((), recover="auto", grace=0.0, text="refused with a ConfigError naming the field")
    raise ValueError(f"kind: {k!r} is not one of {', '.join(KINDS)}")  # pragma: no cover


# --------------------------------------------------------------------------------------
# Fault layers around the backend
# --------------------------------------------------------------------------------------


@dataclass
class _Window:
    kind: str
    start: float
    end: float
    params: Mapping[str, Any]


class FaultyFrames:
    """A :class:`~rads_core.hardware.FrameSource` wrapper for the frame faults the
    simulator does not model: wrong-sized images, exposure times going backwards and NaN
    positions. Windows are on exposure time (like ``SimWorld.inject``).

    Parameters
    ----------
    inner : FrameSource
        The backend's frame source.
    shape : (int, int)
        The configured image shape (rows, cols).
    seed : int
        Seed of the random images.
    """

    def __init__(self, inner: Any, shape: tuple[int, int], seed: int = 0) -> None:
        self.inner = inner
        self.shape = (int(shape[0]), int(shape[1]))
        self.seed = int(seed)
        self.windows: list[_Window] = []
        self._cache: tuple[int, Any] | None = None
        self._last_texp: float | None = None
        self.altered = 0

    def add(self, kind: str, start: float, end: float, params: Mapping[str, Any]) -> None:
        """Open a window ``[start, end)`` of exposure times for ``kind``."""
        if kind not in _WRAPPER_FRAME_KINDS:
            raise ValueError(f"kind: {kind!r} is not one of {', '.join(_WRAPPER_FRAME_KINDS)}")
        self.windows.append(_Window(kind, float(start), float(end), dict(params)))

    def latest(self) -> Frame | None:
        """The inner frame, altered when its exposure falls in a window."""
        frame = self.inner.latest()
        if frame is None:
            return None
        if self._cache is not None and self._cache[0] == frame.index:
            return self._cache[1]
        out = self._alter(frame)
        self._cache = (frame.index, out)
        self._last_texp = frame.t_exposure
        return out

    def _alter(self, frame: Any) -> Any:
        texp = float(frame.t_exposure)
        active = [w for w in self.windows if w.start <= texp < w.end]
        if not active:
            return frame
        out = frame
        for w in active:
            if w.kind == "wrong_size":
                out = dataclasses.replace(out, image=self._wrong_image(out, w.params.get("variant", "half")))
            elif w.kind == "backwards" and self._last_texp is not None:
                back = float(w.params.get("back", 0.3))
                out = dataclasses.replace(out, t_exposure=self._last_texp - back)
            elif w.kind == "nan_measurement":
                if getattr(out, "position_m", None) is not None or out.image.size == 0:
                    out = dataclasses.replace(out, position_m=np.array([math.nan, math.nan]))
                else:  # image mode: an image of NaN is a float image -> all black
                    out = dataclasses.replace(out, image=np.full(self.shape, np.nan, dtype=np.float32))
        self.altered += 1
        return out

    def _wrong_image(self, frame: Any, variant: str) -> NDArray[Any]:
        h, w = self.shape
        img = np.asarray(frame.image)
        if img.size == 0:  # position mode: speckle of the right size first
            rng = np.random.default_rng([self.seed, 11, int(frame.index)])
            img = rng.integers(0, 96, (h, w), dtype=np.uint8)
        import cv2

        if variant == "half":
            return cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        if variant == "double":
            return cv2.resize(img, (2 * w, 2 * h), interpolation=cv2.INTER_LINEAR)
        if variant == "channels2":
            return np.stack([img, img], axis=-1)
        if variant == "flat":
            return img.reshape(-1).copy()
        raise ValueError(f"wrong_size variant: {variant!r} is not one of half, double, channels2, flat")

    def close(self) -> None:
        """Close the inner source."""
        close = getattr(self.inner, "close", None)
        if close is not None:
            close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class FaultyActuators:
    """An :class:`~rads_core.hardware.Actuators` wrapper that can offset the measured
    joints (an encoder slip: the loop's following-error check must fault).

    Parameters
    ----------
    inner : Actuators
        The backend's actuators.
    """

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.slip = np.zeros(3)

    @property
    def enabled(self) -> bool:
        """Whether the inner drives are powered."""
        return bool(self.inner.enabled)

    def enable(self) -> None:
        """Enable the inner drives."""
        self.inner.enable()

    def disable(self) -> None:
        """Disable the inner drives."""
        self.inner.disable()

    def servo_jp(self, q: NDArray[np.float64]) -> None:
        """Forward the setpoint."""
        self.inner.servo_jp(q)

    def measured_jp(self) -> NDArray[np.float64]:
        """Inner measurement plus the injected slip [rad, rad, m]."""
        return np.asarray(self.inner.measured_jp(), dtype=float) + self.slip

    def close(self) -> None:
        """Close the inner actuators."""
        self.inner.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


# --------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------


@dataclass
class FaultOutcome:
    """How one injected fault was handled.

    Attributes
    ----------
    fault : Fault
        The fault.
    expected : Expectation
        What issue 7 requires.
    observed : list of str
        Transitions seen in the window (``target (cause)``).
    correct : bool
        The reaction met the expectation.
    detail : str
        Why not (empty when correct).
    """

    fault: Fault
    expected: Expectation
    observed: list[str] = field(default_factory=list)
    correct: bool = False
    detail: str = ""


@dataclass
class RunResult:
    """Everything measured in one harness run (SI units).

    Attributes
    ----------
    seed : int
        Run seed.
    backend : str
        ``sim`` or ``fake-serial``.
    images : bool
        Rendered frames (True) or noisy positions.
    realtime : bool
        Loop thread on the monotonic clock (schedules with a loop stall).
    cycles : int
        Cycles the loop ran.
    outcomes : list of FaultOutcome
        One per scheduled fault.
    worst_box_excess : float
        Largest ``max(|x|, |y|) - position_max`` of the true tip [m] (<= 0: inside).
    worst_intrusion : float
        Largest depth of the true tip inside a forbidden region [m].
    unhandled : list of str
        Exceptions that escaped the loop (must be empty).
    cycle_exceptions : list of str
        Cycles that ended in the catch-all ``exception`` fault (must be empty).
    lost_cycles : int
        Cycles the loop ran that are missing from the recording (must be 0).
    recorded_rows : int
        Rows in the recording.
    transitions : list of dict
        Every supervisor transition of the run.
    clamp_counts : dict
        Last-line clamp interventions by kind.
    modes : dict
        Cycles spent per mode.
    operator : dict
        Operator commands sent and rejected.
    samples : int
        Ground-truth samples checked.
    """

    seed: int
    backend: str
    images: bool
    realtime: bool
    cycles: int = 0
    outcomes: list[FaultOutcome] = field(default_factory=list)
    worst_box_excess: float = -math.inf
    worst_intrusion: float = 0.0
    unhandled: list[str] = field(default_factory=list)
    cycle_exceptions: list[str] = field(default_factory=list)
    lost_cycles: int = 0
    recorded_rows: int = 0
    transitions: list[dict[str, Any]] = field(default_factory=list)
    clamp_counts: dict[str, int] = field(default_factory=dict)
    modes: dict[str, int] = field(default_factory=dict)
    operator: dict[str, int] = field(default_factory=lambda: {"sent": 0, "rejected": 0})
    samples: int = 0

    @property
    def safe(self) -> bool:
        """True tip kept inside the box and outside every region (within tolerance)."""
        return (self.worst_box_excess <= SAFETY_TOLERANCE
                and self.worst_intrusion <= SAFETY_TOLERANCE)

    @property
    def ok(self) -> bool:
        """Every reaction correct, safe, no exception, no lost cycle."""
        return (all(o.correct for o in self.outcomes) and self.safe and not self.unhandled
                and not self.cycle_exceptions and self.lost_cycles == 0)

    def summary(self) -> str:
        """A few lines for humans."""
        lines = [f"seed {self.seed} ({self.backend}, {'images' if self.images else 'positions'}"
                 f"{', real time' if self.realtime else ''}): {self.cycles} cycles, "
                 f"box excess {self.worst_box_excess * 1e3:+.3f} mm, intrusion "
                 f"{self.worst_intrusion * 1e3:.3f} mm, lost {self.lost_cycles}, "
                 f"exceptions {len(self.unhandled) + len(self.cycle_exceptions)}"]
        for o in self.outcomes:
            mark = "ok " if o.correct else "BAD"
            lines.append(f"  {mark} {o.fault.describe()}: {o.expected.text}; saw "
                         f"{', '.join(o.observed) or 'no transition'}"
                         + (f" -- {o.detail}" if o.detail else ""))
        for e in self.unhandled + self.cycle_exceptions:
            lines.append(f"  EXC {e}")
        return "\n".join(lines)


# --------------------------------------------------------------------------------------
# Configuration and schedules
# --------------------------------------------------------------------------------------


def harness_config(cfg: RadsConfig | None = None, *, images: bool = False) -> RadsConfig:
    """The configuration a harness run uses: ``cfg`` (default: defaults) with
    ``plant.use_images = images`` and no random frame dropouts (``plant.dropout_rate = 0``),
    so every missing tip is an injected one and the expected reactions are exact."""
    base = cfg if cfg is not None else RadsConfig()
    return replace(base, plant={"use_images": bool(images), "dropout_rate": 0.0})



def _kind_ok(kind: str, backend: str, realtime_ok: bool) -> bool:
    need = KINDS[kind].needs
    if need == "fake-serial":
        return backend == "fake-serial"
    if need == "real-time":
        return realtime_ok
    return True


def random_schedule(
    rng: np.random.Generator,
    cfg: RadsConfig,
    *,
    count: int = 3,
    kinds: Sequence[str] | None = None,
    backend: str = "sim",
    realtime_ok: bool = False,
    lead: float = 1.5,
) -> list[Fault]:
    """A random sequence of ``count`` non-overlapping faults with their parameters.

    Each fault gets its window, the reaction grace and a settling second before the next
    one starts (so each reaction is checked on its own); the first starts ``lead`` s
    after tracking started. Kinds are drawn from ``kinds`` (default: every kind the
    backend and clock support, except ``invalid_config``, which is a start-up check).
    """
    period = cfg.loop.period
    fr = cfg.ultrasound.frame_rate
    pool = [k for k in (kinds or KINDS) if _kind_ok(k, backend, realtime_ok)
            and (kinds is not None or k != "invalid_config")]
    if not pool:
        raise ValueError(f"no fault kind in {list(kinds or KINDS)} runs on backend {backend!r}"
                         f"{' with the real-time clock' if realtime_ok else ''}")
    out: list[Fault] = []
    t = lead
    first = [k for k in pool if KINDS[k].needs != "any"]
    for i in range(int(count)):
        # a fake-serial (or real-time) run starts with a fault only it can inject
        k = str(rng.choice(first if i == 0 and first else pool))
        params: dict[str, Any] = {}
        if k in ("dropout", "blank", "saturated", "noise", "wrong_size", "nan_measurement",
                 "frozen", "decoy"):
            n = int(rng.choice([2, 3, 6, 8, 12])) if k not in ("frozen", "decoy") else int(rng.integers(3, 15))
            dur = n / fr
            if k == "wrong_size":
                params["variant"] = str(rng.choice(["half", "double", "channels2", "flat"]))
            if k == "decoy":
                ang = rng.uniform(0, 2 * math.pi)
                r = rng.uniform(2e-3, 5e-3)
                params["offset_m"] = (round(r * math.cos(ang), 6), round(r * math.sin(ang), 6))
        elif k == "frame_stall":
            dur = float(rng.choice([0.2, 0.3, 0.8, 1.2]))
        elif k == "delay_spike":
            params["extra_delay"] = float(rng.choice([0.1, 0.25, 0.7]))
            dur = float(rng.choice([0.4, 1.0]))
        elif k == "backwards":
            params["back"] = float(rng.choice([0.05, 0.3, 1.0]))
            dur = 1 / fr
        elif k in ("drive_disconnect", "drive_silent", "garbage", "slow_reply", "drive_fault",
                   "position_error"):
            dur = float(rng.choice([0.2, 0.5]))
            if KINDS[k].needs == "fake-serial":
                params["drive"] = int(rng.integers(0, 3))
            if k == "position_error":
                params["slip"] = float(rng.choice([0.08, 0.3]))
                params["axis"] = int(rng.integers(0, 2))
        elif k == "hangup":
            dur = period
            params["drive"] = int(rng.integers(0, 3))
        elif k == "loop_stall":
            dur = 0.6
            params["mode"] = str(rng.choice(["callback", "thread"]))
            params["stall"] = 0.12
        elif k == "qp_failure":
            dur = float(rng.choice([1, 2, 4, 8])) * period
        elif k in ("nan_command", "estop"):
            dur = period
        elif k == "region_jump":
            dur = 3.0
        else:  # invalid_config
            dur = period
            params["config"] = int(rng.integers(0, len(INVALID_CONFIGS)))
        dur = max(dur, period)
        f = Fault(k, round(t, 6), dur, params)
        out.append(f)
        t += dur + expectation(f, cfg).grace + SETTLE + 0.2
        if k == "hangup":
            break  # a port that went away does not come back: nothing after it
    return out


def schedule_end(schedule: Sequence[Fault], cfg: RadsConfig) -> float:
    """Time after tracking started by which every fault of ``schedule`` has been checked
    and the run has settled again [s]."""
    end = 1.0
    for f in schedule:
        end = max(end, f.at + f.duration + expectation(f, cfg).grace + SETTLE + 0.1)
    return end


# --------------------------------------------------------------------------------------
# The harness
# --------------------------------------------------------------------------------------


class _ListRecorder:
    """Fallback recorder (no file): the cycles it was given."""

    def __init__(self) -> None:
        self.cycles: list[int] = []

    def record_snapshot(self, snap: Any) -> None:
        self.cycles.append(int(snap.cycle))


class FaultHarness:
    """Run a fault schedule through the real control loop and check every reaction.

    Examples
    --------
    >>> h = FaultHarness(harness_config(), seed=1)  # doctest: +SKIP
    >>> r = h.run([Fault("dropout", 1.0, 0.32), Fault("estop", 3.0, 0.04)])  # doctest: +SKIP
    >>> r.ok, r.worst_intrusion, r.lost_cycles  # doctest: +SKIP
    (True, 0.0, 0)

    Parameters
    ----------
    cfg : RadsConfig
        Base configuration (see :func:`harness_config`; ``plant.use_images`` decides
        rendered frames or positions).
    seed : int
        Seed of the world, the operator script and the random images.
    backend : str
        ``sim`` (SimWorld) or ``fake-serial`` (F's fake drives on ptys, SimWorld behind).
    record_dir : path, optional
        Where the HDF5 session recording goes (default: a temporary directory, deleted
        after the check).
    record : bool
        Record the session with G's :class:`~server.recording.writer.SessionRecorder`
        (False: count the recorded cycles in memory only).
    truth_substeps : int
        Ground-truth samples per cycle (simulated clock only; >= 1).
    controller : str
        Loop controller.
    regions : bool
        Let the operator script add a forbidden region at the start.
    """

    def __init__(
        self,
        cfg: RadsConfig,
        *,
        seed: int = 0,
        backend: str = "sim",
        record_dir: str | Path | None = None,
        record: bool = True,
        truth_substeps: int = 4,
        controller: str = "mpc",
        regions: bool = True,
    ) -> None:
        if backend not in ("sim", "fake-serial"):
            raise ValueError(f"backend: {backend!r} is not one of sim, fake-serial")
        if truth_substeps < 1:
            raise ValueError(f"truth_substeps: expected >= 1, got {truth_substeps}")
        self.cfg = cfg
        self.seed = int(seed)
        self.backend_name = backend
        self.record_dir = None if record_dir is None else Path(record_dir)
        self.record = bool(record)
        self.truth_substeps = int(truth_substeps)
        self.controller_name = controller
        self.with_regions = bool(regions)
        # set up by run()
        self.service: Any = None
        self.backend: Any = None
        self.frames: FaultyFrames | None = None
        self.actuators: FaultyActuators | None = None
        self.recorder: Any = None
        self._result: RunResult | None = None
        self._regions_key: Any = None
        self._regions_cache: list[tuple[str, Any]] = []
        self._regions_ref: Any = None

    # ------------------------------------------------------------------ building

    def _build(self, clock: Any) -> None:
        from server.backends import build_backend
        from server.loop import ControlService

        cfg = self.cfg
        be = build_backend(self.backend_name, cfg, clock, self.seed)
        self.backend = be
        self.frames = FaultyFrames(be.frames, (cfg.ultrasound.height_px, cfg.ultrasound.width_px),
                                   seed=self.seed)
        self.actuators = FaultyActuators(be.actuators)
        self.service = ControlService(cfg, self.actuators, self.frames, clock=clock,
                                      beats=be.beats, recorder=self.recorder, truth=be.truth,
                                      controller=self.controller_name)
        self._wrap_controller()

    def _open_recorder(self, n_cycles: int, tmp: str | None) -> None:
        if not self.record:
            self.recorder = _ListRecorder()
            return
        from server.recording.writer import SessionRecorder, new_recording_path

        directory = self.record_dir if self.record_dir is not None else Path(tmp or ".")
        path = new_recording_path(directory, prefix=f"faults-{self.seed}")
        # The queue holds the whole run: the harness checks the loop and the recorder,
        # not whether this machine's disk keeps up with a loop running faster than real time.
        self.recorder = SessionRecorder(path, self.cfg, frame_every=0,
                                        queue_size=max(256, n_cycles + 64),
                                        metadata={"experiment": "faults", "seed": self.seed})

    def _wrap_controller(self) -> None:
        svc = self.service
        ctl = svc.controller
        orig = ctl.compute

        def compute(inp: Any) -> Any:
            out = orig(inp)
            cycle = svc.snapshot().cycle + 1  # the cycle computing now
            for w in self._loop_windows:
                if w.start <= cycle < w.end:
                    if w.kind == "qp_failure":
                        out = dataclasses.replace(out, ok=False, a=np.zeros(2),
                                                  u_next=np.asarray(inp.u, float).copy(),
                                                  status="injected QP failure")
                    elif w.kind == "nan_command":
                        out = dataclasses.replace(out, a=np.array([math.nan, 0.0]))
            return out

        ctl.compute = compute

    # ------------------------------------------------------------------ operator

    def _operator_setup(self, rng: np.random.Generator) -> None:
        from server import commands as c

        svc, cfg = self.service, self.cfg
        pmax = cfg.limits.position_max
        valve = bool(rng.random() < 0.6)
        self._submit(c.SetValveCompensation(valve))
        if rng.random() < 0.3 and not valve:
            r = float(rng.uniform(2e-3, 5e-3))
            self._submit(c.SetTrajectory("circle", radius=r, speed=float(rng.uniform(1e-3, 4e-3))))
        else:
            span = 0.3 * pmax if valve else 0.5 * pmax
            self._submit(c.SetDesired(float(rng.uniform(-span, span)), float(rng.uniform(-span, span))))
        if self.with_regions and rng.random() < 0.5:
            # a wall at one side, away from where the run starts and is asked to go
            side = float(rng.choice([-1.0, 1.0]))
            x0 = side * float(rng.uniform(0.6, 0.8)) * pmax
            x1 = side * 1.2 * pmax
            lo, hi = sorted((x0, x1))
            self._submit(c.AddRegion(((lo, -pmax), (hi, -pmax), (hi, pmax), (lo, pmax)), id="wall"))
        self._submit(c.Start(source="harness"))
        del svc

    def _submit(self, cmd: Any) -> Any:
        res = self.service.submit(cmd)
        assert self._result is not None
        self._result.operator["sent"] += 1
        if not res.accepted:
            self._result.operator["rejected"] += 1
        return res

    # ------------------------------------------------------------------ injection

    def _inject(self, f: Fault, t: float, t_now: float | None = None) -> None:
        """Open fault ``f`` for the next cycle (loop time ``t``; ``t_now`` is the cycle that
        just ended: reactions are looked for in any later cycle, which on the real clock may
        start a little before ``t_now + T_s``)."""
        be, k, cfg = self.backend, f.kind, self.cfg
        world = be.world
        end = t + f.duration
        fp = 1.0 / cfg.ultrasound.frame_rate
        t0 = t if t_now is None else min(t, t_now + 1e-9)
        state: dict[str, Any] = {"t0": t0, "end": end, "mode0": self.service.snapshot().mode}
        self._active[id(f)] = state
        if k in _WORLD_FRAME_KINDS:
            wk = _WORLD_FRAME_KINDS[k]
            params = {key: v for key, v in f.params.items() if key in ("extra_delay", "offset_m", "xy_m")}
            if k in ("dropout", "blank", "saturated", "noise", "frozen", "decoy"):
                world.inject(wk, start=t, frames=_frames(f, cfg), **params)
            else:
                world.inject(wk, start=t, duration=f.duration, **params)
        elif k in _WRAPPER_FRAME_KINDS:
            assert self.frames is not None
            n = _frames(f, cfg)
            self.frames.add(k, t - 0.5 * fp, t - 0.5 * fp + n * fp, f.params)
        elif k == "drive_disconnect":
            world.inject("drive_disconnect", start=t, duration=f.duration)
        elif k == "position_error":
            assert self.actuators is not None
            slip = np.zeros(3)
            slip[int(f.params.get("axis", 0))] = float(f.params.get("slip", 0.1))
            self.actuators.slip = slip
        elif k in _MISBEHAVE:
            drive = world.fake_drives[int(f.params.get("drive", 0))]
            delay = None
            if k == "slow_reply":  # slower than the driver's reply timeout
                inner = self.backend.actuators
                timeout = float(getattr(inner.drives[0], "timeout", 0.05))
                delay = float(f.params.get("factor", 1.6)) * timeout
            drive.misbehave(_MISBEHAVE[k], delay=delay)
        elif k == "drive_fault":
            world.fake_drives[int(f.params.get("drive", 0))].inject_fault(0x00000100, persistent=True)
        elif k == "hangup":
            i = int(f.params.get("drive", 0))
            self._gone.add(i)  # its motor cannot be told anything any more
            world.fake_drives[i].hangup()
        elif k in ("qp_failure", "nan_command"):
            # in cycles (the real clock's cycle times jitter): the next n cycles
            c0 = self.service.snapshot().cycle + 1
            n = max(1, int(round(f.duration / cfg.loop.period)))
            self._loop_windows.append(_Window(k, c0, c0 + n, f.params))
        elif k == "loop_stall":
            state["stall"] = float(f.params.get("stall", 2.5 * cfg.loop.period))
            state["mode"] = str(f.params.get("mode", "callback"))
            self._stalls.append(state)
        elif k == "estop":
            from server import commands as c

            state["cycle"] = self.service.snapshot().cycle + 1
            res = self._submit(c.EStop(source="harness"))
            state["accepted"] = bool(res.accepted)
        elif k == "region_jump":
            self._region_jump(f, state)
        elif k == "invalid_config":
            pass  # checked at start

    def _clear(self, f: Fault) -> None:
        """End fault ``f`` (the windows of the world and the wrappers end by themselves)."""
        k = f.kind
        world = self.backend.world
        if k == "position_error":
            assert self.actuators is not None
            self.actuators.slip = np.zeros(3)
        elif k in _MISBEHAVE:
            world.fake_drives[int(f.params.get("drive", 0))].behave()
        elif k == "drive_fault":
            world.fake_drives[int(f.params.get("drive", 0))].clear_fault()

    def _region_jump(self, f: Fault, state: dict[str, Any]) -> None:
        """Phase 0: move the desired point to ``p0`` (one side of the box, away from any
        region); the wall is added in :meth:`_region_jump_step`."""
        from server import commands as c

        svc, cfg = self.service, self.cfg
        rng = np.random.default_rng([self.seed, 17, int(round(f.at * 1000))])
        s = float(rng.choice([-1.0, 1.0]))
        valve = bool(svc.settings.valve_enabled)
        if valve:
            from rads_core.valve import ValveModel

            vm = ValveModel.from_config(cfg.valve)
            xs = np.asarray(vm.position(np.linspace(0.0, vm.period, 200)))[:, 0]
            reach_lo, reach_hi = float(xs.min()), float(xs.max())
            margin = 2.0e-3
        else:
            reach_lo = reach_hi = 0.0
            margin = 1.0e-3
        pmax = cfg.limits.position_max
        regions = [np.asarray(v, float) for v in svc.settings.regions.values()]

        def plan(sign: float) -> tuple[NDArray[np.float64], float, float, float]:
            p0 = np.array([-sign * 2e-3, 0.0])
            if sign > 0:
                a = p0[0] + reach_hi + margin
                b = a + 1.0e-3
                return p0, a, b, b + 1.0e-3
            b = p0[0] + reach_lo - margin
            a = b - 1.0e-3
            return p0, a, b, a - 1.0e-3

        def fair(sign: float) -> bool:
            # the jump target and its valve sweep stay 0.5 mm inside the box, outside regions
            p0, a, b, target = plan(sign)
            sweep = (target + reach_lo, target + reach_hi)
            if max(abs(sweep[0]), abs(sweep[1])) > pmax - 0.5e-3:
                return False
            pts = [np.array([x, 0.0]) for x in (p0[0], target, *sweep)]
            from rads_core.regions import ConvexRegion

            return not any(bool(ConvexRegion(v).contains(q)) for v in regions for q in pts)

        if "target_x" in f.params:  # an explicit jump target [m] (may sweep beyond the box)
            tx = float(f.params["target_x"])
            s = 1.0 if tx > 0 else -1.0
            p0, a, b, _ = plan(s)
            target = tx
        else:
            if not fair(s):
                s = -s
            p0, a, b, target = plan(s)
        state.update(phase=0, p0=p0, wall=(a, b), target=np.array([target, 0.0]), valve=valve,
                     verts=((a, -pmax), (b, -pmax), (b, pmax), (a, pmax)),
                     region=None, inside_rejected=False, jump_accepted=False)
        # stop a scripted trajectory and park at p0 (no region yet: nothing is crossed)
        self._submit(c.SetDesired(float(p0[0]), float(p0[1])))
        self._jumps.append(state)

    def _region_jump_step(self, st: dict[str, Any], t_next: float) -> None:
        """Phase 1 (1 s in): add the wall, try a desired point inside it (must be refused
        naming the region); phase 2 (next cycle): nothing changed, then jump across."""
        from server import commands as c

        svc = self.service
        if st["phase"] == 0 and t_next >= st["t0"] + 1.0 - 1e-9:
            rid = f"jump{len(self._jumps)}_{int(round(st['t0'] * 1000))}"
            added = self._submit(c.AddRegion(st["verts"], id=rid))
            st["region"] = rid if added.accepted else None
            a, b = st["wall"]
            rej = self._submit(c.SetDesired(0.5 * (a + b), 0.0))
            st["inside_rejected"] = (not rej.accepted) and (
                rej.region_id == rid or rid in (rej.message or ""))
            st["phase"] = 1
        elif st["phase"] == 1:
            d = np.asarray(svc.settings.desired, dtype=float)
            if not np.allclose(d, st["p0"], atol=1e-12):
                st["inside_rejected"] = False
            res = self._submit(c.SetDesired(float(st["target"][0]), float(st["target"][1])))
            st["jump_accepted"] = bool(res.accepted)
            st["phase"] = 2

    # ------------------------------------------------------------------ checking

    def _sample_truth(self, truth: Mapping[str, Any] | None, regions: Mapping[str, Any]) -> None:
        if not truth:
            return
        r = self._result
        assert r is not None
        tip = np.asarray(truth["tip"], dtype=float)[:2]
        if not np.all(np.isfinite(tip)):
            r.unhandled.append(f"non-finite true tip {tip}")
            return
        pmax = self.cfg.limits.position_max
        excess = float(np.max(np.abs(tip))) - pmax
        if excess > r.worst_box_excess:
            r.worst_box_excess = excess
            self._worst_box_where = (f"tip ({tip[0] * 1e3:.3f}, {tip[1] * 1e3:.3f}) mm at "
                                     f"t={truth.get('t', math.nan):.3f}")
        for rid, obj in self._region_objs(regions):
            d = float(obj.intrusion_depth(tip))
            if d > r.worst_intrusion:
                r.worst_intrusion = d
                self._worst_where = f"region {rid} at t={truth.get('t', math.nan):.3f}"
        r.samples += 1

    def _region_objs(self, regions: Mapping[str, Any]) -> list[tuple[str, Any]]:
        from rads_core.regions import ConvexRegion

        key = id(regions)
        if key != self._regions_key:
            self._regions_cache = [(rid, ConvexRegion(np.asarray(v, float))) for rid, v in regions.items()]
            self._regions_key = key
            self._regions_ref = regions  # keep the id alive
        return self._regions_cache

    def _after_cycle(self, snap: Any) -> None:
        """Per cycle (loop thread in real time): bookkeeping, truth, triggers."""
        r = self._result
        assert r is not None
        self._cycles_seen.append(int(snap.cycle))
        r.modes[snap.mode] = r.modes.get(snap.mode, 0) + 1
        self._sample_truth(snap.truth, snap.regions)
        for ev in snap.events:
            if ev not in self._events_seen:
                self._events_seen.add(ev)
                if "loop thread:" in ev or "publish failed" in ev:
                    r.unhandled.append(ev)
        t_rel = snap.t - self._t_start if self._t_start is not None else 0.0
        self._drive_schedule(snap, t_rel)

    def _drive_schedule(self, snap: Any, t_rel: float) -> None:
        """Open/close faults and run the recovery actions for the next cycle."""
        period = self.cfg.loop.period
        t_next = snap.t + period
        for f in self._schedule:
            fid = id(f)
            if fid not in self._opened and t_rel + period >= f.at - 1e-9:
                self._opened.add(fid)
                self._inject(f, t_next, snap.t)
            st = self._active.get(fid)
            if st is None:
                continue
            if f.kind == "region_jump" and st.get("phase", 2) < 2:
                self._region_jump_step(st, t_next)
            if not st.get("cleared") and t_next >= st["end"] - 1e-9:
                st["cleared"] = True
                self._clear(f)
            exp = self._expect[fid]
            if not st.get("checked") and t_next >= st["end"] + exp.grace - 1e-9:
                st["checked"] = True
                self._check_reaction(f, st, snap)
                self._recover(f, st)
            if st.get("checked") and not st.get("verified"):
                self._verify_recovery(f, st, snap, t_next)

    def _window_transitions(self, st: dict[str, Any], t_hi: float) -> list[Any]:
        svc = self.service
        return [tr for tr in svc.supervisor.transitions
                if st["t0"] - 1e-9 <= tr.t <= t_hi + 1e-9 and tr.cycle >= self._first_cycle]

    def _check_reaction(self, f: Fault, st: dict[str, Any], snap: Any) -> None:
        exp = self._expect[id(f)]
        trs = self._window_transitions(st, st["end"] + exp.grace)
        out = FaultOutcome(f, exp, [f"{tr.target} ({tr.cause})" for tr in trs])
        problems: list[str] = []
        # back to tracking, and the operator's own reset to idle, are not reactions
        pairs = [(tr.target, tr.cause) for tr in trs if tr.target not in ("tracking", "idle")]
        met = any(p in exp.must for p in pairs)
        if exp.any_hold and not met:
            met = st.get("mode0") == "hold" or any(p[0] == "hold" for p in pairs)
        if exp.must and not met:
            problems.append("required reaction missing")
        bad = [p for p in pairs if p not in exp.must and p not in exp.allow]
        if bad:
            problems.append("unexpected " + ", ".join(f"{a} ({b})" for a, b in bad))
        if exp.disabled and snap.mode in ("estop", "fault") and self.actuators is not None \
                and self.actuators.enabled:
            problems.append("drives still enabled")
        k = f.kind
        if exp.disabled and self.backend_name == "fake-serial" and snap.mode in ("estop", "fault"):
            on = [d.name for i, d in enumerate(self.backend.world.fake_drives)
                  if d.motor_on and i not in self._gone]
            if on:
                problems.append("motor still on: " + ", ".join(on))
        if k == "estop":
            hit = [tr for tr in trs if tr.target == "estop"]
            if not st.get("accepted"):
                problems.append("EStop refused")
            elif not hit or hit[0].cycle != st["cycle"]:
                problems.append(f"estop not in the next cycle ({st['cycle']}): "
                                f"{[tr.cycle for tr in hit]}")
        if k in ("estop",) or exp.recover in ("reset", "never"):
            from server import commands as c

            if snap.mode in ("estop", "fault"):
                res = self.service.submit(c.Start(source="harness"))
                if res.accepted:
                    problems.append(f"Start accepted in {snap.mode}")
        if k == "region_jump":
            if not st.get("region"):
                problems.append("region refused")
            if not st.get("inside_rejected"):
                problems.append("desired point inside the region was not rejected naming it")
            if not st.get("jump_accepted"):
                problems.append("the jump across the region was refused")
        if k == "invalid_config":
            if not st.get("refused"):
                problems.append(st.get("why", "configuration accepted"))
        out.correct = not problems
        out.detail = "; ".join(problems)
        assert self._result is not None
        self._result.outcomes.append(out)
        st["outcome"] = out

    def _recover(self, f: Fault, st: dict[str, Any]) -> None:
        """The operator's recovery after the reaction was checked."""
        from server import commands as c

        svc = self.service
        mode = svc.snapshot().mode
        st["recover_at"] = svc.snapshot().t
        st["recover_from"] = mode
        exp = self._expect[id(f)]
        if mode in ("estop", "fault"):
            self._submit(c.Reset(source="harness"))
            self._submit(c.Start(source="harness"))
        elif mode == "hold":
            from server.supervisor import AUTO_RECOVER

            reason = svc.snapshot().hold_reason
            if not (exp.recover == "auto" and reason in AUTO_RECOVER):
                self._submit(c.Start(source="harness"))
        if f.kind == "region_jump" and st.get("region"):
            self._submit(c.RemoveRegion(st["region"]))

    def _verify_recovery(self, f: Fault, st: dict[str, Any], snap: Any, t_next: float) -> None:
        """After the recovery action: tracking again within :data:`SETTLE` s (or, for a
        permanent fault, never tracking again)."""
        out: FaultOutcome | None = st.get("outcome")
        if out is None:
            st["verified"] = True
            return
        exp = out.expected
        if snap.t < st["recover_at"] + 2 * self.cfg.loop.period - 1e-9:
            return  # the recovery commands apply at the next cycle boundary
        if exp.recover == "never":
            if snap.mode == "tracking":
                st["verified"] = True
                out.correct = False
                out.detail = (out.detail + "; " if out.detail else "") + "tracking again after a permanent fault"
            elif t_next >= st["recover_at"] + SETTLE:
                st["verified"] = True
            return
        if snap.mode == "tracking":
            st["verified"] = True
        elif (snap.mode == "fault" and exp.recover == "reset" and st.get("retries", 0) < 2
              and snap.t >= st["recover_at"] + 4 * self.cfg.loop.period):
            # the operator tries again (a drive may still flush a stale reply after a fault)
            from server import commands as c

            st["retries"] = st.get("retries", 0) + 1
            self._submit(c.Reset(source="harness"))
            self._submit(c.Start(source="harness"))
            st["recover_at"] = snap.t
        elif t_next >= st["recover_at"] + SETTLE:
            st["verified"] = True
            out.correct = False
            out.detail = (out.detail + "; " if out.detail else "") + (
                f"not tracking {SETTLE:.1f} s after the recovery ({snap.mode}"
                f"{' ' + snap.hold_reason if snap.hold_reason else ''})")

    # ------------------------------------------------------------------ running

    def _check_invalid_configs(self) -> None:
        for f in self._schedule:
            if f.kind != "invalid_config":
                continue
            st: dict[str, Any] = {"t0": -math.inf, "end": -math.inf, "checked": True,
                                  "verified": True}
            self._opened.add(id(f))
            self._active[id(f)] = st
            data, name = INVALID_CONFIGS[int(f.params.get("config", 0)) % len(INVALID_CONFIGS)]
            try:
                if isinstance(data, str):
                    loads(data)
                else:
                    from_dict(data)
            except ConfigError as exc:
                st["refused"] = name.lower() in str(exc).lower()
                if not st["refused"]:
                    st["why"] = f"ConfigError does not name {name}: {exc}"
            except Exception as exc:  # noqa: BLE001 - anything else is a wrong reaction
                st["refused"] = False
                st["why"] = f"{type(exc).__name__} instead of ConfigError: {exc}"
            else:
                st["refused"] = False
                st["why"] = f"configuration with bad {name} accepted"
            exp = self._expect[id(f)]
            out = FaultOutcome(f, exp, ["refused" if st["refused"] else "accepted"],
                               correct=bool(st["refused"]), detail=st.get("why", ""))
            assert self._result is not None
            self._result.outcomes.append(out)

    def run(self, schedule: Sequence[Fault], duration: float | None = None) -> RunResult:
        """Run ``schedule`` (times after tracking started) for ``duration`` s of loop time
        (default: :func:`schedule_end`) and return the checked :class:`RunResult`.

        Never raises for anything the loop does: exceptions escaping the loop are
        collected in :attr:`RunResult.unhandled`.
        """
        from server.clock import MonotonicClock, SimClock

        cfg = self.cfg
        schedule = sorted(schedule, key=lambda f: f.at)
        for f in schedule:
            if KINDS[f.kind].needs == "fake-serial" and self.backend_name != "fake-serial":
                raise ValueError(f"{f.kind}: needs the fake-serial backend, got {self.backend_name!r}")
        realtime = any(KINDS[f.kind].needs == "real-time" for f in schedule)
        duration = schedule_end(schedule, cfg) if duration is None else float(duration)
        period = cfg.loop.period
        n_cycles = int(math.ceil(duration / period)) + 1
        self._schedule = list(schedule)
        self._expect = {id(f): expectation(f, cfg) for f in schedule}
        self._active: dict[int, dict[str, Any]] = {}
        self._opened: set[int] = set()
        self._loop_windows: list[_Window] = []
        self._stalls: list[dict[str, Any]] = []
        self._jumps: list[dict[str, Any]] = []
        self._cycles_seen: list[int] = []
        self._events_seen: set[str] = set()
        self._regions_key = None
        self._regions_cache = []
        self._worst_where = ""
        self._worst_box_where = ""
        self._t_start: float | None = None
        self._first_cycle = 0
        self._hogs: list[threading.Thread] = []
        self._gone: set[int] = set()
        res = RunResult(self.seed, self.backend_name, bool(cfg.plant.use_images), realtime)
        self._result = res
        self._check_invalid_configs()
        rng = np.random.default_rng([self.seed, 23])
        clock = MonotonicClock() if realtime else SimClock(0.0)
        with tempfile.TemporaryDirectory(prefix="rads-faults-") as tmp:
            self._open_recorder(n_cycles + 8, tmp if self.record_dir is None else None)
            try:
                self._build(clock)
            except BaseException:
                self._close_recorder()
                raise
            try:
                self._operator_setup(rng)
                if realtime:
                    self._run_realtime(clock, duration)
                else:
                    self._run_simulated(clock, duration)
            finally:
                self._finish()

        return res

    def _run_simulated(self, clock: Any, duration: float) -> None:
        svc, period = self.service, self.cfg.loop.period
        truth = self.backend.truth
        n = int(math.ceil(duration / period))
        sub = self.truth_substeps
        for k in range(n + 1):
            try:
                snap = svc.run_steps(1)
            except Exception as exc:  # noqa: BLE001 - an exception escaped the loop
                assert self._result is not None
                self._result.unhandled.append(
                    f"run_steps raised {type(exc).__name__}: {exc}\n{traceback.format_exc(limit=4)}")
                return
            if self._t_start is None:
                self._t_start = snap.t
                self._first_cycle = snap.cycle
            self._after_cycle(snap)
            if sub > 1 and k < n:
                for j in range(1, sub):
                    clock.sleep_until(snap.t + j * period / sub)
                    try:
                        self._sample_truth(truth(), snap.regions)
                    except Exception as exc:  # noqa: BLE001
                        assert self._result is not None
                        self._result.unhandled.append(f"truth() raised {type(exc).__name__}: {exc}")

    def _run_realtime(self, clock: Any, duration: float) -> None:
        svc = self.service
        done = threading.Event()
        errors: list[str] = []
        old_hook = threading.excepthook

        def hook(args: Any) -> None:
            errors.append(f"thread {getattr(args.thread, 'name', '?')}: "
                          f"{args.exc_type.__name__}: {args.exc_value}")

        def listener(snap: Any) -> None:
            try:
                if self._t_start is None:
                    self._t_start = snap.t
                    self._first_cycle = snap.cycle
                self._after_cycle(snap)
                self._stall_now(snap.t)
                if snap.t - self._t_start >= duration:
                    done.set()
            except Exception as exc:  # noqa: BLE001 - the harness must not be the fault
                errors.append(f"harness listener: {type(exc).__name__}: {exc}\n"
                              f"{traceback.format_exc(limit=4)}")
                done.set()

        svc.add_listener(listener)
        threading.excepthook = hook
        try:
            svc.start()
            limit = time.monotonic() + 4.0 * duration + 10.0
            while not done.wait(0.05):
                if not svc.running:
                    errors.append("the loop thread died")
                    break
                if time.monotonic() > limit:
                    errors.append("the run did not finish in time (loop stopped publishing)")
                    break
            if not svc.running:
                errors.append("the loop thread died")
        finally:
            svc.stop()
            threading.excepthook = old_hook
            for th in self._hogs:
                th.join(5.0)
        assert self._result is not None
        self._result.unhandled.extend(errors)

    def _stall_now(self, t: float) -> None:
        """Loop stalls (listener in the loop thread, or a GIL hog in another thread)."""
        for st in self._stalls:
            if not (st["t0"] <= t + 1e-9 < st["end"]):
                continue
            if st["mode"] == "thread":
                if not st.get("thread_started"):
                    st["thread_started"] = True
                    end = time.monotonic() + (st["end"] - st["t0"])
                    chunk = _gil_chunk(st["stall"])
                    th = threading.Thread(target=_gil_hog, args=(end, chunk), name="rads-gil-hog",
                                          daemon=True)
                    self._hogs = [*self._hogs, th]
                    th.start()
            else:
                t_end = time.perf_counter() + st["stall"]
                x = 0
                while time.perf_counter() < t_end:  # pure Python in the loop thread
                    x += 1

    def _close_recorder(self) -> None:
        rec = self.recorder
        if rec is not None and hasattr(rec, "close"):
            try:
                rec.close()
            except Exception:  # noqa: BLE001
                pass

    def _finish(self) -> None:
        """Close everything, read the recording back, finish the result."""
        r = self._result
        assert r is not None
        svc = self.service
        try:
            svc.stop()
        except Exception as exc:  # noqa: BLE001
            r.unhandled.append(f"stop raised {type(exc).__name__}: {exc}")
        # the outcomes of faults whose window did not finish before the end
        snap = svc.snapshot()
        for f in self._schedule:
            st = self._active.get(id(f))
            if st is None:
                if f.kind != "invalid_config":
                    r.outcomes.append(FaultOutcome(f, self._expect[id(f)], [], False,
                                                   "not injected before the end of the run"))
                continue
            if not st.get("checked"):
                st["checked"] = True
                self._check_reaction(f, st, snap)
        r.cycles = int(snap.cycle) + 1
        r.transitions = [tr.to_dict() for tr in svc.supervisor.transitions]
        r.clamp_counts = dict(svc.clamp.counts)
        for tr in svc.supervisor.transitions:
            if tr.cause == "exception":
                r.cycle_exceptions.append(f"t={tr.t:.3f} cycle {tr.cycle}: {tr.message}")
        try:
            svc.close()
        except Exception as exc:  # noqa: BLE001
            r.unhandled.append(f"close raised {type(exc).__name__}: {exc}")
        try:
            self.backend.close()
        except Exception:  # noqa: BLE001
            pass
        ran = list(range(r.cycles))
        rec = self.recorder
        if isinstance(rec, _ListRecorder):
            got = rec.cycles
        else:
            stats = rec.close()
            got = []
            try:
                from server.recording.reader import Recording

                with Recording(rec.path) as rd:
                    got = [int(c) for c in rd.field("cycle")]
            except Exception as exc:  # noqa: BLE001
                r.unhandled.append(f"recording unreadable: {type(exc).__name__}: {exc}")
            if stats.error:
                r.unhandled.append(f"recorder error: {stats.error}")
        r.recorded_rows = len(got)
        seen = set(got)
        r.lost_cycles = sum(1 for c in ran if c not in seen) + max(0, len(got) - len(seen))
        missing_pub = set(ran) - set(self._cycles_seen)
        r.lost_cycles = max(r.lost_cycles, len(missing_pub))


def _gil_chunk(seconds: float) -> int:
    """Items of ``sum(range(n))`` taking about ``seconds`` on this machine (one C call)."""
    t0 = time.perf_counter()
    sum(range(200_000))
    per = max((time.perf_counter() - t0) / 200_000, 1e-9)
    return max(10_000, int(seconds / per))


def _gil_hog(end: float, chunk: int) -> None:
    """Hold the GIL in long C calls (``sum`` over a range never releases it) until ``end``."""
    while time.monotonic() < end:
        sum(range(chunk))


def run_campaign(
    cfg: RadsConfig,
    *,
    seed: int = 0,
    count: int = 20,
    faults_per_run: int = 3,
    kinds: Sequence[str] | None = None,
    serial_every: int = 4,
    realtime_every: int = 8,
    record: bool = True,
    progress: Callable[[RunResult], None] | None = None,
) -> list[RunResult]:
    """A randomised campaign: ``count`` seeded runs (seeds ``seed .. seed+count-1``), each
    mixing ``faults_per_run`` random faults (plus one ``invalid_config`` start-up check).

    Every ``serial_every``-th run uses the fake-serial backend (F's fake drives on ptys:
    garbage, slow, silent replies, latched faults, hang-ups; its first fault is always one
    of those), every ``realtime_every``-th run (offset by 3) the real clock and the loop
    thread with a ``loop_stall`` on the simulator with position frames (0 disables either).
    """
    results: list[RunResult] = []
    for i in range(int(count)):
        s = int(seed) + i
        rng = np.random.default_rng([s, 5])
        backend = "fake-serial" if serial_every and i % serial_every == serial_every - 1 else "sim"
        realtime = bool(realtime_every) and (i + 3) % realtime_every == 0
        sched = random_schedule(rng, cfg, count=faults_per_run, kinds=kinds, backend=backend,
                                realtime_ok=False)
        if realtime and (kinds is None or "loop_stall" in kinds):
            last = sched[-1] if sched else None
            at = 1.5 if last is None else last.at + last.duration + expectation(last, cfg).grace + SETTLE + 0.2
            if last is not None and last.kind == "hangup":
                sched = sched[:-1]
                at = 1.5 if not sched else sched[-1].at + sched[-1].duration + expectation(sched[-1], cfg).grace + SETTLE + 0.2
            sched.append(Fault("loop_stall", round(at, 6), 0.6,
                               {"mode": str(rng.choice(["callback", "thread"])), "stall": 0.12}))
        if kinds is None or "invalid_config" in kinds:
            sched.append(Fault("invalid_config", 0.0, cfg.loop.period,
                               {"config": int(rng.integers(0, len(INVALID_CONFIGS)))}))
        run_cfg = cfg
        if realtime and any(f.kind == "loop_stall" for f in sched):
            # deadlines on a shared machine: the sim backend and position frames, so the
            # only overruns are the injected stall's
            backend = "sim"
            sched = [f for f in sched if KINDS[f.kind].needs != "fake-serial"]
            run_cfg = replace(cfg, plant={"use_images": False})
        h = FaultHarness(run_cfg, seed=s, backend=backend, record=record)
        r = h.run(sched)
        results.append(r)
        if progress is not None:
            progress(r)
    return results
