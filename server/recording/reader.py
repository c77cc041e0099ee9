"""Read RADS recordings (HDF5, layout in :mod:`server.recording.writer`) and replay frames.

Examples
--------
>>> with Recording("recordings/rads-20260101-120000-000.h5") as rec:  # doctest: +SKIP
...     t, x = rec.field("t"), rec.field("measured_x")
...     first = rec.frame(0)                   # (H, W) uint8
...     cfg = rec.config                       # RadsConfig the session ran with
>>> src = ReplayFrameSource(rec, speed=None)   # doctest: +SKIP (one frame per latest())
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

from rads_core.config import ConfigError, RadsConfig, loads
from rads_core.hardware import Frame

from .writer import FORMAT_NAME, FieldSpec

__all__ = [
    "Recording",
    "RecordingEvent",
    "RecordingFormatError",
    "RecordingInfo",
    "ReplayFrameSource",
    "list_recordings",
]


class RecordingFormatError(ValueError):
    """The file is not a readable RADS recording; the message says why."""


@dataclass(frozen=True)
class RecordingEvent:
    """One logged event: time [s, loop clock], kind, decoded JSON data."""

    t: float
    kind: str
    data: Any


@dataclass(frozen=True)
class RecordingInfo:
    """Summary of one recording file (what ``GET /api/recordings`` lists)."""

    id: str
    path: Path
    start_time_utc: str
    duration_s: float
    cycles: int
    frames: int
    size_bytes: int
    complete: bool


def _open_h5(path: Path) -> h5py.File:
    try:
        # SWMR read works for files still being written and for files whose writer was
        # killed (their "open for write" flag is still set).
        return h5py.File(path, "r", libver="latest", swmr=True)
    except OSError:
        try:
            return h5py.File(path, "r")
        except OSError as exc:
            raise RecordingFormatError(f"{path}: cannot open as HDF5: {exc}") from exc


class Recording:
    """An open recording (read-only; safe on a file that is still being written).

    Parameters
    ----------
    path : path-like
        The ``.h5`` file.

    Raises
    ------
    RecordingFormatError
        Not HDF5, or not a ``rads-recording`` file.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise RecordingFormatError(f"{self.path}: no such recording file")
        self._f = _open_h5(self.path)
        fmt = self._f.attrs.get("format")
        if isinstance(fmt, bytes):
            fmt = fmt.decode()
        if fmt != FORMAT_NAME or "cycles" not in self._f:
            self._f.close()
            raise RecordingFormatError(
                f"{self.path}: not a {FORMAT_NAME} file (format attribute {fmt!r})"
            )
        self._cache: dict[str, NDArray[Any]] = {}

    # -------------------------------------------------------------- metadata
    @property
    def id(self) -> str:
        """Recording id (file stem)."""
        return self.path.stem

    @property
    def attrs(self) -> dict[str, Any]:
        """Root attributes (format, software_version, start_time_utc, config_toml, ...)."""
        return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in self._f.attrs.items()}

    @property
    def config(self) -> RadsConfig:
        """The configuration the session ran with."""
        text = self.attrs.get("config_toml", "")
        try:
            return loads(str(text))
        except ConfigError as exc:
            raise RecordingFormatError(f"{self.path}: stored configuration invalid: {exc}") from exc

    @property
    def complete(self) -> bool:
        """True when the writer closed the file cleanly (False after a crash/kill)."""
        return bool(self._f.attrs.get("complete", False))

    @property
    def schema(self) -> tuple[FieldSpec, ...]:
        """The per-cycle columns stored in this file."""
        raw = json.loads(self._f["cycles"].attrs["schema_json"])
        return tuple(
            FieldSpec(n, d, u, desc, float("nan") if fill == "nan" else fill)
            for n, d, u, desc, fill in raw
        )

    @property
    def status(self) -> dict[str, float]:
        """Writer counters at the last flush (rows, frames, dropped_records, ...)."""
        st = self._f["status"]
        return {k: st[k][0].item() for k in st}

    @property
    def n_cycles(self) -> int:
        """Number of complete cycle rows (the shortest column, robust after a kill)."""
        g = self._f["cycles"]
        return min((g[k].shape[0] for k in g), default=0)

    @property
    def names(self) -> tuple[str, ...]:
        """Names of the stored per-cycle columns."""
        return tuple(s.name for s in self.schema)

    @property
    def duration(self) -> float:
        """Time from the first to the last recorded cycle [s] (0 for < 2 cycles)."""
        t = self.field("t")
        ok = t[np.isfinite(t)]
        return float(ok[-1] - ok[0]) if ok.size >= 2 else 0.0

    # -------------------------------------------------------------- per-cycle data
    def field(self, name: str) -> NDArray[Any]:
        """One per-cycle column, shape ``(n_cycles,)``; strings decoded to ``str``.

        Raises
        ------
        KeyError
            Unknown column (the message lists the stored ones).
        """
        if name not in self._cache:
            g = self._f["cycles"]
            if name not in g:
                raise KeyError(f"no column {name!r} in {self.path.name}; stored: {sorted(g)}")
            arr = g[name][: self.n_cycles]
            if arr.dtype.kind == "S":
                arr = np.array([b.decode("utf-8", "ignore") for b in arr], dtype=object)
            self._cache[name] = arr
        return self._cache[name]

    @property
    def cycles(self) -> dict[str, NDArray[Any]]:
        """All per-cycle columns as ``{name: array}``."""
        return {n: self.field(n) for n in self.names}

    def has(self, name: str) -> bool:
        """Whether a column exists and holds at least one finite (or non-empty) value."""
        if name not in self._f["cycles"]:
            return False
        a = self.field(name)
        if a.dtype.kind == "f":
            return bool(np.isfinite(a).any())
        return a.size > 0

    # -------------------------------------------------------------- frames
    @property
    def n_frames(self) -> int:
        """Number of stored frames."""
        if "frames" not in self._f:
            return 0
        g = self._f["frames"]
        return min(g["images"].shape[0], g["t"].shape[0], g["row"].shape[0])

    @property
    def frame_shape(self) -> tuple[int, int] | None:
        """``(H, W)`` of the stored frames (None before the writer made the dataset)."""
        if "frames" not in self._f:
            return None
        s = self._f["frames/images"].shape
        return int(s[1]), int(s[2])

    def frame(self, i: int) -> NDArray[np.uint8]:
        """Frame ``i`` (0..n_frames-1) as ``(H, W) uint8``."""
        n = self.n_frames
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range (recording has {n} frames)")
        return np.asarray(self._f["frames/images"][i % n], dtype=np.uint8)

    def frame_table(self, name: str) -> NDArray[Any]:
        """A frame column: ``t``, ``t_exposure``, ``index`` or ``row`` (shape (n_frames,))."""
        if "frames" not in self._f:
            return np.zeros(0)
        return np.asarray(self._f["frames"][name][: self.n_frames])

    def iter_frames(self) -> Iterator[tuple[int, NDArray[np.uint8]]]:
        """Yield ``(row in /cycles, image)`` for each stored frame."""
        rows = self.frame_table("row")
        for i in range(self.n_frames):
            yield int(rows[i]), self.frame(i)

    # -------------------------------------------------------------- events
    @property
    def events(self) -> list[RecordingEvent]:
        """All logged events in order."""
        g = self._f["events"]
        n = min(g[k].shape[0] for k in ("t", "kind", "offset", "length"))
        if n == 0:
            return []
        data = g["data"][:].tobytes()
        out = []
        for t, k, o, ln in zip(g["t"][:n], g["kind"][:n], g["offset"][:n], g["length"][:n],
                               strict=True):
            chunk = data[int(o): int(o) + int(ln)]
            try:
                payload = json.loads(chunk.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError):
                continue  # a torn last event after a kill
            out.append(RecordingEvent(float(t), k.decode("utf-8", "ignore"), payload))
        return out

    def regions(self) -> list[NDArray[np.float64]]:
        """Every distinct forbidden region ever active, as ``(M, 2)`` vertex arrays [m]."""
        seen: list[NDArray[np.float64]] = []
        keys: set[bytes] = set()
        for ev in self.events:
            if ev.kind != "regions" or not isinstance(ev.data, dict):
                continue
            for verts in ev.data.values():
                v = np.asarray(verts, dtype=float).reshape(-1, 2)
                key = v.tobytes()
                if key not in keys:
                    keys.add(key)
                    seen.append(v)
        return seen

    def refresh(self) -> None:
        """See rows/frames appended since opening (a recording still being written).

        Calls HDF5 SWMR ``refresh()`` on every dataset and drops the cached columns.
        """
        self._cache.clear()
        if self._f.swmr_mode:
            def visit(_name: str, obj: Any) -> None:
                if isinstance(obj, h5py.Dataset):
                    obj.refresh()

            self._f.visititems(visit)

    def info(self) -> RecordingInfo:
        """Summary for listings."""
        return RecordingInfo(
            id=self.id, path=self.path, start_time_utc=str(self.attrs.get("start_time_utc", "")),
            duration_s=self.duration, cycles=self.n_cycles, frames=self.n_frames,
            size_bytes=self.path.stat().st_size, complete=self.complete,
        )

    def close(self) -> None:
        """Close the file."""
        self._f.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def list_recordings(directory: str | os.PathLike[str]) -> list[RecordingInfo]:
    """Summaries of the readable ``*.h5`` recordings in ``directory`` (newest first).

    Files that are not recordings are skipped.
    """
    d = Path(directory)
    out: list[RecordingInfo] = []
    if not d.is_dir():
        return out
    for p in sorted(d.glob("*.h5")):
        try:
            with Recording(p) as rec:
                out.append(rec.info())
        except (RecordingFormatError, OSError, KeyError):
            continue
    out.sort(key=lambda i: (i.start_time_utc, i.id), reverse=True)
    return out


class ReplayFrameSource:
    """A recording's frames as a :class:`rads_core.hardware.FrameSource`.

    Parameters
    ----------
    recording : Recording or path-like
        The recording (opened here when a path is given, and closed by :meth:`close`).
    speed : float or None
        ``> 0``: paced at the recorded times, ``speed`` times real time (1.0: as recorded),
        on ``clock``; ``latest()`` returns the newest frame whose recorded arrival time has
        passed. ``None``: as fast as asked: every ``latest()`` returns the next frame.
    clock : callable, optional
        Clock for pacing and for the returned exposure times (default
        ``time.monotonic``; pass the loop's clock, e.g. a simulated one).
    loop : bool
        Start again from the first frame at the end (else ``latest()`` keeps returning the
        last frame in paced mode and None in as-fast mode once exhausted).
    rebase_time : bool
        Paced mode: map the recorded times onto ``clock``: recorded time ``origin`` is the
        clock at the first ``latest()`` call, so ``t_exposure = start + (t_rec - origin) /
        speed`` (the recorded imaging delay is kept, scaled). As-fast mode: ignored,
        recorded times are returned unchanged.
    origin : float, optional
        Recorded loop time that corresponds to the first call (default: the first frame's
        cycle time; pass the recording's first cycle time to replay a whole session).

    Notes
    -----
    ``Frame.index`` is the replay's own monotonic counter (0, 1, ...), so a consumer that
    deduplicates by index sees every replayed frame once, also across loops.
    """

    def __init__(
        self,
        recording: Recording | str | os.PathLike[str],
        *,
        speed: float | None = 1.0,
        clock: Callable[[], float] | None = None,
        loop: bool = False,
        rebase_time: bool = True,
        origin: float | None = None,
    ) -> None:
        self._own = not isinstance(recording, Recording)
        self.recording: Recording = (
            recording if isinstance(recording, Recording) else Recording(recording)
        )
        if speed is not None and not (speed > 0 and np.isfinite(speed)):
            raise ValueError(f"speed must be > 0 or None, got {speed!r}")
        self.speed = speed
        self.clock = clock or time.monotonic
        self.loop = loop
        self.rebase_time = rebase_time
        self._n = self.recording.n_frames
        self._t = self.recording.frame_table("t").astype(float)
        self._te = self.recording.frame_table("t_exposure").astype(float)
        if self._n:
            bad = ~np.isfinite(self._te)
            self._te[bad] = self._t[bad]
            span = float(self._t[-1] - self._t[0]) if self._n > 1 else 0.0
            dt = float(np.median(np.diff(self._t))) if self._n > 1 else 0.0
            self._period = span + (dt if dt > 0 else 0.04)
        else:
            self._period = 0.0
        self._origin = float(origin) if origin is not None else (
            float(self._t[0]) if self._n else 0.0)
        self._start: float | None = None
        self._next = 0  # as-fast mode: next position to return
        self._served = -1  # absolute position (loops included) of the last frame returned
        self._cache: tuple[int, NDArray[np.uint8]] | None = None
        self._count = -1

    @property
    def n_frames(self) -> int:
        """Frames in the recording."""
        return self._n

    @property
    def exhausted(self) -> bool:
        """True when not looping and every frame has been returned."""
        return not self.loop and self._served >= self._n - 1

    def _image(self, i: int) -> NDArray[np.uint8]:
        if self._cache is None or self._cache[0] != i:
            self._cache = (i, self.recording.frame(i))
        return self._cache[1]

    def _make(self, absolute: int, t_offset: float) -> Frame:
        i = absolute % self._n
        cycles = absolute // self._n
        te = self._te[i] + cycles * self._period + t_offset
        if absolute != self._served:
            self._served = absolute
            self._count += 1
        return Frame(image=self._image(i), t_exposure=float(te), index=self._count)

    def latest(self) -> Frame | None:
        """The newest due frame (paced) or the next frame (as fast as asked); see class doc."""
        if self._n == 0:
            return None
        if self.speed is None:
            if self._next >= self._n and not self.loop:
                return None
            frame = self._make(self._next, 0.0)
            self._next += 1
            return frame
        now = self.clock()
        if self._start is None:
            self._start = now
        elapsed = (now - self._start) * self.speed
        target = self._origin + elapsed
        if target < self._t[0] - 1e-9:
            return None  # the first frame is not due yet
        if self.loop and self._period > 0:
            cycles = int((target - self._t[0]) // self._period)
            pos = int(np.searchsorted(self._t, target - cycles * self._period + 1e-9,
                                      side="right")) - 1
            absolute = cycles * self._n + max(pos, 0)
        else:
            pos = int(np.searchsorted(self._t, target + 1e-9, side="right")) - 1
            absolute = min(max(pos, 0), self._n - 1)
        frame = self._make(absolute, 0.0)
        if not self.rebase_time:
            return frame
        # recorded (exposure) time -> clock: start + (t_rec - origin) / speed
        return Frame(
            image=frame.image, index=frame.index,
            t_exposure=float(self._start + (frame.t_exposure - self._origin) / self.speed),
        )

    def close(self) -> None:
        """Close the recording when this source opened it."""
        if self._own:
            self.recording.close()
