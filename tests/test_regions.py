"""Forbidden regions: polygon validation and the geometry the MPC relies on."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rads_core.regions import MAX_VERTICES, ConvexRegion, RegionError, check_polygon


@st.composite
def convex_polygons(draw: st.DrawFn) -> np.ndarray:
    """Random convex polygons (CCW) on a rotated ellipse, millimetre scale, in metres."""
    m = draw(st.integers(3, 12))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    gaps = rng.uniform(0.2, 1.0, m)
    angles = np.cumsum(gaps) / np.sum(gaps) * 2 * np.pi
    a, b = rng.uniform(1e-3, 8e-3, 2)
    rot = rng.uniform(0, np.pi)
    c = rng.uniform(-8e-3, 8e-3, 2)
    pts = np.stack([a * np.cos(angles), b * np.sin(angles)], axis=1)
    r = np.array([[np.cos(rot), -np.sin(rot)], [np.sin(rot), np.cos(rot)]])
    return pts @ r.T + c


points = st.lists(
    st.tuples(st.floats(-0.02, 0.02), st.floats(-0.02, 0.02)), min_size=1, max_size=20
).map(np.array)


def brute_distance(poly: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Distance to the densely sampled boundary (independent reference)."""
    t = np.linspace(0.0, 1.0, 2001)[:, None]
    nxt = np.roll(poly, -1, axis=0)
    samples = np.concatenate([poly[i] + t * (nxt[i] - poly[i]) for i in range(len(poly))])
    return np.min(np.linalg.norm(p[:, None, :] - samples[None], axis=2), axis=1)


@settings(max_examples=60, deadline=None)
@given(convex_polygons(), points)
def test_signed_distance_matches_brute_force(poly: np.ndarray, p: np.ndarray) -> None:
    r = ConvexRegion(poly)
    sd = np.asarray(r.signed_distance(p))
    inside = np.asarray(r.contains(p))
    assert sd.shape == inside.shape == (len(p),)
    ref = brute_distance(r.vertices, p)
    # sampling error of the reference <= half the longest edge / 2000
    tol = np.max(np.linalg.norm(np.diff(poly, axis=0, append=poly[:1]), axis=1)) / 2000 + 1e-12
    assert np.allclose(np.abs(sd), ref, atol=tol)
    assert np.all((sd < 0) == inside)
    assert np.allclose(r.intrusion_depth(p), np.maximum(0.0, -sd))


@settings(max_examples=60, deadline=None)
@given(convex_polygons(), st.booleans())
def test_winding_is_normalised(poly: np.ndarray, flip: bool) -> None:
    given_poly = poly[::-1] if flip else poly
    v = check_polygon(given_poly)
    x, y = v[:, 0], v[:, 1]
    assert np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0
    r = ConvexRegion(given_poly)
    # outward normals: every vertex satisfies normals @ v <= offsets
    assert np.all(r.vertices @ r.normals.T - r.offsets <= 1e-12)
    assert r.contains(np.mean(poly, axis=0))


@settings(max_examples=80, deadline=None)
@given(convex_polygons(), points, st.integers(0, 2**31 - 1))
def test_separating_halfplane_is_safe(poly: np.ndarray, pred: np.ndarray, seed: int) -> None:
    """Every point of the returned half-plane is outside the polygon."""
    r = ConvexRegion(poly)
    n, b = r.separating_halfplane(pred)
    assert n.shape == (2,)
    assert np.isclose(np.linalg.norm(n), 1.0)
    # The polygon lies on the far side: n . v >= b for every vertex (hence for all of it).
    assert np.all(r.vertices @ n >= b - 1e-12)
    rng = np.random.default_rng(seed)
    samples = rng.uniform(-0.03, 0.03, (500, 2))
    keep = samples @ n <= b
    assert not np.any(r.contains(samples[keep]))
    # If every predicted point is outside, the half-plane keeps each of them feasible
    # whenever a single separating candidate exists; for one point it always does.
    if len(pred) == 1 and not r.contains(pred[0]):
        assert pred[0] @ n <= b + 1e-12


def test_separating_halfplane_from_inside_uses_nearest_edge() -> None:
    r = ConvexRegion([(0.004, -0.01), (0.02, -0.01), (0.02, 0.01), (0.004, 0.01)])
    n, b = r.separating_halfplane((0.005, 0.0))  # 1 mm from the x = 4 mm edge
    assert np.allclose(n, [1.0, 0.0]) and np.isclose(b, 0.004)


def test_halfplane_rotates_around_a_corner() -> None:
    r = ConvexRegion([(0.0, 0.0), (0.01, 0.0), (0.01, 0.01), (0.0, 0.01)])
    n, b = r.separating_halfplane((-0.001, -0.001))  # diagonal to the corner (0, 0)
    assert np.allclose(n, [np.sqrt(0.5), np.sqrt(0.5)]) and np.isclose(b, 0.0)


def test_vectorised_shapes() -> None:
    r = ConvexRegion([(0.0, 0.0), (0.01, 0.0), (0.0, 0.01)])
    p = np.zeros((4, 3, 2))
    assert np.shape(r.signed_distance(p)) == (4, 3)
    assert np.shape(r.contains(p)) == (4, 3)
    assert np.shape(r.closest_point(p)) == (4, 3, 2)
    assert isinstance(r.contains((0.001, 0.001)), bool)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\)"):
        r.signed_distance(np.zeros(3))


@pytest.mark.parametrize(
    ("vertices", "fragment"),
    [
        ([(0, 0), (1, 0)], "at least 3 vertices"),
        ([(np.cos(a), np.sin(a)) for a in np.linspace(0, 6, MAX_VERTICES + 1)], "at most 32"),
        ([(0, 0), (1, 0), (np.nan, 1)], "vertex 2 is not finite"),
        ([(0, 0), (1, 0), (np.inf, 1)], "not finite"),
        ([(0, 0), (1, 0), (1, 0), (0, 1)], "duplicate"),
        ([(0, 0), (1, 0), (2, 0)], "zero area"),
        ([(0, 0), (2, 0), (2, 2), (1, 0.5), (0, 2)], "not convex: reflex angle at vertex 3"),
        ([(0, 2), (1, 0.5), (2, 2), (2, 0), (0, 0)], "not convex: reflex angle at vertex 1"),
        ([(0, 0), (1, 1), (1, 0), (0, 1)], "self-intersecting"),
        ([(np.cos(a), np.sin(a)) for a in np.arange(5) * 4 * np.pi / 5], "self-intersecting"),
        (np.zeros((3, 3)), "shape (M, 2), got shape (3, 3)"),
        ([[0, 0, 0], [1, 1]], "numbers of shape (M, 2)"),
        ("abc", "numbers"),
    ],
)
def test_check_polygon_names_the_problem(vertices: object, fragment: str) -> None:
    with pytest.raises(RegionError) as info:
        check_polygon(vertices)  # type: ignore[arg-type]
    assert fragment in str(info.value)
    with pytest.raises(RegionError):
        ConvexRegion(vertices)  # type: ignore[arg-type]


def test_collinear_vertex_is_accepted_and_read_only() -> None:
    r = ConvexRegion([(0, 0), (0.5, 0), (1, 0), (1, 1)])
    assert r.vertices.shape == (4, 2)
    with pytest.raises(ValueError):
        r.vertices[0, 0] = 1.0
    assert r.to_dict() == {"vertices": r.vertices.tolist()}
