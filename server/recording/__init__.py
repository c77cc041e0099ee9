"""Session recording, replay and reports (HDF5 files that h5py, MATLAB, HDFView etc. read).

- :mod:`server.recording.writer`: :class:`SessionRecorder` (non-blocking, crash-safe writer)
  and the per-cycle schema :data:`CYCLE_FIELDS`.
- :mod:`server.recording.reader`: :class:`Recording` (read a file) and
  :class:`ReplayFrameSource` (recorded frames as a :class:`rads_core.hardware.FrameSource`).
- :mod:`server.recording.report`: Table-2 metrics, PNG plots and a one-page HTML summary.
"""

from __future__ import annotations

from .reader import Recording, RecordingFormatError, ReplayFrameSource, list_recordings
from .writer import (
    CYCLE_FIELDS,
    FORMAT_NAME,
    FORMAT_VERSION,
    FieldSpec,
    RecordingError,
    SessionRecorder,
    new_recording_path,
    open_session_recorder,
    record_from_snapshot,
)

__all__ = [
    "CYCLE_FIELDS",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "FieldSpec",
    "Recording",
    "RecordingError",
    "RecordingFormatError",
    "ReplayFrameSource",
    "SessionRecorder",
    "list_recordings",
    "new_recording_path",
    "open_session_recorder",
    "record_from_snapshot",
]
