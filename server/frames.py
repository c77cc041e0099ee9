"""Frame sources from files (image files, a directory of images, a video file) and synthetic
frames rendered from a tip-position provider.

Each source implements :class:`rads_core.hardware.FrameSource` (``latest()``, ``close()``)
and can also be iterated for batch processing (``for frame in source: ...``), which yields
every frame once, in order, as fast as the caller consumes them.

Pacing
------
``paced=True`` (default) replays the recording in real time on ``clock``: ``latest()`` gives
the frame whose time has come (``index = floor((now - t0) * fps)``, skipping frames the caller
was too slow for) and repeats it until the next one is due; after the last frame it keeps
returning the last one (``exhausted`` becomes True) or starts again when ``loop=True``.
``paced=False`` gives the next frame on every call ("as fast as asked") and None at the end
(or starts again when ``loop=True``).

Frame timestamps ``t_exposure`` are ``t0 + index / fps`` on ``clock`` (``t0`` = the first
call to ``latest()``). Images are 8-bit grayscale (colour files and video frames are
converted).
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from rads_core.config import UltrasoundConfig
from rads_core.hardware import Frame
from rads_core.ultrasound import UltrasoundRenderer

__all__ = [
    "IMAGE_SUFFIXES",
    "VIDEO_SUFFIXES",
    "FrameSourceError",
    "ImageFilesSource",
    "SyntheticSource",
    "DirectorySource",
    "VideoFileSource",
    "list_images",
    "open_frame_source",
    "read_gray",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".mpg", ".mpeg", ".m4v", ".wmv", ".webm")


class FrameSourceError(RuntimeError):
    """A file or directory cannot be used as a frame source (the message names it)."""


def _natural_key(path: Path) -> list[object]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def list_images(directory: str | Path) -> list[Path]:
    """Image files of a directory in natural order (``f2`` before ``f10``)."""
    d = Path(directory)
    return sorted(
        (p for p in d.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
        key=_natural_key,
    )


def read_gray(path: Path) -> NDArray[np.uint8] | None:
    """Read an image file as 8-bit grayscale; None when it cannot be decoded."""
    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
    if data is None or data.size == 0:
        return None
    img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    return None if img is None else np.asarray(img, dtype=np.uint8)


def _to_gray(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    if img.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        img = np.asarray(cv2.cvtColor(img, code), dtype=np.uint8)
    return np.ascontiguousarray(img)


def _due_index(t: float, t0: float, fps: float) -> int:
    """Index of the newest frame exposed by time ``t`` [s] in a stream whose frame 0 is
    exposed at ``t0`` [s], ``fps`` frames per second (a call at an exact frame time gets that
    frame despite rounding)."""
    return int(math.floor((t - t0) * fps + 1e-9))


class _PacedSource:
    """Shared pacing logic; subclasses implement ``_count``, ``_read(index)``."""

    def __init__(
        self, *, fps: float, paced: bool, loop: bool, clock: Callable[[], float]
    ) -> None:
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps: expected a positive frame rate, got {fps!r}")
        self.fps = float(fps)
        self.paced = paced
        self.loop = loop
        self.clock = clock
        self._t0: float | None = None
        self._next = 0  # unpaced: next index to give
        self._served = 0  # unpaced: running frame counter (grows across loops)
        self._last: Frame | None = None
        self.exhausted = False
        self.closed = False

    # subclasses --------------------------------------------------------------------
    def _count(self) -> int | None:
        raise NotImplementedError

    def _read(self, index: int) -> NDArray[np.uint8] | None:
        raise NotImplementedError

    def _rewind(self) -> None:
        """Go back to the first frame (video files reopen)."""

    # FrameSource -------------------------------------------------------------------
    def latest(self) -> Frame | None:
        """The newest frame (paced) or the next frame (unpaced); see the module docstring."""
        if self.closed:
            return None
        now = self.clock()
        if self._t0 is None:
            self._t0 = now
        if not self.paced:
            return self._next_unpaced(now)
        due = _due_index(now, self._t0, self.fps)
        n = self._count()
        if n is not None and n > 0 and due >= n:
            if self.loop:
                if self._last is not None and self._last.index == due:
                    return self._last
                return self._serve(due % n, due)
            self.exhausted = True
            if self._last is not None and self._last.index == n - 1:
                return self._last
            return self._serve(n - 1, n - 1)
        if self._last is not None and self._last.index == due:
            return self._last
        return self._serve(due, due)

    def _serve(self, pos: int, index: int) -> Frame | None:
        img = self._read(pos)
        if img is None:
            self.exhausted = True
            return self._last
        assert self._t0 is not None
        self._last = Frame(image=img, t_exposure=self._t0 + index / self.fps, index=index)
        return self._last

    def _next_unpaced(self, now: float) -> Frame | None:
        img = self._read(self._next)
        if img is None:
            if not self.loop or self._next == 0:
                self.exhausted = True
                return None
            self._rewind()
            self._next = 0
            img = self._read(0)
            if img is None:
                self.exhausted = True
                return None
        assert self._t0 is not None
        frame = Frame(image=img, t_exposure=self._t0 + self._served / self.fps, index=self._served)
        self._next += 1
        self._served += 1
        self._last = frame
        return frame

    def __iter__(self) -> Iterator[Frame]:
        """Every frame once, in order, unpaced (independent of ``latest()``)."""
        self._rewind()
        i = 0
        t0 = self.clock()
        while not self.closed:
            img = self._read(i)
            if img is None:
                return
            yield Frame(image=img, t_exposure=t0 + i / self.fps, index=i)
            i += 1

    def __len__(self) -> int:
        n = self._count()
        return 0 if n is None else n

    def close(self) -> None:
        """Release the file."""
        self.closed = True

    def __enter__(self) -> _PacedSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ImageFilesSource(_PacedSource):
    """Frames from a list of image files, in the given order.

    Parameters
    ----------
    paths : sequence of path
        Image files (any format OpenCV decodes; colour is converted to gray).
    fps : float
        Frame rate used for pacing and timestamps [1/s].
    paced, loop, clock
        See the module docstring; ``clock`` defaults to ``time.monotonic``.

    Raises
    ------
    FrameSourceError
        When the list is empty or a path does not exist.
    """

    def __init__(
        self,
        paths: Sequence[str | Path],
        *,
        fps: float = 25.0,
        paced: bool = True,
        loop: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(fps=fps, paced=paced, loop=loop, clock=clock)
        self.paths = [Path(p) for p in paths]
        if not self.paths:
            raise FrameSourceError("no image files given")
        for p in self.paths:
            if not p.is_file():
                raise FrameSourceError(f"no such image file: {p}")
        self.unreadable: list[Path] = []
        self._shape: tuple[int, ...] = (1, 1)

    def _count(self) -> int:
        return len(self.paths)

    def _read(self, index: int) -> NDArray[np.uint8] | None:
        if index >= len(self.paths):
            return None
        img = read_gray(self.paths[index])
        if img is None:
            # keep the stream going: an undecodable file gives a blank frame
            self.unreadable.append(self.paths[index])
            return np.zeros(self._shape, np.uint8)
        self._shape = img.shape
        return img

    def path_of(self, index: int) -> Path:
        """The file of frame ``index`` (modulo the list length)."""
        return self.paths[index % len(self.paths)]


class DirectorySource(ImageFilesSource):
    """Frames from the image files of a directory, in natural order (``f2`` before ``f10``).

    Raises
    ------
    FrameSourceError
        When ``path`` is not a directory or holds no image file.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        fps: float = 25.0,
        paced: bool = True,
        loop: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        d = Path(path)
        if not d.is_dir():
            raise FrameSourceError(f"not a directory: {d}")
        files = list_images(d)
        if not files:
            raise FrameSourceError(
                f"no image files ({', '.join(IMAGE_SUFFIXES)}) in directory {d}"
            )
        self.directory = d
        super().__init__(files, fps=fps, paced=paced, loop=loop, clock=clock)


class VideoFileSource(_PacedSource):
    """Frames from a video file through ``cv2.VideoCapture``.

    Parameters
    ----------
    path : path
        Video file.
    fps : float, optional
        Override the file's frame rate (default: the rate in the file, 25 if it has none).
    paced, loop, clock
        See the module docstring.

    Raises
    ------
    FrameSourceError
        When the file does not exist or OpenCV cannot open it.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        fps: float | None = None,
        paced: bool = True,
        loop: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FrameSourceError(f"no such video file: {self.path}")
        self._cap = cv2.VideoCapture(str(self.path))
        if not self._cap.isOpened():
            raise FrameSourceError(f"cannot open video file {self.path} (unsupported codec or container?)")
        file_fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        rate = fps if fps is not None else (file_fps if math.isfinite(file_fps) and file_fps > 0 else 25.0)
        super().__init__(fps=rate, paced=paced, loop=loop, clock=clock)
        n = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self._n: int | None = n if n > 0 else None
        self._pos = 0  # index of the next frame the capture will decode

    def _count(self) -> int | None:
        return self._n

    def _rewind(self) -> None:
        if self._pos != 0:
            self._cap.release()
            self._cap = cv2.VideoCapture(str(self.path))
            self._pos = 0

    def _read(self, index: int) -> NDArray[np.uint8] | None:
        if self.closed:
            return None
        if index < self._pos:
            self._rewind()
        while self._pos < index:  # skip frames the caller was too slow for
            if not self._cap.grab():
                self._n = self._pos
                return None
            self._pos += 1
        ok, img = self._cap.read()
        if not ok or img is None:
            self._n = self._pos
            return None
        self._pos += 1
        return _to_gray(np.asarray(img, dtype=np.uint8))

    def close(self) -> None:
        """Release the capture."""
        super().close()
        self._cap.release()


class SyntheticSource:
    """Synthetic B-mode frames of a tip that moves as ``tip_at(t)`` says (a FrameSource).

    Frames are exposed every ``1 / fps`` seconds on ``clock`` and become available
    ``delay`` seconds after their exposure (the imaging latency); ``latest()`` renders the
    newest available one (once) with :class:`rads_core.ultrasound.UltrasoundRenderer`, the
    tip velocity from a central difference of ``tip_at`` (motion smear), and
    ``out_of_plane_at(t)`` [m] when given. For a whole simulated robot use
    :class:`rads_core.sim.SimWorld`; this source is for demos and segmentation tests.

    Parameters
    ----------
    us_cfg : UltrasoundConfig
        Image geometry; ``frame_rate`` and ``delay`` are the defaults of ``fps``/``delay``.
    sheath_radius : float
        Sheath outer radius [m].
    tip_at : callable
        ``t [s] -> (x, y) [m]`` in the base frame.
    out_of_plane_at : callable, optional
        ``t [s] -> distance from the image plane [m]``.
    fps, delay : float, optional
        Frame rate [1/s] and exposure-to-availability latency [s].
    clock : callable
        Loop clock (default ``time.monotonic``).
    seed : int
        Seeds the textures and every frame (frame k uses ``default_rng([seed, k])``).
    """

    def __init__(
        self,
        us_cfg: UltrasoundConfig,
        sheath_radius: float,
        tip_at: Callable[[float], Sequence[float] | NDArray[np.float64]],
        *,
        out_of_plane_at: Callable[[float], float] | None = None,
        fps: float | None = None,
        delay: float | None = None,
        clock: Callable[[], float] = time.monotonic,
        seed: int = 0,
    ) -> None:
        self.fps = float(us_cfg.frame_rate if fps is None else fps)
        self.delay = float(us_cfg.delay if delay is None else delay)
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps: expected a positive frame rate, got {fps!r}")
        if not (math.isfinite(self.delay) and self.delay >= 0):
            raise ValueError(f"delay: expected >= 0 s, got {delay!r}")
        self.renderer = UltrasoundRenderer(us_cfg, sheath_radius, seed=seed, bank_size=3)
        self.tip_at = tip_at
        self.out_of_plane_at = out_of_plane_at
        self.clock = clock
        self.seed = seed
        self._t0: float | None = None
        self._last: Frame | None = None
        self.closed = False

    def latest(self) -> Frame | None:
        """The newest frame whose exposure is at least ``delay`` old (None before)."""
        if self.closed:
            return None
        now = self.clock()
        if self._t0 is None:
            self._t0 = now
        k = _due_index(now - self.delay, self._t0, self.fps)
        if k < 0:
            return None
        if self._last is not None and self._last.index == k:
            return self._last
        t = self._t0 + k / self.fps
        h = 0.5 / self.fps
        tip = np.asarray(self.tip_at(t), dtype=np.float64)
        vel = (np.asarray(self.tip_at(t + h), float) - np.asarray(self.tip_at(t - h), float)) / (2 * h)
        oop = float(self.out_of_plane_at(t)) if self.out_of_plane_at is not None else 0.0
        img, _ = self.renderer.render(
            tip, rng=np.random.default_rng([self.seed, k]), out_of_plane_m=oop, speed_m_s=vel
        )
        self._last = Frame(image=img, t_exposure=t, index=k)
        return self._last

    def close(self) -> None:
        """Stop giving frames."""
        self.closed = True


def open_frame_source(
    path: str | Path,
    *,
    fps: float | None = None,
    paced: bool = True,
    loop: bool = False,
    clock: Callable[[], float] = time.monotonic,
) -> ImageFilesSource | VideoFileSource:
    """Open a directory, an image file or a video file as a frame source (by its kind).

    Raises
    ------
    FrameSourceError
        When the path does not exist or is neither a directory, an image nor a video.
    """
    p = Path(path)
    if p.is_dir():
        return DirectorySource(p, fps=fps or 25.0, paced=paced, loop=loop, clock=clock)
    if not p.exists():
        raise FrameSourceError(f"no such file or directory: {p}")
    suffix = p.suffix.lower()
    if suffix in IMAGE_SUFFIXES:
        return ImageFilesSource([p], fps=fps or 25.0, paced=paced, loop=loop, clock=clock)
    if suffix in VIDEO_SUFFIXES:
        return VideoFileSource(p, fps=fps, paced=paced, loop=loop, clock=clock)
    # unknown suffix: try as an image, then as a video
    if read_gray(p) is not None:
        return ImageFilesSource([p], fps=fps or 25.0, paced=paced, loop=loop, clock=clock)
    try:
        return VideoFileSource(p, fps=fps, paced=paced, loop=loop, clock=clock)
    except FrameSourceError:
        raise FrameSourceError(f"not an image, video or directory: {p}") from None
