"""Forbidden regions: convex polygons in the image plane that the sheath tip must not enter.

A region is a convex polygon given by its vertices in the base frame's image-plane
coordinates ``(x, y)`` in metres (the frame of the MPC's tip position ``p``, paper eq. 20).
The MPC keeps each region out with **one linear half-plane per region per control cycle**
(:meth:`ConvexRegion.separating_halfplane`); every half-plane offered here contains no
interior point of the polygon, so any point satisfying it is outside the region. This
makes the non-convex "outside of a polygon" constraint a convex (linear) one for the QP,
which is conservative but safe: the QP may be more restricted than necessary, never less.

Conventions
-----------
- Vertices are stored counter-clockwise (CCW, positive signed area); either winding is
  accepted on input and normalised.
- Outward unit edge normals ``o_e`` and offsets ``c_e`` describe the polygon as
  ``{x : o_e . x <= c_e for every edge e}``.
- Signed distance is negative inside (minus the depth to the nearest edge), zero on the
  boundary and the Euclidean distance to the polygon outside.
- The boundary itself is *not* forbidden (the MPC may touch it): :meth:`contains` is true
  only for interior points.

Examples
--------
>>> r = ConvexRegion([(0.004, -0.01), (0.02, -0.01), (0.02, 0.01), (0.004, 0.01)])
>>> bool(r.contains((0.005, 0.0))), round(float(r.signed_distance((0.0, 0.0))), 6)
(True, 0.004)
>>> n, b = r.separating_halfplane((0.0, 0.0))
>>> n.round(6).tolist(), round(b, 6)
([1.0, 0.0], 0.004)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "MAX_VERTICES",
    "ConvexRegion",
    "RegionError",
    "check_polygon",
]

MAX_VERTICES = 32
"""Largest number of polygon vertices accepted by :func:`check_polygon`."""

FloatArray = NDArray[np.float64]


class RegionError(ValueError):
    """A polygon is not a valid convex forbidden region; the message names the problem."""


def _edges_cross(p: FloatArray, tol: float) -> NDArray[np.bool_]:
    """Pairwise proper crossing of the closed outline's edges ``p[i] -> p[i+1]``.

    ``p`` (M, 2) are the polygon vertices; returns (M, M) booleans for edges i, j.
    """
    a = p
    b = np.roll(p, -1, axis=0)
    d = b - a  # (M,2)

    def orient(o: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        return (u[..., 0] - o[..., 0]) * (w[..., 1] - o[..., 1]) - (u[..., 1] - o[..., 1]) * (
            w[..., 0] - o[..., 0]
        )

    ai, bi = a[:, None, :], b[:, None, :]
    aj, bj = a[None, :, :], b[None, :, :]
    o1 = orient(ai, bi, aj)
    o2 = orient(ai, bi, bj)
    o3 = orient(aj, bj, ai)
    o4 = orient(aj, bj, bi)
    scale = np.linalg.norm(d, axis=1)
    s = scale[:, None] * scale[None, :]
    t = tol * s
    proper = (((o1 > t) & (o2 < -t)) | ((o1 < -t) & (o2 > t))) & (
        ((o3 > t) & (o4 < -t)) | ((o3 < -t) & (o4 > t))
    )
    return proper


def check_polygon(vertices: ArrayLike) -> FloatArray:
    """Validate a convex polygon and return its vertices counter-clockwise.

    Parameters
    ----------
    vertices : array_like, shape (M, 2)
        Polygon corners ``(x, y)`` in metres, in order (either winding), ``3 <= M <= 32``,
        without repeating the first vertex at the end.

    Returns
    -------
    numpy.ndarray, shape (M, 2)
        A float64 copy, counter-clockwise (positive signed area).

    Raises
    ------
    RegionError
        Naming the problem: wrong shape, too few or too many vertices, non-finite values,
        duplicate points, zero area, self-intersecting outline, or non-convex outline
        (reflex vertex). Collinear vertices on a straight edge are accepted.
    """
    try:
        v = np.array(vertices, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise RegionError(f"polygon vertices must be numbers of shape (M, 2): {exc}") from exc
    if v.ndim != 2 or v.shape[1] != 2:
        raise RegionError(f"polygon vertices must have shape (M, 2), got shape {v.shape}")
    m = v.shape[0]
    if m < 3:
        raise RegionError(f"polygon needs at least 3 vertices, got {m}")
    if m > MAX_VERTICES:
        raise RegionError(f"polygon has {m} vertices, at most {MAX_VERTICES} are allowed")
    if not np.all(np.isfinite(v)):
        bad = int(np.argwhere(~np.isfinite(v))[0, 0])
        raise RegionError(f"polygon vertex {bad} is not finite: {v[bad].tolist()}")
    extent = float(np.max(np.ptp(v, axis=0)))
    scale = max(extent, 1e-12)
    tol = 1e-9 * scale
    diff = np.linalg.norm(v[:, None, :] - v[None, :, :], axis=2)
    iu = np.triu_indices(m, k=1)
    dup = diff[iu] <= tol
    if np.any(dup):
        k = int(np.argmax(dup))
        i, j = int(iu[0][k]), int(iu[1][k])
        raise RegionError(f"polygon vertices {i} and {j} are duplicate points {v[i].tolist()}")
    # Non-adjacent edges must not cross (a pentagram has only left turns but crosses itself).
    crossing = _edges_cross(v, 1e-12)
    idx = np.arange(m)
    adjacent = (np.abs(idx[:, None] - idx[None, :]) <= 1) | (
        np.abs(idx[:, None] - idx[None, :]) == m - 1
    )
    crossing &= ~adjacent
    if np.any(crossing):
        i, j = (int(c) for c in np.argwhere(crossing)[0])
        raise RegionError(f"polygon is self-intersecting: edge {i} crosses edge {j}")
    x, y = v[:, 0], v[:, 1]
    area = 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    if abs(area) <= 1e-9 * scale * scale:
        raise RegionError(f"polygon has zero area (signed area {area:.3g} m^2): collinear vertices")
    reversed_input = area < 0.0
    if reversed_input:
        v = v[::-1].copy()
    e = np.roll(v, -1, axis=0) - v
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    lengths = np.linalg.norm(e, axis=1)
    reflex = cross < -1e-9 * lengths * np.roll(lengths, -1)
    if np.any(reflex):
        k = (int(np.argmax(reflex)) + 1) % m
        k_in = m - 1 - k if reversed_input else k
        raise RegionError(f"polygon is not convex: reflex angle at vertex {k_in} {v[k].tolist()}")
    # All turns left and no crossings still admits a multiply wound outline.
    turning = float(np.sum(np.arctan2(cross, np.sum(e * np.roll(e, -1, axis=0), axis=1))))
    if turning > 2.0 * np.pi + 1e-6:
        raise RegionError("polygon is self-intersecting: its outline winds more than once")
    return v


def _as_points(p: ArrayLike, name: str = "p") -> FloatArray:
    arr = np.asarray(p, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (..., 2) in metres, got shape {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class ConvexRegion:
    """A convex forbidden polygon in the image plane.

    Parameters
    ----------
    vertices : array_like, shape (M, 2)
        Corners ``(x, y)`` in metres, either winding; validated by :func:`check_polygon`
        and stored counter-clockwise as a read-only array.

    Attributes
    ----------
    vertices : numpy.ndarray, shape (M, 2)
        CCW vertices [m].
    normals : numpy.ndarray, shape (M, 2)
        Outward unit normal of edge ``e`` (from vertex ``e`` to ``e + 1``).
    offsets : numpy.ndarray, shape (M,)
        ``normals[e] . vertices[e]`` [m]; the polygon is ``normals @ x <= offsets``.
    """

    vertices: FloatArray
    normals: FloatArray = field(init=False, repr=False)
    offsets: FloatArray = field(init=False, repr=False)
    _starts: FloatArray = field(init=False, repr=False)
    _edges: FloatArray = field(init=False, repr=False)
    _edge_len2: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        v = check_polygon(self.vertices)
        e = np.roll(v, -1, axis=0) - v
        length = np.linalg.norm(e, axis=1)
        normals = np.stack([e[:, 1], -e[:, 0]], axis=1) / length[:, None]  # CCW: right = out
        offsets = np.einsum("ij,ij->i", normals, v)
        for name, arr in (
            ("vertices", v), ("normals", normals), ("offsets", offsets), ("_starts", v),
            ("_edges", e), ("_edge_len2", length * length),
        ):
            arr = np.ascontiguousarray(arr)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __repr__(self) -> str:
        return f"ConvexRegion(vertices={self.vertices.tolist()!r})"

    # ------------------------------------------------------------------ queries

    def edge_values(self, p: ArrayLike) -> FloatArray:
        """``normals @ p - offsets`` per edge, shape (..., M) [m] (all <= 0 inside)."""
        pts = _as_points(p)
        return pts @ self.normals.T - self.offsets

    def contains(self, p: ArrayLike) -> NDArray[np.bool_] | bool:
        """Whether points lie strictly inside the polygon (the boundary is allowed).

        Parameters
        ----------
        p : array_like, shape (..., 2)
            Points [m].

        Returns
        -------
        bool or numpy.ndarray of bool, shape (...)
        """
        inside = np.max(self.edge_values(p), axis=-1) < 0.0
        return bool(inside) if np.ndim(inside) == 0 else inside

    def closest_point(self, p: ArrayLike) -> FloatArray:
        """Closest point on the polygon boundary to each point, shape (..., 2) [m]."""
        pts = _as_points(p)
        rel = pts[..., None, :] - self._starts  # (..., M, 2)
        t = np.clip(np.einsum("...mk,mk->...m", rel, self._edges) / self._edge_len2, 0.0, 1.0)
        q = self._starts + t[..., None] * self._edges  # (..., M, 2)
        d2 = np.sum((pts[..., None, :] - q) ** 2, axis=-1)
        k = np.argmin(d2, axis=-1)
        return np.take_along_axis(q, k[..., None, None], axis=-2)[..., 0, :]

    def signed_distance(self, p: ArrayLike) -> FloatArray | float:
        """Signed Euclidean distance to the polygon boundary [m].

        Negative inside (minus the distance to the nearest edge, exact for a convex
        polygon), positive outside (distance to the nearest boundary point).

        Parameters
        ----------
        p : array_like, shape (..., 2)

        Returns
        -------
        float or numpy.ndarray, shape (...)
        """
        pts = _as_points(p)
        g = pts @ self.normals.T - self.offsets  # (..., M)
        gmax = np.max(g, axis=-1)
        rel = pts[..., None, :] - self._starts
        t = np.clip(np.einsum("...mk,mk->...m", rel, self._edges) / self._edge_len2, 0.0, 1.0)
        d2 = np.sum((rel - t[..., None] * self._edges) ** 2, axis=-1)
        dist = np.sqrt(np.min(d2, axis=-1))
        out = np.where(gmax < 0.0, gmax, dist)
        return float(out) if np.ndim(out) == 0 else out

    def intrusion_depth(self, p: ArrayLike) -> FloatArray | float:
        """How far points are inside the polygon, ``max(0, -signed_distance)`` [m]."""
        g = np.max(self.edge_values(p), axis=-1)
        out = np.maximum(0.0, -g)
        return float(out) if np.ndim(out) == 0 else out

    def separating_halfplane(self, p_pred: ArrayLike) -> tuple[FloatArray, float]:
        """A half-plane ``n . p <= b`` outside the polygon, chosen for a predicted path.

        Candidates are (i) the outside half-plane of every edge, ``-o_e . p <= -c_e``, and
        (ii) for the predicted point nearest to the polygon (if outside), the supporting
        half-plane at its closest boundary point ``q``: ``n = -(p - q)/|p - q|``,
        ``b = n . q`` (this one lets the constraint turn smoothly around a corner). Every
        candidate contains no interior point of the polygon (the polygon lies on the far
        side of a supporting line of a convex set), so *any* point satisfying the chosen
        constraint is outside the region - including the straight segments between
        consecutive predicted points, since a half-plane is convex. Among the candidates
        the one maximising the worst margin ``min_k (b - n . p_k)`` over the predicted
        points is returned, i.e. the candidate line that best separates the predicted path
        from the polygon; a point inside the polygon therefore gets the edge it is
        closest to leaving through.

        Parameters
        ----------
        p_pred : array_like, shape (2,) or (K, 2)
            Predicted tip position(s) [m] (e.g. the previous MPC plan).

        Returns
        -------
        n : numpy.ndarray, shape (2,)
            Unit normal (pointing into the polygon).
        b : float
            Offset [m]; the constraint is ``n @ p <= b``.
        """
        pts = _as_points(p_pred, "p_pred").reshape(-1, 2)
        n, b, _ = self._halfplane(pts)
        return n, b

    def _halfplane(self, pts: FloatArray) -> tuple[FloatArray, float, float]:
        """Best candidate (n, b, margin) for points (K, 2); see :meth:`separating_halfplane`."""
        # (i) edge candidates: margin_e = min_k (o_e . p_k - c_e)
        g = pts @ self.normals.T - self.offsets  # (K, M)
        edge_margin = np.min(g, axis=0)
        e_best = int(np.argmax(edge_margin))
        best_margin = float(edge_margin[e_best])
        n = -self.normals[e_best]
        b = -float(self.offsets[e_best])
        # (ii) the supporting line at the closest boundary point of the most critical
        # predicted point outside the polygon (smallest max edge value: nearest to it).
        gmax = np.max(g, axis=1)
        outside = gmax > 0.0
        if np.any(outside):
            k = int(np.argmin(np.where(outside, gmax, np.inf)))
            p = pts[k]
            q = self._closest_one(p)
            d = p - q
            dn = math.hypot(float(d[0]), float(d[1]))
            if dn > 1e-15:
                o = d / dn  # outward, from the polygon to the point
                c = float(o @ q)
                margin = float(np.min(pts @ o)) - c
                if margin > best_margin:
                    best_margin = margin
                    n = -o
                    b = -c
        return np.array(n, dtype=np.float64), b, best_margin

    def _closest_one(self, p: FloatArray) -> FloatArray:
        """Closest boundary point to one point ``p`` (2,)."""
        rel = p - self._starts  # (M, 2)
        e = self._edges
        t = np.clip((rel[:, 0] * e[:, 0] + rel[:, 1] * e[:, 1]) / self._edge_len2, 0.0, 1.0)
        q = self._starts + t[:, None] * e
        d2 = np.sum((p - q) ** 2, axis=1)
        return q[int(np.argmin(d2))]

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly ``{"vertices": [[x, y], ...]}`` in metres."""
        return {"vertices": self.vertices.tolist()}
