"""Ultrasound image geometry and synthetic B-mode frames of the sheath tip (paper Fig. 4a).

Image coordinates
-----------------
A frame is a ``(H, W)`` uint8 array, row 0 nearest the transducer (top of the image). Pixel
coordinates are ``(x, y) = (column, row)`` from the top-left, with pixel *centres* at integer
coordinates (the top-left pixel covers ``[-0.5, 0.5]`` in both axes).

Sheath base frame (Psi_0) in the image plane
--------------------------------------------
The image plane is perpendicular to the shaft. The base frame is right-handed:

* origin: the position of the straight sheath, at pixel ``(origin_x_px, origin_y_px)``;
* ``x`` along **+columns** (to the right in the image);
* ``y`` along **-rows** (up, toward the transducer);
* ``z = x cross y`` points out of the image toward the viewer and is the shaft direction
  toward the tip (the viewer looks back along the shaft).

So, with ``s = pixel_spacing`` [m/px]::

    x_m = (col - origin_x_px) * s          col = origin_x_px + x_m / s
    y_m = (origin_y_px - row) * s          row = origin_y_px - y_m / s

Depth
-----
The default frame is 640 x 480 px at 0.12 mm/px, i.e. 76.8 mm wide and 57.6 mm tall, while the
scanner's imaging depth is 40 mm (``ultrasound.depth``). The frame is the grabbed picture of the
scanner's display: rows deeper than ``depth / pixel_spacing`` (333 rows by default) carry no
echo and are rendered black. The straight-sheath origin (row 240, 28.8 mm deep) and the tip box
of +-10 mm (rows 157..323) lie inside the imaged depth.

Synthetic frames
----------------
:class:`UltrasoundRenderer` composes a frame in the log-compressed (display) domain, where
multiplicative speckle is additive: background echo level (dark water, near-field
reverberation band, faint tissue structure, depth attenuation) + bright sheath arc on the
transducer-facing half of the tip cross-section + acoustic shadow behind it + reverberation
(comet tail) dashes inside the shadow + random clutter blobs and short lines + Rayleigh
speckle + per-frame gain and contrast. The tip echo is smeared along the motion direction in
proportion to the tip speed (over ``smear_time``) and fades with speed (one-way factor
``1 / (1 + (v / fade_speed)^4)``) and with the out-of-plane distance (one-way Gaussian beam
profile whose FWHM is ``slice_thickness``); the echo amplitude is the square of the product
(pulse-echo). With the defaults the tip is found reliably up to about 25 mm/s and 0.7 mm out
of plane, and lost above about 30 mm/s or 0.8 mm. The renderer
precomputes its speckle bank once; every random draw per frame comes from the generator passed
in, so a seeded generator reproduces a frame exactly. It does no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .config import UltrasoundConfig

__all__ = [
    "FrameTruth",
    "UltrasoundRenderer",
    "px_from_m",
    "m_from_px",
    "render_frame",
]

# Display mapping: gray = GRAY_PER_DB * level_db (after gain), 0 dB = black.
_GRAY_PER_DB = 255.0 / 60.0  # 60 dB dynamic range
_WATER_DB = 8.0  # mean echo level of water (dark, speckled)
_SHEATH_DB = 52.0  # peak echo of the sheath's transducer-facing wall
_SHADOW_DB = 14.0  # attenuation behind the sheath
_BAND_PX_FRACTION = 0.24  # bright wall thickness as a fraction of the radius


def _as_xy(value: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 2:
        raise ValueError(f"{name}: expected shape (..., 2), got {arr.shape}")
    return arr


def px_from_m(us_cfg: UltrasoundConfig, xy_m: ArrayLike) -> NDArray[np.float64]:
    """Map base-frame positions [m] to pixel coordinates ``(col, row)``.

    Parameters
    ----------
    us_cfg : UltrasoundConfig
        Pixel spacing [m/px] and straight-sheath pixel ``(origin_x_px, origin_y_px)``.
    xy_m : array_like, shape (..., 2)
        Positions ``(x, y)`` in the sheath base frame (x right, y toward the transducer) [m].

    Returns
    -------
    ndarray, shape (..., 2)
        ``(col, row)`` [px], pixel centres at integers.
    """
    xy = _as_xy(xy_m, "xy_m")
    s = us_cfg.pixel_spacing
    out = np.empty_like(xy)
    out[..., 0] = us_cfg.origin_x_px + xy[..., 0] / s
    out[..., 1] = us_cfg.origin_y_px - xy[..., 1] / s
    return out


def m_from_px(us_cfg: UltrasoundConfig, px: ArrayLike) -> NDArray[np.float64]:
    """Map pixel coordinates ``(col, row)`` to base-frame positions ``(x, y)`` [m].

    Inverse of :func:`px_from_m`: ``x = (col - origin_x_px) s``, ``y = (origin_y_px - row) s``.

    Parameters
    ----------
    us_cfg : UltrasoundConfig
        Image geometry.
    px : array_like, shape (..., 2)
        ``(col, row)`` [px].

    Returns
    -------
    ndarray, shape (..., 2)
        ``(x, y)`` [m].
    """
    p = _as_xy(px, "px")
    s = us_cfg.pixel_spacing
    out = np.empty_like(p)
    out[..., 0] = (p[..., 0] - us_cfg.origin_x_px) * s
    out[..., 1] = (us_cfg.origin_y_px - p[..., 1]) * s
    return out


@dataclass(frozen=True)
class FrameTruth:
    """Ground truth of one synthetic frame.

    Attributes
    ----------
    tip_xy_m : ndarray, shape (2,)
        True tip centre in the base frame [m] (at mid-exposure).
    tip_px : ndarray, shape (2,)
        True tip centre ``(col, row)`` [px].
    radius_px : float
        Sheath outer radius [px].
    sheath_visible : bool
        Whether the sheath was drawn at all.
    visibility : float
        One-way contrast factor in [0, 1] after speed and out-of-plane fading (0 when not
        drawn); the echo amplitude is ``visibility**2`` (pulse-echo).
    out_of_plane_m : float
        Distance of the tip cross-section from the image plane [m].
    speed_m_s : float
        Tip speed in the image plane [m/s].
    gain : float
        Display gain factor applied to the frame.
    n_clutter : int
        Number of clutter blobs and lines drawn.
    """

    tip_xy_m: NDArray[np.float64]
    tip_px: NDArray[np.float64]
    radius_px: float
    sheath_visible: bool
    visibility: float
    out_of_plane_m: float
    speed_m_s: float
    gain: float
    n_clutter: int


def _speckle_field(rng: np.random.Generator, shape: tuple[int, int]) -> NDArray[np.float32]:
    """Log-compressed, spatially correlated Rayleigh speckle [dB], zero mean, float32.

    The envelope of a low-pass filtered complex Gaussian field is Rayleigh distributed
    (fully developed speckle); its grain is elongated laterally like a B-mode PSF.
    """
    re = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigmaX=1.4, sigmaY=0.7)
    im = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigmaX=1.4, sigmaY=0.7)
    env = np.asarray(cv2.magnitude(re, im), dtype=np.float32)
    env /= float(env.mean())
    db = 20.0 * np.log10(np.maximum(env, 1e-3))
    db -= float(db.mean())
    return db.astype(np.float32)


class UltrasoundRenderer:
    """Synthetic B-mode renderer with precomputed speckle and background (pure, no I/O).

    Parameters
    ----------
    us_cfg : UltrasoundConfig
        Image size, pixel spacing, origin, depth, slice thickness and the synthetic-frame
        parameters (``smear_time``, ``fade_speed``, ``clutter_blobs``, ``clutter_lines``,
        ``gain_variation``).
    sheath_radius : float
        Sheath outer radius [m].
    seed : int
        Seed of the precomputed textures (speckle bank, tissue background).
    bank_size : int
        Number of precomputed speckle fields; each frame uses a random window of one.

    Notes
    -----
    Building the renderer costs tens of milliseconds; :meth:`render` costs about a
    millisecond for 640 x 480. Create it once and render every frame with it.
    """

    def __init__(
        self, us_cfg: UltrasoundConfig, sheath_radius: float, *, seed: int = 0, bank_size: int = 6
    ) -> None:
        if not (math.isfinite(sheath_radius) and sheath_radius > 0):
            raise ValueError(f"sheath_radius: expected a positive length [m], got {sheath_radius!r}")
        if bank_size < 1:
            raise ValueError(f"bank_size: expected >= 1, got {bank_size}")
        self.cfg = us_cfg
        self.sheath_radius = float(sheath_radius)
        self.radius_px = self.sheath_radius / us_cfg.pixel_spacing
        h, w = us_cfg.height_px, us_cfg.width_px
        self.shape = (h, w)
        rng = np.random.default_rng(seed)
        self._pad = 48
        self._bank = [
            _speckle_field(rng, (h + self._pad, w + self._pad)) for _ in range(bank_size)
        ]
        rows = np.arange(h, dtype=np.float32)[:, None]
        depth_rows = us_cfg.depth / us_cfg.pixel_spacing
        self._depth_rows = depth_rows
        # depth attenuation not fully compensated by TGC: -6 dB over the imaged depth
        self._atten_db = (-6.0 * rows[:, 0] / max(depth_rows, 1.0)).astype(np.float32)
        bg = np.full((h, w), _WATER_DB, np.float32) + self._atten_db[:, None]
        # near-field: bright transducer/skin band with horizontal reverberation lines
        near = np.exp(-rows / 9.0) * 30.0 + 5.0 * (0.5 + 0.5 * np.cos(rows * 2 * np.pi / 9.0)) * np.exp(
            -rows / 30.0
        )
        bg += near.astype(np.float32)
        # faint large-scale tissue/debris structure (seeded)
        coarse = rng.standard_normal((h // 16 + 2, w // 16 + 2)).astype(np.float32)
        bg += 3.0 * np.asarray(cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC), np.float32)
        # nothing beyond the imaging depth
        bg[int(math.ceil(depth_rows)) :, :] = -40.0
        self._bg = bg
        rp = self.radius_px
        self._band_px = max(2.0, _BAND_PX_FRACTION * rp)
        # shadow column profile (smooth edges), relative to the tip column
        half = int(math.ceil(rp * 1.3)) + 2
        dx = np.arange(-half, half + 1, dtype=np.float32)
        self._shadow_dx = half
        self._shadow_profile = (
            _SHADOW_DB / (1.0 + np.exp((np.abs(dx) - 0.92 * rp) / 1.2))
        ).astype(np.float32)

    # ------------------------------------------------------------------------------
    def _sheath_patch(
        self,
        cx: float,
        cy: float,
        amp_db: float,
        velocity_px: NDArray[np.float64],
        rng: np.random.Generator,
    ) -> tuple[int, int, NDArray[np.float32], NDArray[np.float32]]:
        """Sheath echo (dB above black, -inf-like elsewhere) and its shadow mask in a patch.

        Returns ``(row0, col0, echo_db, inside)`` where ``inside`` is 1 inside the lumen
        below the bright wall (for the shadow).
        """
        rp = self.radius_px
        smear = float(np.hypot(*velocity_px))
        m = int(math.ceil(rp + self._band_px + smear / 2 + 4))
        c0 = int(math.floor(cx)) - m
        r0 = int(math.floor(cy)) - m
        n = 2 * m + 1
        yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
        dxp = xx + c0 - cx
        dyp = yy + r0 - cy
        r = np.sqrt(dxp * dxp + dyp * dyp)
        # wall band between rp - band and rp with 1-px soft edges (sub-pixel exact)
        band = self._band_px
        # logistic edges; arguments clipped so exp cannot overflow float32 far from the wall
        outer = 1.0 / (1.0 + np.exp(np.clip((r - rp) / 0.45, -60.0, 60.0)))
        inner = 1.0 / (1.0 + np.exp(np.clip(((rp - band) - r) / 0.45, -60.0, 60.0)))
        wall = outer * inner
        # specular: strongest where the surface faces the transducer (dy < 0, up)
        cos_t = np.clip(-dyp / np.maximum(r, 1e-3), -1.0, 1.0)
        spread = rng.uniform(0.55, 0.8)
        facing = np.clip((cos_t + spread * 0.35) / (1.0 + spread * 0.35), 0.0, 1.0) ** 0.7
        level = wall * facing
        # reverberation / comet tail: short decaying dashes below the top of the wall
        spacing = rng.uniform(0.28, 0.4) * rp
        for k in range(1, 4):
            yk = -rp + band + k * spacing
            dash = np.exp(-0.5 * ((dyp - yk) / 0.9) ** 2) * np.exp(
                -0.5 * (dxp / (rp * (0.42 - 0.08 * k))) ** 2
            )
            level = np.maximum(level, dash * (0.55 * 0.6 ** (k - 1)))
        if smear > 0.5:
            k_len = int(math.ceil(smear)) | 1
            kern = np.zeros((k_len, k_len), np.float32)
            hc = k_len // 2
            ux, uy = velocity_px / smear
            # symmetric about the kernel centre: the smear does not move the echo's centroid
            ddx, ddy = int(round(ux * smear / 2)), int(round(uy * smear / 2))
            p1 = (hc - ddx, hc - ddy)
            p2 = (hc + ddx, hc + ddy)
            cv2.line(kern, p1, p2, 1.0, 1)
            kern /= max(float(kern.sum()), 1e-6)
            level = cv2.filter2D(level.astype(np.float32), -1, kern)
        echo = np.where(level > 1e-3, amp_db + 20.0 * np.log10(np.maximum(level, 1e-3)), -60.0)
        inside = ((r < rp - band * 0.6) & (dyp > -rp + band)).astype(np.float32)
        return r0, c0, echo.astype(np.float32), inside

    def _draw_clutter(self, frame: NDArray[np.float32], rng: np.random.Generator) -> int:
        h, w = self.shape
        rp = self.radius_px
        n_blobs = int(rng.poisson(self.cfg.clutter_blobs))
        n_lines = int(rng.poisson(self.cfg.clutter_lines))
        maxrow = int(min(h - 1, self._depth_rows))
        for _ in range(n_blobs):
            c = (int(rng.integers(0, w)), int(rng.integers(12, max(13, maxrow))))
            big = rng.random() < 0.2
            ax = rng.uniform(0.35, 1.6) * rp if big else rng.uniform(1.5, 0.3 * rp + 2)
            ay = ax * rng.uniform(0.3, 0.9)
            level = float(rng.uniform(22.0, 46.0))
            if big:  # irregular tissue chunk: partial, open arc of a much larger or smaller circle
                cv2.ellipse(
                    frame, c, (int(ax * rng.uniform(1.8, 3.0)), int(ay)), float(rng.uniform(0, 180)),
                    0.0, float(rng.uniform(40, 110)), level, int(rng.integers(2, 5)),
                )
            else:
                cv2.ellipse(frame, c, (int(ax), int(ay)), float(rng.uniform(0, 180)), 0.0, 360.0, level, -1)
        for _ in range(n_lines):
            x0, y0 = float(rng.uniform(0, w)), float(rng.uniform(12, maxrow))
            ang = rng.uniform(-0.6, 0.6) + (0.0 if rng.random() < 0.7 else np.pi / 2)
            length = rng.uniform(0.5, 2.5) * rp
            x1, y1 = x0 + length * math.cos(ang), y0 + length * math.sin(ang)
            cv2.line(
                frame, (int(x0), int(y0)), (int(x1), int(y1)), float(rng.uniform(22.0, 44.0)),
                int(rng.integers(1, 4)),
            )
        return n_blobs + n_lines

    def render(
        self,
        tip_xy_m: ArrayLike,
        *,
        rng: np.random.Generator,
        out_of_plane_m: float = 0.0,
        speed_m_s: float | ArrayLike = 0.0,
        clutter: bool = True,
        sheath_visible: bool = True,
    ) -> tuple[NDArray[np.uint8], FrameTruth]:
        """Render one synthetic B-mode frame of the sheath tip.

        Parameters
        ----------
        tip_xy_m : array_like, shape (2,)
            Tip centre in the base frame [m] (see the module docstring for the axes).
        rng : numpy.random.Generator
            Source of every per-frame random draw (speckle window, gain, clutter, ...).
        out_of_plane_m : float
            Distance of the tip cross-section from the image plane [m]; the echo fades with
            a Gaussian beam profile of FWHM ``slice_thickness``.
        speed_m_s : float or array_like, shape (2,)
            Tip velocity in the base frame [m/s] (a vector gives the smear direction; a
            scalar speed is smeared in a random direction). The echo is smeared over
            ``speed * smear_time`` and its contrast halves at ``fade_speed``.
        clutter : bool
            Draw random clutter blobs and line segments.
        sheath_visible : bool
            Draw the sheath (False: a frame without it, for false-detection tests).

        Returns
        -------
        image : ndarray, shape (H, W), uint8
        truth : FrameTruth
        """
        cfg = self.cfg
        tip = _as_xy(tip_xy_m, "tip_xy_m").reshape(2)
        if not np.all(np.isfinite(tip)):
            raise ValueError(f"tip_xy_m: expected finite values, got {tip}")
        vel = np.asarray(speed_m_s, dtype=np.float64)
        if vel.ndim == 0:
            speed = abs(float(vel))
            ang = rng.uniform(0, 2 * np.pi)
            vel_xy = speed * np.array([math.cos(ang), math.sin(ang)])
        elif vel.shape == (2,):
            vel_xy = vel
            speed = float(np.hypot(*vel))
        else:
            raise ValueError(f"speed_m_s: expected a scalar or shape (2,), got {vel.shape}")
        if not math.isfinite(speed) or not math.isfinite(out_of_plane_m):
            raise ValueError("speed_m_s and out_of_plane_m must be finite")
        h, w = self.shape
        tip_px = px_from_m(cfg, tip)
        cx, cy = float(tip_px[0]), float(tip_px[1])

        frame = self._bg.copy()
        n_clutter = self._draw_clutter(frame, rng) if clutter else 0
        visibility = 0.0
        if sheath_visible:
            sigma_z = cfg.slice_thickness / (2.0 * math.sqrt(2.0 * math.log(2.0)))
            fade_z = math.exp(-0.5 * (out_of_plane_m / sigma_z) ** 2)
            fade_v = 1.0 / (1.0 + (speed / cfg.fade_speed) ** 4)
            visibility = fade_z * fade_v
            if visibility > 1e-3:
                smear_px = np.array([vel_xy[0], -vel_xy[1]]) * cfg.smear_time / cfg.pixel_spacing
                # pulse-echo: the echo amplitude is visibility**2 (beam profile on transmit
                # and receive), i.e. 40 log10(visibility) dB
                amp_db = (
                    _SHEATH_DB + float(self._atten_db[int(np.clip(cy, 0, h - 1))])
                    + 40.0 * math.log10(visibility)
                )
                r0, c0, echo, inside = self._sheath_patch(cx, cy, amp_db, smear_px, rng)
                n = echo.shape[0]
                # clip the patch to the frame
                rr0, cc0 = max(r0, 0), max(c0, 0)
                rr1, cc1 = min(r0 + n, h), min(c0 + n, w)
                if rr1 > rr0 and cc1 > cc0:
                    sl = (slice(rr0, rr1), slice(cc0, cc1))
                    psl = (slice(rr0 - r0, rr1 - r0), slice(cc0 - c0, cc1 - c0))
                    shade = _SHADOW_DB * visibility
                    frame[sl] -= inside[psl] * shade
                    # shadow below the patch, full depth
                    ic = int(round(cx))
                    s0, s1 = max(ic - self._shadow_dx, 0), min(ic + self._shadow_dx + 1, w)
                    row_start = max(int(round(cy)), 0)
                    if s1 > s0 and row_start < h:
                        prof = self._shadow_profile[s0 - (ic - self._shadow_dx) : s1 - (ic - self._shadow_dx)]
                        frame[row_start:, s0:s1] -= prof[None, :] * visibility
                    np.maximum(frame[sl], echo[psl], out=frame[sl])
        # speckle (multiplicative -> additive in dB), random window of a bank field
        bank = self._bank[int(rng.integers(len(self._bank)))]
        oy, ox = int(rng.integers(self._pad)), int(rng.integers(self._pad))
        frame += bank[oy : oy + h, ox : ox + w]
        gv = cfg.gain_variation
        gain = float(np.clip(1.0 + gv * rng.standard_normal(), 0.5, 1.6))
        offset_db = float(rng.normal(0.0, 2.0 * gv / 0.15)) if gv > 0 else 0.0
        cv2.max(frame, -offset_db, dst=frame)
        img = cv2.convertScaleAbs(frame, alpha=_GRAY_PER_DB * gain, beta=_GRAY_PER_DB * gain * offset_db)
        truth = FrameTruth(
            tip_xy_m=tip.copy(),
            tip_px=np.array([cx, cy]),
            radius_px=self.radius_px,
            sheath_visible=bool(sheath_visible),
            visibility=float(visibility),
            out_of_plane_m=float(out_of_plane_m),
            speed_m_s=speed,
            gain=gain,
            n_clutter=n_clutter,
        )
        return np.asarray(img, dtype=np.uint8), truth


def render_frame(
    us_cfg: UltrasoundConfig,
    sheath_radius: float,
    tip_xy_m: ArrayLike,
    *,
    rng: np.random.Generator,
    out_of_plane_m: float = 0.0,
    speed_m_s: float | ArrayLike = 0.0,
    clutter: bool = True,
    sheath_visible: bool = True,
    renderer: UltrasoundRenderer | None = None,
) -> tuple[NDArray[np.uint8], FrameTruth]:
    """Render one synthetic B-mode frame (see :meth:`UltrasoundRenderer.render`).

    Parameters
    ----------
    us_cfg : UltrasoundConfig
        Image geometry and synthetic-frame parameters.
    sheath_radius : float
        Sheath outer radius [m].
    tip_xy_m : array_like, shape (2,)
        Tip centre in the base frame [m].
    rng : numpy.random.Generator
        Per-frame randomness.
    out_of_plane_m, speed_m_s, clutter, sheath_visible
        As in :meth:`UltrasoundRenderer.render`.
    renderer : UltrasoundRenderer, optional
        A prebuilt renderer for ``(us_cfg, sheath_radius)``; without it a one-field renderer
        is built from ``rng`` for this call (slow: build one and pass it when rendering a
        stream of frames).

    Returns
    -------
    image : ndarray, shape (H, W), uint8
    truth : FrameTruth
    """
    if renderer is None:
        renderer = UltrasoundRenderer(
            us_cfg, sheath_radius, seed=int(rng.integers(2**31 - 1)), bank_size=1
        )
    elif renderer.cfg != us_cfg or renderer.sheath_radius != float(sheath_radius):
        raise ValueError("renderer: built for a different ultrasound config or sheath radius")
    return renderer.render(
        tip_xy_m,
        rng=rng,
        out_of_plane_m=out_of_plane_m,
        speed_m_s=speed_m_s,
        clutter=clutter,
        sheath_visible=sheath_visible,
    )
