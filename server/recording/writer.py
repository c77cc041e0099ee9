"""Session recorder: per-cycle records and ultrasound frames to an HDF5 file, never blocking.

The control loop calls :meth:`SessionRecorder.record` once per cycle. That call only checks
the field names and puts the record into a bounded queue (a full queue drops the record and
counts the drop); a writer thread appends the records to the file and flushes it at least
every ``flush_interval`` (<= 1 s). The file is written in HDF5 SWMR mode
(single-writer/multiple-reader), so after a crash or ``SIGKILL`` it is still readable and
holds everything up to the last flush: at most the last second is lost.

Record contract (what the loop passes)
--------------------------------------
``record(fields, frame=None)`` where ``fields`` is a ``dict[str, float | int | str | bool |
ndarray-scalar]`` keyed by names of :data:`CYCLE_FIELDS` (plus any ``extra_fields`` declared
when the recorder was made). All values are SI (m, rad, s) except the stage times, which are
milliseconds (the name says so). Missing names take their fill value (``NaN`` for floats,
``-1`` or ``0`` for integers, ``""`` for strings), so the loop passes what it has.
**Unknown names are rejected** with :class:`RecordingError` naming them (a typo would
otherwise silently lose a column); declare additional columns with ``extra_fields``.
A value that cannot be converted to its column's type is stored as the fill value and
counted in ``stats.bad_values`` (ordinary bad data is not an exception in the loop).

Frames cost most of the writing (compression). When the writer falls behind (a record
waited longer than ``frame_lag_limit`` in the queue), it drops that record's frame and
counts it, so the cycle rows keep reaching the file within the flush guarantee.

``frame`` is ``None``, a ``(H, W) uint8`` array, or a :class:`rads_core.hardware.Frame`
(its ``index``/``t_exposure`` then fill ``frame_index``/``frame_t_exposure``). A frame whose
``frame_index`` equals the previous one is not a new frame and is not stored again; of the
new frames every ``frame_every``-th is stored (config ``recording.frame_every``; 0 stores
none). Frames of another shape than the first stored one are rejected and counted.

:meth:`SessionRecorder.record_snapshot` maps the loop's ``Snapshot`` with
:func:`record_from_snapshot` and also logs region/limit changes as events.

File layout (format ``rads-recording`` version 1)
-------------------------------------------------
``/`` attributes
    ``format``, ``format_version``, ``software_version``, ``start_time_utc`` (ISO 8601),
    ``start_time_unix`` (s), ``config_toml`` (full effective configuration,
    :func:`rads_core.config.dumps`), ``frame_every``, ``hostname``, any user ``metadata``;
    after a clean :meth:`~SessionRecorder.close` also ``complete = True`` and
    ``end_time_utc``.
``/cycles/<name>``
    One 1-D chunked, gzip-compressed, resizable dataset per field of :data:`CYCLE_FIELDS`
    (float64, int64/int8, or fixed-length byte strings), attributes ``unit``,
    ``description``, ``fill``. Row ``i`` of every dataset is cycle record ``i``.
``/frames/images``
    ``(n, H, W) uint8``, one chunk per frame, deflate (gzip) level ``compression_level``
    (chunks are compressed in the writer thread with :func:`zlib.compress`, which releases
    the GIL, and written with HDF5 direct chunk writes; any HDF5 reader decodes them).
    ``/frames/t`` (s, loop time of the cycle), ``/frames/t_exposure`` (s),
    ``/frames/index`` (source frame counter), ``/frames/row`` (row in ``/cycles``).
``/events/``
    ``t`` (s), ``kind`` (S32), ``offset``/``length`` into ``data`` (uint8, UTF-8 JSON):
    a ragged list of JSON events (``regions``, ``limits``, user events).
``/status/<name>``
    ``(1,)`` int64 counters updated at every flush: ``rows``, ``frames``, ``events``,
    ``dropped_records``, ``dropped_frames``, ``rejected_frames``, ``bad_values``,
    ``flushes``, ``closed``; ``/status/last_flush_unix`` float64.

Reading a file that was killed: open it with ``h5py.File(path, "r", swmr=True)`` (what
:class:`server.recording.reader.Recording` does) or clear the flag with ``h5clear -s``.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
import os
import queue
import socket
import threading
import time
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import h5py
import numpy as np
from numpy.typing import NDArray

from rads_core.config import RadsConfig, dumps

__all__ = [
    "CYCLE_FIELDS",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "FieldSpec",
    "RecorderStats",
    "RecordingError",
    "RecordingFileError",
    "SessionRecorder",
    "new_recording_path",
    "open_session_recorder",
    "record_from_snapshot",
    "software_version",
]

log = logging.getLogger(__name__)

FORMAT_NAME = "rads-recording"
FORMAT_VERSION = 1


class RecordingError(ValueError):
    """Bad use of the recorder (unknown field, bad schema, bad path); the message names it."""


class RecordingFileError(RecordingError, OSError):
    """The recording file cannot be created or already exists (also an ``OSError``)."""


class FieldSpec(NamedTuple):
    """One per-cycle column: ``(name, dtype, unit, description, fill)``.

    ``dtype`` is a numpy dtype string: ``"f8"``, ``"i8"``, ``"i1"`` (booleans as 0/1) or
    ``"S<n>"`` (UTF-8 text truncated to ``n`` bytes). ``fill`` is stored when the loop does
    not give the value (``NaN`` for floats).
    """

    name: str
    dtype: str
    unit: str
    description: str
    fill: float | int | str


_NAN = math.nan

#: The documented per-cycle schema (SI units; stage times in ms as their names say).
CYCLE_FIELDS: tuple[FieldSpec, ...] = (
    FieldSpec("t", "f8", "s", "loop time at the start of the cycle", _NAN),
    FieldSpec("cycle", "i8", "1", "cycle counter of the control loop", -1),
    FieldSpec("mode", "S16", "", "supervisor mode: idle|tracking|hold|estop|fault", ""),
    FieldSpec("measured_x", "f8", "m", "segmented tip x in the base frame (NaN: not found)", _NAN),
    FieldSpec("measured_y", "f8", "m", "segmented tip y in the base frame (NaN: not found)", _NAN),
    FieldSpec("estimate_x", "f8", "m", "EKF tip estimate x", _NAN),
    FieldSpec("estimate_y", "f8", "m", "EKF tip estimate y", _NAN),
    FieldSpec("estimate_z", "f8", "m", "EKF tip estimate z (along the shaft)", _NAN),
    FieldSpec("true_x", "f8", "m", "true tip x (simulation only; NaN on hardware)", _NAN),
    FieldSpec("true_y", "f8", "m", "true tip y (simulation only; NaN on hardware)", _NAN),
    FieldSpec("true_z", "f8", "m", "true tip z (simulation only; NaN on hardware)", _NAN),
    FieldSpec("true_valve_x", "f8", "m", "true valve position x (simulation only)", _NAN),
    FieldSpec("true_valve_y", "f8", "m", "true valve position y (simulation only)", _NAN),
    FieldSpec("reference_x", "f8", "m", "reference r = valve motion + desired offset, x", _NAN),
    FieldSpec("reference_y", "f8", "m", "reference r = valve motion + desired offset, y", _NAN),
    FieldSpec("desired_x", "f8", "m", "clinician's desired offset r_d, x", _NAN),
    FieldSpec("desired_y", "f8", "m", "clinician's desired offset r_d, y", _NAN),
    FieldSpec("valve_x", "f8", "m", "valve motion model f_x(t) (eq. 31)", _NAN),
    FieldSpec("valve_y", "f8", "m", "valve motion model f_y(t) (eq. 32)", _NAN),
    FieldSpec("psi_x", "f8", "rad", "commanded x pulley angle", _NAN),
    FieldSpec("psi_y", "f8", "rad", "commanded y pulley angle", _NAN),
    FieldSpec("stage_z", "f8", "m", "commanded linear stage position", _NAN),
    FieldSpec("slack", "f8", "m", "largest MPC constraint slack", _NAN),
    FieldSpec("clamped", "i1", "bool", "1 when a command was clamped to a limit", 0),
    FieldSpec("valve_enabled", "i1", "bool", "1 when valve motion compensation is on", 0),
    FieldSpec("time_segmentation_ms", "f8", "ms", "segmentation stage time", _NAN),
    FieldSpec("time_ekf_ms", "f8", "ms", "EKF stage time", _NAN),
    FieldSpec("time_mpc_ms", "f8", "ms", "MPC stage time", _NAN),
    FieldSpec("time_total_ms", "f8", "ms", "whole cycle compute time", _NAN),
    FieldSpec("frame_index", "i8", "1", "index of the frame used this cycle (-1: none)", -1),
    FieldSpec("frame_t_exposure", "f8", "s", "exposure time of that frame", _NAN),
    FieldSpec("inliers", "i8", "1", "RANSAC inliers of the detection (-1: unknown)", -1),
    FieldSpec("confidence", "f8", "1", "detection confidence 0..1", _NAN),
    FieldSpec("faults", "S256", "", "active faults, '; '-separated (truncated to 256 bytes)", ""),
)

_STATUS_NAMES = (
    "rows", "frames", "events", "dropped_records", "dropped_frames", "rejected_frames",
    "bad_values", "flushes", "closed",
)

_CYCLE_CHUNK = 1024
_EVENT_CHUNK = 256
_STOP = object()


def software_version() -> str:
    """The installed ``rads`` version (falls back to ``rads_core.__version__``)."""
    try:
        from importlib.metadata import version

        return version("rads")
    except Exception:  # noqa: BLE001 - not installed as a distribution
        import rads_core

        return str(getattr(rads_core, "__version__", "unknown"))


def new_recording_path(directory: str | os.PathLike[str], prefix: str = "rads") -> Path:
    """A fresh file name ``<prefix>-YYYYmmdd-HHMMSS-<n>.h5`` in ``directory`` (created).

    The stem is the recording id used by the API (letters, digits, ``-``).
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")
    for n in range(1000):
        p = d / f"{prefix}-{stamp}-{n:03d}.h5"
        if not p.exists():
            return p
    raise RecordingError(f"no free recording name in {d} for {stamp}")


def open_session_recorder(
    cfg: RadsConfig, *, prefix: str = "rads", force: bool = False,
    metadata: Mapping[str, Any] | None = None, blocking: bool = False,
) -> SessionRecorder | None:
    """A recorder in ``cfg.recording.directory`` when ``cfg.recording.enabled`` (or ``force``).

    What ``rads serve`` / ``rads experiment`` call: pass the result as
    ``ControlService(..., recorder=...)`` and ``close()`` it at shutdown. Returns None when
    recording is off. Use ``blocking=True`` for simulated-time runs (``rads experiment``).
    """
    if not (cfg.recording.enabled or force):
        return None
    path = new_recording_path(cfg.recording.directory, prefix)
    return SessionRecorder(path, cfg, metadata=metadata, blocking=blocking)


def _check_schema(fields: Sequence[FieldSpec]) -> tuple[FieldSpec, ...]:
    seen: set[str] = set()
    out = []
    for spec in fields:
        spec = FieldSpec(*spec)
        if not spec.name.isidentifier():
            raise RecordingError(f"field name {spec.name!r} is not an identifier")
        if spec.name in seen:
            raise RecordingError(f"field {spec.name!r} declared twice")
        dt = np.dtype(spec.dtype)
        if dt.kind not in "fiuS":
            raise RecordingError(
                f"field {spec.name!r}: dtype {spec.dtype!r} not supported (use f8, i8, i1, S<n>)"
            )
        seen.add(spec.name)
        out.append(spec)
    return tuple(out)


@dataclass(frozen=True)
class RecorderStats:
    """Counters of a recorder (read at any time from any thread)."""

    queued: int
    rows: int  # cycle rows flushed to the file (on disk)
    frames: int
    events: int
    dropped_records: int
    dropped_frames: int
    rejected_frames: int
    bad_values: int
    flushes: int
    error: str | None


def _vertices_list(regions: Any) -> dict[str, list[list[float]]]:
    out: dict[str, list[list[float]]] = {}
    if not regions:
        return out
    for key, value in dict(regions).items():
        verts = getattr(value, "vertices", value)
        out[str(key)] = np.asarray(verts, dtype=float).reshape(-1, 2).tolist()
    return out


def _regions_key(regions: Any) -> tuple[tuple[str, bytes], ...]:
    items = []
    for key, value in dict(regions).items():
        verts = getattr(value, "vertices", value)
        items.append((str(key), np.asarray(verts, dtype=float).tobytes()))
    return tuple(sorted(items))


def _floats(value: Any) -> tuple[float, ...]:
    """A flat tuple of floats (fast path for the loop's tuples)."""
    if isinstance(value, tuple):
        try:
            return tuple(float(v) for v in value)
        except (TypeError, ValueError):
            pass
    return tuple(np.asarray(value, dtype=float).ravel().tolist())


def _pair(value: Any) -> tuple[float, float] | None:
    if value is None:
        return None
    v = _floats(value)
    if len(v) < 2:
        return None
    return v[0], v[1]


def _get(obj: Any, name: str, default: Any = None) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(name, default)
    return getattr(obj, name, default)


def record_from_snapshot(snapshot: Any) -> tuple[dict[str, Any], Any]:
    """Map a control-loop ``Snapshot`` (server/loop.py) to ``(fields, frame)`` for ``record``.

    Reads :class:`server.loop.Snapshot`'s ``t``, ``cycle``, ``mode``, ``measured`` (x, y) or
    None (no new frame / not found), ``measured_t``, ``estimate`` (x, y, z), ``reference``,
    ``desired``, ``valve`` (x, y) or None, ``valve_enabled``, ``command``
    ``(psi_x, psi_y, z_stage)`` or None, ``slack``, ``clamped``, ``loop_stats.stage_ms``
    (per-stage ms), ``faults`` (tuple of str), ``frame``, ``detection`` (inliers,
    confidence) and ``truth`` (``tip`` (3,), ``valve`` (2,); simulation only). A mapping
    with the same keys works too. Missing attributes are left out (the recorder stores the
    fill value).

    Returns
    -------
    fields : dict
        Keys of :data:`CYCLE_FIELDS`, SI units.
    frame : Frame or ndarray or None
        The snapshot's frame (image + index + exposure time) or None.
    """
    f: dict[str, Any] = {}
    for name in ("t", "cycle"):
        v = _get(snapshot, name)
        if v is not None:
            f[name] = v
    mode = _get(snapshot, "mode")
    if mode is not None:
        f["mode"] = str(getattr(mode, "value", mode))
    m = _pair(_get(snapshot, "measured"))
    if m is not None:
        f["measured_x"], f["measured_y"] = m
    est = _get(snapshot, "estimate")
    if est is not None:
        e = _floats(est)
        for i, axis in enumerate("xyz"[: len(e)]):
            f[f"estimate_{axis}"] = e[i]
    for src, dst in (("reference", "reference"), ("desired", "desired"), ("valve", "valve")):
        p = _pair(_get(snapshot, src))
        if p is not None:
            f[f"{dst}_x"], f[f"{dst}_y"] = p
    ve = _get(snapshot, "valve_enabled")
    if ve is not None:
        f["valve_enabled"] = int(bool(ve))
    cmd = _get(snapshot, "command")
    if cmd is None:
        cmd = _get(snapshot, "q")
    if cmd is not None:
        q = _floats(cmd)
        for i, name in enumerate(("psi_x", "psi_y", "stage_z")[: len(q)]):
            f[name] = q[i]
    for name in ("slack", "clamped"):
        v = _get(snapshot, name)
        if v is not None:
            f[name] = v
    truth = _get(snapshot, "truth")
    if truth:
        tip = _get(truth, "tip")
        if tip is None:
            tip = _get(truth, "p_tip")
        if tip is not None:
            tp = _floats(tip)
            for i, axis in enumerate("xyz"[: len(tp)]):
                f[f"true_{axis}"] = tp[i]
        tv = _pair(_get(truth, "valve"))
        if tv is not None:
            f["true_valve_x"], f["true_valve_y"] = tv
    stats = _get(snapshot, "loop_stats")
    stage = _get(stats, "stage_ms") if stats is not None else None
    if stage is None and stats is not None:
        stage = _get(stats, "per_stage_ms")
    if stage:
        for key, value in dict(stage).items():
            name = f"time_{key}_ms"
            if name in _DEFAULT_NAMES:
                f[name] = value
    faults = _get(snapshot, "faults")
    if faults:
        f["faults"] = faults if isinstance(faults, str) else "; ".join(str(x) for x in faults)
    det = _get(snapshot, "detection")
    if det is not None:
        for name in ("inliers", "confidence"):
            v = _get(det, name)
            if v is not None:
                f[name] = v
    frame = _get(snapshot, "frame")
    if frame is not None and hasattr(frame, "index"):
        f["frame_index"] = int(frame.index)
        f["frame_t_exposure"] = float(frame.t_exposure)
    mt = _get(snapshot, "measured_t")
    if mt is not None:
        f["frame_t_exposure"] = float(mt)
    return f, frame


_DEFAULT_NAMES = frozenset(s.name for s in CYCLE_FIELDS)


class _Pending:
    __slots__ = ("fields", "image", "frame_t", "frame_exposure", "frame_index", "t_queued",
                 "chunk", "shape")

    def __init__(self, fields: dict[str, Any], image: NDArray[np.uint8] | None,
                 frame_t: float, frame_exposure: float, frame_index: int) -> None:
        self.fields = fields
        self.image = image
        self.frame_t = frame_t
        self.frame_exposure = frame_exposure
        self.frame_index = frame_index
        self.t_queued = time.monotonic()
        self.chunk: bytes | None = None  # the frame, compressed by the writer thread
        self.shape: tuple[int, ...] = ()


class SessionRecorder:
    """Non-blocking, crash-safe HDF5 session recorder (see the module docstring).

    Parameters
    ----------
    path : path-like
        The ``.h5`` file to create (must not exist; parent directories are created).
    cfg : RadsConfig, optional
        Effective configuration stored in the file (default: defaults); gives
        ``recording.frame_every`` and the fallback frame shape.
    frame_every : int, optional
        Store every k-th new frame (0: none); default ``cfg.recording.frame_every``.
    queue_size : int, optional
        Bound of the record queue; a full queue drops the record (counted); default
        ``cfg.recording.queue_size``.
    flush_interval : float, optional
        Seconds between flushes of the writer thread, ``0 < flush_interval <= 1``; default
        ``cfg.recording.flush_interval``.
    compression_level : int, optional
        Deflate level 0..9 for the frames (0: uncompressed; the cycle columns use at least
        1); default ``cfg.recording.compression_level``.
    frame_lag_limit : float, optional
        When the writer takes a record that waited longer than this in the queue [s]
        (the machine cannot keep up), its frame is dropped (counted in
        ``dropped_frames``) so the cycle rows still reach the file within the flush
        guarantee; default ``flush_interval / 2``.
    blocking : bool
        For simulated-time runs (``ControlService.run_steps``, ``rads experiment``) that
        outpace the writer: ``record()`` waits for queue space instead of dropping, and no
        frame is shed, so the file is complete and deterministic. Never use it in a
        real-time loop.
    extra_fields : sequence of FieldSpec
        Additional per-cycle columns (same layout as :data:`CYCLE_FIELDS`).
    metadata : mapping, optional
        Extra root attributes (str/int/float values), e.g. ``{"experiment": "valve"}``.

    Raises
    ------
    RecordingFileError
        The file exists or cannot be created (a :class:`RecordingError` and an
        ``OSError``).
    RecordingError
        Bad schema or parameters.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        cfg: RadsConfig | None = None,
        *,
        frame_every: int | None = None,
        queue_size: int | None = None,
        flush_interval: float | None = None,
        compression_level: int | None = None,
        frame_lag_limit: float | None = None,
        blocking: bool = False,
        extra_fields: Iterable[FieldSpec] = (),
        metadata: Mapping[str, Any] | None = None,
    ) -> None:
        self.cfg = cfg if cfg is not None else RadsConfig()
        rc = self.cfg.recording
        queue_size = rc.queue_size if queue_size is None else queue_size
        flush_interval = rc.flush_interval if flush_interval is None else flush_interval
        compression_level = rc.compression_level if compression_level is None else compression_level
        self.path = Path(path)
        self.frame_every = int(rc.frame_every if frame_every is None else frame_every)
        if self.frame_every < 0:
            raise RecordingError(f"frame_every must be >= 0, got {self.frame_every}")
        if not 0.0 < float(flush_interval) <= 1.0:
            raise RecordingError(f"flush_interval must be in (0, 1] s, got {flush_interval!r}")
        if queue_size < 1:
            raise RecordingError(f"queue_size must be >= 1, got {queue_size}")
        if not 0 <= compression_level <= 9:
            raise RecordingError(f"compression_level must be 0..9, got {compression_level}")
        self.flush_interval = float(flush_interval)
        self.blocking = bool(blocking)
        self.frame_lag_limit = (math.inf if self.blocking else 0.5 * self.flush_interval
                                if frame_lag_limit is None else float(frame_lag_limit))
        self.compression_level = int(compression_level)
        self.schema = _check_schema((*CYCLE_FIELDS, *extra_fields))
        self._names = frozenset(s.name for s in self.schema)
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._lock = threading.Lock()
        self._dropped_records = 0
        self._dropped_frames = 0
        self._rejected_frames = 0
        self._bad_values = 0
        self._rows = 0
        self._frames = 0
        self._events = 0
        self._flushes = 0
        self._error: str | None = None
        self._closed = False
        self._frames_offered = 0
        self._last_frame_index: int | None = None
        self._frame_shape: tuple[int, int] | None = None
        self._last_regions: Any = None
        self._last_regions_key: Any = None
        self._last_limits: Any = None
        self._last_limits_data: Any = None
        self._file = self._create(metadata or {})
        self._thread = threading.Thread(
            target=self._run, name=f"rads-recorder-{self.path.stem}", daemon=True
        )
        self._thread.start()

    # ------------------------------------------------------------------ producer side
    @property
    def id(self) -> str:
        """The recording id (file stem)."""
        return self.path.stem

    def record(self, fields: Mapping[str, Any], frame: Any = None) -> bool:
        """Queue one cycle record (never blocks; see the module docstring for the contract).

        Parameters
        ----------
        fields : mapping
            Column name -> value (names of :attr:`schema`); missing names take their fill.
        frame : ndarray (H, W) uint8 or Frame or None
            The cycle's ultrasound frame; stored when new and every ``frame_every``-th.

        Returns
        -------
        bool
            True when queued, False when dropped (queue full, or recorder closed). With
            ``blocking=True`` it waits for space instead.

        Raises
        ------
        RecordingError
            A name not in the schema (the message lists the unknown and known names).
        """
        if not self._names.issuperset(fields):
            unknown = sorted(set(fields) - self._names)
            raise RecordingError(
                f"unknown recording field(s) {unknown}; known: {sorted(self._names)} "
                "(declare extra columns with extra_fields=)"
            )
        if self._closed:
            return False
        row = dict(fields)
        image = None
        frame_t = _NAN
        frame_exposure = _NAN
        frame_index = -1
        if frame is not None and hasattr(frame, "index"):
            row.setdefault("frame_index", int(frame.index))
            row.setdefault("frame_t_exposure", float(frame.t_exposure))
        if frame is not None and self.frame_every > 0:
            img = getattr(frame, "image", frame)
            idx = row.get("frame_index")
            new = idx is None or idx != self._last_frame_index
            if new:
                self._last_frame_index = idx
                take = self._frames_offered % self.frame_every == 0
                self._frames_offered += 1
                if take:
                    image = self._accept_image(img)
                    if image is not None:
                        frame_t = _as_float(row.get("t", _NAN))
                        frame_exposure = _as_float(row.get("frame_t_exposure", frame_t))
                        frame_index = int(idx) if idx is not None else self._frames_offered - 1
        item = _Pending(row, image, frame_t, frame_exposure, frame_index)
        try:
            if self.blocking:
                while True:
                    try:
                        self._queue.put(item, timeout=0.5)
                        break
                    except queue.Full:
                        if not self._thread.is_alive():  # never wait for a dead writer
                            raise
            else:
                self._queue.put_nowait(item)
        except queue.Full:
            with self._lock:
                self._dropped_records += 1
                if image is not None:
                    self._dropped_frames += 1
            return False
        return True

    def record_snapshot(self, snapshot: Any) -> bool:
        """Record a loop ``Snapshot`` (via :func:`record_from_snapshot`) and log changes of
        its ``regions`` and ``limits`` as events (used by the report's Fig. 9 shading)."""
        fields, frame = record_from_snapshot(snapshot)
        t = _as_float(fields.get("t", _NAN))
        regions = _get(snapshot, "regions")
        if regions is not None and regions is not self._last_regions:
            key = _regions_key(regions)
            if key != self._last_regions_key:
                self.event("regions", _vertices_list(regions), t=t)
                self._last_regions_key = key
            self._last_regions = regions
        limits = _get(snapshot, "limits")
        if limits is not None and limits is not self._last_limits:
            data_l = _limits_dict(limits)
            if data_l != self._last_limits_data:
                self.event("limits", data_l, t=t)
                self._last_limits_data = data_l
            self._last_limits = limits
        return self.record(fields, frame)

    def event(self, kind: str, data: Any, *, t: float | None = None) -> bool:
        """Queue a JSON event (``kind`` <= 32 bytes; ``data`` JSON-serialisable).

        ``regions`` events carry ``{id: [[x, y], ...]}`` in metres (forbidden regions);
        ``limits`` events ``{"position_max": m, "speed_max": m/s}``.
        """
        kb = str(kind).encode("utf-8")
        if not kb or len(kb) > 32:
            raise RecordingError(f"event kind must be 1..32 bytes, got {kind!r}")
        try:
            payload = json.dumps(data, allow_nan=True, default=_json_default).encode("utf-8")
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"event {kind!r}: data is not JSON-serialisable: {exc}") from exc
        if self._closed:
            return False
        try:
            self._queue.put_nowait(("event", _as_float(t if t is not None else _NAN), kb, payload))
        except queue.Full:
            with self._lock:
                self._dropped_records += 1
            return False
        return True

    @property
    def stats(self) -> RecorderStats:
        """Current counters (rows/frames written so far, drops, errors)."""
        with self._lock:
            return RecorderStats(
                queued=self._queue.qsize(), rows=self._rows, frames=self._frames,
                events=self._events, dropped_records=self._dropped_records,
                dropped_frames=self._dropped_frames, rejected_frames=self._rejected_frames,
                bad_values=self._bad_values, flushes=self._flushes, error=self._error,
            )

    def close(self, timeout: float | None = 30.0) -> RecorderStats:
        """Write what is queued, finish the file and stop the thread; idempotent."""
        if not self._closed:
            self._closed = True
            while True:
                try:
                    self._queue.put(_STOP, timeout=0.1)
                    break
                except queue.Full:
                    if not self._thread.is_alive():
                        break
            self._thread.join(timeout)
        return self.stats

    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ helpers
    def _accept_image(self, img: Any) -> NDArray[np.uint8] | None:
        arr = np.asarray(img)
        ok = arr.ndim == 2 and arr.dtype == np.uint8 and arr.size > 0
        if ok and self._frame_shape is None:
            self._frame_shape = (int(arr.shape[0]), int(arr.shape[1]))
        if not ok or arr.shape != self._frame_shape:
            with self._lock:
                self._rejected_frames += 1
            return None
        return np.array(arr, dtype=np.uint8, copy=True, order="C")

    # ------------------------------------------------------------------ writer side
    def _create(self, metadata: Mapping[str, Any]) -> h5py.File:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            raise RecordingFileError(f"recording file {self.path} already exists")
        try:
            f = h5py.File(self.path, "w-", libver="latest")
        except OSError as exc:
            raise RecordingFileError(f"cannot create recording {self.path}: {exc}") from exc
        now = time.time()
        f.attrs["format"] = FORMAT_NAME
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["software_version"] = software_version()
        f.attrs["start_time_unix"] = now
        f.attrs["start_time_utc"] = _dt.datetime.fromtimestamp(now, _dt.UTC).isoformat()
        f.attrs["config_toml"] = dumps(self.cfg)
        f.attrs["frame_every"] = self.frame_every
        f.attrs["hostname"] = socket.gethostname()
        f.attrs["complete"] = False
        for key, value in metadata.items():
            if not isinstance(value, (str, int, float, bool)):
                f.close()
                self.path.unlink(missing_ok=True)
                raise RecordingError(f"metadata {key!r}: expected str/int/float/bool, got {value!r}")
            f.attrs[str(key)] = value
        g = f.create_group("cycles")
        g.attrs["schema_json"] = json.dumps(
            [[s.name, s.dtype, s.unit, s.description, _json_fill(s.fill)] for s in self.schema]
        )
        for s in self.schema:
            d = g.create_dataset(
                s.name, shape=(0,), maxshape=(None,), dtype=np.dtype(s.dtype),
                chunks=(_CYCLE_CHUNK,), compression="gzip",
                compression_opts=max(1, self.compression_level), shuffle=True,
                fillvalue=_fill_value(s),
            )
            d.attrs["unit"] = s.unit
            d.attrs["description"] = s.description
            d.attrs["fill"] = _fill_value(s)
        e = f.create_group("events")
        e.attrs["description"] = "JSON events: data[offset:offset+length] is UTF-8 JSON"
        for name, dt in (("t", "f8"), ("kind", "S32"), ("offset", "i8"), ("length", "i8")):
            e.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dt, chunks=(_EVENT_CHUNK,))
        e.create_dataset("data", shape=(0,), maxshape=(None,), dtype="u1", chunks=(4096,))
        e["t"].attrs["unit"] = "s"
        st = f.create_group("status")
        for name in _STATUS_NAMES:
            st.create_dataset(name, data=np.zeros(1, dtype=np.int64))
        st.create_dataset("last_flush_unix", data=np.array([now]))
        f.flush()
        return f

    def _make_frames(self, f: h5py.File, shape: tuple[int, int]) -> None:
        h, w = shape
        g = f.create_group("frames")
        kwargs: dict[str, Any] = {}
        if self.compression_level > 0:
            kwargs = {"compression": "gzip", "compression_opts": self.compression_level}
        d = g.create_dataset(
            "images", shape=(0, h, w), maxshape=(None, h, w), dtype=np.uint8,
            chunks=(1, h, w), **kwargs,
        )
        d.attrs["description"] = "ultrasound frames, row 0 nearest the transducer"
        d.attrs["pixel_spacing_m"] = self.cfg.ultrasound.pixel_spacing
        for name, dt, unit, desc in (
            ("t", "f8", "s", "loop time of the cycle that used the frame"),
            ("t_exposure", "f8", "s", "exposure time of the frame"),
            ("index", "i8", "1", "frame counter of the source"),
            ("row", "i8", "1", "row in /cycles of the cycle that used the frame"),
        ):
            x = g.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dt, chunks=(1024,))
            x.attrs["unit"] = unit
            x.attrs["description"] = desc

    def _run(self) -> None:
        pending: list[_Pending] = []
        events: list[tuple[float, bytes, bytes]] = []
        swmr = False
        next_flush = time.monotonic() + self.flush_interval
        stop = False
        while not stop:
            timeout = max(0.0, next_flush - time.monotonic())
            try:
                item = self._queue.get(timeout=timeout)
                while True:
                    if item is _STOP:
                        stop = True
                        break
                    if isinstance(item, tuple):
                        events.append(item[1:])
                    else:
                        self._prepare(item)
                        pending.append(item)
                    if len(pending) >= 4 * _CYCLE_CHUNK or time.monotonic() >= next_flush:
                        break
                    item = self._queue.get_nowait()
            except queue.Empty:
                pass
            now = time.monotonic()
            if not (stop or now >= next_flush or len(pending) >= 4 * _CYCLE_CHUNK):
                continue
            next_flush = now + self.flush_interval
            if self._error is not None:
                # Broken file: keep draining so the producer never blocks; count the loss.
                with self._lock:
                    self._dropped_records += len(pending) + len(events)
                    self._dropped_frames += sum(p.chunk is not None for p in pending)
                pending, events = [], []
                continue
            try:
                if not swmr:
                    shape = self._frame_shape
                    if shape is None:
                        shape = (self.cfg.ultrasound.height_px, self.cfg.ultrasound.width_px)
                    self._make_frames(self._file, shape)
                    self._file.swmr_mode = True
                    swmr = True
                self._write(pending, events, closed=stop)
            except Exception as exc:  # noqa: BLE001 - report, never kill the producer
                self._error = f"{type(exc).__name__}: {exc}"
                log.error("recording %s failed: %s", self.path, self._error)
                with self._lock:  # this batch is lost: count it
                    self._dropped_records += len(pending) + len(events)
                    self._dropped_frames += sum(p.chunk is not None for p in pending)
            pending, events = [], []
        self._finish()

    def _prepare(self, p: _Pending) -> None:
        """Compress the record's frame now (GIL released), or drop it when far behind."""
        img = p.image
        if img is None:
            return
        p.image = None
        if time.monotonic() - p.t_queued > self.frame_lag_limit:
            with self._lock:
                self._dropped_frames += 1
            return
        p.shape = img.shape
        raw = img.tobytes()
        p.chunk = zlib.compress(raw, self.compression_level) if self.compression_level else raw

    def _write(self, pending: list[_Pending], events: list[tuple[float, bytes, bytes]],
               *, closed: bool) -> None:
        f = self._file
        n0 = self._rows
        n = len(pending)
        bad = 0
        if n:
            g = f["cycles"]
            for s in self.schema:
                col, nbad = _column([p.fields.get(s.name, s.fill) for p in pending], s)
                bad += nbad
                d = g[s.name]
                d.resize((n0 + n,))
                d[n0:] = col
                _yield_gil()
        images = [(i, p) for i, p in enumerate(pending) if p.chunk is not None]
        m0 = self._frames
        if images and f["frames/images"].shape[1:] != images[0][1].shape:
            f = self._reshape_frames(images[0][1].shape)
        if images:
            g = f["frames"]
            di = g["images"]
            m = len(images)
            di.resize((m0 + m, *di.shape[1:]))
            for k, (_, p) in enumerate(images):
                di.id.write_direct_chunk((m0 + k, 0, 0), p.chunk, 0)
                _yield_gil()
            for name, vals in (
                ("t", [p.frame_t for _, p in images]),
                ("t_exposure", [p.frame_exposure for _, p in images]),
                ("index", [p.frame_index for _, p in images]),
                ("row", [n0 + i for i, _ in images]),
            ):
                d = g[name]
                d.resize((m0 + m,))
                d[m0:] = np.asarray(vals, dtype=d.dtype)
        e0 = self._events
        if events:
            g = f["events"]
            off0 = g["data"].shape[0]
            blob = b"".join(e[2] for e in events)
            lengths = np.array([len(e[2]) for e in events], dtype=np.int64)
            offsets = off0 + np.concatenate(([0], np.cumsum(lengths)[:-1])).astype(np.int64)
            k = len(events)
            ev_cols: tuple[tuple[str, NDArray[Any]], ...] = (
                ("t", np.array([e[0] for e in events], dtype=float)),
                ("kind", np.array([e[1] for e in events], dtype="S32")),
                ("offset", offsets),
                ("length", lengths),
            )
            for name, col in ev_cols:
                d = g[name]
                d.resize((e0 + k,))
                d[e0:] = col
            d = g["data"]
            d.resize((off0 + len(blob),))
            if blob:
                d[off0:] = np.frombuffer(blob, dtype=np.uint8)
        with self._lock:
            counters = {
                "rows": n0 + n, "frames": m0 + len(images), "events": e0 + len(events),
                "dropped_records": self._dropped_records, "dropped_frames": self._dropped_frames,
                "rejected_frames": self._rejected_frames, "bad_values": self._bad_values + bad,
                "flushes": self._flushes + 1, "closed": int(closed),
            }
        st = f["status"]
        for name, value in counters.items():
            st[name][0] = value
        st["last_flush_unix"][0] = time.time()
        f.flush()
        # publish only what is on disk now
        with self._lock:
            self._rows = n0 + n
            self._frames = m0 + len(images)
            self._events = e0 + len(events)
            self._bad_values += bad
            self._flushes += 1

    def _reshape_frames(self, shape: tuple[int, ...]) -> h5py.File:
        """Re-create the still empty frames dataset for the first frame's shape.

        The dataset is made with the configured image size when SWMR starts (before any
        frame may have arrived); new datasets cannot be made in SWMR mode, so the file is
        closed, reopened, changed and put back into SWMR mode (the reopen takes
        milliseconds; everything before it is already flushed).
        """
        if self._frames != 0:
            raise RecordingError(f"frame shape changed to {shape} after {self._frames} frames")
        self._file.close()
        f = h5py.File(self.path, "r+", libver="latest")
        del f["frames"]
        self._make_frames(f, (int(shape[0]), int(shape[1])))
        f.swmr_mode = True
        self._file = f
        return f

    def _finish(self) -> None:
        try:
            self._file.close()
        except Exception as exc:  # noqa: BLE001
            self._error = self._error or f"close failed: {exc}"
        if self._error is not None:
            return
        try:
            with h5py.File(self.path, "r+") as f:
                f.attrs["complete"] = True
                f.attrs["end_time_utc"] = _dt.datetime.now(_dt.UTC).isoformat()
        except OSError as exc:
            self._error = f"cannot finalise {self.path}: {exc}"


def _yield_gil() -> None:
    """Let a waiting thread (the control loop) take the GIL now.

    h5py calls hold the GIL; a thread that wants it otherwise waits up to the interpreter's
    switch interval (5 ms) before CPython forces a switch. ``sleep(0)`` releases it at once,
    so the writer never holds the GIL for more than one HDF5 call at a time.
    """
    time.sleep(0)


def _as_float(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return _NAN


def _fill_value(s: FieldSpec) -> Any:
    dt = np.dtype(s.dtype)
    if dt.kind == "S":
        return np.bytes_(str(s.fill).encode("utf-8")[: dt.itemsize])
    return dt.type(s.fill)


def _json_fill(v: Any) -> Any:
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return v


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if hasattr(o, "__dict__"):
        return {k: v for k, v in vars(o).items() if not k.startswith("_")}
    raise TypeError(f"{type(o).__name__} is not JSON-serialisable")


def _limits_dict(limits: Any) -> dict[str, Any]:
    if isinstance(limits, Mapping):
        return {str(k): _json_default(v) if isinstance(v, np.generic | np.ndarray) else v
                for k, v in limits.items()}
    out = {}
    for name in ("position_max", "speed_max"):
        v = getattr(limits, name, None)
        if v is not None:
            out[name] = float(v)
    return out


def _column(values: list[Any], s: FieldSpec) -> tuple[NDArray[Any], int]:
    """Convert one column; values that do not convert become the fill (counted as bad).

    ``None`` means "not given" and becomes the fill without counting. Numbers (Python,
    numpy scalars, 0-d arrays, bools) convert; text for a numeric column does not.
    """
    dt = np.dtype(s.dtype)
    bad = 0
    if dt.kind == "S":
        out = []
        for v in values:
            if isinstance(v, bytes):
                b = v
            elif v is None:
                b = b""
            else:
                b = str(v).encode("utf-8")
            out.append(b[: dt.itemsize])
        return np.array(out, dtype=dt), bad
    fill = float(s.fill)
    arr = np.empty(len(values), dtype=np.float64)
    for i, v in enumerate(values):
        if v is None:
            arr[i] = fill
            continue
        if isinstance(v, (str, bytes)):
            arr[i] = fill
            bad += 1
            continue
        try:
            x = float(v)
        except (TypeError, ValueError):
            arr[i] = fill
            bad += 1
            continue
        if dt.kind in "iu" and not math.isfinite(x):
            arr[i] = fill
            bad += 1
            continue
        arr[i] = x
    if dt.kind == "f":
        return arr.astype(dt), bad
    info = np.iinfo(dt)
    over = (arr < info.min) | (arr > info.max)
    if over.any():
        bad += int(np.count_nonzero(over))
        arr[over] = fill
    return np.round(arr).astype(dt), bad
