"""The real actuators: three Elmo drives (pulley x, pulley y, linear stage) as one
:class:`rads_core.hardware.Actuators`.

The control loop sees the same protocol as the simulator (``enable``, ``disable``,
``servo_jp``, ``measured_jp`` with ``q = [psi_x rad, psi_y rad, z_stage m]``); this class
turns it into SimplIQ commands on three serial ports:

- ``enable``: per drive ``MO=0; UM=5; SP=..; AC=..; DC=..; MO=1;`` then ``MF;`` (must be 0)
  and ``PX;``.
- ``servo_jp(q)``: every value checked against its axis's software limits first (a
  :class:`~server.hardware.elmo.SoftLimitError` naming the axis, nothing sent), then per
  drive ``PA=counts; BG;`` (a streamed setpoint re-targets the running profile).
- ``measured_jp``: per drive ``PX;`` (retried: it is an idempotent read).

The three ports are served in parallel (one worker thread per drive), so a cycle costs the
slowest drive's round trip, not the sum; every exchange is bounded by the drive timeout, so a
call never blocks longer than ``timeout * (1 + retries)`` plus the byte times.

Any drive error (refused command, timeout, partial reply, garbage, port gone) switches **all**
motors off (best effort ``MO=0`` on every drive), latches the fault and raises
:class:`ActuatorFault` (a :class:`rads_core.hardware.DriveFault`) naming the axis and the
cause; further ``servo_jp`` calls raise until a successful :meth:`ElmoActuators.enable`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rads_core.config import RadsConfig
from rads_core.hardware import DriveFault
from server.hardware.elmo import (
    UNIT_MODE_POSITION,
    AxisScale,
    DriveStatus,
    ElmoDrive,
    SoftLimitError,
)

if TYPE_CHECKING:
    from server.hardware.fake_elmo import FakeElmoDrive

__all__ = ["open_fake_rig", "AXIS_NAMES", "AxisSpec", "axis_specs", "ActuatorFault", "ElmoActuators"]

AXIS_NAMES = ("pulley_x", "pulley_y", "stage")

T = TypeVar("T")


@dataclass(frozen=True)
class AxisSpec:
    """One axis: unit conversion, software limits and motion profile (SI units).

    Attributes
    ----------
    name : str
        ``pulley_x``, ``pulley_y`` or ``stage``.
    scale : AxisScale
        Counts per rad (pulleys) or per m (stage).
    lower, upper : float
        Software limits [rad or m], inclusive.
    speed : float
        Profile speed ``SP`` [rad/s or m/s].
    accel : float
        Profile acceleration/deceleration ``AC``/``DC`` [rad/s^2 or m/s^2].
    """

    name: str
    scale: AxisScale
    lower: float
    upper: float
    speed: float
    accel: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lower) and math.isfinite(self.upper) and self.lower < self.upper):
            raise ValueError(f"axis {self.name}: software limits must be finite with lower < upper, got [{self.lower}, {self.upper}]")
        if not (self.speed > 0 and self.accel > 0):
            raise ValueError(f"axis {self.name}: speed and accel must be > 0, got {self.speed}, {self.accel}")

    def check(self, value: float) -> int:
        """Counts for ``value`` after the software-limit check.

        Raises
        ------
        SoftLimitError
            ``value`` is not finite or outside ``[lower, upper]``.
        """
        if not math.isfinite(value) or not (self.lower <= value <= self.upper):
            raise SoftLimitError(
                f"axis {self.name}: setpoint {value!r} {self.scale.unit} is outside the software "
                f"limits [{self.lower:g}, {self.upper:g}] {self.scale.unit}; nothing was sent"
            )
        return self.scale.to_counts(value)


def axis_specs(cfg: RadsConfig) -> tuple[AxisSpec, AxisSpec, AxisSpec]:
    """The three axes from ``[hardware]`` (scales, pulley limit and profile) and ``[limits]``
    (stage travel, speed, acceleration)."""
    hw, lim = cfg.hardware, cfg.limits
    pulley = AxisScale.pulley(hw.pulley_counts_per_rev, hw.pulley_gear_ratio)
    stage = AxisScale.stage(hw.stage_counts_per_m)
    return (
        AxisSpec("pulley_x", pulley, -hw.pulley_limit, hw.pulley_limit, hw.pulley_speed, hw.pulley_accel),
        AxisSpec("pulley_y", pulley, -hw.pulley_limit, hw.pulley_limit, hw.pulley_speed, hw.pulley_accel),
        AxisSpec("stage", stage, -lim.stage_travel, lim.stage_travel, lim.stage_speed_max, lim.stage_accel_max),
    )


class ActuatorFault(DriveFault):
    """A drive failed; all motors were switched off.

    Attributes
    ----------
    axis : str or None
        The failing axis.
    cause : DriveFault
        The driver's typed error (``ElmoError`` with its code, ``ElmoTimeout``...).
    """

    def __init__(self, message: str, axis: str | None = None, cause: BaseException | None = None) -> None:
        super().__init__(message)
        self.axis = axis
        self.cause = cause


class ElmoActuators:
    """Pulley x, pulley y and linear stage on three Elmo drives (implements ``Actuators``).

    Parameters
    ----------
    drives : sequence of 3 ElmoDrive
        In the order of :data:`AXIS_NAMES`.
    specs : sequence of 3 AxisSpec
        Matching axes (see :func:`axis_specs`).

    Examples
    --------
    >>> act = ElmoActuators.from_config(cfg)  # doctest: +SKIP
    >>> act.enable(); act.servo_jp([0.1, 0.0, 0.002]); act.measured_jp()  # doctest: +SKIP
    """

    def __init__(self, drives: Sequence[ElmoDrive], specs: Sequence[AxisSpec], *, fault_check_every: int = 10) -> None:
        if fault_check_every < 1:
            raise ValueError(f"fault_check_every must be >= 1, got {fault_check_every!r}")
        if len(drives) != 3 or len(specs) != 3:
            raise ValueError(f"ElmoActuators needs 3 drives and 3 axis specs, got {len(drives)} and {len(specs)}")
        self._drives = tuple(drives)
        self.specs = tuple(specs)
        self._pool = ThreadPoolExecutor(max_workers=3, thread_name_prefix="elmo")
        self._enabled = False
        self._closed = False
        self.fault: str | None = None
        self._last_counts: list[int | None] = [None, None, None]
        self._q_measured = np.zeros(3)
        self.fault_check_every = int(fault_check_every)
        self._reads = 0

    @classmethod
    def from_config(cls, cfg: RadsConfig, ports: Sequence[str] | None = None) -> ElmoActuators:
        """Open the three drives on the configured ports (or ``ports``).

        Raises
        ------
        ActuatorFault
            A port is missing or cannot be opened (the message names axis and port); ports
            already opened are closed again.
        """
        hw = cfg.hardware
        names = list(ports) if ports is not None else [hw.port_pulley_x, hw.port_pulley_y, hw.port_stage]
        if len(names) != 3:
            raise ValueError(f"ports: expected 3 serial ports (pulley_x, pulley_y, stage), got {len(names)}")
        drives: list[ElmoDrive] = []
        try:
            for axis, port in zip(AXIS_NAMES, names, strict=True):
                drives.append(
                    ElmoDrive.open(port, name=axis, baud=hw.baud, timeout=hw.timeout, echo=hw.echo, retries=hw.retries)
                )
        except DriveFault as exc:
            for d in drives:
                d.close()
            raise ActuatorFault(f"hardware backend: {exc}", axis=AXIS_NAMES[len(drives)], cause=exc) from exc
        return cls(drives, axis_specs(cfg))

    # ------------------------------------------------------------------ helpers

    @property
    def drives(self) -> tuple[ElmoDrive, ...]:
        """The three drivers (pulley x, pulley y, stage)."""
        return self._drives

    def _parallel(self, funcs: Sequence[Callable[[], T]]) -> list[T]:
        """Run one call per drive in parallel; the first DriveFault (by axis) is raised."""
        futures = [self._pool.submit(f) for f in funcs]
        results: list[T] = []
        first: tuple[int, BaseException] | None = None
        for i, fut in enumerate(futures):
            try:
                results.append(fut.result())
            except BaseException as exc:  # noqa: BLE001 - collect, re-raise below
                results.append(None)  # type: ignore[arg-type]
                if first is None:
                    first = (i, exc)
        if first is not None:
            raise first[1]
        return results

    def _trip(self, exc: BaseException, action: str) -> ActuatorFault:
        """Switch every motor off, latch the fault, build the error to raise."""
        axis = getattr(exc, "axis", None)
        off = self._all_off()
        self._enabled = False
        on_ok = [n for n, ok in zip(AXIS_NAMES, off, strict=True) if ok]
        on_bad = [n for n, ok in zip(AXIS_NAMES, off, strict=True) if not ok]
        if not on_bad:
            state = "all motors disabled"
        elif not on_ok:
            state = "MO=0 sent to every drive, none confirmed it (" + ", ".join(on_bad) + ")"
        else:
            state = f"motors disabled on {', '.join(on_ok)}; could not confirm MO=0 on {', '.join(on_bad)}"
        self.fault = f"{action} failed: {exc}; {state}"
        return ActuatorFault(self.fault, axis=axis, cause=exc)

    def _all_off(self) -> list[bool]:
        futures = [self._pool.submit(d.safe_motor_off) for d in self._drives]
        out = []
        for fut in futures:
            try:
                out.append(bool(fut.result()))
            except Exception:  # noqa: BLE001
                out.append(False)
        return out

    # ------------------------------------------------------------------ Actuators

    def enable(self) -> None:
        """Configure and power the three drives (clears a latched fault on success).

        Raises
        ------
        ActuatorFault
            A drive refused (e.g. a latched motor fault, code 66) or did not answer; all
            motors are off afterwards.
        """
        if self._closed:
            raise ActuatorFault("hardware backend is closed")

        def setup(drive: ElmoDrive, spec: AxisSpec) -> int:
            drive.motor_off()
            drive.set_unit_mode(UNIT_MODE_POSITION)
            drive.set_profile(spec.scale.rate_to_counts(spec.speed), spec.scale.rate_to_counts(spec.accel))
            drive.motor_on()
            mf = drive.fault_register()
            if mf:
                raise ActuatorFault(
                    f"drive {spec.name}: motor fault register MF=0x{mf:08x} "
                    f"({', '.join(DriveStatus.decode_mf(mf))}) after MO=1", axis=spec.name,
                )
            return drive.position()

        try:
            counts = self._parallel([
                functools.partial(setup, d, s) for d, s in zip(self._drives, self.specs, strict=True)
            ])
        except DriveFault as exc:
            raise self._trip(exc, "enable") from exc
        self._q_measured = np.array([s.scale.from_counts(c) for s, c in zip(self.specs, counts, strict=True)])
        self._last_counts = [None, None, None]
        self.fault = None
        self._enabled = True

    def disable(self) -> None:
        """``MO=0`` on every drive (best effort; never raises)."""
        self._enabled = False
        if not self._closed:
            self._all_off()

    @property
    def enabled(self) -> bool:
        """Whether the drives are powered (False after any fault)."""
        return self._enabled

    def _check_q(self, q: ArrayLike) -> list[int]:
        arr = np.asarray(q, dtype=float)
        if arr.shape != (3,):
            raise ValueError(f"servo_jp: q must have shape (3,) [psi_x rad, psi_y rad, z_stage m], got shape {arr.shape}")
        return [spec.check(float(v)) for spec, v in zip(self.specs, arr, strict=True)]

    def servo_jp(self, q: ArrayLike) -> None:
        """Stream the joint setpoint ``q = [psi_x rad, psi_y rad, z_stage m]``.

        Raises
        ------
        SoftLimitError
            A value outside its software limits (nothing sent; the drives keep their
            previous target and stay enabled).
        ActuatorFault
            Drives disabled or faulted, or a drive failed now (all motors switched off).
        """
        counts = self._check_q(q)
        if not self._enabled:
            raise ActuatorFault("servo_jp: drives are disabled" + (f" ({self.fault})" if self.fault else "; call enable() first"))

        def send(i: int) -> None:
            if counts[i] != self._last_counts[i]:
                self._drives[i].move_absolute(counts[i])
                self._last_counts[i] = counts[i]

        try:
            self._parallel([functools.partial(send, i) for i in range(3)])
        except DriveFault as exc:
            raise self._trip(exc, "servo_jp") from exc

    def measured_jp(self) -> NDArray[np.float64]:
        """Measured joints ``[psi_x rad, psi_y rad, z_stage m]`` (``PX;`` on each drive).

        While enabled, every ``fault_check_every``-th call also reads the fault register
        (``MF;``), so a drive that switched itself off (limit switch, tracking error) is
        noticed even while the setpoint does not change.

        Raises
        ------
        ActuatorFault
            A drive failed after the read retries, or reports a motor fault (all motors
            switched off).
        """
        self._reads += 1
        check = self._enabled and self._reads % self.fault_check_every == 0

        def read(i: int) -> int:
            drive = self._drives[i]
            if check:
                mf = drive.fault_register()
                if mf:
                    raise ActuatorFault(
                        f"drive {self.specs[i].name}: motor fault MF=0x{mf:08x} ({', '.join(DriveStatus.decode_mf(mf))})",
                        axis=self.specs[i].name,
                    )
            return drive.position()

        try:
            counts = self._parallel([functools.partial(read, i) for i in range(3)])
        except DriveFault as exc:
            raise self._trip(exc, "measured_jp") from exc
        self._q_measured = np.array([s.scale.from_counts(c) for s, c in zip(self.specs, counts, strict=True)])
        return self._q_measured.copy()

    def measured_jv(self) -> NDArray[np.float64]:
        """Measured joint velocities ``[rad/s, rad/s, m/s]`` (``VX;``)."""
        try:
            counts = self._parallel([d.velocity for d in self._drives])
        except DriveFault as exc:
            raise self._trip(exc, "measured_jv") from exc
        return np.array([s.scale.from_counts(c) for s, c in zip(self.specs, counts, strict=True)])

    def status(self) -> dict[str, DriveStatus]:
        """``SR``/``MF`` of each drive, decoded (a failure trips like any other)."""
        try:
            stats = self._parallel([d.status for d in self._drives])
        except DriveFault as exc:
            raise self._trip(exc, "status") from exc
        return dict(zip(AXIS_NAMES, stats, strict=True))

    def hold(self) -> None:
        """``ST;`` on every drive (decelerate and stay powered)."""
        try:
            self._parallel([d.stop for d in self._drives])
        except DriveFault as exc:
            raise self._trip(exc, "hold") from exc
        self._last_counts = [None, None, None]

    def close(self) -> None:
        """Motors off, ports closed (idempotent, never raises)."""
        if self._closed:
            return
        self.disable()
        self._closed = True
        for d in self._drives:
            d.close()
        self._pool.shutdown(wait=True)


def open_fake_rig(
    cfg: RadsConfig,
    mechanics: Sequence[object] | None = None,
    *,
    now: Callable[[], float] | None = None,
    hardware_margin: float = 0.05,
) -> tuple[ElmoActuators, list[FakeElmoDrive]]:
    """Three :class:`~server.hardware.fake_elmo.FakeElmoDrive` on ptys and the real
    :class:`ElmoActuators` connected to them (ports from the fakes, the rest from ``cfg``).

    The fakes' own software limits equal the axes' limits (so a driver-side check that let a
    value through would be refused by the drive too) and their limit switches sit
    ``hardware_margin`` (fraction of the range) beyond.

    Parameters
    ----------
    cfg : RadsConfig
        ``[hardware]`` and ``[limits]`` give scales, limits, baud, timeout, echo, retries.
    mechanics : sequence of 3 AxisMechanics, optional
        What moves behind each fake (default: a :class:`TrapezoidalAxis` each on ``now``).
    now : callable, optional
        Clock of the default mechanics (default ``time.monotonic``).
    """
    import time

    from server.hardware.fake_elmo import FakeElmoDrive

    clock = now if now is not None else time.monotonic
    specs = axis_specs(cfg)
    fakes: list[FakeElmoDrive] = []
    for i, spec in enumerate(specs):
        lo, hi = spec.scale.to_counts(spec.lower), spec.scale.to_counts(spec.upper)
        margin = hardware_margin * (hi - lo)
        fakes.append(FakeElmoDrive(
            mechanics[i] if mechanics is not None else None,  # type: ignore[arg-type]
            now=clock, software_limits=(lo, hi), hardware_limits=(lo - margin, hi + margin),
            echo=cfg.hardware.echo, name=f"fake-{spec.name}",
        ))
    try:
        act = ElmoActuators.from_config(cfg, ports=[f.port for f in fakes])
    except Exception:
        for f in fakes:
            f.close()
        raise
    return act, fakes
