"""Scene geometry for the 3D console (pure numpy; millimetres in the scene).

The viser scene is the sheath base frame ``Psi_0`` (z along the straight shaft) drawn in
millimetres. These helpers build the vertex arrays the console sends: the bending
section from the kinematics (arc + rigid link, eq. 12), forbidden-region prisms, the
workspace box and the intersection of a click ray with the image plane.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from rads_core.kinematics import (
    SheathGeometry,
    arc_from_curvature,
    curvature_from_tip,
    tip_position,
)

__all__ = [
    "Backbone",
    "prism_mesh",
    "box_segments",
    "ray_plane_z",
    "polygon_problem",
]

MM = 1e3


class Backbone:
    """Points along the sheath (constant-curvature arc then the rigid link), eq. (12).

    Parameters
    ----------
    geom : SheathGeometry
        Sheath geometry [m].
    samples : int
        Points along the arc (>= 2).
    """

    def __init__(self, geom: SheathGeometry, samples: int = 16) -> None:
        if samples < 2:
            raise ValueError(f"samples: expected >= 2, got {samples}")
        self.geom = geom
        self._s = np.linspace(0.0, geom.arc_length, samples)  # arc length of each sample [m]

    def arc_parameters(self, tip_xy_m: NDArray[np.float64]) -> tuple[float, float]:
        """``(phi, kappa)`` whose tip is at lateral position ``tip_xy_m`` [m] (clipped to reach)."""
        xy = np.asarray(tip_xy_m, dtype=float)[:2]
        r = float(np.hypot(*xy))
        reach = 0.999 * self.geom.reachable_radius
        if r > reach:
            xy = xy * (reach / r)
        cx, cy = curvature_from_tip(self.geom, xy[0], xy[1])
        phi, kappa = arc_from_curvature(cx, cy)
        return float(phi), float(kappa)

    def points_mm(self, phi: float, kappa: float) -> NDArray[np.float64]:
        """Backbone polyline ``(samples + 1, 3)`` [mm]: arc samples from the base, then the tip.

        Arc point at arc length ``s`` (eq. 12 with ``l_t = 0`` and ``ell = s``):
        ``rho(s) = s^2 kappa V(kappa s)``, ``z(s) = s S(kappa s)`` with ``S = sin x / x``,
        ``V = (1 - cos x) / x^2`` (exact at kappa = 0); the last point is the tip from
        :func:`rads_core.kinematics.tip_position` (arc + rigid link).
        """
        s = self._s
        x = kappa * s
        sinc = np.sinc(x / np.pi)  # sin(x)/x
        half = np.sinc(x / (2 * np.pi))
        verc = 0.5 * half * half  # (1 - cos x)/x^2 = 2 sin^2(x/2)/x^2 = sinc^2(x/2)/2
        rho = kappa * s * s * verc
        pts = np.column_stack([rho * math.cos(phi), rho * math.sin(phi), s * sinc])
        tip = np.asarray(tip_position(self.geom, phi, kappa), dtype=float)
        return np.vstack([pts, tip]) * MM

    @staticmethod
    def segments(points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Polyline ``(K, 3)`` -> line segments ``(K - 1, 2, 3)``."""
        return np.stack([points[:-1], points[1:]], axis=1)


def prism_mesh(
    vertices_mm: NDArray[np.float64], z_mm: float, half_height_mm: float
) -> tuple[NDArray[np.float32], NDArray[np.uint32]]:
    """A convex polygon extruded along z: ``(2M, 3)`` vertices and triangle faces.

    Parameters
    ----------
    vertices_mm : ndarray, shape (M, 2)
        Convex polygon in the image plane [mm], either orientation.
    z_mm : float
        Height of the image plane [mm].
    half_height_mm : float
        Half thickness of the prism [mm].
    """
    v = np.asarray(vertices_mm, dtype=float)
    m = v.shape[0]
    lo = np.column_stack([v, np.full(m, z_mm - half_height_mm)])
    hi = np.column_stack([v, np.full(m, z_mm + half_height_mm)])
    verts = np.vstack([lo, hi]).astype(np.float32)
    i = np.arange(1, m - 1)
    bottom = np.column_stack([np.zeros(m - 2, int), i + 1, i])
    top = np.column_stack([np.full(m - 2, m), m + i, m + i + 1])
    j = np.arange(m)
    k = (j + 1) % m
    sides = np.vstack([np.column_stack([j, k, m + k]), np.column_stack([j, m + k, m + j])])
    faces = np.vstack([bottom, top, sides]).astype(np.uint32)
    return verts, faces


def box_segments(half_xy_mm: float, z0_mm: float, z1_mm: float) -> NDArray[np.float64]:
    """The 12 edges ``(12, 2, 3)`` of the box ``|x|, |y| <= half_xy_mm``, ``z0 <= z <= z1``."""
    h = float(half_xy_mm)
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    lo = np.column_stack([corners, np.full(4, z0_mm)])
    hi = np.column_stack([corners, np.full(4, z1_mm)])
    segs = []
    for a in range(4):
        b = (a + 1) % 4
        segs += [(lo[a], lo[b]), (hi[a], hi[b]), (lo[a], hi[a])]
    return np.asarray(segs, dtype=float)


def ray_plane_z(
    origin: tuple[float, float, float], direction: tuple[float, float, float], z: float
) -> NDArray[np.float64] | None:
    """Intersection ``(x, y)`` of a ray with the plane ``z = const``, or None if it misses."""
    o = np.asarray(origin, dtype=float)
    d = np.asarray(direction, dtype=float)
    if abs(d[2]) < 1e-12:
        return None
    t = (z - o[2]) / d[2]
    if t < 0:
        return None
    p = o + t * d
    return p[:2]


def polygon_problem(vertices_mm: NDArray[np.float64]) -> str | None:
    """Why a (partial) polygon cannot become a convex region, or None if it still can.

    Uses :func:`rads_core.regions.check_polygon` for 3+ vertices (the same check the
    command layer applies), so the console refuses exactly what the loop would refuse.
    """
    v = np.asarray(vertices_mm, dtype=float)
    if v.shape[0] < 3:
        return None
    from rads_core.regions import RegionError, check_polygon

    try:
        check_polygon(v / MM)
    except RegionError as exc:
        return str(exc)
    return None
