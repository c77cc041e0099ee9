"""Sheath-tip segmentation in 2D ultrasound: Gaussian blur, Canny, RANSAC circle (paper §2.2).

Pipeline (paper Fig. 4 b-d, Algorithm 2):

1. 2D Gaussian blur (``blur_sigma_px``) against speckle.
2. Canny edge detection with hysteresis thresholds (``canny_low``, ``canny_high``).
3. RANSAC circle, Algorithm 2, vectorised over all ``n = iterations`` hypotheses at once:

   (I) hypothesis: three edge points -> algebraic circle through them (circumcentre);
   (II) preliminary test ``suffice(m_c)``: finite, radius within
   ``sheath_radius * (1 +- radius_tolerance)``, centre inside the image (or the search window);
   cost ``C(m_c, x_c) = 1`` when ``| ||x_c - c|| - r | <= inlier_tolerance_px``, consensus
   ``J_c = sum C`` counted chunk by chunk (an inlier's intensity gradient must also be within
   ``max_normal_angle`` of the circle normal, with one gradient sign per circle); the model is
   acceptable only if its inliers cover at least ``min_coverage`` of the angular bins
   (``coverage_bins`` over the half circle facing the transducer, up, row 0) in *each* of the
   two quarters of that half, and ``J_c >= max(min_inliers, min_arc_fraction * pi * r)``;
   (III) evaluation: the acceptable model with the largest consensus is kept. With
   ``early_stop = p > 0`` the hypotheses are evaluated chunk by chunk and the loop ends once
   ``log(1 - p) / log(1 - w^3)`` hypotheses were evaluated, ``w`` being the best consensus's
   inlier fraction (adaptive RANSAC; for local sampling ``w^3`` becomes ``w w_b^2`` with
   ``w_b`` the fraction in the sampling block); ``early_stop = 0`` evaluates all ``n``.

4. Refinement: geometric least squares (Gauss-Newton on ``||x - c|| - r``) on the inliers,
   re-collecting the inliers of the refined circle, ``refine_iterations`` rounds (sub-pixel).

Triples are drawn either uniformly over all edge points (the paper) or, by default, "locally":
the first point uniformly, the second and third uniformly among the edge points of the 2 x 2
block of grid cells (cell side ``2 r_max``) nearest the first point. Both are seeded.

With a predicted tip position the search runs in a window around it (blur and Canny only on
that region of interest) and falls back to the full frame when nothing is found there.

Coordinates are pixel ``(x, y) = (column, row)``, pixel centres at integers; the metric
position uses :func:`rads_core.ultrasound.m_from_px` (base frame: x right, y toward the
transducer, origin at the straight-sheath pixel).

An ordinary bad frame (blank, saturated, too small, a float/16-bit/colour image) never
raises: it is converted, or it gives ``Detection(found=False, reason=...)``. Only an array
that cannot be an image (wrong number of dimensions or channels) raises ``ValueError``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .config import SegmentationConfig, UltrasoundConfig
from .ultrasound import m_from_px

__all__ = [
    "Detection",
    "REASONS",
    "as_gray_u8",
    "circle_from_triples",
    "fit_circle",
    "segment_tip",
]

#: Every reason a :class:`Detection` can give for "not found".
REASONS = (
    "blank frame",
    "saturated frame",
    "frame too small",
    "no edges",
    "radius out of band",
    "no consensus",
)

_CHUNK_ELEMENTS = 1 << 15  # (hypothesis, edge point) pairs evaluated per chunk


@dataclass(frozen=True)
class Detection:
    """Result of :func:`segment_tip`.

    Attributes
    ----------
    found : bool
        Whether the tip was found.
    x_px, y_px : float or None
        Tip centre, column and row [px] (None when not found).
    radius_px : float or None
        Fitted radius [px].
    x_m, y_m : float or None
        Tip centre in the sheath base frame [m].
    inliers : int
        Consensus size of the refined circle (0 when not found).
    confidence : float
        Heuristic in [0, 1]: coverage of the transducer-facing half circle times the inlier
        count relative to the half circumference (0 when not found).
    timings : dict of str to float
        Seconds per stage: ``blur``, ``edges``, ``ransac``, ``refine``, ``total``.
    reason : str
        Empty when found, else one of :data:`REASONS`.
    window : bool
        Whether the result came from the search window (False: full frame).
    edge_points : int
        Number of Canny edge points in the searched region.
    ransac_px : tuple of 3 float or None
        The best RANSAC circle ``(x, y, r)`` [px] before the least-squares refinement.
    hypotheses : int
        RANSAC hypotheses evaluated (all attempts; fewer than ``iterations`` per attempt
        with ``early_stop``).
    """

    found: bool
    x_px: float | None = None
    y_px: float | None = None
    radius_px: float | None = None
    x_m: float | None = None
    y_m: float | None = None
    inliers: int = 0
    confidence: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    reason: str = ""
    window: bool = False
    edge_points: int = 0
    ransac_px: tuple[float, float, float] | None = None
    hypotheses: int = 0


def as_gray_u8(image: ArrayLike) -> NDArray[np.uint8]:
    """Convert an image to 2D uint8 grayscale (the only form the pipeline uses).

    Accepts ``(H, W)``, ``(H, W, 1)``, BGR ``(H, W, 3)`` or BGRA ``(H, W, 4)`` arrays of any
    numeric dtype: uint8 as is; bool to 0/255; floats in [0, 1] scaled by 255, other floats
    clipped to [0, 255] (NaN -> 0); wider integers scaled by 255/max when they exceed 255.

    Raises
    ------
    ValueError
        For an array that is not an image: wrong number of dimensions or channels, or a
        non-numeric dtype. The message names the shape/dtype received.
    """
    arr = np.asarray(image)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] not in (3, 4)):
        raise ValueError(
            f"image: expected shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {arr.shape}"
        )
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8) * 255
    elif arr.dtype != np.uint8:
        if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
            raise ValueError(f"image: expected a numeric dtype, got {arr.dtype}")
        f = np.nan_to_num(arr.astype(np.float32), nan=0.0, posinf=255.0, neginf=0.0)
        if f.size:
            hi = float(f.max())
            if np.issubdtype(arr.dtype, np.floating) and hi <= 1.0:
                f = f * 255.0
            elif np.issubdtype(arr.dtype, np.integer) and hi > 255.0:
                f = f * (255.0 / hi)
        arr = np.rint(np.clip(f, 0.0, 255.0)).astype(np.uint8)
    if arr.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if arr.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        arr = cv2.cvtColor(np.ascontiguousarray(arr), code)
    return np.ascontiguousarray(arr)


def circle_from_triples(
    p1: NDArray[np.float64], p2: NDArray[np.float64], p3: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Circles through point triples (the algebraic model ``f: H_3 -> m_c`` of Algorithm 2).

    Parameters
    ----------
    p1, p2, p3 : ndarray, shape (n, 2)
        Points ``(x, y)`` [px].

    Returns
    -------
    cx, cy, r : ndarray, shape (n,)
        Centre and radius [px]; NaN for (near-)collinear or repeated points.
    """
    x1, y1 = p1[:, 0], p1[:, 1]
    a = p2[:, 0] - x1
    b = p2[:, 1] - y1
    c = p3[:, 0] - x1
    d = p3[:, 1] - y1
    e = a * (a + 2 * x1) + b * (b + 2 * y1)  # |p2|^2 - |p1|^2
    f = c * (c + 2 * x1) + d * (d + 2 * y1)  # |p3|^2 - |p1|^2
    g = 2.0 * (a * d - b * c)
    ok = np.abs(g) > 1e-9
    gs = np.where(ok, g, 1.0)
    cx = np.where(ok, (d * e - b * f) / gs, np.nan)
    cy = np.where(ok, (a * f - c * e) / gs, np.nan)
    r = np.hypot(x1 - cx, y1 - cy)
    return cx, cy, r


def fit_circle(
    pts: NDArray[np.float64], init: tuple[float, float, float] | None = None, iterations: int = 8
) -> tuple[float, float, float]:
    """Least-squares circle: algebraic (Kasa) start, then Gauss-Newton on geometric distance.

    Minimises ``sum_i (||x_i - c|| - r)^2`` over ``(c, r)``.

    Parameters
    ----------
    pts : ndarray, shape (m, 2)
        Points [px], ``m >= 3``.
    init : tuple, optional
        Starting ``(cx, cy, r)``; the algebraic fit when None.
    iterations : int
        Gauss-Newton steps.

    Returns
    -------
    cx, cy, r : float
        NaN when the points are degenerate.
    """
    x, y = pts[:, 0], pts[:, 1]
    mx, my = float(x.mean()), float(y.mean())
    u, v = x - mx, y - my
    if init is None:
        a_mat = np.column_stack([u, v, np.ones_like(u)])
        rhs = u * u + v * v
        sol, *_ = np.linalg.lstsq(a_mat, rhs, rcond=None)
        cu, cv = sol[0] / 2, sol[1] / 2
        rr = math.sqrt(max(sol[2] + cu * cu + cv * cv, 0.0))
    else:
        cu, cv, rr = init[0] - mx, init[1] - my, init[2]
    m = float(u.shape[0])
    for _ in range(iterations):
        du, dv = u - cu, v - cv
        dist = np.maximum(np.sqrt(du * du + dv * dv), 1e-9)
        ca, cb = du / dist, dv / dist  # Jacobian of the residual: -[ca, cb, 1]
        res = dist - rr
        sab = float(ca @ cb)
        sa, sb = float(ca.sum()), float(cb.sum())
        jtj = [[float(ca @ ca), sab, sa], [sab, float(cb @ cb), sb], [sa, sb, m]]
        step = _solve3(jtj, [float(ca @ res), float(cb @ res), float(res.sum())])
        if step is None:
            break
        cu, cv, rr = cu + step[0], cv + step[1], rr + step[2]
        if max(abs(step[0]), abs(step[1]), abs(step[2])) < 1e-4:
            break
    if not (math.isfinite(cu) and math.isfinite(cv) and math.isfinite(rr)):
        return math.nan, math.nan, math.nan
    return float(cu + mx), float(cv + my), float(abs(rr))


def _clamp(a: NDArray[Any], lo: int, hi: int) -> NDArray[Any]:
    """``np.clip`` without its Python-level overhead (small arrays, hot path)."""
    return np.minimum(np.maximum(a, lo), hi)


def _solve3(a: list[list[float]], b: list[float]) -> tuple[float, float, float] | None:
    """Solve a 3 x 3 linear system by Cramer's rule (None when singular)."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a
    c0 = a11 * a22 - a12 * a21
    c1 = a12 * a20 - a10 * a22
    c2 = a10 * a21 - a11 * a20
    det = a00 * c0 + a01 * c1 + a02 * c2
    if not abs(det) > 1e-12:
        return None
    b0, b1, b2 = b
    x0 = (b0 * c0 + a01 * (a12 * b2 - b1 * a22) + a02 * (b1 * a21 - a11 * b2)) / det
    x1 = (a00 * (b1 * a22 - a12 * b2) + b0 * c1 + a02 * (a10 * b2 - b1 * a20)) / det
    x2 = (a00 * (a11 * b2 - b1 * a21) + a01 * (b1 * a20 - a10 * b2) + b0 * c2) / det
    return x0, x1, x2


class _Grid:
    """Edge points bucketed in square cells of side ``cell`` (sorted by cell, row-major).

    Any disc of diameter <= ``cell`` lies inside the 2 x 2 block of cells picked by the
    quadrant of the cell that holds its centre; :meth:`segments` returns that block as two
    contiguous index ranges (one per cell row) of the sorted points.
    """

    def __init__(self, pts: NDArray[np.float64], normals: NDArray[np.float32], cell: float) -> None:
        self.cell = cell
        gx = np.floor(pts[:, 0] / cell).astype(np.int64)
        gy = np.floor(pts[:, 1] / cell).astype(np.int64)
        self.gx0, self.gy0 = int(gx.min()), int(gy.min())
        gx -= self.gx0
        gy -= self.gy0
        self.ncols = int(gx.max()) + 1
        self.nrows = int(gy.max()) + 1
        key = gy * self.ncols + gx
        order = np.argsort(key, kind="stable")
        self.pts = pts[order]
        self.normals = normals[order]
        skey = key[order]
        cells = np.arange(self.nrows * self.ncols)
        self.starts = np.searchsorted(skey, cells, side="left")
        self.ends = np.searchsorted(skey, cells, side="right")

    def segments(
        self, x: NDArray[np.float64], y: NDArray[np.float64]
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
        """``(start0, count0, start1, count1)`` of the 2 x 2 block around each ``(x, y)``."""
        fx = x / self.cell
        fy = y / self.cell
        cx = np.floor(fx)
        cy = np.floor(fy)
        c1 = cx.astype(np.int64) - self.gx0 - 1 + (fx - cx >= 0.5)
        r1 = cy.astype(np.int64) - self.gy0 - 1 + (fy - cy >= 0.5)
        lo_c = _clamp(c1, 0, self.ncols - 1)
        hi_c = _clamp(c1 + 1, 0, self.ncols - 1)
        col_ok = (c1 + 1 >= 0) & (c1 < self.ncols)
        out = []
        for rr in (r1, r1 + 1):
            valid = (rr >= 0) & (rr < self.nrows) & col_ok
            rc = _clamp(rr, 0, self.nrows - 1) * self.ncols
            st = self.starts[rc + lo_c]
            out.append(st)
            out.append(np.where(valid, self.ends[rc + hi_c] - st, 0))
        return out[0], out[1], out[2], out[3]


def _ransac(
    pts: NDArray[np.float64],
    normals: NDArray[np.float32],
    cfg: SegmentationConfig,
    r_lo: float,
    r_hi: float,
    centre_box: tuple[float, float, float, float],
    img_w: int,
    rng: np.random.Generator,
) -> tuple[str, tuple[float, float, float] | None, int, float]:
    """Algorithm 2 over all hypotheses at once.

    Returns ``(reason, model (cx, cy, r) or None, hypotheses evaluated, coverage)``.
    """
    n = cfg.iterations
    m = pts.shape[0]
    tol = cfg.inlier_tolerance_px
    grid = _Grid(pts, normals, 2.0 * (r_hi + tol + 1.0))
    spts = grid.pts
    # (I) hypotheses: n triples at once
    ia = rng.integers(0, m, size=n)
    p1 = np.take(spts, ia, axis=0)
    if cfg.sampling == "local":
        s0, n0, s1, n1 = grid.segments(p1[:, 0], p1[:, 1])
        total = np.maximum(n0 + n1, 1)
        draws = []
        for _ in range(2):
            u = np.floor(rng.random(n) * total).astype(np.int64)
            draws.append(np.take(spts, _clamp(np.where(u < n0, s0 + u, s1 + u - n0), 0, m - 1), axis=0))
        p2, p3 = draws
    else:
        idx = rng.integers(0, m, size=(2, n))
        p2, p3 = spts[idx[0]], spts[idx[1]]
    cx, cy, r = circle_from_triples(p1, p2, p3)
    # (II) preliminary test
    x0, y0, x1, y1 = centre_box
    with np.errstate(invalid="ignore"):
        band_ok = np.isfinite(r) & (r >= r_lo) & (r <= r_hi)
        ok = band_ok & (cx >= x0) & (cx <= x1) & (cy >= y0) & (cy <= y1)
        # the transducer-facing half must lie inside the image
        ok &= (cy - r >= -0.5) & (cx - r >= -0.5) & (cx + r <= img_w - 0.5)
    if not ok.any():
        return ("radius out of band" if not band_ok.any() else "no consensus"), None, n, 0.0
    hyp_index = np.flatnonzero(ok)  # hypothesis number of each candidate
    cx, cy, r = cx[ok], cy[ok], r[ok]
    # cost C(m_c, x_c) only against the points of the block that can hold the circle
    g0, k0, g1, k1 = grid.segments(cx, cy)
    pt4 = np.empty((m, 4), np.float32)  # x, y, gradient direction (unit) per sorted point
    pt4[:, :2] = spts
    pt4[:, 2:] = grid.normals
    lo2 = np.maximum(r - tol, 0.0) ** 2
    hi2 = (r + tol) ** 2
    cand4 = np.column_stack([cx, cy, lo2, hi2]).astype(np.float32)
    bins = cfg.coverage_bins
    cos_max = np.float32(math.cos(cfg.max_normal_angle))
    c = cx.shape[0]
    kk = k0 + k1
    # ragged (candidate, point) pairs, in chunks of about _CHUNK_ELEMENTS pairs
    csum = np.cumsum(kk)
    cuts = np.searchsorted(
        csum, np.arange(1, int(csum[-1]) // _CHUNK_ELEMENTS + 1) * _CHUNK_ELEMENTS, side="right"
    )
    bounds = sorted({0, c, *(int(v) for v in cuts)})
    seg_len = np.column_stack([k0, k1]).ravel()  # two index ranges per candidate
    seg_start = np.column_stack([g0, g1]).ravel()
    best_j, best_k, best_cov = -1, -1, 0.0
    evaluated = n
    for s, e in zip(bounds[:-1], bounds[1:], strict=True):
        ncand = e - s
        kc = kk[s:e]
        total = int(kc.sum())
        if total == 0:
            continue
        lens = seg_len[2 * s : 2 * e]
        # concatenation of the ranges [start, start + len): one repeat and one subtraction
        shift = np.repeat(np.cumsum(lens) - lens - seg_start[2 * s : 2 * e], lens)
        pidx = np.arange(total, dtype=np.int64) - shift
        cand = np.repeat(np.arange(ncand, dtype=np.int64), kc)
        pp = np.take(pt4, pidx, axis=0)  # np.take: far faster than fancy indexing on rows
        cc = np.take(cand4[s:e], cand, axis=0)
        dxm = pp[:, 0] - cc[:, 0]
        dym = pp[:, 1] - cc[:, 1]
        d2 = dxm * dxm + dym * dym
        near = (d2 >= cc[:, 2]) & (d2 <= cc[:, 3])
        sel_n = np.flatnonzero(near)
        ci, ddx, ddy = np.take(cand, sel_n), np.take(dxm, sel_n), np.take(dym, sel_n)
        pn = np.take(pp, sel_n, axis=0)
        dist = np.sqrt(np.take(d2, sel_n))
        ccr = r[s:e].astype(np.float32)
        # edge gradient along the circle normal; one sign per circle (all inliers on the
        # outer wall edge, gradient toward the centre, or all on the inner edge)
        dot = pn[:, 2] * ddx + pn[:, 3] * ddy
        keep = np.abs(dot) >= cos_max * dist
        ci, ddx, ddy = ci[keep], ddx[keep], ddy[keep]
        sgn = (dot[keep] > 0).astype(np.int64)  # 1: gradient away from the centre
        both = np.bincount(ci * 2 + sgn, minlength=2 * ncand).reshape(ncand, 2)
        side = np.argmax(both, axis=1)
        counts = both[np.arange(ncand), side]
        sel = (ddy < 0) & (sgn == side[ci])  # the transducer-facing half, dominant sign
        ci, ddx, ddy = ci[sel], ddx[sel], ddy[sel]
        theta = np.arctan2(-ddy, ddx)  # (0, pi)
        b = np.minimum((theta * (bins / math.pi)).astype(np.int64), bins - 1)
        occ = np.bincount(ci * bins + b, minlength=ncand * bins).reshape(ncand, bins) > 0
        half = bins // 2  # both quarters facing the transducer must be covered
        cov = np.minimum(occ[:, :half].mean(axis=1), occ[:, bins - half :].mean(axis=1))
        need = np.maximum(cfg.min_inliers, cfg.min_arc_fraction * math.pi * ccr)
        # (III) evaluation: largest consensus among the acceptable models
        acceptable = (cov >= cfg.min_coverage) & (counts >= need)
        if acceptable.any():
            score = np.where(acceptable, counts, -1)
            k = int(np.argmax(score))
            if score[k] > best_j:
                best_j, best_k, best_cov = int(score[k]), s + k, float(cov[k])
        if cfg.early_stop > 0 and best_j > 0:
            # adaptive termination (Hartley & Zisserman, alg. 4.5): with inlier fraction w an
            # all-inlier triple is drawn within log(1 - p) / log(1 - w^3) hypotheses; the
            # local sampler draws the 2nd and 3rd point in the block (fraction w_b there)
            w = min(best_j / m, 1.0)
            if cfg.sampling == "local":
                w_b = min(best_j / max(int(kk[best_k]), 1), 1.0)
                w3 = w * w_b * w_b
            else:
                w3 = w**3
            needed = 0.0 if w3 >= 1.0 else math.log(1.0 - cfg.early_stop) / math.log1p(-w3)
            if hyp_index[e - 1] + 1 >= needed:
                evaluated = int(hyp_index[e - 1]) + 1
                break
    if best_k < 0:
        return "no consensus", None, evaluated, 0.0
    return "", (float(cx[best_k]), float(cy[best_k]), float(r[best_k])), evaluated, best_cov


def _edge_normals(
    blurred: NDArray[np.uint8], xs: NDArray[np.int32], ys: NDArray[np.int32]
) -> NDArray[np.float32]:
    """Unit intensity-gradient directions at edge pixels (central differences), shape (m, 2)."""
    hh, ww = blurred.shape
    b = blurred.astype(np.int16)
    xl, xr = _clamp(xs - 1, 0, ww - 1), _clamp(xs + 1, 0, ww - 1)
    yu, yd = _clamp(ys - 1, 0, hh - 1), _clamp(ys + 1, 0, hh - 1)
    gx = (b[ys, xr] - b[ys, xl]).astype(np.float32)
    gy = (b[yd, xs] - b[yu, xs]).astype(np.float32)
    norm = np.sqrt(gx * gx + gy * gy)
    norm[norm == 0] = np.inf  # no direction: never an inlier
    return np.column_stack([gx / norm, gy / norm]).astype(np.float32)


def _inlier_mask(
    pts: NDArray[np.float64],
    normals: NDArray[np.float32],
    cx: float,
    cy: float,
    r: float,
    cfg: SegmentationConfig,
) -> NDArray[np.bool_]:
    """Cost C(m_c, x_c) of Algorithm 2 for one circle: near the circle and gradient normal."""
    dx, dy = pts[:, 0] - cx, pts[:, 1] - cy
    dist = np.hypot(dx, dy)
    near = np.abs(dist - r) <= cfg.inlier_tolerance_px
    dot = normals[:, 0] * dx + normals[:, 1] * dy
    lim = math.cos(cfg.max_normal_angle) * dist
    inward = near & (dot <= -lim)
    outward = near & (dot >= lim)
    return inward if int(inward.sum()) >= int(outward.sum()) else outward


def _coverage(pts: NDArray[np.float64], cx: float, cy: float, bins: int) -> float:
    """Coverage of the transducer-facing half circle: the smaller of the occupied-bin
    fractions of its two quarters (left-up and right-up)."""
    dy = pts[:, 1] - cy
    up = dy < 0
    if not up.any():
        return 0.0
    theta = np.arctan2(-dy[up], pts[up, 0] - cx)
    b = np.minimum((theta * (bins / math.pi)).astype(np.int64), bins - 1)
    occ = np.bincount(b, minlength=bins) > 0
    half = bins // 2
    return float(min(occ[:half].mean(), occ[bins - half :].mean()))


def segment_tip(
    image: ArrayLike,
    seg_cfg: SegmentationConfig,
    us_cfg: UltrasoundConfig,
    sheath_radius: float,
    *,
    window_center_px: ArrayLike | None = None,
    rng: np.random.Generator | None = None,
    seed: int | None = None,
) -> Detection:
    """Find the sheath tip (circle centre) in one B-mode frame (paper §2.2, Algorithm 2).

    Parameters
    ----------
    image : array_like, shape (H, W) or (H, W, C)
        Frame, row 0 nearest the transducer; converted by :func:`as_gray_u8`.
    seg_cfg : SegmentationConfig
        Blur, Canny, RANSAC and window parameters.
    us_cfg : UltrasoundConfig
        Pixel spacing [m/px] and the straight-sheath pixel (for ``x_m``, ``y_m``).
    sheath_radius : float
        Sheath outer radius [m]; the radius band is ``sheath_radius * (1 +- radius_tolerance)``.
    window_center_px : array_like, shape (2,), optional
        Predicted tip ``(col, row)`` [px]: search there first (half-size
        ``seg_cfg.window_radius``), then the full frame if not found.
    rng : numpy.random.Generator, optional
        RANSAC randomness; default a generator seeded with ``seed``.
    seed : int, optional
        Seed when ``rng`` is None; default ``seg_cfg.seed``. Same frame + seed -> same result.

    Returns
    -------
    Detection
        Never raises for an ordinary bad frame (see :data:`REASONS`).

    Raises
    ------
    ValueError
        When ``image`` is not an image array (see :func:`as_gray_u8`), or
        ``window_center_px`` is not two finite numbers.
    """
    t_start = time.perf_counter()
    gray = as_gray_u8(image)
    if rng is None:
        rng = np.random.default_rng(seg_cfg.seed if seed is None else seed)
    timings = {"blur": 0.0, "edges": 0.0, "ransac": 0.0, "refine": 0.0}
    r_nom = sheath_radius / us_cfg.pixel_spacing
    r_lo = r_nom * (1.0 - seg_cfg.radius_tolerance)
    r_hi = r_nom * (1.0 + seg_cfg.radius_tolerance)
    h, w = gray.shape

    def done(det: Detection) -> Detection:
        timings["total"] = time.perf_counter() - t_start
        return dataclasses.replace(det, timings=dict(timings))

    if h < 2 * r_lo + 3 or w < 2 * r_lo + 3:
        return done(Detection(False, reason="frame too small"))
    lo_v, hi_v = (float(v) for v in cv2.minMaxLoc(gray)[:2])
    if hi_v - lo_v < 8.0:
        return done(Detection(False, reason="saturated frame" if lo_v >= 247 else "blank frame"))
    if int(np.count_nonzero(gray >= 250)) > 0.9 * h * w:
        return done(Detection(False, reason="saturated frame"))

    attempts: list[tuple[int, int, int, int, tuple[float, float, float, float], bool]] = []
    margin = int(math.ceil(3.0 * seg_cfg.blur_sigma_px)) + 2
    if window_center_px is not None and seg_cfg.window_radius > 0:
        wc = np.asarray(window_center_px, dtype=np.float64).reshape(-1)
        if wc.shape != (2,) or not np.all(np.isfinite(wc)):
            raise ValueError(f"window_center_px: expected two finite numbers, got {wc}")
        half_w = seg_cfg.window_radius / us_cfg.pixel_spacing
        ext = half_w + r_hi + seg_cfg.inlier_tolerance_px + 2
        c0, c1 = int(max(0, math.floor(wc[0] - ext))), int(min(w, math.ceil(wc[0] + ext) + 1))
        r0, r1 = int(max(0, math.floor(wc[1] - ext))), int(min(h, math.ceil(wc[1] + ext) + 1))
        if c1 - c0 >= 2 * r_lo + 3 and r1 - r0 >= 2 * r_lo + 3:
            box = (wc[0] - half_w, wc[1] - half_w, wc[0] + half_w, wc[1] + half_w)
            attempts.append((r0, r1, c0, c1, box, True))
    # tip centres lie below the near-field band and above the imaging depth
    row_lo = seg_cfg.min_depth / us_cfg.pixel_spacing
    row_hi = min(float(h - 1), us_cfg.depth / us_cfg.pixel_spacing)
    attempts = [
        (a, b_, c, d, (bx0, max(by0, row_lo), bx1, min(by1, row_hi)), win)
        for a, b_, c, d, (bx0, by0, bx1, by1), win in attempts
    ]
    attempts.append((0, h, 0, w, (0.0, row_lo, float(w - 1), row_hi), False))
    # edges farther than r_hi + tol from any allowed centre cannot be inliers: skip them
    reach = r_hi + seg_cfg.inlier_tolerance_px + 1.0
    top = max(0, int(math.floor(row_lo - reach)))
    bottom = min(h, int(math.ceil(row_hi + reach)) + 1)
    attempts = [
        (max(a, top), min(b_, bottom), c, d, box, win)
        for a, b_, c, d, box, win in attempts
        if min(b_, bottom) - max(a, top) >= 2 * r_lo + 3
    ]

    last = Detection(False, reason="no edges")
    hypotheses = 0
    for r0, r1, c0, c1, box, is_window in attempts:
        # blur and edges on the region (with a margin so borders do not make edges)
        br0, br1 = max(0, r0 - margin), min(h, r1 + margin)
        bc0, bc1 = max(0, c0 - margin), min(w, c1 + margin)
        t0 = time.perf_counter()
        roi: NDArray[np.uint8] = gray[br0:br1, bc0:bc1]
        if seg_cfg.blur_sigma_px > 0:
            roi = np.asarray(cv2.GaussianBlur(roi, (0, 0), seg_cfg.blur_sigma_px), np.uint8)
        t1 = time.perf_counter()
        edges = cv2.Canny(roi, seg_cfg.canny_low, seg_cfg.canny_high, L2gradient=True)
        edges = edges[r0 - br0 : r1 - br0, c0 - bc0 : c1 - bc0]
        nz = cv2.findNonZero(edges)
        t2 = time.perf_counter()
        timings["blur"] += t1 - t0
        timings["edges"] += t2 - t1
        if nz is None or nz.shape[0] < max(3, seg_cfg.min_inliers):
            last = Detection(False, reason="no edges", edge_points=0 if nz is None else int(nz.shape[0]))
            continue
        loc = np.asarray(nz, dtype=np.int32).reshape(-1, 2)
        normals = _edge_normals(roi, loc[:, 0] + (c0 - bc0), loc[:, 1] + (r0 - br0))
        all_pts = loc.astype(np.float64)
        all_pts[:, 0] += c0
        all_pts[:, 1] += r0
        n_edges = all_pts.shape[0]
        pts, pnorm = all_pts, normals
        if n_edges > seg_cfg.max_edge_points:
            sel = rng.choice(n_edges, seg_cfg.max_edge_points, replace=False)
            pts, pnorm = all_pts[sel], normals[sel]
        reason, model, evaluated, cov = _ransac(pts, pnorm, seg_cfg, r_lo, r_hi, box, w, rng)
        hypotheses += evaluated
        t3 = time.perf_counter()
        timings["ransac"] += t3 - t2
        if model is None:
            radius_seen = None
            if not is_window:
                # is there a clear circle of the wrong size (e.g. a wrong pixel spacing)?
                wide_cfg = dataclasses.replace(seg_cfg, iterations=max(400, seg_cfg.iterations))
                _, wide, _, _ = _ransac(
                    pts, pnorm, wide_cfg, 0.45 * r_nom, 2.5 * r_hi, box, w, rng
                )
                if wide is not None and not (r_lo <= wide[2] <= r_hi):
                    reason, radius_seen = "radius out of band", wide[2]
                elif reason == "radius out of band":
                    reason = "no consensus"
                timings["ransac"] += time.perf_counter() - t3
            last = Detection(False, reason=reason, radius_px=radius_seen, edge_points=n_edges,
                             hypotheses=hypotheses)
            continue
        # refinement on the inliers among all edge points of the region
        cx, cy, r = model
        reach = r * 1.25 + seg_cfg.inlier_tolerance_px + 3.0  # refits move the circle little
        near_box = np.flatnonzero(
            (np.abs(all_pts[:, 0] - cx) <= reach) & (np.abs(all_pts[:, 1] - cy) <= reach)
        )
        cand_pts = np.take(all_pts, near_box, axis=0)
        cand_nrm = np.take(normals, near_box, axis=0)
        for _ in range(seg_cfg.refine_iterations):
            inl = cand_pts[_inlier_mask(cand_pts, cand_nrm, cx, cy, r, seg_cfg)]
            if inl.shape[0] < 3:
                break
            ncx, ncy, nr = fit_circle(inl, (cx, cy, r), iterations=4)
            if not math.isfinite(ncx):
                break
            cx, cy, r = ncx, ncy, nr
        inl = all_pts[_inlier_mask(all_pts, normals, cx, cy, r, seg_cfg)]  # final: all points
        cov = _coverage(inl, cx, cy, seg_cfg.coverage_bins)
        timings["refine"] += time.perf_counter() - t3
        if not (r_lo <= r <= r_hi):
            last = Detection(False, reason="radius out of band", radius_px=r, edge_points=n_edges)
            continue
        need = max(seg_cfg.min_inliers, seg_cfg.min_arc_fraction * math.pi * r)
        if inl.shape[0] < need or cov < seg_cfg.min_coverage:
            last = Detection(False, reason="no consensus", edge_points=n_edges)
            continue
        xy = m_from_px(us_cfg, np.array([cx, cy]))
        conf = min(1.0, max(0.0, cov * min(1.0, inl.shape[0] / (math.pi * r))))
        return done(
            Detection(
                True, x_px=cx, y_px=cy, radius_px=r, x_m=float(xy[0]), y_m=float(xy[1]),
                inliers=int(inl.shape[0]), confidence=conf, reason="", window=is_window,
                edge_points=n_edges, ransac_px=model, hypotheses=hypotheses,
            )
        )
    return done(last)
