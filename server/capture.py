"""Live frame source: an OpenCV ``VideoCapture`` device or URL read by a background thread.

The reader thread grabs continuously and keeps only the newest frame, so ``latest()`` never
blocks and never returns a stale backlog (``CAP_PROP_BUFFERSIZE`` is set to 1 where the
backend supports it). Each grabbed picture is converted to 8-bit gray, optionally cropped to
the ultrasound sector (``crop = (x, y, w, h)`` in the grabbed picture, e.g. the
``hardware.crop`` setting) and optionally resized (``scale``): the pixel spacing in
``[ultrasound]`` must describe the *output* image.

Timestamps: ``t_exposure = t_grab - exposure_delay`` on ``clock`` (the grab time minus the
known scanner + grabber latency; ``ultrasound.delay`` is the usual value).

A device that cannot be opened raises :class:`CaptureError` at construction (OpenCV itself
only returns ``isOpened() == False``). A device that stops delivering is detectable:
``stalled`` turns True when no frame arrived for ``stall_timeout`` seconds, ``frame_age()``
gives the age of the newest frame and ``error`` the last read problem; the thread keeps
trying (a file used as a device ends with ``ended = True``).
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from rads_core.config import HardwareConfig, UltrasoundConfig
from rads_core.hardware import Frame

__all__ = ["CaptureError", "CaptureSource", "capture_from_config", "parse_device"]


class CaptureError(RuntimeError):
    """The capture device cannot be opened or configured (the message names it)."""


def parse_device(device: str | int) -> str | int:
    """``"0"`` -> device index 0; anything else (path, URL, pipeline) stays a string."""
    if isinstance(device, int):
        return device
    text = device.strip()
    return int(text) if text.isdigit() else text


class CaptureSource:
    """Newest-frame source over ``cv2.VideoCapture`` with a reader thread.

    Parameters
    ----------
    device : str or int
        Device index (``0`` or ``"0"``), file path or URL.
    crop : tuple of 4 int, optional
        ``(x, y, w, h)`` of the sector in the grabbed picture [px]; ``(0, 0, 0, 0)`` or None
        keeps the whole picture. Clipped to the picture; a crop outside it is an error.
    scale : tuple of 2 int, optional
        Output ``(width, height)`` [px] after cropping (None: no resizing).
    clock : callable
        Loop clock for timestamps (default ``time.monotonic``).
    exposure_delay : float
        Latency subtracted from the grab time [s].
    stall_timeout : float
        Seconds without a new frame after which :attr:`stalled` is True.
    capture_factory : callable
        Builds the capture object from ``device`` (default ``cv2.VideoCapture``; tests pass
        a fake).
    open_timeout : float
        Seconds to wait in the constructor for the first frame (0: do not wait).

    Raises
    ------
    CaptureError
        When the device cannot be opened, or ``crop``/``scale`` are malformed.
    """

    def __init__(
        self,
        device: str | int,
        *,
        crop: tuple[int, int, int, int] | None = None,
        scale: tuple[int, int] | None = None,
        clock: Callable[[], float] = time.monotonic,
        exposure_delay: float = 0.0,
        stall_timeout: float = 0.5,
        capture_factory: Callable[[Any], Any] = cv2.VideoCapture,
        open_timeout: float = 0.0,
    ) -> None:
        self.device = parse_device(device)
        if crop is not None:
            if len(crop) != 4 or any(int(v) < 0 for v in crop):
                raise CaptureError(f"crop: expected (x, y, w, h) >= 0, got {crop!r}")
            crop = (int(crop[0]), int(crop[1]), int(crop[2]), int(crop[3]))
            if crop[2] == 0 or crop[3] == 0:
                if any(crop):
                    raise CaptureError(f"crop: width and height must be > 0, got {crop!r}")
                crop = None
        if scale is not None and (len(scale) != 2 or int(scale[0]) < 1 or int(scale[1]) < 1):
            raise CaptureError(f"scale: expected (width, height) >= 1, got {scale!r}")
        if not (math.isfinite(stall_timeout) and stall_timeout > 0):
            raise CaptureError(f"stall_timeout: expected > 0 s, got {stall_timeout!r}")
        self.crop = crop
        self.scale = None if scale is None else (int(scale[0]), int(scale[1]))
        self.clock = clock
        self.exposure_delay = float(exposure_delay)
        self.stall_timeout = float(stall_timeout)
        cap = capture_factory(self.device)
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            raise CaptureError(
                f"cannot open capture device {self.device!r} (no such device, busy, or "
                "unsupported URL/backend; check hardware.capture_device)"
            )
        try:
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        except Exception:  # noqa: BLE001 - backends without the property may raise
            pass
        self._cap = cap
        self._is_file = isinstance(self.device, str) and os.path.isfile(self.device)
        self._lock = threading.Lock()
        self._newest: Frame | None = None
        self._index = 0
        self._t_last: float | None = None
        self._t_start = clock()
        self.error: str | None = None
        self.ended = False
        self.failures = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rads-capture", daemon=True)
        self._thread.start()
        if open_timeout > 0:
            deadline = time.monotonic() + open_timeout
            while self._newest is None and not self.ended and time.monotonic() < deadline:
                time.sleep(0.002)

    # ----------------------------------------------------------------------------------
    def _process(self, img: NDArray[np.uint8]) -> NDArray[np.uint8]:
        if img.ndim == 3:
            code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            img = np.asarray(cv2.cvtColor(img, code), np.uint8)
        if self.crop is not None:
            x, y, w, h = self.crop
            hh, ww = img.shape[:2]
            if x >= ww or y >= hh:
                raise CaptureError(f"crop {self.crop} lies outside the grabbed {ww}x{hh} picture")
            img = img[y : min(y + h, hh), x : min(x + w, ww)]
        if self.scale is not None and (img.shape[1], img.shape[0]) != self.scale:
            img = np.asarray(cv2.resize(img, self.scale, interpolation=cv2.INTER_AREA), np.uint8)
        return np.ascontiguousarray(img)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ok, img = self._cap.read()
            except Exception as exc:  # noqa: BLE001 - a backend error must not kill the thread
                ok, img = False, None
                self.error = f"read failed: {exc}"
            t = self.clock()
            if not ok or img is None:
                self.failures += 1
                if self.error is None or not self.error.startswith("read failed"):
                    self.error = "device delivered no frame"
                if self._is_file:  # a video file used as a device has ended
                    self.ended = True
                    return
                self._stop.wait(0.01)
                continue
            try:
                out = self._process(np.asarray(img, dtype=np.uint8))
            except CaptureError as exc:
                self.error = str(exc)
                self._stop.wait(0.05)
                continue
            frame = Frame(image=out, t_exposure=t - self.exposure_delay, index=self._index)
            with self._lock:
                self._newest = frame
                self._t_last = t
                self._index += 1
            self.failures = 0

    # FrameSource ----------------------------------------------------------------------
    def latest(self) -> Frame | None:
        """The newest grabbed frame (None before the first); never blocks on the device."""
        with self._lock:
            return self._newest

    def frame_age(self) -> float:
        """Seconds since the newest frame was grabbed (since start when none yet)."""
        with self._lock:
            t = self._t_last if self._t_last is not None else self._t_start
        return self.clock() - t

    @property
    def stalled(self) -> bool:
        """True when no frame arrived for ``stall_timeout`` seconds (or the stream ended)."""
        return self.ended or self.frame_age() > self.stall_timeout

    @property
    def frames_grabbed(self) -> int:
        """Number of frames grabbed so far."""
        with self._lock:
            return self._index

    def close(self) -> None:
        """Stop the reader thread and release the device (idempotent)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        try:
            self._cap.release()
        except Exception:  # noqa: BLE001
            pass

    def __enter__(self) -> CaptureSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def capture_from_config(
    hw_cfg: HardwareConfig,
    us_cfg: UltrasoundConfig,
    *,
    clock: Callable[[], float] = time.monotonic,
    resize: bool = True,
    **kwargs: Any,
) -> CaptureSource:
    """Open ``hardware.capture_device`` with ``hardware.crop``; resize the sector to
    ``(ultrasound.width_px, ultrasound.height_px)`` when ``resize`` (so the configured pixel
    spacing applies) and stamp frames with ``ultrasound.delay``.
    """
    crop = tuple(int(v) for v in hw_cfg.crop)
    return CaptureSource(
        hw_cfg.capture_device,
        crop=(crop[0], crop[1], crop[2], crop[3]),
        scale=(us_cfg.width_px, us_cfg.height_px) if resize else None,
        clock=clock,
        exposure_delay=us_cfg.delay,
        **kwargs,
    )
