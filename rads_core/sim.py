"""Simulation world: the "mocked hardware" behind the hardware protocols.

:class:`SimWorld` implements :class:`~rads_core.hardware.Actuators`,
:class:`~rads_core.hardware.FrameSource` and :class:`~rads_core.hardware.BeatSource` on top of
:class:`~rads_core.plant.SimulatedPlant` (physics) and
:class:`~rads_core.heart.TrueValveMotion` (the patient's valve). It has no thread and does no
I/O: every call first integrates the physics lazily up to ``now()`` with a fixed substep
(``plant.substep``), so a simulated clock gives a deterministic run for a seed and a real
clock (``time.monotonic``) gives a live simulator.

Frames
------
Frame ``n`` is exposed at ``t0 + n / frame_rate`` (``t0`` = ``now()`` at construction); the
true tip is sampled at the first substep at or after that time. It becomes available
``ultrasound.delay`` later; :meth:`SimWorld.latest` returns the newest available frame as a
:class:`SimFrame`:

* ``plant.use_images = true``: ``image`` is a synthetic B-mode frame rendered by
  :class:`rads_core.ultrasound.UltrasoundRenderer` (speckle, clutter, smear with the tip
  velocity, fading with the out-of-plane distance); ``position_m`` is None. The loop segments
  the image itself.
* ``plant.use_images = false``: ``image`` is an empty ``(0, 0)`` uint8 array and
  ``position_m`` carries the measured tip ``(x, y)`` [m] = true tip + N(0, position_noise^2),
  or None when the tip is not detected. The loop uses ``position_m`` when ``image.size == 0``.
  The tip is not detected when its echo visibility (the renderer's Gaussian beam profile,
  FWHM ``slice_thickness``, times its speed fade) is below 0.1; the noise grows as
  ``1/sqrt(visibility)``.

With probability ``plant.dropout_rate`` a frame shows no tip (image: rendered without the
sheath; positions: ``position_m = None``). ``truth_tip_m`` and ``out_of_plane_m`` on the frame
are ground truth for evaluation only; a controller must not use them.

Fault hooks
-----------
:meth:`SimWorld.inject` ``(kind, start=None, duration=None, frames=None, **params)`` opens a
window ``[start, start + duration)`` on the loop clock (default start: now; ``frames=n``: the
next ``n`` exposures; neither ``duration`` nor ``frames``: until :meth:`SimWorld.clear`). It
returns an id for :meth:`SimWorld.clear`; :meth:`SimWorld.active_faults` lists the open
windows. Frame faults apply to frames *exposed* in the window:

=================  ==========================================================================
``dropout``        no tip in the frame (as a random dropout)
``frame_drop``     frames are not delivered at all (``latest`` keeps the older frame)
``blank``          all-black image (positions: not detected)
``saturated``      all-white image (positions: not detected)
``noise``          uniform random image (positions: not detected)
``frozen``         the grabber repeats the last frame before the window (new index/time)
``delay_spike``    extra delay ``extra_delay`` [s] (default 0.3)
``decoy``          a bright tip-like arc at ``xy_m`` (absolute) or ``offset_m`` (from the
                   true tip, default (3 mm, 0)); positions: the detector reports the decoy
``drive_disconnect``  (loop time window) every actuator call raises DriveFault; the drives
                   keep their last setpoint
=================  ==========================================================================

Public methods are serialised by a lock, so a fault harness or a viewer may call
:meth:`SimWorld.inject` / :meth:`SimWorld.truth` from another thread while the loop runs.
The physics substep does no kinematics (only motors, backlash, stage); the kinematics of the
true geometry is evaluated per exposed frame and per :meth:`SimWorld.truth` call.
"""

from __future__ import annotations

import functools
import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar, cast

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from rads_core.config import RadsConfig
from rads_core.hardware import DriveFault, Frame
from rads_core.heart import TrueValveMotion
from rads_core.kinematics import SheathGeometry, input_from_pulleys, input_to_tip
from rads_core.plant import SimulatedPlant
from rads_core.ultrasound import UltrasoundRenderer, px_from_m
from rads_core.valve import ValveModel

__all__ = ["SimFrame", "SimWorld", "FAULT_KINDS", "DETECTION_VISIBILITY"]

FAULT_KINDS = (
    "dropout",
    "frame_drop",
    "blank",
    "saturated",
    "noise",
    "frozen",
    "delay_spike",
    "decoy",
    "drive_disconnect",
)

#: Position mode: below this echo visibility the tip is not detected.
DETECTION_VISIBILITY = 0.1

_EMPTY_IMAGE = np.zeros((0, 0), dtype=np.uint8)
_EMPTY_IMAGE.setflags(write=False)


_F = TypeVar("_F", bound=Callable[..., Any])


def _locked(method: _F) -> _F:
    """Serialise a public SimWorld call (the loop thread and, e.g., a fault harness)."""

    @functools.wraps(method)
    def wrapper(self: SimWorld, *args: Any, **kwargs: Any) -> Any:
        with self._lock:
            return method(self, *args, **kwargs)

    return cast(_F, wrapper)


@dataclass(frozen=True)
class SimFrame(Frame):
    """A simulated frame: a :class:`~rads_core.hardware.Frame` plus simulation extras.

    Attributes
    ----------
    position_m : ndarray (2,) or None
        Position mode only: the measured tip ``(x, y)`` [m], None when not detected. Always
        None in image mode (segment ``image`` instead).
    truth_tip_m : ndarray (2,) or None
        True tip ``(x, y)`` [m] at exposure (evaluation only).
    out_of_plane_m : float
        True out-of-plane distance of the tip at exposure [m] (evaluation only).
    fault : str
        Injected fault kinds affecting this frame, comma separated ("" for none).
    """

    position_m: NDArray[np.float64] | None = None
    truth_tip_m: NDArray[np.float64] | None = None
    out_of_plane_m: float = 0.0
    fault: str = ""


@dataclass
class _Exposure:
    index: int
    t_exposure: float
    t_available: float
    tip_xy: NDArray[np.float64]
    velocity_xy: NDArray[np.float64]
    out_of_plane: float
    tip_shown: bool
    position: NDArray[np.float64] | None
    faults: tuple[str, ...]
    params: dict[str, Any]
    frozen_from: _Exposure | None


@dataclass
class _Fault:
    kind: str
    start: float
    end: float
    params: dict[str, Any]


class SimWorld:
    """Simulated sheath, stage, probe and patient behind the hardware protocols.

    Parameters
    ----------
    cfg : RadsConfig
        Uses ``geometry``, ``plant``, ``limits``, ``ultrasound``, ``valve`` and ``heart``.
    now : callable () -> float
        The loop clock [s]; ``now()`` at construction is the simulation's time origin.
    seed : int, optional
        Seed of every random stream (default ``cfg.plant.seed``). Streams are keyed by frame
        index, so the result does not depend on which frames are fetched.
    """

    def __init__(self, cfg: RadsConfig, now: Callable[[], float], seed: int | None = None) -> None:
        if not isinstance(cfg, RadsConfig):
            raise TypeError(f"cfg: expected RadsConfig, got {type(cfg).__name__}")
        if not callable(now):
            raise TypeError("now: expected a callable returning the loop time [s]")
        self.cfg = cfg
        self._lock = threading.RLock()
        self._now = now
        self.seed = int(cfg.plant.seed if seed is None else seed)
        self.t0 = float(now())
        self.geometry = SheathGeometry.from_config(cfg.geometry)
        self.plant = SimulatedPlant(self.geometry, cfg.plant, cfg.limits)
        self.valve_model = ValveModel.from_config(cfg.valve)
        self.heart = TrueValveMotion(self.valve_model, cfg.heart, self.seed)
        self.dt = cfg.plant.substep
        self.frame_period = 1.0 / cfg.ultrasound.frame_rate
        self._k = 0  # substeps integrated
        self._next_frame = 0
        # Frames waiting for / past their arrival: keep enough for the longest delay spike.
        self._exposures: deque[_Exposure] = deque()
        self._last_unfrozen: _Exposure | None = None
        self._renderer: UltrasoundRenderer | None = None
        self._delivered: SimFrame | None = None
        self._faults: list[_Fault] = []
        self._enabled = False
        self._closed = False
        self._prev_tendon = self.plant.tendon
        self.stats = {
            "frames_exposed": 0,
            "frames_without_tip": 0,
            "frames_rendered": 0,
            "ignored_commands": 0,
            "drive_faults": 0,
        }
        self._capture_due()

    # ------------------------------------------------------------------ time
    @property
    def t(self) -> float:
        """Simulated time integrated so far, on the loop clock [s]."""
        return self.t0 + self._k * self.dt

    def _advance(self) -> float:
        now = float(self._now())
        target = int(math.floor((now - self.t0) / self.dt + 1e-9))
        while self._k < target:
            # run to the next exposure (or the target); keep the tendons of the substep
            # before it for the tip velocity (motion smear)
            stop = min(target, self._exposure_substep(self._next_frame))
            n = stop - self._k
            if n > 1:
                self.plant.run(n - 1, self.dt)
            self._prev_tendon = self.plant.tendon
            self.plant.run(1, self.dt)
            self._k = stop
            self._capture_due()
        return now

    def _exposure_substep(self, n: int) -> int:
        return int(math.ceil(n * self.frame_period / self.dt - 1e-9))

    def _capture_due(self) -> None:
        while self._exposure_substep(self._next_frame) <= self._k:
            self._capture(self._next_frame)
            self._next_frame += 1

    def _tip_of_tendon(self, tendon: NDArray[np.float64]) -> NDArray[np.float64]:
        psi = self.plant._crosstalk @ tendon
        u = input_from_pulleys(self.plant.geometry, psi, "curvature")
        return np.asarray(input_to_tip(self.plant.geometry, u, "curvature"), dtype=float)

    def _capture(self, n: int) -> None:
        us = self.cfg.ultrasound
        t_exp = self.t0 + n * self.frame_period
        tip = self._tip_of_tendon(self.plant.tendon)
        if self._k > 0:
            prev = self._tip_of_tendon(self._prev_tendon)
            vel = (tip[:2] - prev[:2]) / self.dt
        else:
            vel = np.zeros(2)
        oop = float(tip[2] + self.plant.stage_z - self.plant.z_plane)
        faults = [f for f in self._faults if f.kind != "drive_disconnect" and f.start <= t_exp < f.end]
        kinds = tuple(f.kind for f in faults)
        params: dict[str, Any] = {}
        for f in faults:
            params.update(f.params)
        extra = sum(float(f.params.get("extra_delay", 0.3)) for f in faults if f.kind == "delay_spike")
        rng = np.random.default_rng([self.seed, 7, n])
        dropped = bool(rng.random() < self.cfg.plant.dropout_rate) or "dropout" in kinds
        noise = rng.standard_normal(2)
        position: NDArray[np.float64] | None = None
        if not self.cfg.plant.use_images and not dropped:
            sigma_z = us.slice_thickness / 2.3548
            speed = float(np.hypot(vel[0], vel[1]))
            vis = math.exp(-0.5 * (oop / sigma_z) ** 2) / (1.0 + (speed / us.fade_speed) ** 4)
            if vis >= DETECTION_VISIBILITY:
                position = tip[:2] + noise * (self.cfg.plant.position_noise / math.sqrt(vis))
        frozen_from = None
        if "frozen" in kinds:
            frozen_from = self._last_unfrozen
        self._exposures.append(
            _Exposure(
                index=n,
                t_exposure=t_exp,
                t_available=t_exp + us.delay + extra,
                tip_xy=tip[:2].copy(),
                velocity_xy=vel,
                out_of_plane=oop,
                tip_shown=not dropped,
                position=position,
                faults=kinds,
                params=params,
                frozen_from=frozen_from,
            )
        )
        if "frozen" not in kinds:
            self._last_unfrozen = self._exposures[-1]
        if len(self._exposures) > 1000:  # nobody fetches frames: keep memory bounded
            self._exposures.popleft()
        self.stats["frames_exposed"] += 1
        if dropped or (not self.cfg.plant.use_images and position is None):
            self.stats["frames_without_tip"] += 1

    # ------------------------------------------------------------------ frames
    @_locked
    def latest(self) -> SimFrame | None:
        """The newest frame whose exposure + delay <= now (FrameSource), or None yet."""
        now = self._advance()
        best: _Exposure | None = None
        for e in self._exposures:
            if e.t_available <= now + 1e-12 and "frame_drop" not in e.faults:
                if best is None or e.index > best.index:
                    best = e
        if best is None:
            return self._delivered
        # Older exposures can never be the newest again: drop them (keeps the scan short).
        while self._exposures and self._exposures[0].index <= best.index:
            self._exposures.popleft()
        if self._delivered is not None and self._delivered.index >= best.index:
            return self._delivered
        self._delivered = self._make_frame(best)
        return self._delivered

    def _make_frame(self, e: _Exposure) -> SimFrame:
        content = e if e.frozen_from is None else e.frozen_from
        kinds = set(e.faults)
        blanked = kinds & {"blank", "saturated", "noise"}
        position = content.position
        if blanked:
            position = None
        if "decoy" in kinds and not blanked:
            decoy = self._decoy_xy(e)
            if not self.cfg.plant.use_images:
                position = decoy
        if self.cfg.plant.use_images:
            image = self._render(content, e, decoy_xy=self._decoy_xy(e) if "decoy" in kinds else None)
        else:
            image = _EMPTY_IMAGE
        return SimFrame(
            image=image,
            t_exposure=e.t_exposure,
            index=e.index,
            position_m=None if position is None else position.copy(),
            truth_tip_m=e.tip_xy.copy(),
            out_of_plane_m=e.out_of_plane,
            fault=",".join(e.faults),
        )

    def _decoy_xy(self, e: _Exposure) -> NDArray[np.float64]:
        if "xy_m" in e.params:
            return np.asarray(e.params["xy_m"], dtype=float).reshape(2)
        offset = np.asarray(e.params.get("offset_m", (0.003, 0.0)), dtype=float).reshape(2)
        return e.tip_xy + offset

    def _render(
        self, content: _Exposure, e: _Exposure, decoy_xy: NDArray[np.float64] | None
    ) -> NDArray[np.uint8]:
        us = self.cfg.ultrasound
        kinds = set(e.faults)
        shape = (us.height_px, us.width_px)
        if "blank" in kinds:
            return np.zeros(shape, np.uint8)
        if "saturated" in kinds:
            return np.full(shape, 255, np.uint8)
        if "noise" in kinds:
            return np.random.default_rng([self.seed, 9, e.index]).integers(0, 256, shape, dtype=np.uint8)
        if self._renderer is None:
            self._renderer = UltrasoundRenderer(us, self.cfg.geometry.sheath_radius, seed=self.seed)
        img, _ = self._renderer.render(
            content.tip_xy,
            rng=np.random.default_rng([self.seed, 8, content.index]),
            out_of_plane_m=content.out_of_plane,
            speed_m_s=content.velocity_xy,
            sheath_visible=content.tip_shown,
        )
        self.stats["frames_rendered"] += 1
        if decoy_xy is not None:
            img = img.copy() if not img.flags.writeable else img
            c = px_from_m(us, decoy_xy)
            r = self.cfg.geometry.sheath_radius / us.pixel_spacing
            thick = max(2, int(round(0.25 * r)))
            cv2.ellipse(
                img, (int(round(c[0])), int(round(c[1]))), (int(round(r)), int(round(r))),
                0.0, 180.0, 360.0, 235, thick, cv2.LINE_AA,
            )
        return img

    # ------------------------------------------------------------------ actuators
    def _check_drive(self, now: float) -> None:
        if self._closed:
            raise DriveFault("simulated drives: closed")
        for f in self._faults:
            if f.kind == "drive_disconnect" and f.start <= now < f.end:
                self.stats["drive_faults"] += 1
                raise DriveFault("simulated drives: disconnected (injected fault)")

    @_locked
    def enable(self) -> None:
        """Power the drives; they hold the present position until commanded."""
        now = self._advance()
        self._check_drive(now)
        self.plant.command(self.plant.motor)
        self._enabled = True

    @_locked
    def disable(self) -> None:
        """Power off: the motors stop where they are (gearhead friction); never raises."""
        try:
            self._advance()
        except Exception:  # noqa: BLE001 - disable must never raise
            pass
        self._enabled = False
        self.plant.hold()

    @property
    def enabled(self) -> bool:
        """Whether the drives are powered."""
        return self._enabled

    @_locked
    def servo_jp(self, q: NDArray[np.float64]) -> None:
        """Joint setpoint ``[psi_x rad, psi_y rad, z_stage m]``; ignored (and counted in
        ``stats["ignored_commands"]``) while disabled; stage clipped to ``limits.stage_travel``.

        Raises
        ------
        DriveFault
            Injected disconnect or closed world.
        ValueError
            ``q`` not of shape (3,) or not finite.
        """
        now = self._advance()
        self._check_drive(now)
        if not self._enabled:
            self.stats["ignored_commands"] += 1
            return
        self.plant.command(q)

    @_locked
    def measured_jp(self) -> NDArray[np.float64]:
        """Encoder positions ``[psi_x, psi_y, z_stage]`` (motor side, before the backlash)."""
        now = self._advance()
        self._check_drive(now)
        return self.plant.motor.copy()

    @_locked
    def close(self) -> None:
        """Disable; later actuator calls raise DriveFault."""
        self.disable()
        self._closed = True

    # ------------------------------------------------------------------ beats
    @_locked
    def last_beat(self) -> float | None:
        """Time of the most recent R-wave on the loop clock [s] (BeatSource)."""
        now = self._advance()
        tb = self.heart.last_beat(now - self.t0)
        return None if tb is None else self.t0 + tb

    # ------------------------------------------------------------------ truth
    @_locked
    def valve_position(self, t: ArrayLike) -> NDArray[np.float64]:
        """True valve position at loop times ``t`` [m], shape ``t.shape + (2,)``."""
        return self.heart.position(np.asarray(t, dtype=float) - self.t0)

    @_locked
    def truth(self) -> dict[str, Any]:
        """Ground truth now: ``t``, ``tip`` (3,) base frame incl. stage, ``tip_sheath`` (3,),
        ``valve`` (2,), ``stage_z``, ``out_of_plane``, ``motor`` (3,), ``tendon`` (2,) — SI."""
        now = self._advance()
        tip_s = self._tip_of_tendon(self.plant.tendon)
        tip_w = tip_s.copy()
        tip_w[2] += self.plant.stage_z
        return {
            "t": now,
            "tip": tip_w,
            "tip_sheath": tip_s,
            "valve": self.valve_position(now),
            "stage_z": self.plant.stage_z,
            "out_of_plane": float(tip_w[2] - self.plant.z_plane),
            "motor": self.plant.motor.copy(),
            "tendon": self.plant.tendon.copy(),
        }

    # ------------------------------------------------------------------ faults
    @_locked
    def inject(
        self,
        kind: str,
        *,
        start: float | None = None,
        duration: float | None = None,
        frames: int | None = None,
        **params: Any,
    ) -> int:
        """Open a fault window (see the module docstring); returns its id for :meth:`clear`.

        Parameters
        ----------
        kind : str
            One of :data:`FAULT_KINDS`.
        start : float, optional
            Loop time the window opens [s] (default: now).
        duration : float, optional
            Window length [s]; ``frames`` gives it in frame periods; neither: forever.
        **params
            ``extra_delay`` (delay_spike), ``xy_m`` or ``offset_m`` (decoy).
        """
        if kind not in FAULT_KINDS:
            raise ValueError(f"kind: {kind!r} is not one of {', '.join(FAULT_KINDS)}")
        allowed = {"delay_spike": {"extra_delay"}, "decoy": {"xy_m", "offset_m"}}.get(kind, set())
        unknown = set(params) - allowed
        if unknown:
            raise ValueError(
                f"inject({kind!r}): unknown parameter(s) {sorted(unknown)} (allowed: {sorted(allowed)})"
            )
        if duration is not None and frames is not None:
            raise ValueError("inject: give duration or frames, not both")
        now = self._advance()
        t_start = now if start is None else float(start)
        if frames is not None:
            if frames < 1:
                raise ValueError(f"frames: must be >= 1, got {frames}")
            length = frames * self.frame_period
            # a window of n frames covers the next n exposures (from now or from start)
            if start is None:
                first = self._next_frame
            else:
                first = math.ceil((t_start - self.t0) / self.frame_period - 1e-9)
            t_start = self.t0 + (first - 0.5) * self.frame_period
        elif duration is not None:
            if not duration > 0.0:
                raise ValueError(f"duration: must be > 0 s, got {duration!r}")
            length = float(duration)
        else:
            length = math.inf
        if kind == "delay_spike":
            extra = float(params.get("extra_delay", 0.3))
            if not (math.isfinite(extra) and extra >= 0.0):
                raise ValueError(f"extra_delay: must be a finite delay >= 0 s, got {extra!r}")
            params["extra_delay"] = extra
        for key in ("xy_m", "offset_m"):
            if key in params:
                arr = np.asarray(params[key], dtype=float)
                if arr.shape != (2,) or not np.all(np.isfinite(arr)):
                    raise ValueError(f"{key}: expected 2 finite numbers [m], got {params[key]!r}")
        self._faults.append(_Fault(kind, t_start, t_start + length, dict(params)))
        return len(self._faults) - 1

    @_locked
    def clear(self, fault_id: int | None = None) -> None:
        """End one fault window now (by id) or all of them (None)."""
        now = self._advance()
        targets = self._faults if fault_id is None else [self._faults[fault_id]]
        for f in targets:
            f.end = min(f.end, now)

    @_locked
    def active_faults(self) -> list[str]:
        """Kinds of the fault windows open now."""
        now = self._advance()
        return [f.kind for f in self._faults if f.start <= now < f.end]
