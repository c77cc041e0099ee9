"""The fake-serial rig's physics: the simulator's plant behind three fake Elmo drives.

In ``--backend fake-serial`` the control loop talks to the *real* driver
(:class:`~server.hardware.backend.ElmoActuators`), which talks SimplIQ ASCII over three real
pyserial ports (ptys) to three :class:`~server.hardware.fake_elmo.FakeElmoDrive`. Behind the
fakes there is no second motion model: :class:`SimWorldJoints` hands every ``PA``+``BG``
setpoint to :meth:`rads_core.sim.SimWorld.servo_jp` and answers ``PX``/``VX`` from the
world's motor state, so motors, backlash, crosstalk, stage, the true tip and the synthetic
ultrasound all come from :class:`rads_core.sim.SimWorld` -- the physics stays in one place,
and the frames show the tip the fake drives' positions imply.

(The fakes' ``SP``/``AC``/``DC`` are accepted but the speed and acceleration limits in this
mode are the plant's, ``[plant] motor_speed_max``/``motor_accel_max`` and ``[limits]``.)

SimWorld is not thread-safe and is called both from the fakes' serving threads and from the
loop (frames, beats, truth), so :class:`SimWorldJoints` serialises every call with one lock
and is also the frame source, beat source and truth provider of the backend.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

import numpy as np

from server.hardware.elmo import AxisScale

__all__ = ["SimWorldJoints", "SimJointMechanics"]


class SimWorldJoints:
    """A :class:`rads_core.sim.SimWorld` shared by three fake drives and the loop.

    Parameters
    ----------
    world : SimWorld
        The simulator (its ``now`` is the loop clock).
    scales : sequence of 3 AxisScale
        Counts per rad/m of pulley x, pulley y, stage (as the driver uses them).

    Attributes
    ----------
    fake_drives : list
        Set by the builder: the three :class:`FakeElmoDrive` (for fault injection:
        ``backend.world.fake_drives[1].misbehave("silent")``).
    """

    def __init__(self, world: Any, scales: Sequence[AxisScale]) -> None:
        if len(scales) != 3:
            raise ValueError(f"SimWorldJoints needs 3 axis scales, got {len(scales)}")
        self.world = world
        self.scales = tuple(scales)
        self.lock = threading.RLock()
        self._on = [False, False, False]
        with self.lock:
            self._q = np.asarray(world.measured_jp(), dtype=float).copy()
        self.fake_drives: list[Any] = []

    def axis(self, i: int) -> SimJointMechanics:
        """The mechanics of joint ``i`` (0: pulley x, 1: pulley y, 2: stage)."""
        return SimJointMechanics(self, i)

    # ------------------------------------------------------------------ joint side (fake drives)

    def _set_enabled(self, i: int, on: bool) -> None:
        with self.lock:
            self._on[i] = on
            if all(self._on) and not self.world.enabled:
                self.world.enable()
                self._q = np.asarray(self.world.measured_jp(), dtype=float).copy()
            elif not on and self.world.enabled:
                self.world.disable()

    def _begin(self, i: int, target_counts: float) -> None:
        with self.lock:
            self._q[i] = self.scales[i].from_counts(target_counts)
            self.world.servo_jp(self._q.copy())

    def _stop(self, i: int) -> None:
        with self.lock:
            self._q[i] = float(np.asarray(self.world.measured_jp())[i])
            self.world.servo_jp(self._q.copy())

    def _position(self, i: int) -> float:
        with self.lock:
            return float(np.asarray(self.world.measured_jp())[i]) * self.scales[i].counts_per_unit

    def _velocity(self, i: int) -> float:
        with self.lock:
            self.world.measured_jp()  # integrate to now
            vel = getattr(getattr(self.world, "plant", None), "velocity", None)
            return 0.0 if vel is None else float(np.asarray(vel)[i]) * self.scales[i].counts_per_unit

    # ------------------------------------------------------------------ loop side (FrameSource, BeatSource)

    def latest(self) -> Any:
        """The world's newest frame (FrameSource)."""
        with self.lock:
            return self.world.latest()

    def last_beat(self) -> float | None:
        """The world's last R-wave time (BeatSource)."""
        with self.lock:
            return self.world.last_beat()

    def truth(self) -> dict[str, Any]:
        """The world's ground truth."""
        with self.lock:
            return self.world.truth()

    def close(self) -> None:
        """Close the world (after the drives)."""
        with self.lock:
            self.world.close()

    def __getattr__(self, name: str) -> Any:
        """Anything else of the world (``inject``, ``clear``, ``stats``...), under the lock."""
        if name in ("world", "lock"):
            raise AttributeError(name)
        attr = getattr(self.world, name)
        if not callable(attr):
            return attr

        def locked(*args: Any, **kwargs: Any) -> Any:
            with self.lock:
                return attr(*args, **kwargs)

        return locked


class SimJointMechanics:
    """One joint of :class:`SimWorldJoints` as :class:`~server.hardware.fake_elmo.AxisMechanics`."""

    def __init__(self, rig: SimWorldJoints, index: int) -> None:
        self._rig = rig
        self._i = index

    def set_enabled(self, on: bool) -> None:
        self._rig._set_enabled(self._i, on)

    def begin(self, target: float, speed: float, accel: float, decel: float) -> None:
        self._rig._begin(self._i, target)

    def stop(self, decel: float) -> None:
        self._rig._stop(self._i)

    def position(self) -> float:
        return self._rig._position(self._i)

    def velocity(self) -> float:
        return self._rig._velocity(self._i)
