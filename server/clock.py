"""Clocks for the control loop: the real monotonic clock and a simulated clock.

The loop never calls :func:`time.monotonic` or :func:`time.sleep` directly; it asks its
clock. On hardware that is :class:`MonotonicClock`; in simulation (tests, experiments,
``rads soak``) it is :class:`SimClock`, whose time only moves when the loop advances it, so
a run is deterministic for a seed and as fast as the computer allows.

Both clocks give seconds (float). Frame exposure times and beat times from the backends
are on the same clock the loop uses (see :mod:`rads_core.hardware`).
"""

from __future__ import annotations

import threading
import time
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "MonotonicClock", "SimClock"]


@runtime_checkable
class Clock(Protocol):
    """What the control loop needs from a clock."""

    #: True when time only moves through :meth:`sleep_until` (simulation).
    simulated: bool

    def now(self) -> float:
        """Current time [s]."""
        ...

    def sleep_until(self, deadline: float) -> None:
        """Return at (or, for a real clock, as soon as possible after) ``deadline`` [s]."""
        ...


class MonotonicClock:
    """The real clock: :func:`time.monotonic`, sleeping to absolute deadlines.

    :meth:`sleep_until` sleeps to about ``spin`` seconds before the deadline and then
    yields in a short busy wait, so the wake-up jitter is well below a millisecond on an
    idle machine (``time.sleep`` alone often overshoots by ~0.1-1 ms).

    Parameters
    ----------
    spin : float
        Final busy-wait interval [s] (0 disables it).
    """

    simulated = False

    def __init__(self, spin: float = 0.0005) -> None:
        if not spin >= 0.0:
            raise ValueError(f"spin: expected a non-negative number of seconds, got {spin!r}")
        self._spin = float(spin)

    def now(self) -> float:
        """``time.monotonic()`` [s]."""
        return time.monotonic()

    def sleep_until(self, deadline: float) -> None:
        """Sleep until the absolute monotonic time ``deadline`` [s]."""
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return
            if remaining > self._spin:
                time.sleep(remaining - self._spin)
            else:
                time.sleep(0)


class SimClock:
    """Simulated time: starts at ``start`` and moves only when told.

    ``sleep_until(t)`` jumps to ``t`` at once (never backwards), so a loop driven by this
    clock runs as fast as possible. Thread-safe.

    Parameters
    ----------
    start : float
        Initial time [s].
    """

    simulated = True

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)
        self._lock = threading.Lock()

    def now(self) -> float:
        """Current simulated time [s]."""
        return self._t

    def sleep_until(self, deadline: float) -> None:
        """Advance to ``deadline`` [s] (no-op when it is in the past)."""
        with self._lock:
            if deadline > self._t:
                self._t = float(deadline)

    def advance(self, dt: float) -> float:
        """Advance by ``dt`` >= 0 seconds; returns the new time."""
        if not dt >= 0.0:
            raise ValueError(f"dt: expected a non-negative number of seconds, got {dt!r}")
        with self._lock:
            self._t += float(dt)
            return self._t
