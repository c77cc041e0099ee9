"""Driver for Elmo SimplIQ-style drives speaking the ASCII interpreter over pyserial.

Protocol (DESIGN.md section 6; SimplIQ Software Manual, "Communication with the Host"):

- A command is a two-letter mnemonic, an optional ``[index]`` and an optional ``=value``,
  terminated by ``;`` (or CR): ``MO=1;``, ``UM=5;``, ``PA=1000;``, ``BG;``, ``PX;``,
  ``CA[2]=1;``.
- On RS-232 each received character is echoed back immediately (``EO=1``, the default);
  the driver checks the echo character for character (``echo=False`` for ``EO=0``).
- The reply is the value (empty for an assignment or an action) then ``;``. A command the
  drive cannot execute is answered with the error marker ``?`` (some firmware puts the
  error code before it, ``21?;``); the driver then asks ``EC;`` for the code and raises
  :class:`ElmoError` carrying it.
- The drive never sends anything unless asked, so every exchange is one transaction:
  flush stale input, write, read the echo, read the reply.

Failure handling:

- No (complete) answer within ``timeout`` -> :class:`ElmoTimeout`; an answer that is not
  the protocol (wrong echo, non-ASCII, no number where one was asked, overlong) ->
  :class:`ElmoProtocolError`; the port vanished -> :class:`ElmoDisconnected`. All are
  :class:`ElmoCommError`, a :class:`rads_core.hardware.DriveFault`.
- Only idempotent reads (queries such as ``PX;``, ``MF;``) are retried, ``retries`` times;
  an assignment or action (``PA=``, ``BG``, ``MO=``) is never repeated, because it may have
  been executed although its reply was lost.

Units: the drive speaks encoder counts (``PX``, ``PA``) and counts/s (``VX``, ``SP``),
counts/s^2 (``AC``, ``DC``). :class:`AxisScale` converts to SI (rad for a pulley through
encoder counts per motor revolution and the gear ratio, m for the linear stage).
"""

from __future__ import annotations

import math
import re
import threading
import time
from dataclasses import dataclass
from typing import Any

import serial

from rads_core.hardware import DriveFault

try:  # termios.error (tcflush on a vanished pty) is not an OSError
    import termios

    _PORT_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError, termios.error)
except ImportError:  # pragma: no cover - not POSIX
    _PORT_ERRORS = (serial.SerialException, OSError)

__all__ = [
    "ERROR_TEXT",
    "MF_BITS",
    "READ_MNEMONICS",
    "ACTION_MNEMONICS",
    "UNIT_MODE_POSITION",
    "ElmoError",
    "ElmoCommError",
    "ElmoTimeout",
    "ElmoProtocolError",
    "ElmoDisconnected",
    "SoftLimitError",
    "AxisScale",
    "DriveStatus",
    "format_command",
    "ElmoDrive",
]

#: Unit mode for position control with a profiled point-to-point motion (``UM=5``).
UNIT_MODE_POSITION = 5

#: Error codes (``EC``) this package knows by name: the ones :mod:`fake_elmo` produces,
#: modelled on the SimplIQ command reference. Check your drive's table; an unknown code is
#: reported by number.
ERROR_TEXT: dict[int, str] = {
    2: "bad command (syntax)",
    3: "bad index",
    5: "unknown mnemonic",
    19: "motor must be off (assignment only allowed with MO=0)",
    21: "operand out of range",
    22: "position outside the drive's software limits",
    57: "motor must be on",
    66: "motor fault latched (read MF; remove the cause, then MO=1)",
}

#: Motor-fault register (``MF``) bits this package decodes (SimplIQ MF layout where known).
MF_BITS: dict[int, str] = {
    0x00000004: "feedback loss",
    0x00000008: "peak current exceeded",
    0x00000080: "speed tracking error",
    0x00000100: "position tracking error",
    0x00001000: "servo drive fault",
    0x00400000: "position limit switch (hardware limit) hit",
}

#: Queries of these variables are idempotent reads (retried on a communication error).
READ_MNEMONICS = frozenset({"PX", "VX", "MF", "SR", "EC", "MO", "UM", "SP", "AC", "DC", "PA", "EO"})
#: Actions without ``=``; never retried.
ACTION_MNEMONICS = frozenset({"BG", "ST"})

_MNEMONIC = re.compile(r"^[A-Z]{2}$")
_MAX_REPLY = 64  # bytes; a longer reply without terminator is garbage
_ERROR_CODE = re.compile(r"^\s*(-?\d+)?\s*$")


class ElmoError(DriveFault):
    """The drive refused a command (``?``); :attr:`code` is what ``EC;`` answered.

    Attributes
    ----------
    axis : str
        Name of the drive (``pulley_x`` ...).
    command : str
        The refused command, e.g. ``"PA=99999"``.
    code : int or None
        The drive's error code (None if ``EC;`` itself could not be read).
    """

    def __init__(self, axis: str, command: str, code: int | None, detail: str = "") -> None:
        self.axis = axis
        self.command = command
        self.code = code
        text = ERROR_TEXT.get(code, "unknown error code") if code is not None else "EC unreadable"
        msg = f"drive {axis}: command {command!r} refused, error code {code} ({text})"
        super().__init__(msg + (f"; {detail}" if detail else ""))


class ElmoCommError(DriveFault):
    """Communication with a drive failed (timeout, garbage, disconnect)."""

    def __init__(self, axis: str, command: str, message: str) -> None:
        self.axis = axis
        self.command = command
        super().__init__(f"drive {axis}: {message}" + (f" (command {command!r})" if command else ""))


class ElmoTimeout(ElmoCommError):
    """No complete answer within the timeout (drive silent, or a partial reply)."""


class ElmoProtocolError(ElmoCommError):
    """The drive answered something that is not the protocol (garbage, wrong echo)."""


class ElmoDisconnected(ElmoCommError):
    """The serial port failed or went away."""


class SoftLimitError(DriveFault):
    """A setpoint outside an axis's software limits; refused before anything was sent."""


@dataclass(frozen=True)
class AxisScale:
    """Linear conversion between drive counts and SI units of one axis.

    ``counts = value * counts_per_unit`` (rounded to the nearest count when sent).

    Attributes
    ----------
    counts_per_unit : float
        Encoder counts per rad (pulley) or per m (stage).
    unit : str
        ``"rad"`` or ``"m"`` (for messages).
    """

    counts_per_unit: float
    unit: str = "rad"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.counts_per_unit) and self.counts_per_unit > 0):
            raise ValueError(f"AxisScale.counts_per_unit must be finite and > 0, got {self.counts_per_unit!r}")

    @classmethod
    def pulley(cls, counts_per_rev: float, gear_ratio: float) -> AxisScale:
        """Pulley axis: ``counts/rad = counts_per_rev * gear_ratio / (2 pi)``.

        Parameters
        ----------
        counts_per_rev : float
            Encoder counts per motor revolution (after quadrature decoding).
        gear_ratio : float
            Motor revolutions per pulley revolution.
        """
        return cls(counts_per_rev * gear_ratio / (2.0 * math.pi), "rad")

    @classmethod
    def stage(cls, counts_per_m: float) -> AxisScale:
        """Linear stage axis: counts per metre of travel."""
        return cls(float(counts_per_m), "m")

    def to_counts(self, value: float) -> int:
        """SI value [rad or m] -> nearest integer count."""
        return int(round(value * self.counts_per_unit))

    def from_counts(self, counts: float) -> float:
        """Counts (or counts/s, counts/s^2) -> SI value [rad or m (/s, /s^2)]."""
        return float(counts) / self.counts_per_unit

    def rate_to_counts(self, value: float) -> int:
        """Speed or acceleration [unit/s or unit/s^2] -> integer counts/s (>= 1)."""
        return max(1, int(round(abs(value) * self.counts_per_unit)))

    @property
    def resolution(self) -> float:
        """One count in SI units [rad or m]."""
        return 1.0 / self.counts_per_unit


@dataclass(frozen=True)
class DriveStatus:
    """Decoded status (``SR``) and fault (``MF``) registers.

    Attributes
    ----------
    sr : int
        Raw status register.
    mf : int
        Raw motor-fault register (0: no fault).
    motor_on : bool
        SR bit 4 (motor enabled).
    faults : tuple of str
        Names of the set MF bits (unknown bits as ``"bit 0x..."``).
    """

    sr: int
    mf: int
    motor_on: bool
    faults: tuple[str, ...]

    @staticmethod
    def decode_mf(mf: int) -> tuple[str, ...]:
        """Names of the bits set in an MF value."""
        names = []
        for bit in range(32):
            mask = 1 << bit
            if mf & mask:
                names.append(MF_BITS.get(mask, f"bit 0x{mask:08x}"))
        return tuple(names)


def format_command(mnemonic: str, index: int | None = None, value: Any = None) -> str:
    """The command text without terminator, e.g. ``format_command("PA", value=10) == "PA=10"``.

    Raises
    ------
    ValueError
        The mnemonic is not two capital letters, or the value is not a finite number.
    """
    if not _MNEMONIC.match(mnemonic):
        raise ValueError(f"Elmo mnemonic must be two capital letters, got {mnemonic!r}")
    text = mnemonic
    if index is not None:
        if isinstance(index, bool) or not isinstance(index, int) or index < 0:
            raise ValueError(f"{mnemonic}: index must be an integer >= 0, got {index!r}")
        text += f"[{index}]"
    if value is not None:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{mnemonic}: value must be a number, got {value!r}")
        if isinstance(value, float):
            if not math.isfinite(value):
                raise ValueError(f"{mnemonic}: value must be finite, got {value!r}")
            text += f"={value:.6g}" if not value.is_integer() else f"={int(value)}"
        else:
            text += f"={value}"
    return text


class ElmoDrive:
    """One Elmo drive on one serial port (thread-safe: one transaction at a time).

    Parameters
    ----------
    port : serial.SerialBase
        An open pyserial port (``serial.Serial``, or ``serial_for_url`` for ``socket://``).
        Use :meth:`open` to open by name.
    name : str
        Axis name used in every message (``pulley_x``...).
    timeout : float
        Time allowed for the echo and the reply of one command [s].
    echo : bool
        The drive echoes every character (RS-232 with ``EO=1``).
    retries : int
        Extra attempts for idempotent reads after a communication error (never for writes).

    Examples
    --------
    >>> drive = ElmoDrive.open("/dev/ttyUSB0", name="pulley_x")  # doctest: +SKIP
    >>> drive.set_unit_mode(5); drive.motor_on(); drive.move_absolute(1000)  # doctest: +SKIP
    >>> drive.position()  # doctest: +SKIP
    998
    """

    def __init__(
        self,
        port: serial.SerialBase,
        *,
        name: str = "drive",
        timeout: float = 0.05,
        echo: bool = True,
        retries: int = 2,
    ) -> None:
        if not (timeout > 0 and math.isfinite(timeout)):
            raise ValueError(f"ElmoDrive timeout must be > 0 s, got {timeout!r}")
        if retries < 0:
            raise ValueError(f"ElmoDrive retries must be >= 0, got {retries!r}")
        self._port = port
        self.name = name
        self.timeout = float(timeout)
        self.echo = echo
        self.retries = int(retries)
        self._lock = threading.Lock()
        self._closed = False
        baud = getattr(port, "baudrate", None) or 115200
        self._char_time = 10.0 / float(baud)  # 8N1: 10 bits per character
        self.transactions = 0
        self.retried = 0
        self.bytes_out = 0
        self.bytes_in = 0

    @classmethod
    def open(
        cls,
        url: str,
        *,
        name: str = "drive",
        baud: int = 19200,
        timeout: float = 0.05,
        echo: bool = True,
        retries: int = 2,
    ) -> ElmoDrive:
        """Open a drive by device path or pyserial URL (``/dev/ttyUSB0``, ``socket://h:p``).

        Raises
        ------
        ElmoDisconnected
            The port does not exist or cannot be opened (message names axis and port).
        """
        try:
            port = serial.serial_for_url(
                url, baudrate=baud, timeout=timeout, write_timeout=timeout, exclusive=True
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ElmoDisconnected(name, "", f"cannot open serial port {url!r}: {exc}") from exc
        return cls(port, name=name, timeout=timeout, echo=echo, retries=retries)

    # ------------------------------------------------------------------ transactions

    def _read_until(self, buf: bytearray, stop: bytes, deadline: float, command: str, what: str) -> int:
        """Read into ``buf`` until it holds a byte of ``stop``; return that byte's index."""
        port = self._port
        while True:
            for i, b in enumerate(buf):
                if b in stop:
                    return i
            if len(buf) > _MAX_REPLY:
                raise ElmoProtocolError(self.name, command, f"garbage reply {bytes(buf[:_MAX_REPLY])!r}...")
            if time.monotonic() >= deadline:
                if buf:
                    raise ElmoTimeout(self.name, command, f"partial {what} {bytes(buf)!r}, no terminator within {self.timeout:g} s")
                raise ElmoTimeout(self.name, command, f"no {what} within {self.timeout:g} s (drive not answering)")
            try:
                n = port.in_waiting
                chunk = port.read(n if n > 0 else 1)
            except _PORT_ERRORS as exc:
                raise ElmoDisconnected(self.name, command, f"serial port failed: {exc}") from exc
            buf.extend(chunk)

    def _exchange(self, command: str) -> tuple[str, bool, int | None]:
        """One transaction; returns (body, is_error, code-in-reply)."""
        if self._closed:
            raise ElmoDisconnected(self.name, command, "port is closed")
        out = (command + ";").encode("ascii")
        port = self._port
        self.transactions += 1
        self.bytes_out += len(out)
        try:
            port.reset_input_buffer()
            port.write(out)
        except serial.SerialTimeoutException as exc:
            raise ElmoTimeout(self.name, command, f"write timed out: {exc}") from exc
        except _PORT_ERRORS as exc:
            raise ElmoDisconnected(self.name, command, f"serial port failed: {exc}") from exc
        deadline = time.monotonic() + self.timeout + 2.0 * len(out) * self._char_time
        buf = bytearray()
        if self.echo:
            while len(buf) < len(out):
                if buf and not out.startswith(bytes(buf)):
                    raise ElmoProtocolError(self.name, command, f"wrong echo {bytes(buf)!r}, expected {out!r}")
                if time.monotonic() >= deadline:
                    kind = f"partial echo {bytes(buf)!r}" if buf else "no echo"
                    raise ElmoTimeout(self.name, command, f"{kind} within {self.timeout:g} s (drive not answering)")
                try:
                    n = port.in_waiting
                    buf.extend(port.read(n if n > 0 else 1))
                except _PORT_ERRORS as exc:
                    raise ElmoDisconnected(self.name, command, f"serial port failed: {exc}") from exc
            if bytes(buf[: len(out)]) != out:
                raise ElmoProtocolError(self.name, command, f"wrong echo {bytes(buf[:len(out)])!r}, expected {out!r}")
            del buf[: len(out)]
        end = self._read_until(buf, b";?", deadline, command, "reply")
        self.bytes_in += (len(out) if self.echo else 0) + end + 1
        raw = bytes(buf[:end])
        is_error = buf[end : end + 1] == b"?"
        try:
            body = raw.decode("ascii")
        except UnicodeDecodeError as exc:
            raise ElmoProtocolError(self.name, command, f"garbage reply {raw!r}") from exc
        if not body.isprintable():
            raise ElmoProtocolError(self.name, command, f"garbage reply {raw!r}")
        if is_error:
            # swallow a ';' that follows the '?' if it is already there (flushed otherwise)
            try:
                if port.in_waiting:
                    port.read(1)
            except _PORT_ERRORS:
                pass
            m = _ERROR_CODE.match(body)
            if m is None:
                raise ElmoProtocolError(self.name, command, f"garbage error reply {raw!r}?")
            return body, True, int(m.group(1)) if m.group(1) else None
        return body, False, None

    def _read_error_code(self) -> int | None:
        try:
            body, is_error, _ = self._exchange("EC")
        except ElmoCommError:
            return None
        if is_error:
            return None
        try:
            return int(body)
        except ValueError:
            return None

    def command(self, mnemonic: str, index: int | None = None, value: Any = None) -> str:
        """Send one command and return the reply value text ('' for assignments/actions).

        Queries of :data:`READ_MNEMONICS` are retried ``retries`` times on a communication
        error; anything else is sent exactly once.

        Raises
        ------
        ElmoError
            The drive answered ``?``; carries the ``EC`` code.
        ElmoCommError
            Timeout, partial reply, garbage or a failed port (after the retries for reads).
        """
        text = format_command(mnemonic, index, value)
        is_read = value is None and mnemonic in READ_MNEMONICS
        attempts = 1 + (self.retries if is_read else 0)
        with self._lock:
            for attempt in range(attempts):
                try:
                    body, is_error, code = self._exchange(text)
                except ElmoDisconnected:
                    raise
                except ElmoCommError:
                    if attempt + 1 >= attempts:
                        raise
                    self.retried += 1
                    continue
                if is_error:
                    if code is None:
                        code = self._read_error_code()
                    raise ElmoError(self.name, text, code)
                return body
        raise AssertionError("unreachable")  # pragma: no cover

    def query_int(self, mnemonic: str, index: int | None = None) -> int:
        """Query an integer variable (``PX;`` -> 1234).

        Raises
        ------
        ElmoProtocolError
            The reply is not an integer (after the retries).
        """
        last: ElmoProtocolError | None = None
        for _ in range(1 + self.retries):
            body = self.command(mnemonic, index)
            try:
                return int(body.strip())
            except ValueError:
                try:
                    f = float(body.strip())
                except ValueError:
                    f = math.nan
                if math.isfinite(f) and f.is_integer():
                    return int(f)
                last = ElmoProtocolError(self.name, format_command(mnemonic, index), f"expected an integer, got {body!r}")
        assert last is not None
        raise last

    def query_float(self, mnemonic: str, index: int | None = None) -> float:
        """Query a numeric variable as float."""
        last: ElmoProtocolError | None = None
        for _ in range(1 + self.retries):
            body = self.command(mnemonic, index)
            try:
                value = float(body.strip())
                if math.isfinite(value):
                    return value
            except ValueError:
                pass
            last = ElmoProtocolError(self.name, format_command(mnemonic, index), f"expected a number, got {body!r}")
        assert last is not None
        raise last

    def set(self, mnemonic: str, value: int | float, index: int | None = None) -> None:
        """Assign a variable (``SP=1000;``); sent once, never retried."""
        self.command(mnemonic, index, value)

    # ------------------------------------------------------------------ drive functions

    def motor_on(self) -> None:
        """``MO=1`` (enable the power stage; refused with a latched fault)."""
        self.set("MO", 1)

    def motor_off(self) -> None:
        """``MO=0`` (disable the power stage)."""
        self.set("MO", 0)

    def motor_enabled(self) -> bool:
        """``MO;`` -> whether the motor is on."""
        return self.query_int("MO") == 1

    def set_unit_mode(self, mode: int = UNIT_MODE_POSITION) -> None:
        """``UM=mode`` (5: position mode); the drive accepts it only with the motor off."""
        self.set("UM", mode)

    def unit_mode(self) -> int:
        """``UM;``."""
        return self.query_int("UM")

    def set_profile(self, speed: int, accel: int, decel: int | None = None) -> None:
        """``SP=``, ``AC=``, ``DC=`` for point-to-point moves [counts/s, counts/s^2]."""
        self.set("SP", int(speed))
        self.set("AC", int(accel))
        self.set("DC", int(accel if decel is None else decel))

    def move_absolute(self, counts: int) -> None:
        """``PA=counts; BG;`` absolute move (also used to stream setpoints: a new PA+BG
        re-targets the running profile)."""
        self.set("PA", int(counts))
        self.command("BG")

    def stop(self) -> None:
        """``ST;`` decelerate to a stop (DC)."""
        self.command("ST")

    def position(self) -> int:
        """``PX;`` main encoder position [counts]."""
        return self.query_int("PX")

    def velocity(self) -> int:
        """``VX;`` main encoder velocity [counts/s]."""
        return self.query_int("VX")

    def fault_register(self) -> int:
        """``MF;`` motor-fault register (0: none)."""
        return self.query_int("MF")

    def status_register(self) -> int:
        """``SR;`` status register."""
        return self.query_int("SR")

    def status(self) -> DriveStatus:
        """Read ``SR`` and ``MF`` and decode them."""
        sr = self.status_register()
        mf = self.fault_register()
        return DriveStatus(sr=sr, mf=mf, motor_on=bool(sr & 0x10), faults=DriveStatus.decode_mf(mf))

    def error_code(self) -> int:
        """``EC;`` code of the last refused command."""
        return self.query_int("EC")

    def safe_motor_off(self) -> bool:
        """Best effort ``MO=0`` that never raises; True if the drive confirmed it."""
        try:
            self.motor_off()
            return True
        except Exception:  # noqa: BLE001 - must never raise (used on the fault path)
            return False

    def close(self) -> None:
        """Close the port (does not switch the motor off; see :meth:`safe_motor_off`)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                try:
                    self._port.close()
                except Exception:  # noqa: BLE001
                    pass

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed
