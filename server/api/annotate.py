"""Annotated ultrasound frame (OpenCV): detected circle, reference, estimate, regions.

Used by ``GET /api/frame.jpg``, the dashboard and the 3D console's image plane. One
:class:`FrameAnnotator` caches the JPEG of the newest snapshot, so any number of
clients polling the frame cost at most one encode per cycle and ~12 per second.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from rads_core.config import RadsConfig

__all__ = ["annotate", "encode_jpeg", "FrameAnnotator", "placeholder_frame"]

# BGR colours
_GREEN = (80, 220, 80)
_CYAN = (255, 220, 0)
_YELLOW = (0, 220, 255)
_MAGENTA = (255, 80, 255)
_RED = (40, 40, 230)
_WHITE = (235, 235, 235)


def _px(cfg: RadsConfig, xy_m: Any) -> NDArray[np.float64]:
    from rads_core.ultrasound import px_from_m

    return np.asarray(px_from_m(cfg.ultrasound, np.asarray(xy_m, dtype=float)), dtype=float)


def placeholder_frame(cfg: RadsConfig, text: str = "no frame yet") -> NDArray[np.uint8]:
    """A dark frame of the configured size with a message (before the first frame)."""
    img = np.full((cfg.ultrasound.height_px, cfg.ultrasound.width_px), 16, dtype=np.uint8)
    cv2.putText(img, text, (20, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.8, 160, 2, cv2.LINE_AA)
    return img


def _image_of(snap: Any) -> NDArray[np.uint8] | None:
    frame = getattr(snap, "frame", None)
    if frame is None:
        return None
    img = getattr(frame, "image", frame)
    img = np.asarray(img)
    if img.ndim not in (2, 3) or img.size == 0:
        return None
    return img.astype(np.uint8, copy=False)


def annotate(snap: Any, cfg: RadsConfig) -> NDArray[np.uint8]:
    """Draw the loop's view on the newest frame of ``snap``.

    Parameters
    ----------
    snap : server.loop.Snapshot
        Snapshot with ``frame`` (image or :class:`rads_core.hardware.Frame`), ``detection``
        (``found, x_px, y_px, radius_px``), ``reference``, ``estimate``, ``desired`` and
        ``regions`` (SI, sheath base frame).
    cfg : RadsConfig
        Configuration (image geometry for metres -> pixels).

    Returns
    -------
    ndarray, shape (H, W, 3), uint8
        BGR image: forbidden regions red and translucent, the workspace box white, the
        detected circle green, the reference cyan, the estimated tip yellow.
    """
    img = _image_of(snap)
    if img is None:
        img = placeholder_frame(cfg)
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    h, w = bgr.shape[:2]
    aa = cv2.LINE_AA

    regions = getattr(snap, "regions", None) or {}
    if regions:
        overlay = bgr.copy()
        polys = []
        for verts in regions.values():
            v = np.asarray(getattr(verts, "vertices", verts), dtype=float)
            polys.append(np.round(_px(cfg, v)).astype(np.int32))
        cv2.fillPoly(overlay, polys, _RED, lineType=aa)
        cv2.addWeighted(overlay, 0.35, bgr, 0.65, 0.0, dst=bgr)
        cv2.polylines(bgr, polys, True, _RED, 2, aa)

    limits = getattr(snap, "limits", None)
    pmax = getattr(limits, "position_max", None) if limits is not None else None
    if pmax is None:
        pmax = cfg.limits.position_max
    box = _px(cfg, np.array([[-pmax, -pmax], [pmax, pmax]]))
    p0 = tuple(int(round(c)) for c in box.min(axis=0))
    p1 = tuple(int(round(c)) for c in box.max(axis=0))
    cv2.rectangle(bgr, p0, p1, _WHITE, 1, aa)

    det = getattr(snap, "detection", None)
    if det is not None and getattr(det, "found", False):
        c = (int(round(det.x_px)), int(round(det.y_px)))
        r = max(int(round(getattr(det, "radius_px", 10) or 10)), 2)
        cv2.circle(bgr, c, r, _GREEN, 2, aa)
        cv2.circle(bgr, c, 2, _GREEN, -1, aa)

    ref = getattr(snap, "reference", None)
    if ref is not None:
        rx, ry = _px(cfg, np.asarray(ref, dtype=float)[:2])
        cv2.drawMarker(bgr, (int(round(rx)), int(round(ry))), _CYAN, cv2.MARKER_CROSS, 22, 2, aa)
    est = getattr(snap, "estimate", None)
    if est is not None:
        ex, ey = _px(cfg, np.asarray(est, dtype=float)[:2])
        cv2.drawMarker(bgr, (int(round(ex)), int(round(ey))), _YELLOW, cv2.MARKER_DIAMOND, 14, 2, aa)
    valve = getattr(snap, "valve_target", None)
    if valve is not None:
        vx, vy = _px(cfg, np.asarray(valve, dtype=float)[:2])
        cv2.drawMarker(bgr, (int(round(vx)), int(round(vy))), _MAGENTA, cv2.MARKER_TILTED_CROSS, 14, 2, aa)

    mode = getattr(snap, "mode", "")
    mode = str(getattr(mode, "value", mode))
    label = f"{mode.upper()}  t={float(getattr(snap, 't', 0.0)):.2f}s"
    cv2.putText(bgr, label, (10, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.55, _WHITE, 1, aa)
    scale_px = 5e-3 / cfg.ultrasound.pixel_spacing  # 5 mm scale bar
    x1 = w - 20
    x0 = int(round(x1 - scale_px))
    cv2.line(bgr, (x0, h - 18), (x1, h - 18), _WHITE, 2, aa)
    cv2.putText(bgr, "5 mm", (x0, h - 26), cv2.FONT_HERSHEY_SIMPLEX, 0.45, _WHITE, 1, aa)
    return np.asarray(bgr, dtype=np.uint8)


def encode_jpeg(bgr: NDArray[np.uint8], quality: int = 80) -> bytes:
    """JPEG bytes of a BGR (or grayscale) image."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV fails only on invalid input
        raise ValueError(f"image: OpenCV could not encode an array of shape {bgr.shape}")
    return buf.tobytes()


class FrameAnnotator:
    """Cache of the annotated JPEG of the newest snapshot (thread-safe).

    Parameters
    ----------
    cfg : RadsConfig
        Configuration.
    quality : int
        JPEG quality 1..100.
    """

    def __init__(self, cfg: RadsConfig, quality: int = 80, min_interval: float = 0.08) -> None:
        self._cfg = cfg
        self._quality = int(quality)
        self._min_interval = float(min_interval)
        self._lock = threading.Lock()
        self._key: tuple[int, int] | None = None
        self._jpeg = b""
        self._t = -1e9
        self.encodes = 0

    def jpeg(self, snap: Any) -> bytes:
        """JPEG of ``annotate(snap)``.

        Re-encoded only when the snapshot changed and the cached one is older than
        ``min_interval`` seconds, so many polling clients cost at most ~12 encodes/s.
        """
        key = (int(getattr(snap, "cycle", 0)), id(snap))
        with self._lock:
            now = time.monotonic()
            if key != self._key and (now - self._t >= self._min_interval or not self._jpeg):
                self._jpeg = encode_jpeg(annotate(snap, self._cfg), self._quality)
                self._key = key
                self._t = now
                self.encodes += 1
            return self._jpeg
