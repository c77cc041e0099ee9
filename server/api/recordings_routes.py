"""REST routes for session recordings: list, download, report (mounted by ``create_app``).

``make_router(directory)`` returns an :class:`fastapi.APIRouter` with

- ``GET /api/recordings``: the readable ``*.h5`` recordings in ``directory``, newest first:
  ``[{id, start_time_utc, duration_s, cycles, frames, size_bytes, complete}]``.
- ``GET /api/recordings/{id}``: the HDF5 file (``application/x-hdf5``, attachment).
- ``GET /api/recordings/{id}/report?format=html|zip&skip_s=2``: the one-page HTML report
  (PNG plots embedded) or a zip of HTML, PNGs and ``metrics.json``; generated on first
  request and cached in ``<directory>/.reports/<id>/`` until the recording changes.
- ``GET /api/recordings/{id}/report/{name}``: one file of the cached report
  (``report.html``, ``metrics.json`` or one of the PNGs).

An id is a file stem of letters, digits, ``.``, ``_`` and ``-`` (not starting with ``.``,
at most 128 characters); anything else is 400, so no path can leave ``directory``.
Unknown ids are 404.
"""

from __future__ import annotations

import io
import json
import re
import threading
import zipfile
from pathlib import Path
from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse, HTMLResponse, Response

from server.recording.reader import Recording, RecordingFormatError, list_recordings
from server.recording.report import PLOT_NAMES, make_report

__all__ = ["make_router", "resolve_recording", "ID_PATTERN"]

ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
_REPORT_FILES = {"report.html", "metrics.json", *(f"{n}.png" for n in PLOT_NAMES)}


def resolve_recording(directory: Path, rec_id: str) -> Path:
    """The file of recording ``rec_id`` inside ``directory``.

    Raises
    ------
    HTTPException
        400 for an id that is not a plain file stem, 404 when there is no such recording.
    """
    if not ID_PATTERN.fullmatch(rec_id) or ".." in rec_id:
        raise HTTPException(status_code=400, detail=f"invalid recording id {rec_id!r}")
    base = directory.resolve()
    path = (base / f"{rec_id}.h5").resolve()
    if path.parent != base:
        raise HTTPException(status_code=400, detail=f"invalid recording id {rec_id!r}")
    if not path.is_file():
        raise HTTPException(status_code=404, detail=f"no recording {rec_id!r}")
    return path


def make_router(directory: str | Path, *, cache_dir: str | Path | None = None) -> APIRouter:
    """Build the recordings router over ``directory`` (see the module docstring).

    Parameters
    ----------
    directory : path-like
        Where the ``.h5`` recordings are (need not exist yet).
    cache_dir : path-like, optional
        Where generated reports are cached (default ``<directory>/.reports``).
    """
    root = Path(directory)
    cache = Path(cache_dir) if cache_dir is not None else root / ".reports"
    lock = threading.Lock()
    router = APIRouter(tags=["recordings"])

    def report_dir(rec_id: str, skip_s: float) -> Path:
        path = resolve_recording(root, rec_id)
        out = cache / rec_id
        stamp = out / "source.json"
        st = path.stat()
        key = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "skip_s": skip_s}
        with lock:
            try:
                if json.loads(stamp.read_text()) == key and (out / "report.html").is_file():
                    return out
            except (OSError, ValueError):
                pass
            try:
                make_report(path, out, skip=skip_s)
            except RecordingFormatError as exc:
                raise HTTPException(status_code=422, detail=str(exc)) from exc
            stamp.write_text(json.dumps(key))
        return out

    @router.get("/api/recordings", summary="List recordings")
    def list_all() -> list[dict[str, Any]]:
        """Recordings in the directory, newest first."""
        return [
            {
                "id": i.id, "start_time_utc": i.start_time_utc, "duration_s": i.duration_s,
                "cycles": i.cycles, "frames": i.frames, "size_bytes": i.size_bytes,
                "complete": i.complete,
            }
            for i in list_recordings(root)
        ]

    @router.get(
        "/api/recordings/{rec_id}", summary="Download a recording (HDF5)",
        response_class=FileResponse,
        responses={200: {"content": {"application/x-hdf5": {}}}, 400: {}, 404: {}},
    )
    def download(rec_id: str) -> FileResponse:
        """The recording's HDF5 file."""
        path = resolve_recording(root, rec_id)
        try:
            Recording(path).close()
        except RecordingFormatError as exc:
            raise HTTPException(status_code=404, detail=f"no recording {rec_id!r}: {exc}") from exc
        return FileResponse(path, media_type="application/x-hdf5", filename=path.name)

    @router.get(
        "/api/recordings/{rec_id}/report", summary="Report of a recording (HTML or zip)",
        responses={200: {"content": {"text/html": {}, "application/zip": {}}}, 400: {}, 404: {}},
    )
    def report(
        rec_id: str,
        format: Literal["html", "zip"] = Query("html", description="html page or zip of all files"),  # noqa: A002
        skip_s: float = Query(2.0, ge=0.0, le=3600.0, description="transient skipped [s]"),
    ) -> Response:
        """Generate (or reuse) the report; HTML with embedded plots, or a zip."""
        out = report_dir(rec_id, skip_s)
        if format == "html":
            return HTMLResponse((out / "report.html").read_text(encoding="utf-8"))
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
            for name in sorted(_REPORT_FILES):
                p = out / name
                if p.is_file():
                    z.write(p, arcname=f"{rec_id}/{name}")
        return Response(
            buf.getvalue(), media_type="application/zip",
            headers={"Content-Disposition": f'attachment; filename="{rec_id}-report.zip"'},
        )

    @router.get("/api/recordings/{rec_id}/report/{name}", summary="One file of a report")
    def report_file(rec_id: str, name: str) -> FileResponse:
        """``report.html``, ``metrics.json`` or a plot PNG of the (cached) report."""
        if name not in _REPORT_FILES:
            raise HTTPException(status_code=404, detail=f"no report file {name!r}")
        out = report_dir(rec_id, 2.0)
        media = {"html": "text/html", "json": "application/json", "png": "image/png"}
        return FileResponse(out / name, media_type=media[name.rsplit(".", 1)[1]])

    return router
