"""A fake Elmo SimplIQ drive speaking the ASCII interpreter over a real pyserial port.

:class:`FakeElmoDrive` opens a pseudo-terminal (``pty.openpty()``): the driver opens the
slave side (:attr:`FakeElmoDrive.port`, e.g. ``/dev/pts/7``) exactly like a USB-serial
adapter, and a thread of the fake serves the master side. No hardware, no sockets.

What it models:

- the protocol of :mod:`server.hardware.elmo`: per-character echo (switchable, ``EO=0/1``),
  replies ``value;``, errors ``?`` with the code kept for ``EC;``;
- ``MO`` (motor on/off; refused with a latched fault), ``UM`` (only with the motor off),
  ``PA`` + ``BG`` profiled absolute moves with ``SP``/``AC``/``DC`` limits (a new ``PA``+``BG``
  re-targets a running move, which is how setpoints are streamed), ``ST``, ``PX``, ``VX``,
  ``MF``, ``SR``, ``EC``;
- software limits (``PA`` outside them is refused, code 22) and hardware limit switches
  (crossing one switches the motor off and latches MF bit 0x00400000);
- injected faults (:meth:`FakeElmoDrive.inject_fault`) and misbehaviour switches
  (:meth:`FakeElmoDrive.misbehave`): ``silent`` (stops answering), ``partial`` (reply cut
  before its terminator), ``garbage`` (bytes that are not the protocol), ``flood`` (an
  endless reply), ``bad_echo``,
  ``slow`` (reply after a delay), and :meth:`FakeElmoDrive.hangup` (port goes away).

The motion itself lives in an :class:`AxisMechanics` object: :class:`TrapezoidalAxis`
(speed/acceleration-limited profile on its own, driven by a ``now`` clock) or any adapter,
e.g. one that forwards the setpoints into the simulator's plant
(:func:`server.backends.build_fake_serial_backend`), so the physics stays in one place.
"""

from __future__ import annotations

import math
import os
import pty
import re
import select
import threading
import time
from collections.abc import Callable
from typing import Protocol

from server.hardware.elmo import UNIT_MODE_POSITION

__all__ = ["AxisMechanics", "TrapezoidalAxis", "FakeElmoDrive", "MF_LIMIT_SWITCH", "MISBEHAVIOURS"]

MF_LIMIT_SWITCH = 0x00400000
SR_MOTOR_ON = 0x10
SR_FAULT = 0x40
SR_MOVING = 0x4000

MISBEHAVIOURS = ("silent", "partial", "garbage", "flood", "bad_echo", "slow")

_COMMAND = re.compile(r"^([A-Za-z]{2})(?:\[(\d+)\])?(?:=(.*))?$")


class AxisMechanics(Protocol):
    """The moving part behind a fake drive, in counts."""

    def set_enabled(self, on: bool) -> None:
        """Power on/off (off: the axis coasts to a stop / holds)."""
        ...

    def begin(self, target: float, speed: float, accel: float, decel: float) -> None:
        """Start (or re-target) a profiled move to ``target`` [counts]."""
        ...

    def stop(self, decel: float) -> None:
        """Decelerate to a stop."""
        ...

    def position(self) -> float:
        """Current position [counts]."""
        ...

    def velocity(self) -> float:
        """Current velocity [counts/s]."""
        ...


class TrapezoidalAxis:
    """Speed- and acceleration-limited point-to-point motion, integrated lazily to ``now()``.

    Each step of ``dt`` accelerates towards the target at ``accel`` up to ``speed`` and
    starts braking at ``decel`` when the remaining distance reaches the stopping distance
    ``v^2 / (2 decel)``; the target is snapped to when it is within one step.

    Parameters
    ----------
    now : callable
        Clock [s] (the loop clock: simulated or ``time.monotonic``).
    position : float
        Initial position [counts].
    dt : float
        Integration step [s].
    """

    def __init__(self, now: Callable[[], float], position: float = 0.0, dt: float = 5e-4) -> None:
        self._now = now
        self._t = now()
        self._pos = float(position)
        self._vel = 0.0
        self._target = float(position)
        self._speed = 1.0
        self._accel = 1.0
        self._decel = 1.0
        self._moving = False
        self._enabled = False
        self._dt = dt
        self._lock = threading.Lock()

    def _advance(self) -> None:
        t = self._now()
        elapsed = t - self._t
        self._t = t
        if elapsed <= 0:
            return
        if not self._enabled or not self._moving:
            self._vel = 0.0
            return
        steps = min(int(math.ceil(elapsed / self._dt)), 200_000)
        h = elapsed / steps
        for _ in range(steps):
            err = self._target - self._pos
            if abs(err) <= max(abs(self._vel) * h, 0.5) and abs(self._vel) <= self._decel * h * 2:
                self._pos, self._vel = self._target, 0.0
                self._moving = False
                return
            direction = 1.0 if err > 0 else -1.0
            stopping = self._vel * self._vel / (2.0 * self._decel)
            if self._vel * direction < 0:  # moving away: brake
                a = direction * self._decel
            elif abs(err) <= stopping:
                a = -direction * self._decel
            else:
                a = direction * self._accel
            v = self._vel + a * h
            v = max(-self._speed, min(self._speed, v))
            self._pos += 0.5 * (self._vel + v) * h
            self._vel = v

    def set_enabled(self, on: bool) -> None:
        with self._lock:
            self._advance()
            self._enabled = on
            if not on:
                self._moving = False
                self._vel = 0.0
                self._target = self._pos

    def begin(self, target: float, speed: float, accel: float, decel: float) -> None:
        with self._lock:
            self._advance()
            self._target = float(target)
            self._speed, self._accel, self._decel = float(speed), float(accel), float(decel)
            self._moving = True

    def stop(self, decel: float) -> None:
        with self._lock:
            self._advance()
            v = self._vel
            self._decel = float(decel)
            self._target = self._pos + (v * abs(v) / (2.0 * self._decel) if v else 0.0)

    def position(self) -> float:
        with self._lock:
            self._advance()
            return self._pos

    def velocity(self) -> float:
        with self._lock:
            self._advance()
            return self._vel


class FakeElmoDrive:
    """A fake SimplIQ drive on a pty, served by its own thread.

    Parameters
    ----------
    mechanics : AxisMechanics, optional
        The moving part; default a :class:`TrapezoidalAxis` on ``now``.
    now : callable
        Clock for the default mechanics [s].
    software_limits : (lo, hi) counts, optional
        ``PA`` outside is refused with code 22.
    hardware_limits : (lo, hi) counts, optional
        Crossing one switches the motor off and latches ``MF`` 0x00400000.
    echo : bool
        Echo every received character (``EO=1``).
    name : str
        For the thread name.

    Attributes
    ----------
    port : str
        Device path for the driver (``/dev/pts/N``).
    log : list of str
        Every command received, in order (``"PA=100"``, ``"BG"``...).
    """

    def __init__(
        self,
        mechanics: AxisMechanics | None = None,
        *,
        now: Callable[[], float] = time.monotonic,
        software_limits: tuple[float, float] | None = None,
        hardware_limits: tuple[float, float] | None = None,
        echo: bool = True,
        name: str = "fake-elmo",
    ) -> None:
        self.mechanics: AxisMechanics = mechanics if mechanics is not None else TrapezoidalAxis(now)
        self.software_limits = software_limits
        self.hardware_limits = hardware_limits
        self.echo = echo
        self.name = name
        self.log: list[str] = []
        #: exceptions raised by the mechanics (the fake then does not answer, like a dead drive)
        self.errors: list[str] = []
        self._vars: dict[str, float] = {"SP": 100_000.0, "AC": 1_000_000.0, "DC": 1_000_000.0, "PA": 0.0}
        self._mo = 0
        self._um = UNIT_MODE_POSITION
        self._mf = 0
        self._ec = 0
        self._hard_fault = False
        self._mode: str | None = None
        self._mode_count: int | None = None
        self.slow_delay = 0.5
        #: put the error code before the marker (``22?;``) as some firmware does
        self.inline_error_code = False
        self._lock = threading.Lock()
        self._master, self._slave = pty.openpty()
        self.port = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._hung_up = False
        self._thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ switches

    def misbehave(self, mode: str, count: int | None = None, *, delay: float | None = None) -> None:
        """Misbehave for the next ``count`` commands (None: until :meth:`behave`).

        Modes: ``silent`` (no echo, no reply), ``partial`` (echo, then the reply without its
        terminator), ``garbage`` (echo, then bytes that are not the protocol), ``flood``
        (echo, then 200 digits and no terminator), ``bad_echo``
        (a corrupted echo), ``slow`` (the reply after ``delay`` s, default 0.5).
        """
        if mode not in MISBEHAVIOURS:
            raise ValueError(f"misbehave mode must be one of {', '.join(MISBEHAVIOURS)}, got {mode!r}")
        with self._lock:
            self._mode, self._mode_count = mode, count
            if delay is not None:
                self.slow_delay = float(delay)

    def behave(self) -> None:
        """Back to normal answers."""
        with self._lock:
            self._mode, self._mode_count = None, None

    def inject_fault(self, bits: int = 0x00000100, *, persistent: bool = False) -> None:
        """Latch MF ``bits`` and switch the motor off (as a drive fault does).

        ``persistent``: ``MO=1`` is refused (code 66) until :meth:`clear_fault`; otherwise
        ``MO=1`` clears the latched fault (the cause is gone).
        """
        with self._lock:
            self._mf |= int(bits)
            self._hard_fault = persistent
            self._set_motor(0)

    def clear_fault(self) -> None:
        """Remove the cause of an injected fault."""
        with self._lock:
            self._hard_fault = False

    def hangup(self) -> None:
        """Close the master side: the driver's port fails (like unplugging the cable)."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        if not self._hung_up:
            self._hung_up = True
            os.close(self._master)

    @property
    def motor_on(self) -> bool:
        """Whether the fake's motor is on."""
        return self._mo == 1

    @property
    def fault_bits(self) -> int:
        """The latched MF value."""
        return self._mf

    def close(self) -> None:
        """Stop serving and release the pty."""
        self.hangup()
        try:
            os.close(self._slave)
        except OSError:
            pass

    # ------------------------------------------------------------------ serving

    def _serve(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.05)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return
            if not data:
                return
            for byte in data:
                ch = bytes([byte])
                mode = self._current_mode()
                if self.echo and mode != "silent":
                    self._write(b"#" if mode == "bad_echo" and ch in b";\r" else ch)
                if ch in b";\r":
                    text = buf.decode("ascii", errors="replace").strip()
                    buf.clear()
                    if text:
                        self._handle(text, mode)
                else:
                    buf.extend(ch)

    def _current_mode(self) -> str | None:
        with self._lock:
            return self._mode

    def _consume_mode(self) -> None:
        with self._lock:
            if self._mode_count is not None:
                self._mode_count -= 1
                if self._mode_count <= 0:
                    self._mode, self._mode_count = None, None

    def _write(self, data: bytes) -> None:
        try:
            os.write(self._master, data)
        except OSError:
            pass

    def _handle(self, text: str, mode: str | None) -> None:
        failed = False
        with self._lock:
            self.log.append(text)
            try:
                self._check_limit_switches()
                reply, ok = self._execute(text)
            except Exception as exc:  # noqa: BLE001 - the mechanics failed: a dead drive says nothing
                self.errors.append(f"{text}: {type(exc).__name__}: {exc}")
                failed = True
        if mode is not None:
            self._consume_mode()
        if mode == "silent" or failed:
            return
        if ok:
            out = (reply + ";").encode("ascii")
        else:
            out = f"{self._ec}?;".encode("ascii") if self.inline_error_code else b"?;"
        if mode == "partial":
            out = out[:-1] if len(out) > 1 else b""
        elif mode == "garbage":
            out = b"\xff\x13x%\x00;"
        elif mode == "flood":
            out = b"0123456789" * 20  # never terminated (a babbling line)
        elif mode == "slow":
            time.sleep(self.slow_delay)
        self._write(out)

    def _set_motor(self, on: int) -> None:
        self._mo = on
        self.mechanics.set_enabled(bool(on))

    def _check_limit_switches(self) -> None:
        if self.hardware_limits is None or not self._mo:
            return
        pos = self.mechanics.position()
        lo, hi = self.hardware_limits
        if pos <= lo or pos >= hi:
            self._mf |= MF_LIMIT_SWITCH
            self._set_motor(0)

    def _fail(self, code: int) -> tuple[str, bool]:
        self._ec = code
        return "", False

    def _execute(self, text: str) -> tuple[str, bool]:  # noqa: C901 - one branch per mnemonic
        m = _COMMAND.match(text)
        if m is None:
            return self._fail(2)
        mnemonic = m.group(1).upper()
        value_text = m.group(3)
        value: float | None = None
        if value_text is not None:
            try:
                value = float(value_text)
            except ValueError:
                return self._fail(2)
            if not math.isfinite(value):
                return self._fail(21)
        if m.group(2) is not None and mnemonic not in ("SP", "AC", "DC"):
            return self._fail(3)
        if mnemonic == "MO":
            if value is None:
                return str(self._mo), True
            if value not in (0.0, 1.0):
                return self._fail(21)
            if value == 1.0:
                if self._hard_fault:
                    return self._fail(66)
                self._mf = 0
            self._set_motor(int(value))
            return "", True
        if mnemonic == "UM":
            if value is None:
                return str(self._um), True
            if self._mo:
                return self._fail(19)
            if value not in (1.0, 2.0, 3.0, 4.0, 5.0):
                return self._fail(21)
            self._um = int(value)
            return "", True
        if mnemonic in ("SP", "AC", "DC"):
            if value is None:
                return str(int(self._vars[mnemonic])), True
            if value <= 0 or value > 1e9:
                return self._fail(21)
            self._vars[mnemonic] = value
            return "", True
        if mnemonic == "PA":
            if value is None:
                return str(int(self._vars["PA"])), True
            if self.software_limits is not None:
                lo, hi = self.software_limits
                if not lo <= value <= hi:
                    return self._fail(22)
            self._vars["PA"] = value
            return "", True
        if value is not None:
            return self._fail(2)  # the rest are queries or actions
        if mnemonic == "BG":
            if not self._mo:
                return self._fail(57)
            if self._um != UNIT_MODE_POSITION:
                return self._fail(21)
            self.mechanics.begin(self._vars["PA"], self._vars["SP"], self._vars["AC"], self._vars["DC"])
            return "", True
        if mnemonic == "ST":
            self.mechanics.stop(self._vars["DC"])
            return "", True
        if mnemonic == "PX":
            return str(int(round(self.mechanics.position()))), True
        if mnemonic == "VX":
            return str(int(round(self.mechanics.velocity()))), True
        if mnemonic == "MF":
            return str(self._mf), True
        if mnemonic == "EC":
            return str(self._ec), True
        if mnemonic == "SR":
            sr = (SR_MOTOR_ON if self._mo else 0) | (SR_FAULT if self._mf else 0)
            if abs(self.mechanics.velocity()) > 0:
                sr |= SR_MOVING
            return str(sr), True
        if mnemonic == "EO":
            return str(int(self.echo)), True
        return self._fail(5)
