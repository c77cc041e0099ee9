"""The viser 3D operator console: scene in the sheath base frame, controls, live plots.

:class:`Console3D` runs a :class:`viser.ViserServer` on its own port (viser cannot be
mounted in FastAPI; DESIGN.md section 7) next to the REST API in the same process. It
never touches the control loop directly: every control translates into a
:mod:`server.commands` object and goes through ``service.submit`` — the command layer the
REST routes use — and a console thread refreshes the scene at a modest rate from
``service.snapshot()`` only (lock-free reads, small pure-Python work per update, since the
GIL is shared with the control loop).

Scene (millimetres, sheath base frame ``Psi_0``, z along the shaft): the bending section
from the kinematics (arc + rigid link, eq. 12), the ultrasound image plane textured with
the live annotated frame, the reference (cyan), desired point r_d (white, draggable),
valve target (magenta), estimated tip (yellow) with a fading trail, the allowed workspace
box, forbidden regions as red translucent prisms and the linear stage.

Controls need the access token once per browser tab (typed into the "Access token"
field, checked with :func:`hmac.compare_digest`); everyone can watch. All browsers see the
same scene and state; each one's region draft is its own.
"""

from __future__ import annotations

import collections
import hmac
import math
import socket
import threading
import time
from typing import Any

import cv2
import numpy as np
import viser
import viser.uplot

from console.geometry import Backbone, box_segments, polygon_problem, prism_mesh, ray_plane_z
from rads_core.config import RadsConfig
from rads_core.kinematics import SheathGeometry
from rads_core.ultrasound import m_from_px
from server import commands as cmds
from server.api.annotate import annotate
from server.api.convert import state_dict

__all__ = ["Console3D", "ConsolePortInUse"]

MM = 1e3
_TRAIL = 80  # tip trail length [updates]
_PLOT_S = 10.0  # plot window [s]
_MEAN_BEATS = 3  # "mean error over the last beats"


class ConsolePortInUse(RuntimeError):
    """The requested console port is taken (viser would silently move to another one)."""


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


class Console3D:
    """viser console bound to one control service.

    Parameters
    ----------
    service : server.loop.ControlService
        ``submit(command)``, ``snapshot()``.
    cfg : RadsConfig
        Configuration (geometry, image, limits, valve model).
    host, port : str, int
        Bind address of the viser server (port 0: any free port).
    token : str or None
        Access token needed before a browser may send commands; None: controls open.
    update_hz : float
        Scene/plot refresh rate (default 10 Hz).
    image_hz : float
        Image-plane texture refresh rate (default 3 Hz; each assignment re-encodes).
    strict_port : bool
        Refuse to start (:class:`ConsolePortInUse`) when ``port`` is taken instead of
        letting viser move to the next free port.
    """

    def __init__(
        self,
        service: Any,
        cfg: RadsConfig,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        token: str | None = None,
        update_hz: float = 10.0,
        image_hz: float = 3.0,
        strict_port: bool = True,
    ) -> None:
        if not (update_hz > 0 and image_hz > 0):
            raise ValueError(f"update_hz, image_hz: expected > 0, got {update_hz}, {image_hz}")
        self.service = service
        self.cfg = cfg
        self.host = host
        self.requested_port = int(port)
        self._token = None if token is None else token.encode("utf-8")
        self._update_period = 1.0 / float(update_hz)
        self._image_period = 1.0 / float(image_hz)
        self._strict = strict_port
        self._server: viser.ViserServer | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._unlocked: set[int] = set()
        self._drafts: dict[int, list[tuple[float, float]]] = {}
        self._draw_mode: dict[int, bool] = {}
        self._lock = threading.Lock()
        self.geom = SheathGeometry.from_config(cfg.geometry)
        self.backbone = Backbone(self.geom)
        self._trail: collections.deque[tuple[float, float, float]] = collections.deque(maxlen=_TRAIL)
        self._plot: collections.deque[tuple[float, float, float]] = collections.deque(
            maxlen=int(_PLOT_S / max(self._update_period, 1e-3)) + 2
        )
        self._last_image_t = -1e9
        self._last_frame_key: Any = None
        self._regions_key: Any = None
        self._limits_key: Any = None
        self._desired_seen: tuple[float, float] | None = None
        self._valve_seen: bool | None = None
        self._text_seen = ""
        self._errors: collections.deque[tuple[float, float]] = collections.deque(maxlen=2000)
        self._stage_last = 0.0
        self.updates = 0
        self.update_seconds = 0.0

    # ------------------------------------------------------------------ lifecycle
    @property
    def port(self) -> int:
        """The port viser actually listens on."""
        if self._server is None:
            raise RuntimeError("console not started")
        return int(self._server.get_port())

    @property
    def url(self) -> str:
        """``http://host:port`` of the console."""
        return f"http://{self.host}:{self.port}"

    def start(self) -> int:
        """Start viser and the console thread; returns the port.

        Raises
        ------
        ConsolePortInUse
            When ``strict_port`` and the port is taken (checked before and after start).
        """
        port = self.requested_port
        if port == 0:
            with socket.socket() as s:
                s.bind((self.host, 0))
                port = s.getsockname()[1]
        if self._strict and not _port_free(self.host, port):
            raise ConsolePortInUse(
                f"console port {port} on {self.host} is already in use (pass --console-port)"
            )
        server = viser.ViserServer(host=self.host, port=port, label="RADS 3D console", verbose=False)
        if self._strict and server.get_port() != port:
            server.stop()
            raise ConsolePortInUse(
                f"console port {port} on {self.host} is already in use (pass --console-port)"
            )
        self._server = server
        self._build_scene(server)
        self._build_gui(server)
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="rads-console", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Stop the console thread and the viser server (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._server is not None:
            try:
                self._server.stop()
            finally:
                self._server = None

    # ------------------------------------------------------------------ access
    def _allowed(self, client: Any) -> bool:
        if client is None:
            return False  # programmatic updates of the shared widgets
        if self._token is None:
            return True
        if client.client_id in self._unlocked:
            return True
        self._notify(client, "Locked", "Enter the access token (top of the panel) to send commands.", "red")
        return False

    @staticmethod
    def _notify(client: Any, title: str, body: str, color: str = "blue") -> None:
        if client is None:
            return
        try:
            client.add_notification(title, body, auto_close_seconds=5.0, color=color)
        except Exception:  # noqa: BLE001 - a vanished client must not break the console
            pass

    def _submit(self, client: Any, command: Any) -> bool:
        """Submit through the shared command layer; tell the client about a rejection."""
        if not self._allowed(client):
            return False
        try:
            result = self.service.submit(command)
        except cmds.CommandError as exc:
            self._notify(client, "Rejected", f"{exc.field}: {exc.message}", "red")
            return False
        if not getattr(result, "accepted", True):
            field = getattr(result, "field", None)
            msg = getattr(result, "message", "") or "refused"
            self._notify(client, "Rejected", f"{field}: {msg}" if field else msg, "red")
            return False
        return True

    def _click(self, event: Any, command: Any) -> None:
        """Button callback: submit ``command`` for the clicking browser."""
        self._submit(event.client, command)

    def _on_connect(self, client: viser.ClientHandle) -> None:
        client.camera.position = (-38.0, -66.0, 72.0)
        client.camera.look_at = (0.0, 0.0, 19.0)
        client.camera.up_direction = (0.0, 0.0, 1.0)
        if self._token is None:
            return
        with client.gui.add_folder("Access", order=-100):
            status = client.gui.add_markdown("**Locked**: watching only.")
            field = client.gui.add_text("Access token", "", hint="printed by `rads serve`")

        @field.on_update
        def _(event: viser.GuiEvent) -> None:
            value = field.value.strip().encode("utf-8")
            ok = bool(value) and hmac.compare_digest(value, self._token or b"")
            if ok:
                self._unlocked.add(client.client_id)
                status.content = "**Unlocked**: controls active."
            else:
                self._unlocked.discard(client.client_id)
                status.content = "**Locked**: wrong token." if value else "**Locked**: watching only."

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        self._unlocked.discard(client.client_id)
        self._drafts.pop(client.client_id, None)
        self._draw_mode.pop(client.client_id, None)

    # ------------------------------------------------------------------ scene
    def _plane_z_mm(self, snap: Any) -> float:
        est = getattr(snap, "estimate", None)
        if est is not None and len(est) >= 3 and math.isfinite(float(est[2])):
            return float(est[2]) * MM
        return self.geom.straight_length * MM

    def _build_scene(self, server: viser.ViserServer) -> None:
        sc = server.scene
        sc.set_up_direction("+z")
        sc.add_grid("/grid", width=60.0, height=60.0, cell_size=5.0, section_size=10.0,
                    position=(0.0, 0.0, 0.0), plane="xy")
        sc.add_frame("/base", axes_length=6.0, axes_radius=0.25)
        # linear stage: a rail behind the base and the carriage at the base
        travel = self.cfg.limits.stage_travel * MM
        sc.add_box("/stage/rail", color=(90, 100, 115), dimensions=(3.0, 3.0, travel),
                   position=(0.0, 0.0, -travel / 2 - 4.0))
        self._stage = sc.add_box("/stage/carriage", color=(150, 160, 175),
                                 dimensions=(9.0, 9.0, 4.0), position=(0.0, 0.0, -2.0))
        self._stage_label = sc.add_label("/stage/label", "stage z = 0.0 mm", position=(8.0, 0.0, -4.0))
        pts = self.backbone.points_mm(0.0, 0.0)
        self._body = sc.add_line_segments("/sheath/body", Backbone.segments(pts),
                                          colors=(230, 230, 235), thickness=2.0 * self.cfg.geometry.sheath_radius * MM)
        self._tip = sc.add_icosphere("/sheath/tip", radius=1.2, color=(245, 197, 66), position=tuple(pts[-1]))
        us = self.cfg.ultrasound
        w_mm = us.width_px * us.pixel_spacing * MM
        h_mm = us.height_px * us.pixel_spacing * MM
        centre = m_from_px(us, np.array([(us.width_px - 1) / 2.0, (us.height_px - 1) / 2.0])) * MM
        self._image_centre = centre
        # Rotation pi about x: viser draws image rows along -y_local; base y points up the image.
        z0 = self.geom.straight_length * MM
        placeholder = np.full((us.height_px // 4, us.width_px // 4, 4), 20, dtype=np.uint8)
        placeholder[..., 3] = 120
        self._image = sc.add_image("/us/image", placeholder, render_width=w_mm, render_height=h_mm,
                                   format="png", wxyz=(0.0, 1.0, 0.0, 0.0),
                                   position=(float(centre[0]), float(centre[1]), z0),
                                   cast_shadow=False, receive_shadow=False)
        self._ref = sc.add_icosphere("/targets/reference", radius=0.8, color=(63, 184, 214), position=(0, 0, z0))
        self._valve = sc.add_icosphere("/targets/valve", radius=0.6, color=(231, 101, 231), position=(0, 0, z0))
        self._measured = sc.add_icosphere("/targets/measured", radius=0.5, color=(79, 209, 106),
                                          position=(0, 0, z0), visible=False)
        self._predicted = sc.add_line_segments("/targets/predicted", np.zeros((1, 2, 3), np.float32),
                                               colors=(63, 184, 214), thickness=0.25, visible=False)
        self._desired = sc.add_transform_controls(
            "/targets/desired", scale=5.0, active_axes=(True, True, False), disable_rotations=True,
            disable_sliders=False, position=(0.0, 0.0, z0 + 0.5), depth_test=False,
        )
        sc.add_icosphere("/targets/desired/dot", radius=0.6, color=(240, 240, 240))
        self._trail_pc = sc.add_point_cloud("/sheath/trail", np.zeros((1, 3), np.float32),
                                            colors=(245, 197, 66), point_size=0.6, point_shape="circle")
        pm = self.cfg.limits.position_max * MM
        self._box = sc.add_line_segments("/workspace", box_segments(pm, z0 - 3, z0 + 3),
                                         colors=(200, 200, 200), thickness=0.15)
        self._region_nodes: list[Any] = []

        @self._desired.on_update
        def _(event: Any) -> None:
            client = getattr(event, "client", None)
            if client is None:
                return
            p = self._desired.position
            x, y = float(p[0]), float(p[1])
            self._submit(client, cmds.SetDesired(x / MM, y / MM))

        @sc.on_click()
        def _(event: viser.SceneClickEvent) -> None:
            cid = event.client_id
            if not self._draw_mode.get(cid):
                return
            if not self._allowed(event.client):
                return
            xy = ray_plane_z(event.ray_origin, event.ray_direction, float(self._image.position[2]))
            if xy is None:
                return
            self._add_draft_point(event.client, (float(xy[0]), float(xy[1])))

    def _draw_draft(self, client: Any) -> None:
        pts = self._drafts.get(client.client_id, [])
        z = float(self._image.position[2]) + 0.3
        if not pts:
            client.scene.add_point_cloud("/draft/points", np.zeros((1, 3), np.float32), colors=(255, 120, 120),
                                         point_size=0.0, visible=False)
            client.scene.add_line_segments("/draft/lines", np.zeros((1, 2, 3)), colors=(255, 120, 120), visible=False)
            return
        p3 = np.array([[x, y, z] for x, y in pts], dtype=np.float32)
        client.scene.add_point_cloud("/draft/points", p3, colors=(255, 120, 120), point_size=1.0, point_shape="circle")
        if len(pts) >= 2:
            closed = np.vstack([p3, p3[:1]]) if len(pts) >= 3 else p3
            client.scene.add_line_segments("/draft/lines", Backbone.segments(closed.astype(float)),
                                           colors=(255, 120, 120), thickness=0.3)

    def _add_draft_point(self, client: Any, xy: tuple[float, float]) -> None:
        draft = self._drafts.setdefault(client.client_id, [])
        problem = polygon_problem(np.array(draft + [xy])) if len(draft) >= 2 else None
        if problem is not None:
            self._notify(client, "Point refused", f"the region would not be convex: {problem}", "red")
            return
        if len(draft) >= 32:
            self._notify(client, "Point refused", "a region has at most 32 vertices", "red")
            return
        draft.append(xy)
        self._draw_draft(client)

    # ------------------------------------------------------------------ GUI
    def _build_gui(self, server: viser.ViserServer) -> None:
        gui = server.gui
        gui.configure_theme(dark_mode=True, control_width="large", brand_color=(63, 184, 214))
        self._status = gui.add_markdown("**Mode:** –", order=0)
        gui.add_markdown(
            "<small>yellow: tip (EKF) + trail · green: segmented tip · cyan: reference and MPC "
            "prediction · white: desired r_d (drag the gizmo) · magenta: valve · red: forbidden"
            "</small>", order=0.5)
        estop = gui.add_button("E-STOP", color="red", icon=viser.Icon.ALERT_OCTAGON, order=1,
                               hint="disable the drives now")
        estop.on_click(lambda e: self._click(e, cmds.EStop()))
        with gui.add_folder("Control", order=2):
            row = gui.add_button_group("Mode", ("Start", "Hold", "Reset"))

            @row.on_click
            def _(event: viser.GuiEvent) -> None:
                factory = {"Start": cmds.Start, "Hold": cmds.Hold, "Reset": cmds.Reset}[row.value]
                self._submit(event.client, factory())

            self._ahv = gui.add_checkbox("Valve compensation", True, hint="follow the aortic valve model")

            @self._ahv.on_update
            def _(event: viser.GuiEvent) -> None:
                if event.client is None:
                    return
                self._submit(event.client, cmds.SetValveCompensation(bool(self._ahv.value)))

            pm = self.cfg.limits.position_max * MM
            self._desired_in = gui.add_vector2("Desired r_d [mm]", (0.0, 0.0), min=(-pm, -pm), max=(pm, pm), step=0.1)
            set_d = gui.add_button("Set desired offset")

            @set_d.on_click
            def _(event: viser.GuiEvent) -> None:
                x, y = self._desired_in.value
                self._submit(event.client, cmds.SetDesired(float(x) / MM, float(y) / MM))

        with gui.add_folder("Limits & trajectory", order=3, expand_by_default=False):
            lim = self.cfg.limits
            self._pmax = gui.add_number("Box |p| max [mm]", lim.position_max * MM, min=0.1,
                                        max=lim.position_max * MM, step=0.1)
            self._vmax = gui.add_number("Tip speed max [mm/s]", lim.speed_max * MM, min=0.1,
                                        max=lim.speed_max * MM, step=0.5)
            apply = gui.add_button("Apply limits")
            apply.on_click(lambda e: self._click(
                e, cmds.SetLimits(float(self._pmax.value) / MM, float(self._vmax.value) / MM)))
            self._radius = gui.add_number("Circle radius [mm]", 6.0, min=0.1, max=lim.position_max * MM, step=0.5)
            self._cspeed = gui.add_number("Circle speed [mm/s]", 2.0, min=0.1, max=lim.speed_max * MM, step=0.5)
            circle = gui.add_button("Run circle")
            circle.on_click(lambda e: self._click(e, cmds.SetTrajectory(
                "circle", radius=float(self._radius.value) / MM, speed=float(self._cspeed.value) / MM)))
            stop = gui.add_button("Stop trajectory")
            stop.on_click(lambda e: self._click(e, cmds.SetTrajectory("none")))

        with gui.add_folder("Forbidden regions", order=4, expand_by_default=False):
            gui.add_markdown("Tick *Draw*, then click points on the image plane.")
            draw = gui.add_checkbox("Draw on image plane (this browser)", False)

            @draw.on_update
            def _(event: viser.GuiEvent) -> None:
                if event.client is not None:
                    self._draw_mode[event.client.client_id] = bool(draw.value)

            buttons = gui.add_button_group("Draft", ("Close", "Undo", "Clear"))

            @buttons.on_click
            def _(event: viser.GuiEvent) -> None:
                client = event.client
                if client is None:
                    return
                draft = self._drafts.setdefault(client.client_id, [])
                if buttons.value == "Undo" and draft:
                    draft.pop()
                elif buttons.value == "Clear":
                    draft.clear()
                elif buttons.value == "Close":
                    if len(draft) < 3:
                        self._notify(client, "Region", "a region needs at least 3 points", "red")
                        return
                    problem = polygon_problem(np.array(draft))
                    if problem is not None:
                        self._notify(client, "Region refused", problem, "red")
                        return
                    verts = tuple((x / MM, y / MM) for x, y in draft)
                    if self._submit(client, cmds.AddRegion(verts)):
                        draft.clear()
                self._draw_draft(client)

            self._region_list = gui.add_markdown("no regions")
            self._region_pick = gui.add_dropdown("Region", ("–",))
            delete = gui.add_button("Delete region")

            @delete.on_click
            def _(event: viser.GuiEvent) -> None:
                rid = self._region_pick.value
                if rid != "–":
                    self._submit(event.client, cmds.RemoveRegion(rid))

        with gui.add_folder("Plots", order=5):
            empty = np.zeros(2)
            self._err_plot = gui.add_uplot(
                (np.array([0.0, 1.0]), empty.copy()),
                (viser.uplot.Series(label="t [s]"),
                 viser.uplot.Series(label="error [mm]", stroke="#3fb8d6", width=2)),
                title="Tracking error |p - r| [mm]", aspect=2.2,
            )
            self._spd_plot = gui.add_uplot(
                (np.array([0.0, 1.0]), empty.copy()),
                (viser.uplot.Series(label="t [s]"),
                 viser.uplot.Series(label="speed [mm/s]", stroke="#f5c542", width=2)),
                title="Tip speed [mm/s]", aspect=2.2,
            )

    # ------------------------------------------------------------------ updates
    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                self.update()
            except Exception as exc:  # noqa: BLE001 - keep the console alive, report once
                if self._server is not None and self.updates == 0:
                    print(f"rads console: update failed: {exc!r}")
            self.update_seconds += time.monotonic() - t0
            self.updates += 1
            next_t += self._update_period
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(delay)

    def update(self) -> None:
        """Refresh the scene and the GUI from the newest snapshot (one console tick)."""
        server = self._server
        if server is None:
            return
        snap = self.service.snapshot()
        st = state_dict(snap, self.cfg)
        est = st["estimated_tip_mm"]
        z_plane = self._plane_z_mm(snap)
        now = time.monotonic()
        with server.atomic():
            phi, kappa = self.backbone.arc_parameters(np.array([est["x_mm"], est["y_mm"]]) / MM)
            pts = self.backbone.points_mm(phi, kappa)
            self._body.points = Backbone.segments(pts).astype(np.float32)
            self._tip.position = (float(pts[-1][0]), float(pts[-1][1]), float(pts[-1][2]))
            self._trail.append((float(pts[-1][0]), float(pts[-1][1]), float(pts[-1][2])))
            trail = np.asarray(self._trail, dtype=np.float32)
            fade = np.linspace(0.15, 1.0, len(trail))[:, None]
            self._trail_pc.points = trail
            self._trail_pc.colors = (fade * np.array([245, 197, 66]) + (1 - fade) * 30).astype(np.uint8)
            ref = st["reference_mm"]
            self._ref.position = (ref["x_mm"], ref["y_mm"], z_plane)
            valve = st.get("valve_target_mm")
            if valve is None and st["valve_compensation"]:
                d = st["desired_mm"]
                valve = {"x_mm": ref["x_mm"] - d["x_mm"], "y_mm": ref["y_mm"] - d["y_mm"]}
            self._valve.visible = valve is not None
            if valve is not None:
                self._valve.position = (valve["x_mm"], valve["y_mm"], z_plane)
            self._image.position = (float(self._image_centre[0]), float(self._image_centre[1]), z_plane)
            meas = st["measured_tip_mm"]
            self._measured.visible = meas is not None
            if meas is not None:
                self._measured.position = (meas["x_mm"], meas["y_mm"], z_plane + 0.2)
            pred = getattr(snap, "predicted", None)
            if pred is not None and np.asarray(pred).ndim == 2 and len(pred) >= 2:
                p = np.asarray(pred, dtype=float)[:, :2] * MM
                p3 = np.column_stack([p, np.full(len(p), z_plane + 0.3)])
                self._predicted.points = Backbone.segments(p3).astype(np.float32)
                self._predicted.visible = True
            else:
                self._predicted.visible = False
            if st.get("stage_z_mm") is not None:
                self._stage_last = float(st["stage_z_mm"])
            self._stage_label.text = f"stage z = {self._stage_last:+.1f} mm"
            self._sync_regions(server, st, z_plane)
            self._sync_limits(st, z_plane)
            self._sync_widgets(st)
            frame_key = (getattr(getattr(snap, "frame", None), "index", None), id(getattr(snap, "frame", None)))
            if now - self._last_image_t >= self._image_period and frame_key != self._last_frame_key:
                self._last_image_t = now
                self._last_frame_key = frame_key
                self._image.image = self._texture(annotate(snap, self.cfg))
            self._update_numbers(st)

    def _texture(self, bgr: np.ndarray) -> np.ndarray:
        """Half-resolution RGBA texture: translucent, so the sheath below the plane shows."""
        small = cv2.resize(bgr, (bgr.shape[1] // 2, bgr.shape[0] // 2), interpolation=cv2.INTER_AREA)
        rgba = cv2.cvtColor(small, cv2.COLOR_BGR2RGBA)
        rgba[..., 3] = 200
        us = self.cfg.ultrasound
        deep = int(round(us.depth / us.pixel_spacing / 2))
        rgba[deep:, :, 3] = 70  # below the imaging depth: no echo, mostly see-through
        return rgba

    def _sync_regions(self, server: viser.ViserServer, st: dict[str, Any], z_plane: float) -> None:
        key = (tuple((r["id"], tuple(r["vertices_mm"])) for r in st["regions"]), round(z_plane, 1))
        if key == self._regions_key:
            return
        self._regions_key = key
        for node in self._region_nodes:
            node.remove()
        self._region_nodes = []
        for r in st["regions"]:
            verts, faces = prism_mesh(np.array(r["vertices_mm"]), z_plane, 2.5)
            self._region_nodes.append(server.scene.add_mesh_simple(
                f"/regions/{r['id']}", verts, faces, color=(229, 72, 77), opacity=0.35,
                side="double", cast_shadow=False, receive_shadow=False))
            c = np.mean(np.array(r["vertices_mm"]), axis=0)
            self._region_nodes.append(server.scene.add_label(
                f"/regions/{r['id']}_label", r["id"], position=(float(c[0]), float(c[1]), z_plane + 3.0)))
        ids = tuple(r["id"] for r in st["regions"])
        self._region_pick.options = ids if ids else ("–",)
        self._region_list.content = (
            "\n".join(f"- **{r['id']}**: {len(r['vertices_mm'])} vertices" for r in st["regions"])
            or "no regions"
        )

    def _sync_limits(self, st: dict[str, Any], z_plane: float) -> None:
        key = (round(st["limits"]["position_max_mm"], 3), round(z_plane, 1))
        if key != self._limits_key:
            self._limits_key = key
            self._box.points = box_segments(
                st["limits"]["position_max_mm"], z_plane - 3, z_plane + 3).astype(np.float32)

    def _sync_widgets(self, st: dict[str, Any]) -> None:
        d = (round(st["desired_mm"]["x_mm"], 3), round(st["desired_mm"]["y_mm"], 3))
        if d != self._desired_seen:
            self._desired_seen = d
            self._desired_in.value = d  # type: ignore[misc]  # viser's typed property has a setter
            pos = self._desired.position
            if abs(pos[0] - d[0]) > 1e-3 or abs(pos[1] - d[1]) > 1e-3:
                self._desired.position = (d[0], d[1], float(pos[2]))
        v = bool(st["valve_compensation"])
        if v != self._valve_seen:
            self._valve_seen = v
            self._ahv.value = v  # type: ignore[misc]

    def _update_numbers(self, st: dict[str, Any]) -> None:
        t = st["time_s"]
        err = st["error_mm"]
        est = st["estimated_tip_mm"]
        speed = math.nan
        if self._plot:
            t_prev, _, _ = self._plot[-1]
            if t < t_prev:
                self._plot.clear()
                self._errors.clear()
        if self._plot and t > self._plot[-1][0] and self._trail and len(self._trail) >= 2:
            dt = t - self._plot[-1][0]
            a, b = self._trail[-2], self._trail[-1]
            speed = math.hypot(b[0] - a[0], b[1] - a[1]) / dt
        if not self._plot or t > self._plot[-1][0]:
            self._plot.append((t, err if err is not None else math.nan, speed))
            if err is not None and st["mode"] == "tracking":
                self._errors.append((t, err))
        beat = 2 * math.pi / ((self.cfg.valve.omega_x + self.cfg.valve.omega_y) / 2)
        recent = [e for (te, e) in self._errors if te >= t - _MEAN_BEATS * beat]
        mean = sum(recent) / len(recent) if recent else math.nan
        if len(self._plot) >= 2 and self.updates % 2 == 0:  # plots at half the scene rate
            arr = np.asarray(self._plot, dtype=float)
            arr = arr[arr[:, 0] >= t - _PLOT_S]
            if len(arr) >= 2:
                self._err_plot.data = (arr[:, 0], np.nan_to_num(arr[:, 1]))
                self._spd_plot.data = (arr[:, 0], np.nan_to_num(arr[:, 2]))
        loop = st["loop"]

        def f(v: Any, d: int = 2) -> str:
            return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{d}f}"

        meas = st["measured_tip_mm"]
        meas_text = f"{f(meas['x_mm'])}, {f(meas['y_mm'])} mm" if meas else "not found"
        faults = ", ".join(st["faults"]) or "none"
        text = (
            f"### {st['mode'].upper()}\n"
            f"| | |\n|---|---|\n"
            f"| error | **{f(err)} mm** |\n"
            f"| mean, last {_MEAN_BEATS} beats | {f(mean)} mm |\n"
            f"| loop rate | {f(loop['rate_hz'], 1)} Hz |\n"
            f"| jitter p99 | {f(loop['jitter_p99_ms'])} ms |\n"
            f"| latency | {f(loop.get('latency_ms'), 0)} ms |\n"
            f"| overruns | {loop['overruns']} |\n"
            f"| tip (est.) | {f(est['x_mm'])}, {f(est['y_mm'])}, {f(est['z_mm'])} mm |\n"
            f"| tip (meas.) | {meas_text} |\n"
            f"| valve comp. | {'on' if st['valve_compensation'] else 'off'} |\n"
            f"| faults | {faults} |\n"
            f"| t | {t:.2f} s |"
        )
        if text != self._text_seen:
            self._text_seen = text
            self._status.content = text
