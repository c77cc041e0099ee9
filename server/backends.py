"""Backend builders: what the control loop drives (simulation or hardware).

A backend bundles the three hardware protocols of :mod:`rads_core.hardware` (actuators,
frame source, beat source) plus, in simulation, the ground truth. The control loop
(:class:`server.loop.ControlService`) only sees the protocols, so the same loop runs on the
simulator and on the real sheath.

Builders
--------
``build_sim_backend(cfg, clock, seed)``
    D's :class:`rads_core.sim.SimWorld` (physics, synthetic ultrasound, heart) on ``clock``.

Hardware builders (fake-serial rig, real serial drives + frame grabber) go in the marked
section at the end of this file.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from rads_core.config import RadsConfig
from rads_core.hardware import Actuators, BeatSource, FrameSource

from .clock import Clock

__all__ = ["Backend", "build_sim_backend", "BUILDERS", "build_backend"]


@dataclass
class Backend:
    """The devices a :class:`server.loop.ControlService` drives.

    Attributes
    ----------
    name : str
        ``"sim"``, ``"fake-serial"``, ``"serial"``, ...
    actuators : Actuators
    frames : FrameSource
    beats : BeatSource or None
    truth : callable or None
        Ground truth (simulation only): ``truth() -> dict`` with ``tip`` (3,), ``valve`` (2,).
    world : object or None
        The simulator object itself (fault injection: ``world.inject(...)``), None on hardware.
    closers : list of callables
        Called by :meth:`close` in order (each guarded).
    """

    name: str
    actuators: Actuators
    frames: FrameSource
    beats: BeatSource | None = None
    truth: Callable[[], dict[str, Any]] | None = None
    world: Any = None
    closers: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        """Release everything (never raises)."""
        for fn in self.closers:
            try:
                fn()
            except Exception:  # noqa: BLE001 - closing must not raise
                pass


def build_sim_backend(cfg: RadsConfig, clock: Clock, seed: int | None = None) -> Backend:
    """The simulator: one :class:`rads_core.sim.SimWorld` as actuators, frames and beats.

    Parameters
    ----------
    cfg : RadsConfig
        Full configuration (plant, heart, ultrasound, geometry, valve, limits).
    clock : Clock
        The loop's clock; the world integrates its physics lazily up to ``clock.now()``.
    seed : int, optional
        Seed of every random stream of the world (default ``cfg.plant.seed``).
    """
    from rads_core.sim import SimWorld

    world = SimWorld(cfg, clock.now, seed)
    return Backend(name="sim", actuators=world, frames=world, beats=world, truth=world.truth,
                   world=world, closers=[world.close])


BUILDERS: dict[str, Callable[..., Backend]] = {"sim": build_sim_backend}


def build_backend(name: str, cfg: RadsConfig, clock: Clock, seed: int | None = None) -> Backend:
    """Build the backend called ``name`` (see :data:`BUILDERS`)."""
    try:
        builder = BUILDERS[name]
    except KeyError:
        raise ValueError(f"backend: {name!r} is not one of {', '.join(BUILDERS)}") from None
    return builder(cfg, clock, seed)


# ======================================================================================
# Hardware backends (engineer F): fake-serial rig and real serial drives + frame grabber.
# Add ``build_fake_serial_backend(cfg, clock, seed=None) -> Backend`` and
# ``build_serial_backend(cfg, clock, seed=None) -> Backend`` below and register them in
# BUILDERS, e.g. ``BUILDERS["fake-serial"] = build_fake_serial_backend``.
# ======================================================================================


#: Reply timeout floor of the fake-serial rig [s] (the fake drives run the simulator).
FAKE_SERIAL_MIN_TIMEOUT = 0.5


def build_fake_serial_backend(cfg: RadsConfig, clock: Clock, seed: int | None = None) -> Backend:
    """The real Elmo driver against three fake drives on real pyserial ports (ptys), with the
    simulated plant and ultrasound behind them (engineer F).

    The loop drives :class:`server.hardware.backend.ElmoActuators` -- the same code as on the
    sheath, SimplIQ ASCII over pseudo-terminals -- and each
    :class:`server.hardware.fake_elmo.FakeElmoDrive` forwards its setpoints into one
    :class:`rads_core.sim.SimWorld` (:class:`server.hardware.sim_rig.SimWorldJoints`), which
    renders the frames from the tip the drives' positions imply. ``backend.world`` is that
    shared world (``inject(...)``, ``truth()``) with ``world.fake_drives`` for protocol faults
    (``misbehave("silent")``, ``hangup()``, ``inject_fault(...)``).

    The fakes integrate (and render) the simulation inside their replies, on the same CPU as
    the loop, so the reply timeout is at least :data:`FAKE_SERIAL_MIN_TIMEOUT`. With a
    simulated clock, after a big jump call ``backend.truth()`` before the next drive command,
    so the integration does not happen inside a reply.

    Parameters
    ----------
    cfg : RadsConfig
        ``[hardware]`` (scales, timeout, echo, retries, pulley limit/profile), ``[limits]``
        and everything :class:`~rads_core.sim.SimWorld` uses.
    clock : Clock
        The loop clock (simulated or real); the world integrates up to ``clock.now()``.
    seed : int, optional
        World seed (default ``cfg.plant.seed``).
    """
    from rads_core.config import replace
    from rads_core.sim import SimWorld
    from server.hardware.backend import axis_specs, open_fake_rig
    from server.hardware.sim_rig import SimWorldJoints

    # the fakes integrate (and render) the simulation inside their replies on a shared CPU
    cfg = replace(cfg, hardware={"timeout": max(cfg.hardware.timeout, FAKE_SERIAL_MIN_TIMEOUT)})
    world = SimWorld(cfg, clock.now, seed)
    joints = SimWorldJoints(world, [spec.scale for spec in axis_specs(cfg)])
    try:
        act, fakes = open_fake_rig(cfg, [joints.axis(i) for i in range(3)], now=clock.now)
    except Exception:
        world.close()
        raise
    joints.fake_drives = fakes
    return Backend(
        name="fake-serial", actuators=act, frames=joints, beats=joints, truth=joints.truth,
        world=joints, closers=[act.close, *[f.close for f in fakes], joints.close],
    )


def build_serial_backend(cfg: RadsConfig, clock: Clock, seed: int | None = None) -> Backend:
    """The real sheath: Elmo drives on ``[hardware] port_*`` and live frames (engineer F).

    Frames come from ``[hardware] capture_device``: an OpenCV device index or URL through the
    live capture of :mod:`server.capture` (cropped per ``[hardware] crop``), or
    ``igtl://HOST:PORT`` for IMAGE messages of ``[igtl] image_device`` from a PLUS server
    (:class:`server.igtl.IgtlFrameSource`). ``seed`` is ignored.

    Raises
    ------
    server.hardware.backend.ActuatorFault
        A serial port is missing or cannot be opened (names the axis and the port).
    server.igtl.IgtlError, RuntimeError, ValueError
        The frame device cannot be opened (the drives are closed again).
    ValueError
        ``clock`` is simulated (real drives need the real clock).
    """
    from server.hardware.backend import ElmoActuators

    if getattr(clock, "simulated", False):
        raise ValueError("serial backend: the real drives need the real clock (MonotonicClock), got a simulated clock")
    act = ElmoActuators.from_config(cfg)
    try:
        frames = open_frame_device(cfg, clock)
    except Exception:
        act.close()
        raise
    return Backend(name="serial", actuators=act, frames=frames, closers=[act.close, frames.close])


def open_frame_device(cfg: RadsConfig, clock: Clock) -> FrameSource:
    """The live frame source named by ``[hardware] capture_device`` (see
    :func:`build_serial_backend`), wrapped in a :class:`server.hardware.stall.StallGuard`.

    A device that cannot be opened, or delivers no first frame within
    :data:`CAPTURE_OPEN_TIMEOUT`, raises at once; one that stops delivering for
    ``2 * [supervisor] frame_timeout`` (the supervisor holds after one ``frame_timeout``)
    makes ``latest()`` raise :class:`server.hardware.stall.FrameStall`, which the loop turns
    into its fault state.
    """
    from server.hardware.stall import StallGuard

    device = cfg.hardware.capture_device
    stall = 2.0 * cfg.supervisor.frame_timeout
    source: FrameSource
    if device.startswith("igtl://"):
        from server.igtl import IgtlFrameSource

        hostport = device[len("igtl://"):]
        host, _, port = hostport.rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"hardware.capture_device: expected igtl://HOST:PORT, got {device!r}")
        source = IgtlFrameSource(host, int(port), device=cfg.igtl.image_device, clock=clock.now)
        name = f"OpenIGTLink image source {device} ({cfg.igtl.image_device})"
    else:
        from server.capture import capture_from_config  # engineer B's live OpenCV capture

        source = capture_from_config(cfg.hardware, cfg.ultrasound, clock=clock.now,
                                     stall_timeout=stall, open_timeout=CAPTURE_OPEN_TIMEOUT)
        if source.latest() is None:
            source.close()
            raise RuntimeError(
                f"capture device {device!r} opened but delivered no frame within {CAPTURE_OPEN_TIMEOUT:g} s"
            )
        name = f"capture device {device!r}"
    return StallGuard(source, name, stall, clock.now)


#: Seconds the serial backend waits at start for the grabber's first frame.
CAPTURE_OPEN_TIMEOUT = 2.0


BUILDERS["fake-serial"] = build_fake_serial_backend
BUILDERS["serial"] = build_serial_backend
