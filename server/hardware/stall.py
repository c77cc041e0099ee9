"""Turn a live frame source that stopped delivering into a clear fault (not a silent hang).

The loop's supervisor already holds when no new frame arrived for ``[supervisor]
frame_timeout``; a grabber or PLUS server that stays silent much longer is broken, and
:class:`StallGuard` then raises :class:`FrameStall` from ``latest()`` -- the control loop turns
any exception of a cycle into its ``fault`` state (motors disabled) with this message.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from rads_core.hardware import Frame, FrameSource

__all__ = ["FrameStall", "StallGuard"]


class FrameStall(RuntimeError):
    """A live frame source delivered no new frame for too long."""


class StallGuard:
    """A :class:`~rads_core.hardware.FrameSource` wrapper that raises when frames stop.

    Parameters
    ----------
    source : FrameSource
        The live source (capture, PLUS); ``latest()`` must never block.
    name : str
        Device description for the message (``capture device '0'``).
    stall_timeout : float
        No new frame (new index) for this long -> :class:`FrameStall` [s].
    clock : callable
        Clock [s] (the loop clock; real time on hardware).
    """

    def __init__(
        self,
        source: FrameSource,
        name: str,
        stall_timeout: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(stall_timeout) and stall_timeout > 0):
            raise ValueError(f"stall_timeout: expected > 0 s, got {stall_timeout!r}")
        self.source = source
        self.name = name
        self.stall_timeout = float(stall_timeout)
        self._clock = clock
        self._last_index: int | None = None
        self._last_new = clock()
        self._reported = False

    def latest(self) -> Frame | None:
        """The source's newest frame.

        Raises
        ------
        FrameStall
            No new frame for ``stall_timeout`` seconds (names the device and its last error).
            Raised once per stall: afterwards the old frame is returned again (the loop is in
            its fault state by then, and its frame-timeout hold still applies after a reset)
            until a new frame re-arms the guard.
        """
        frame = self.source.latest()
        now = self._clock()
        if frame is not None and frame.index != self._last_index:
            self._last_index = frame.index
            self._last_new = now
            self._reported = False
        elif now - self._last_new > self.stall_timeout and not self._reported:
            self._reported = True
            err = getattr(self.source, "error", None) or getattr(self.source, "last_error", None)
            raise FrameStall(
                f"{self.name} stalled: no new frame for {now - self._last_new:.2f} s "
                f"(limit {self.stall_timeout:g} s)" + (f"; last error: {err}" if err else "")
            )
        return frame

    def close(self) -> None:
        """Close the source."""
        self.source.close()

    def __getattr__(self, name: str) -> Any:
        if name == "source":
            raise AttributeError(name)
        return getattr(self.source, name)
