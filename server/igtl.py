"""OpenIGTLink bridge (3D Slicer OpenIGTLinkIF, PLUS): tip pose and ultrasound frames out,
optionally frames in. Off by default (``[igtl] enabled = false``).

Out: :class:`IgtlBridge` runs a pyigtl :class:`~pyigtl.OpenIGTLinkServer` (default port
18944) and publishes

- ``TRANSFORM`` ``[igtl] tip_device`` (default ``SheathTipToProbe``): the tip pose in the
  probe/image frame, **millimetres** (Slicer's unit). The probe frame is the sheath base frame
  of :mod:`rads_core.ultrasound` (x along +columns, y along -rows, origin at the
  straight-sheath pixel) shifted along z to the image plane, so a tip in the plane has
  ``z = 0``; the rotation is the tip orientation of eqs. (7)-(10)
  (:func:`rads_core.kinematics.tip_pose`, twist-free) at the published ``(x, y)``.
- ``IMAGE`` ``[igtl] image_device`` (default ``Image_Reference``): the grayscale frame as a
  ``1 x H x W`` uint8 volume, RAS, whose IJK-to-RAS matrix carries the pixel spacing and puts
  every pixel where :func:`rads_core.ultrasound.m_from_px` says (so the TRANSFORM and the
  IMAGE line up in Slicer).

The control loop never waits for the network: :meth:`IgtlBridge.publish` only drops the
values into a newest-only slot and wakes the publisher thread, which builds the messages and
queues them with ``send_message(..., wait=False)`` only while a client is connected, first
discarding any message of the same device the client has not taken yet (so a slow client gets
the newest data, not a backlog). pyigtl's ``send_message(..., wait=True)`` is never used: it blocks forever
without a client (DESIGN.md section 7).

The server is a subclass of pyigtl's that installs no signal handlers (pyigtl's own
``__init__`` replaces SIGINT/SIGTERM and fails outside the main thread), binds port 0 for a
free port, and ends a client session cleanly on EOF (pyigtl's handler spins on a closed
socket).

In: :class:`IgtlFrameSource` (a :class:`rads_core.hardware.FrameSource`) takes ``IMAGE``
messages of one device (PLUS: ``Image_Reference``) from a PLUS server with pyigtl's client.
"""

from __future__ import annotations

import contextlib
import math
import socket
import socketserver
import threading
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
import pyigtl
from numpy.typing import ArrayLike, NDArray
from pyigtl.comm import OpenIGTLinkBase

from rads_core.config import IgtlConfig, UltrasoundConfig
from rads_core.hardware import Frame
from rads_core.kinematics import SheathGeometry, UnreachableError, arc_from_tip, tip_pose
from rads_core.ultrasound import m_from_px

__all__ = [
    "IgtlError",
    "IgtlServer",
    "IgtlBridge",
    "IgtlFrameSource",
    "image_to_probe_mm",
    "tip_to_probe",
    "attach_igtl",
]


class IgtlError(RuntimeError):
    """The OpenIGTLink server could not start, or a PLUS server is not reachable."""


# ------------------------------------------------------------------------------ geometry


def image_to_probe_mm(us_cfg: UltrasoundConfig) -> NDArray[np.float64]:
    """IJK (column, row, slice) -> probe frame [mm] homogeneous matrix of a frame.

    Built from :func:`rads_core.ultrasound.m_from_px`, so it carries the pixel spacing and
    the image axes exactly as the segmentation uses them: column ``i`` -> +x, row ``j`` -> -y,
    slice ``k`` -> -z (right-handed), origin pixel ``(0, 0)`` at ``m_from_px((0, 0))``.

    Returns
    -------
    ndarray, shape (4, 4)
        Columns scaled by the spacing [mm/px].
    """
    o = m_from_px(us_cfg, np.array([0.0, 0.0])) * 1e3
    ei = m_from_px(us_cfg, np.array([1.0, 0.0])) * 1e3 - o
    ej = m_from_px(us_cfg, np.array([0.0, 1.0])) * 1e3 - o
    m = np.eye(4)
    m[:2, 0] = ei
    m[:2, 1] = ej
    ek = np.cross(np.r_[ei, 0.0], np.r_[ej, 0.0])
    m[:3, 2] = ek / np.linalg.norm(ek) * us_cfg.pixel_spacing * 1e3
    m[:2, 3] = o
    return m


def tip_to_probe(geom: SheathGeometry, xy: ArrayLike, z: float = 0.0) -> NDArray[np.float64]:
    """Tip pose in the probe frame [m]: position ``(x, y, z)``, orientation of the bent tip.

    The orientation is the (twist-free) rotation of eqs. (7)-(10) for the arc that puts the
    tip at ``(x, y)`` (:func:`rads_core.kinematics.arc_from_tip`); beyond the reachable
    radius it is the identity.

    Parameters
    ----------
    geom : SheathGeometry
        Model geometry.
    xy : array_like, shape (2,)
        Lateral tip position [m].
    z : float
        Out-of-plane distance [m] (0: in the image plane).

    Returns
    -------
    ndarray, shape (4, 4)
        Homogeneous pose, translation in metres.
    """
    p = np.asarray(xy, dtype=float).reshape(-1)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ValueError(f"tip_to_probe: xy must be 2 finite numbers [m], got {np.asarray(xy)!r}")
    out = np.eye(4)
    try:
        phi, kappa = arc_from_tip(geom, p[0], p[1])
        out[:3, :3] = tip_pose(geom, phi, kappa, twist_free=True)[:3, :3]
    except UnreachableError:
        pass
    out[:2, 3] = p
    out[2, 3] = float(z)
    return out


# ------------------------------------------------------------------------------ server


class _Handler(socketserver.BaseRequestHandler):
    """One client session: forward queued messages, keep incoming ones, end on EOF."""

    server: IgtlServer

    def handle(self) -> None:
        srv = self.server
        sock: socket.socket = self.request
        sock.settimeout(0.01)
        srv._connected = True
        srv.sessions += 1
        try:
            while not srv.communication_thread_stop_requested:
                try:
                    if not sock.recv(1, socket.MSG_PEEK):
                        break  # the client closed the connection
                    srv._receive_message_from_socket(sock)
                except TimeoutError:
                    pass
                while srv._send_queued_message_from_socket(sock):
                    pass
        except (OSError, ValueError):
            pass  # reset by the peer, broken pipe, malformed message: end the session
        finally:
            srv._connected = False
            with srv.lock_outgoing_messages:
                srv.outgoing_messages.clear()


class IgtlServer(pyigtl.OpenIGTLinkServer):
    """pyigtl's server without signal handlers, free-port capable, EOF-safe.

    Parameters
    ----------
    host : str
        Bind address (``127.0.0.1``: local only; ``0.0.0.0``: all interfaces).
    port : int
        TCP port; 0 picks a free one (read :attr:`bound_port`).
    """

    allow_reuse_address = True

    def __init__(self, host: str = "127.0.0.1", port: int = 18944) -> None:
        OpenIGTLinkBase.__init__(self)
        self.host = host
        self.sessions = 0
        try:
            socketserver.TCPServer.__init__(self, (host, port), _Handler)
        except OSError as exc:
            raise IgtlError(f"OpenIGTLink server cannot listen on {host}:{port}: {exc.strerror or exc}") from exc
        self.port = self.server_address[1]
        self._previous_signal_handlers: dict[int, Any] = {}
        self._serve_thread: threading.Thread | None = None

    @property
    def bound_port(self) -> int:
        """The TCP port actually listened on."""
        return int(self.server_address[1])

    def start(self) -> None:
        """Serve in a daemon thread (no host/port printing thread)."""
        if self._serve_thread is None:
            self._serve_thread = threading.Thread(
                target=self.serve_forever, kwargs={"poll_interval": 0.05}, name="igtl-server", daemon=True
            )
            self._serve_thread.start()

    def stop(self) -> None:
        """Stop serving, end the session, close the socket."""
        self.communication_thread_stop_requested = True
        if self._serve_thread is not None:
            self.shutdown()
            self._serve_thread.join(timeout=2.0)
            self._serve_thread = None
        self.server_close()
        self._connected = False


class IgtlBridge:
    """Publishes the tip pose (TRANSFORM) and the frames (IMAGE) on OpenIGTLink.

    Parameters
    ----------
    igtl_cfg : IgtlConfig
        Port and device names.
    us_cfg : UltrasoundConfig
        Pixel spacing and image origin for the IMAGE geometry.
    geom : SheathGeometry
        For the tip orientation.
    host : str
        Bind address (default local only).
    port : int, optional
        Override ``igtl_cfg.port`` (0: a free port, see :attr:`port`).

    Examples
    --------
    >>> bridge = IgtlBridge(cfg.igtl, cfg.ultrasound, SheathGeometry.from_config(cfg.geometry))  # doctest: +SKIP
    >>> service.add_listener(bridge.publish_snapshot)  # doctest: +SKIP
    """

    def __init__(
        self,
        igtl_cfg: IgtlConfig,
        us_cfg: UltrasoundConfig,
        geom: SheathGeometry,
        *,
        host: str = "127.0.0.1",
        port: int | None = None,
    ) -> None:
        self.igtl_cfg = igtl_cfg
        self.geom = geom
        self.ijk_to_probe = image_to_probe_mm(us_cfg)
        self._server = IgtlServer(host, igtl_cfg.port if port is None else port)
        self._server.start()
        self._slot: tuple[Any, ...] | None = None
        self._slot_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._last_frame_index: int | None = None
        self.stats = {"published": 0, "sent_transforms": 0, "sent_images": 0, "skipped_no_client": 0,
                      "discarded_unsent": 0, "errors": 0}
        self.last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name="igtl-publisher", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return self._server.bound_port

    @property
    def connected(self) -> bool:
        """Whether a client (Slicer) is connected."""
        return bool(self._server.is_connected())

    # ------------------------------------------------------------------ producer side

    def publish(self, xy: ArrayLike | None, frame: Frame | None = None, *, z: float = 0.0) -> None:
        """Offer the newest tip ``(x, y)`` [m] (probe frame, out-of-plane ``z`` [m]) and frame.

        Returns at once (never blocks, never raises for a missing client); only the newest
        offer is kept. A frame already sent (same index) is not sent again.
        """
        with self._slot_lock:
            self._slot = (None if xy is None else np.array(xy, dtype=float).reshape(-1)[:2], frame, float(z))
        self.stats["published"] += 1
        self._wake.set()

    def publish_snapshot(self, snapshot: Any) -> None:
        """Loop listener (``ControlService.add_listener``): publish the EKF estimate
        ``(x, y)`` and the newest frame of a :class:`server.loop.Snapshot`."""
        est = getattr(snapshot, "estimate", None)
        xy = None if est is None else (float(est[0]), float(est[1]))
        self.publish(xy, getattr(snapshot, "frame", None))

    # ------------------------------------------------------------------ publisher thread

    def _messages(self, xy: NDArray[np.float64] | None, frame: Frame | None, z: float) -> list[Any]:
        now = time.time()
        msgs: list[Any] = []
        if xy is not None and np.all(np.isfinite(xy)):
            pose = tip_to_probe(self.geom, xy, z)
            pose[:3, 3] *= 1e3  # mm for Slicer
            msgs.append(pyigtl.TransformMessage(pose, timestamp=now, device_name=self.igtl_cfg.tip_device))
        if frame is not None and frame.image.ndim == 2 and frame.image.size and frame.index != self._last_frame_index:
            image = np.ascontiguousarray(frame.image, dtype=np.uint8)[np.newaxis]
            msgs.append(pyigtl.ImageMessage(
                image, ijk_to_world_matrix=self.ijk_to_probe, world_coordinate_system="ras",
                timestamp=now, device_name=self.igtl_cfg.image_device,
            ))
            self._last_frame_index = frame.index
        return msgs

    def _run(self) -> None:
        srv = self._server
        while not self._stop.is_set():
            self._wake.wait(0.1)
            self._wake.clear()
            with self._slot_lock:
                item, self._slot = self._slot, None
            if item is None:
                continue
            if not srv.is_connected():
                self.stats["skipped_no_client"] += 1
                self._last_frame_index = None  # a new client gets the current frame
                continue
            try:
                msgs = self._messages(*item)
                names = {m.device_name for m in msgs}
                with srv.lock_outgoing_messages:  # newest-only per device
                    keep = [m for m in srv.outgoing_messages if m.device_name not in names]
                    self.stats["discarded_unsent"] += len(srv.outgoing_messages) - len(keep)
                    srv.outgoing_messages.clear()
                    srv.outgoing_messages.extend(keep)
                for m in msgs:
                    srv.send_message(m, wait=False)
                    key = "sent_images" if m.message_type == "IMAGE" else "sent_transforms"
                    self.stats[key] += 1
            except Exception as exc:  # noqa: BLE001 - publishing must never stop
                self.stats["errors"] += 1
                self.last_error = f"{type(exc).__name__}: {exc}"

    def close(self) -> None:
        """Stop the publisher thread and the server (idempotent)."""
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._server.stop()


def attach_igtl(cfg: Any, service: Any, *, host: str | None = None, port: int | None = None) -> IgtlBridge | None:
    """Start the bridge if ``[igtl] enabled`` and publish every cycle of ``service``.

    Parameters
    ----------
    cfg : RadsConfig
        ``[igtl]`` (enabled, host, port, device names), ``[ultrasound]``, ``[geometry]``.
    service : server.loop.ControlService
        Gets :meth:`IgtlBridge.publish_snapshot` as a listener (called from the loop thread;
        it only fills the newest-only slot).
    host : str, optional
        Bind address (default ``[igtl] host``).
    port : int, optional
        Override ``[igtl] port`` (0: a free port).

    Returns
    -------
    IgtlBridge or None
        None when disabled; otherwise close it on shutdown.

    Raises
    ------
    IgtlError
        The port is taken.
    """
    if not cfg.igtl.enabled:
        return None
    bridge = IgtlBridge(cfg.igtl, cfg.ultrasound, SheathGeometry.from_config(cfg.geometry),
                        host=cfg.igtl.host if host is None else host, port=port)
    service.add_listener(bridge.publish_snapshot)
    return bridge


# ------------------------------------------------------------------------------ PLUS input


def _to_gray_u8(image: NDArray[Any]) -> NDArray[np.uint8]:
    img = np.asarray(image)
    if img.ndim == 4:  # (k, j, i, components)
        img = img[0]
        if img.shape[-1] == 1:
            img = img[..., 0]
        elif img.shape[-1] >= 3:
            img = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY)
    elif img.ndim == 3:
        img = img[0]
    if img.ndim != 2:
        raise ValueError(f"IMAGE: expected a 2D frame (1 x H x W [x C]), got shape {np.asarray(image).shape}")
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    if img.dtype == np.uint16:
        return (img >> 8).astype(np.uint8)
    return np.clip(img, 0, 255).astype(np.uint8)


class IgtlFrameSource:
    """Frames from a PLUS (or any OpenIGTLink) server's IMAGE messages (``FrameSource``).

    Parameters
    ----------
    host, port : str, int
        The PLUS server (PLUS's default port is 18944).
    device : str
        IMAGE device name (PLUS: ``Image_Reference``).
    clock : callable
        The loop clock [s]; the exposure time is ``clock() - (time.time() - igtl_timestamp)``
        (the message timestamp is wall time), never later than arrival.
    connect_timeout : float
        How long the constructor waits for the connection [s].

    Raises
    ------
    IgtlError
        No server at ``host:port`` within ``connect_timeout`` (a missing device is a clear
        error at start, not a silent wait).

    Notes
    -----
    :meth:`latest` never blocks: it takes the newest received message of ``device`` (pyigtl's
    client thread keeps only the newest per device) or returns the previous frame. A stalled
    or disconnected server therefore shows as a frame that stops getting newer, which the
    supervisor's ``frame_timeout`` turns into a hold.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 18944,
        *,
        device: str = "Image_Reference",
        clock: Callable[[], float] = time.monotonic,
        connect_timeout: float = 2.0,
    ) -> None:
        self.device = device
        self._clock = clock
        self._client = pyigtl.OpenIGTLinkClient(host=host, port=port, start_now=True)
        deadline = time.monotonic() + connect_timeout
        while not self._client.is_connected():
            if time.monotonic() > deadline:
                self._client.stop()
                raise IgtlError(f"no OpenIGTLink server at {host}:{port} within {connect_timeout:g} s (PLUS running?)")
            time.sleep(0.01)
        self._last: Frame | None = None
        self._index = 0
        self.spacing_mm: tuple[float, float] | None = None
        self.rejected = 0
        self.last_error: str | None = None

    @property
    def connected(self) -> bool:
        """Whether the client is connected to the server."""
        return bool(self._client.is_connected())

    def latest(self) -> Frame | None:
        """The newest frame (None before the first); never blocks."""
        with self._client.lock_incoming_messages:
            msg = self._client.incoming_messages.pop(self.device, None)
        if msg is None or getattr(msg, "message_type", "") != "IMAGE":
            return self._last
        try:
            image = _to_gray_u8(msg.image)
        except ValueError as exc:
            self.rejected += 1
            self.last_error = str(exc)
            return self._last
        m = np.asarray(msg.ijk_to_world_matrix, dtype=float)
        self.spacing_mm = (float(np.linalg.norm(m[:3, 0])), float(np.linalg.norm(m[:3, 1])))
        age = time.time() - float(msg.timestamp)
        t_exposure = self._clock() - (age if math.isfinite(age) and age > 0 else 0.0)
        self._last = Frame(image=image, t_exposure=t_exposure, index=self._index)
        self._index += 1
        return self._last

    def close(self) -> None:
        """Disconnect."""
        with contextlib.suppress(Exception):
            self._client.stop()
