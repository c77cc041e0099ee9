"""Hardware interfaces: the protocols every backend (simulated or real) implements.

Nothing above these protocols knows whether it drives the simulator or the real sheath.
Joint vector ``q = [psi_x, psi_y, z_stage]``: pulley angles in rad, linear stage in m.
Frame timestamps are the *exposure* time on the clock the control loop uses (simulated
time in simulation, ``time.monotonic()`` on hardware).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

__all__ = ["Frame", "FrameSource", "Actuators", "BeatSource", "DriveFault"]


class DriveFault(RuntimeError):
    """A drive stopped answering, answered garbage or reported a fault."""


@dataclass(frozen=True)
class Frame:
    """One ultrasound frame.

    Attributes
    ----------
    image : ndarray, shape (H, W), uint8
        Grayscale B-mode image, row 0 nearest the transducer.
    t_exposure : float
        Exposure time [s] on the loop clock (arrival is later by the imaging delay).
    index : int
        Monotonic frame counter of the source.
    """

    image: NDArray[np.uint8]
    t_exposure: float
    index: int


@runtime_checkable
class FrameSource(Protocol):
    """Gives the newest frame (never blocks for long)."""

    def latest(self) -> Frame | None:
        """The newest frame available now, or None when there is none yet."""
        ...

    def close(self) -> None:
        """Release the device or file."""
        ...


@runtime_checkable
class Actuators(Protocol):
    """Two pulley drives and the linear stage (CRTK naming)."""

    def enable(self) -> None:
        """Power the drives (motor on)."""
        ...

    def disable(self) -> None:
        """Power off the drives (motor off); must never raise."""
        ...

    @property
    def enabled(self) -> bool:
        """Whether the drives are powered."""
        ...

    def servo_jp(self, q: NDArray[np.float64]) -> None:
        """Stream a joint setpoint ``[psi_x rad, psi_y rad, z_stage m]``; raises DriveFault."""
        ...

    def measured_jp(self) -> NDArray[np.float64]:
        """Measured joints ``[psi_x, psi_y, z_stage]``; raises DriveFault."""
        ...

    def close(self) -> None:
        """Disable and release the ports."""
        ...


@runtime_checkable
class BeatSource(Protocol):
    """An ECG-like beat trigger (R-wave times)."""

    def last_beat(self) -> float | None:
        """Time [s, loop clock] of the most recent beat, or None before the first."""
        ...
