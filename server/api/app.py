"""FastAPI application factory: thin routes over the control service.

``create_app(service, token=...)`` builds a new application around one running (or
step-driven) :class:`server.loop.ControlService`; there is no module-level app. Every
route translates its millimetre request into a :mod:`server.commands` object and
``submit``\\ s it — the same command layer the viser console uses — so validation and
effects live in one place. Command-layer rejections (:class:`server.commands.CommandError`)
become 422 with ``loc = ["body", field]``, exactly like pydantic's own validation errors.
OpenAPI documentation is served at ``/docs``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

from fastapi import Body, Depends, FastAPI, HTTPException, Query, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from starlette.websockets import WebSocketDisconnect

from rads_core.config import RadsConfig
from server import commands as cmds
from server.api import schemas as s
from server.api.annotate import FrameAnnotator
from server.api.auth import TokenAuth
from server.api.convert import MM, regions_list, state_dict

__all__ = ["create_app", "StateCache", "DEFAULT_MAX_BODY_BYTES"]

DEFAULT_MAX_BODY_BYTES = 64 * 1024
"""Largest accepted request body [bytes] (a 32-vertex polygon is well under 2 KiB)."""

STATIC_DIR = Path(__file__).resolve().parents[2] / "static"
"""The dashboard (``static/``: index.html, app.js, style.css; no build step)."""


class BodySizeLimit:
    """ASGI middleware: reject request bodies larger than ``max_bytes`` with 413.

    Checks ``Content-Length`` first and also counts streamed (chunked) bodies, so an
    oversized payload never reaches a route (and nothing changes).
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    length = self.max_bytes + 1
                if length > self.max_bytes:
                    await self._reject(send)
                    return
        body = bytearray()
        more = True
        messages: list[Message] = []
        while more:
            msg = await receive()
            if msg["type"] != "http.request":
                messages.append(msg)
                break
            body.extend(msg.get("body", b""))
            if len(body) > self.max_bytes:
                await self._reject(send)
                return
            more = bool(msg.get("more_body", False))
        replay = [{"type": "http.request", "body": bytes(body), "more_body": False}, *messages]

        async def replay_receive() -> Message:
            if replay:
                return replay.pop(0)
            return await receive()

        await self.app(scope, replay_receive, send)

    async def _reject(self, send: Send) -> None:
        payload = json.dumps({"detail": [{
            "loc": ["body"], "type": "too_large",
            "msg": f"request body exceeds {self.max_bytes} bytes",
        }]}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(payload)).encode())]})
        await send({"type": "http.response.body", "body": payload})


class StateCache:
    """The JSON text of the newest snapshot, computed once per loop cycle for all readers.

    Stream clients and ``GET /api/state`` share it, so N clients cost one conversion per
    cycle (the conversion holds the GIL, which the control loop needs too).
    """

    def __init__(self, service: Any, cfg: RadsConfig) -> None:
        self._service = service
        self._cfg = cfg
        self._lock = threading.Lock()
        self._snap: Any = None
        self._text = ""
        self._dict: dict[str, Any] = {}

    def get(self) -> tuple[Any, dict[str, Any], str]:
        """``(snapshot, state dict, JSON text)`` of the newest snapshot."""
        snap = self._service.snapshot()
        with self._lock:
            if snap is not self._snap:
                self._dict = state_dict(snap, self._cfg)
                self._text = json.dumps(self._dict, allow_nan=False, separators=(",", ":"))
                self._snap = snap
            return self._snap, self._dict, self._text


def _finite_json(request: Request, exc: RequestValidationError) -> JSONResponse:
    # Pydantic's error context can hold non-JSON values (NaN inputs, exceptions).
    errors = []
    for err in exc.errors():
        item = {k: err[k] for k in ("loc", "msg", "type") if k in err}
        item["loc"] = [str(x) if not isinstance(x, int) else x for x in item.get("loc", ())]
        errors.append(item)
    return JSONResponse(status_code=422, content={"detail": errors})


def create_app(
    service: Any,
    *,
    token: str,
    cfg: RadsConfig | None = None,
    console_url: str | None = None,
    open_reads_on_loopback: bool = True,
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
    static_dir: Path | None = None,
    recordings_dir: Path | None = None,
) -> FastAPI:
    """Build the REST + WebSocket application for one control service.

    Parameters
    ----------
    service : server.loop.ControlService
        The control service: ``submit(command) -> CommandResult``, ``snapshot()``, ``cfg``.
    token : str
        Bearer token required by every state-changing request (never returned or logged).
    cfg : RadsConfig, optional
        Configuration; defaults to ``service.cfg``.
    console_url : str, optional
        URL of the viser 3D console, linked from the dashboard.
    open_reads_on_loopback : bool
        Reads need no token from loopback peers.
    max_body_bytes : int
        Larger request bodies get 413 before any route runs.
    static_dir : Path, optional
        Dashboard directory (default: the repository's ``static/``).
    recordings_dir : Path, optional
        Where recordings live (for the recordings router, when installed).

    Returns
    -------
    FastAPI
        The application; OpenAPI at ``/docs`` and ``/openapi.json``.
    """
    cfg = cfg if cfg is not None else service.cfg
    auth = TokenAuth(token, open_reads_on_loopback=open_reads_on_loopback)
    cache = StateCache(service, cfg)
    annotator = FrameAnnotator(cfg)
    static_dir = static_dir if static_dir is not None else STATIC_DIR

    app = FastAPI(
        title="RADS console API",
        version="0.1.0",
        description=(
            "Control of the robotically actuated delivery sheath. Millimetres in every "
            "length field; state-changing requests need `Authorization: Bearer <token>`."
        ),
    )
    app.add_middleware(BodySizeLimit, max_bytes=max_body_bytes)
    app.add_exception_handler(RequestValidationError, _finite_json)  # type: ignore[arg-type]
    app.state.service = service
    app.state.state_cache = cache

    write = [Depends(auth.require_write)]
    read = [Depends(auth.require_read)]

    def submit(command: Any, fields: dict[str, str] | None = None) -> Any:
        """Submit through the command layer; a rejection becomes 422 (field) or 409 (mode)."""
        try:
            result = service.submit(command)
        except cmds.CommandError as exc:  # validation that raises instead of returning
            raise CommandRejected(_api_field(exc.field, fields), exc.message) from exc
        if not bool(getattr(result, "accepted", True)):
            field = getattr(result, "field", None)
            message = str(getattr(result, "message", "") or "command refused")
            if field and field != "mode":
                raise CommandRejected(_api_field(field, fields), message)
            raise HTTPException(409, detail=message)
        return result

    def answer(result: Any) -> s.CommandOut:
        return s.CommandOut(ok=True, message=str(getattr(result, "message", "") or ""),
                            mode=_mode(service.snapshot()))

    @app.exception_handler(CommandRejected)
    async def _rejected(request: Request, exc: CommandRejected) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": [{
            "loc": ["body", *exc.field.split(".")] if exc.field else ["body"],
            "msg": exc.message, "type": "command_error",
        }]})

    # ------------------------------------------------------------------ reads
    # Reads are ``async``: they only take the lock-free snapshot and a cached conversion,
    # so they run on the event loop without a thread-pool hop (fewer GIL hand-offs).
    @app.get("/api/health", response_model=s.HealthOut, tags=["state"])
    async def health() -> s.HealthOut:
        """Liveness: the loop's mode and cycle counter (always open)."""
        snap = service.snapshot()
        running = bool(getattr(service, "running", True))
        mode = _mode(snap)
        return s.HealthOut(
            status="ok" if running and mode != "fault" else "degraded", mode=mode,
            loop_running=running, cycle=int(getattr(snap, "cycle", 0)),
            time_s=float(getattr(snap, "t", 0.0)), version=app.version,
        )

    @app.get("/api/state", response_model=s.StateOut, dependencies=read, tags=["state"])
    async def get_state() -> Response:
        """The newest loop snapshot in millimetres (see the schema)."""
        _, _, text = cache.get()
        return Response(text, media_type="application/json")

    @app.get("/api/info", dependencies=read, tags=["state"])
    async def info() -> dict[str, Any]:
        """Static facts the dashboard needs: image geometry, period, console URL."""
        us = cfg.ultrasound
        return {
            "console_url": console_url, "period_s": cfg.loop.period,
            "image": {"width_px": us.width_px, "height_px": us.height_px,
                      "pixel_spacing_mm": us.pixel_spacing * MM},
            "hardware_limits": {"position_max_mm": cfg.limits.position_max * MM,
                                "speed_max_mm_s": cfg.limits.speed_max * MM},
        }

    @app.get("/api/regions", response_model=list[s.RegionOut], dependencies=read, tags=["regions"])
    async def get_regions() -> list[dict[str, Any]]:
        """The forbidden regions now active in the loop."""
        return regions_list(getattr(service.snapshot(), "regions", {}) or {})

    @app.get("/api/frame.jpg", dependencies=read, tags=["state"],
             responses={200: {"content": {"image/jpeg": {}}}})
    def frame_jpg() -> Response:
        """Newest ultrasound frame with the detected circle, reference and regions drawn."""
        jpeg = annotator.jpeg(service.snapshot())
        return Response(jpeg, media_type="image/jpeg", headers={"Cache-Control": "no-store"})

    # ------------------------------------------------------------------ writes
    @app.put("/api/desired", response_model=s.CommandOut, dependencies=write, tags=["control"])
    def put_desired(body: s.DesiredRequest) -> s.CommandOut:
        """Set the desired offset r_d (relative to the valve when compensation is on)."""
        return answer(submit(cmds.SetDesired(body.x_mm / MM, body.y_mm / MM)))

    @app.put("/api/ahv", response_model=s.CommandOut, dependencies=write, tags=["control"])
    def put_ahv(body: s.AhvRequest) -> s.CommandOut:
        """Switch aortic heart valve motion compensation on or off."""
        return answer(submit(cmds.SetValveCompensation(body.enabled)))

    @app.post("/api/regions", response_model=s.RegionCreated, status_code=201,
              dependencies=write, tags=["regions"])
    def post_region(body: s.RegionRequest) -> s.RegionCreated:
        """Add a convex forbidden region; returns its id."""
        verts = tuple((x / MM, y / MM) for x, y in body.vertices_mm)
        result = submit(cmds.AddRegion(verts))
        rid = getattr(result, "region_id", None)
        if rid is None:  # pragma: no cover - the command layer always names the new region
            raise HTTPException(500, detail="the loop did not report the new region id")
        return s.RegionCreated(id=str(rid), vertices_mm=[(float(x), float(y)) for x, y in body.vertices_mm])

    @app.delete("/api/regions/{region_id}", response_model=s.CommandOut, dependencies=write,
                tags=["regions"])
    def delete_region(region_id: str) -> s.CommandOut:
        """Remove a forbidden region (404 when there is no such id)."""
        regions = getattr(service.snapshot(), "regions", {}) or {}
        if region_id not in regions:
            raise HTTPException(404, detail=f"region_id: no region {region_id!r}")
        return answer(submit(cmds.RemoveRegion(region_id)))

    @app.put("/api/limits", response_model=s.CommandOut, dependencies=write, tags=["control"])
    def put_limits(body: s.LimitsRequest) -> s.CommandOut:
        """Tighten the tip box and speed (never beyond the configured hardware limits)."""
        return answer(submit(
            cmds.SetLimits(body.position_max_mm / MM, body.speed_max_mm_s / MM),
            {"position_max": "position_max_mm", "speed_max": "speed_max_mm_s"},
        ))

    @app.post("/api/trajectory", response_model=s.CommandOut, dependencies=write,
              tags=["control"])
    def post_trajectory(
        body: Annotated[s.TrajectoryRequest, Body(discriminator="kind")],
    ) -> s.CommandOut:
        """Run a scripted desired-offset trajectory: a circle or timed waypoints."""
        return answer(submit(trajectory_command(body), _TRAJECTORY_FIELDS))

    for name, factory, doc in (
        ("start", cmds.Start, "Enable the drives and start tracking."),
        ("hold", cmds.Hold, "Hold the current position (drives stay enabled)."),
        ("estop", cmds.EStop, "Emergency stop: disable the drives at once."),
        ("reset", cmds.Reset, "Clear faults / e-stop back to idle (drives disabled)."),
    ):
        app.add_api_route(
            f"/api/{name}", _make_simple(submit, answer, factory), methods=["POST"],
            response_model=s.CommandOut, dependencies=write, tags=["control"],
            summary=doc, description=doc, name=name,
        )

    # ------------------------------------------------------------------ stream
    @app.websocket("/api/stream")
    async def stream(ws: WebSocket, rate_hz: float | None = Query(None)) -> None:
        """State JSON at the loop rate, or ``?rate_hz=`` lower; slow clients skip ahead."""
        if not auth.websocket_allowed(ws):
            await ws.close(code=4401, reason="token required")
            return
        await ws.accept()
        period = float(cfg.loop.period)
        if rate_hz is not None and math.isfinite(rate_hz) and rate_hz > 0:
            period = max(period, 1.0 / rate_hz)
        closed = asyncio.Event()

        async def receiver() -> None:
            try:
                while True:
                    msg = await ws.receive()
                    if msg["type"] == "websocket.disconnect":
                        break
            except Exception:  # noqa: BLE001 - any receive failure ends the stream
                pass
            finally:
                closed.set()

        task = asyncio.create_task(receiver())
        last = None
        try:
            while not closed.is_set():
                snap, _, text = cache.get()
                if snap is not last:
                    last = snap
                    await ws.send_text(text)
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(closed.wait(), timeout=period)
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass
        finally:
            task.cancel()
            with contextlib.suppress(BaseException):
                await task

    # ------------------------------------------------------------------ dashboard
    if static_dir.is_dir():
        app.mount("/static", StaticFiles(directory=static_dir), name="static")

        @app.get("/", include_in_schema=False)
        def index() -> FileResponse:
            return FileResponse(static_dir / "index.html", headers={"Cache-Control": "no-store"})
    else:  # pragma: no cover - a broken installation
        @app.get("/", include_in_schema=False)
        def index_missing() -> RedirectResponse:
            return RedirectResponse("/docs")

    _include_recordings(app, cfg, auth, recordings_dir)
    return app


class CommandRejected(Exception):
    """A command-layer rejection, reported as 422 naming the API field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


_FIELDS = {"x": "x_mm", "y": "y_mm", "vertices": "vertices_mm", "id": "region_id",
           "enabled": "enabled"}
_TRAJECTORY_FIELDS = {"radius": "radius_mm", "speed": "speed_mm_s", "center": "center_x_mm",
                      "phase": "phase_rad", "waypoints": "waypoints", "kind": "kind"}


def _api_field(field: str | None, extra: dict[str, str] | None) -> str:
    """Command-layer field name (SI) -> the API's field name (mm)."""
    if not field:
        return ""
    if extra and field in extra:
        return extra[field]
    return _FIELDS.get(field, field)


def trajectory_command(body: Any) -> cmds.SetTrajectory:
    """Translate a validated trajectory request (mm) into the command layer's object (m)."""
    if isinstance(body, s.CircleTrajectory):
        return cmds.SetTrajectory(
            "circle", radius=body.radius_mm / MM, speed=body.speed_mm_s / MM,
            center=(body.center_x_mm / MM, body.center_y_mm / MM), phase=body.phase_rad,
            clockwise=body.clockwise,
        )
    if isinstance(body, s.WaypointTrajectory):
        wp = tuple((w.t_s, w.x_mm / MM, w.y_mm / MM) for w in body.waypoints)
        return cmds.SetTrajectory("waypoints", waypoints=wp, repeat=body.repeat)
    return cmds.SetTrajectory("none")


def _make_simple(submit: Callable[[Any], Any], answer: Callable[[Any], s.CommandOut],
                 factory: Callable[[], Any]) -> Callable[[], s.CommandOut]:
    def route() -> s.CommandOut:
        return answer(submit(factory()))

    return route


def _mode(snap: Any) -> str:
    mode = getattr(snap, "mode", "idle")
    return str(getattr(mode, "value", mode))


def _include_recordings(app: FastAPI, cfg: RadsConfig, auth: TokenAuth, directory: Path | None) -> None:
    """Mount engineer G's recordings router (``server/api/recordings_routes.py``) if present."""
    try:
        from server.api import recordings_routes
    except ImportError:
        return
    make_router = getattr(recordings_routes, "make_router", None)
    if make_router is None:
        return
    directory = directory if directory is not None else Path(cfg.recording.directory)
    router = make_router(directory)
    app.include_router(router, dependencies=[Depends(auth.require_read)])
