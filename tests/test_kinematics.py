"""Property tests of rads_core.kinematics (eqs. 1-14, DESIGN.md section 2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rads_core.config import GeometryConfig
from rads_core.kinematics import (
    Algorithm1DivergedError,
    SheathGeometry,
    UnreachableError,
    arc_from_curvature,
    arc_from_pulleys,
    arc_from_tip,
    arc_from_tip_algorithm1,
    curvature_from_arc,
    curvature_from_pulleys,
    curvature_from_tip,
    input_from_pulleys,
    input_from_tip,
    input_jacobian,
    input_to_pulleys,
    input_to_tip,
    jacobian,
    jacobian_curvature,
    lateral_offset,
    pulleys_from_arc,
    pulleys_from_curvature,
    tendon_lengths,
    tip_pose,
    tip_position,
    tip_position_curvature,
)

GEOM = SheathGeometry.from_config(GeometryConfig())

geometries = st.builds(
    SheathGeometry,
    arc_length=st.floats(0.005, 0.08),
    link_length=st.floats(0.0, 0.03),
    tendon_offset=st.floats(0.0005, 0.005),
    pulley_radius=st.floats(0.002, 0.02),
)
angles = st.floats(-math.pi, math.pi)
unit = st.floats(0.0, 1.0)


def _target(geom: SheathGeometry, frac: float, ang: float) -> tuple[float, float]:
    r = frac * geom.reachable_radius
    return r * math.cos(ang), r * math.sin(ang)


# ---------------------------------------------------------------- defaults and sanity


def test_design_sanity_10mm_offset() -> None:
    """DESIGN.md section 5: 10 mm lateral offset <-> bend ~0.70 rad, tip drops ~2.8 mm."""
    phi, kappa = arc_from_tip(GEOM, 0.010, 0.0)
    assert phi == 0.0
    assert kappa * GEOM.arc_length == pytest.approx(0.70, abs=0.01)
    p = tip_position(GEOM, phi, kappa)
    assert p[0] == pytest.approx(0.010, abs=1e-12)
    assert GEOM.straight_length - p[2] == pytest.approx(2.8e-3, abs=0.05e-3)


def test_straight_sheath_exact() -> None:
    p = tip_position(GEOM, 1.234, 0.0)
    np.testing.assert_array_equal(p, [0.0, 0.0, 0.025])
    np.testing.assert_array_equal(tip_position_curvature(GEOM, 0.0, 0.0), [0.0, 0.0, 0.025])
    h = tip_pose(GEOM, 0.0, 0.0)
    np.testing.assert_allclose(h, np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.025], [0, 0, 0, 1]]), atol=0)


def test_matches_paper_closed_form() -> None:
    """Eq. (12) as printed, away from kappa = 0."""
    phi, kappa = 0.7, 40.0
    ell, lt = GEOM.arc_length, GEOM.link_length
    rho = (1 - math.cos(kappa * ell)) / kappa + lt * math.sin(kappa * ell)
    z = math.sin(kappa * ell) / kappa + lt * math.cos(kappa * ell)
    np.testing.assert_allclose(
        tip_position(GEOM, phi, kappa), [math.cos(phi) * rho, math.sin(phi) * rho, z], rtol=1e-14
    )


def test_paper_jacobian_eq14_away_from_zero() -> None:
    phi, k = -1.1, 55.0
    ell, lt = GEOM.arc_length, GEOM.link_length
    c, s = math.cos(k * ell), math.sin(k * ell)
    a = (c - 1) / k - lt * s
    b = (c - 1) / k**2 + ell * s / k + ell * lt * c
    expected = np.array([
        [math.sin(phi) * a, math.cos(phi) * b],
        [-math.cos(phi) * a, math.sin(phi) * b],
        [0.0, ell * c / k - s / k**2 - ell * lt * s],
    ])
    np.testing.assert_allclose(jacobian(GEOM, phi, k), expected, rtol=1e-12)


def test_pose_is_rigid_and_composed_in_the_right_order() -> None:
    """H_t^0 = H_i^0 . H_t^i: the tip sits l_t along the arc end's z axis."""
    h = tip_pose(GEOM, np.array([0.3, -2.0]), np.array([20.0, 70.0]))
    rot = h[..., :3, :3]
    np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-14)
    # arc-end position = tip - l_t * local z axis must equal the l_t = 0 tip
    arc_only = SheathGeometry(GEOM.arc_length, 0.0, GEOM.tendon_offset, GEOM.pulley_radius)
    end = h[..., :3, 3] - GEOM.link_length * rot[..., :, 2]
    np.testing.assert_allclose(end, tip_position(arc_only, [0.3, -2.0], [20.0, 70.0]), atol=1e-15)
    tf = tip_pose(GEOM, [0.3, -2.0], [20.0, 70.0], twist_free=True)
    np.testing.assert_allclose(tf[..., :3, 2], rot[..., :, 2], atol=1e-15)
    np.testing.assert_allclose(tip_pose(GEOM, 2.0, 0.0, twist_free=True)[:3, :3], np.eye(3), atol=1e-15)


def test_plus_psi_x_bends_to_plus_x() -> None:
    phi, kappa = arc_from_pulleys(GEOM, 0.5, 0.0)
    assert tip_position(GEOM, phi, kappa)[0] > 0
    cx, cy = curvature_from_pulleys(GEOM, 0.0, 0.5)
    assert tip_position_curvature(GEOM, cx, cy)[1] > 0


def test_tendon_lengths_eq1_eq2() -> None:
    psi_x, psi_y = 0.3, -0.2
    lengths = tendon_lengths(GEOM, psi_x, psi_y)
    assert lengths.shape == (4,)
    assert lengths.mean() == pytest.approx(GEOM.arc_length)
    phi, kappa = arc_from_pulleys(GEOM, psi_x, psi_y)
    theta = kappa * GEOM.arc_length
    cphi = [math.cos(phi), math.sin(phi), -math.cos(phi), -math.sin(phi)]
    # eq. (1): ell = l_i + theta d_b cos(phi_i)
    np.testing.assert_allclose(lengths + theta * GEOM.tendon_offset * np.array(cphi), GEOM.arc_length, rtol=1e-14)
    # eq. (3): phi = atan2(l4 - l2, l3 - l1)
    assert math.atan2(lengths[3] - lengths[1], lengths[2] - lengths[0]) == pytest.approx(phi)


def test_batch_shapes() -> None:
    phi = np.zeros((4, 3))
    kappa = np.linspace(0, 90, 12).reshape(4, 3)
    assert tip_position(GEOM, phi, kappa).shape == (4, 3, 3)
    assert tip_pose(GEOM, phi, kappa).shape == (4, 3, 4, 4)
    assert jacobian(GEOM, phi, kappa).shape == (4, 3, 3, 2)
    assert jacobian_curvature(GEOM, phi, kappa).shape == (4, 3, 3, 2)
    assert tendon_lengths(GEOM, phi, kappa).shape == (4, 3, 4)
    u = np.zeros((5, 2))
    for par in ("curvature", "arc"):
        assert input_to_tip(GEOM, u, par).shape == (5, 3)
        assert input_jacobian(GEOM, u, par).shape == (5, 3, 2)
        assert input_to_pulleys(GEOM, u, par).shape == (5, 2)
        assert input_from_pulleys(GEOM, u, par).shape == (5, 2)
        assert input_from_tip(GEOM, u, par).shape == (5, 2)
    x, y = arc_from_tip(GEOM, np.full((2, 2), 0.003), 0.0)
    assert x.shape == y.shape == (2, 2)


def test_bad_inputs_are_named() -> None:
    with pytest.raises(ValueError, match=r"u: expected shape \(\.\.\., 2\), got \(3,\)"):
        input_to_tip(GEOM, np.zeros(3), "arc")
    with pytest.raises(ValueError, match="parametrisation: 'polar' is not one of curvature, arc"):
        input_to_tip(GEOM, np.zeros(2), "polar")
    with pytest.raises(ValueError, match="x: 1 non-finite"):
        arc_from_tip(GEOM, [0.0, math.nan], 0.0)
    with pytest.raises(ValueError, match="SheathGeometry.arc_length"):
        SheathGeometry(arc_length=0.0)
    with pytest.raises(ValueError, match="SheathGeometry.link_length"):
        SheathGeometry(link_length=-1e-3)


# ---------------------------------------------------------------- inverse kinematics


@settings(max_examples=300, deadline=None)
@given(geometries, unit, angles)
def test_inverse_of_forward_to_1e_9_m(geom: SheathGeometry, frac: float, ang: float) -> None:
    x, y = _target(geom, frac, ang)
    phi, kappa = arc_from_tip(geom, x, y)
    assert 0.0 <= kappa <= geom.max_curvature
    p = tip_position(geom, phi, kappa)
    assert abs(p[0] - x) <= 1e-9 and abs(p[1] - y) <= 1e-9
    cx, cy = curvature_from_tip(geom, x, y)
    p2 = tip_position_curvature(geom, cx, cy)
    assert abs(p2[0] - x) <= 1e-9 and abs(p2[1] - y) <= 1e-9
    for par in ("curvature", "arc"):
        u = input_from_tip(geom, [x, y], par)
        np.testing.assert_allclose(input_to_tip(geom, u, par)[:2], [x, y], rtol=0, atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(geometries, st.lists(st.tuples(unit, angles), min_size=1, max_size=40))
def test_inverse_vectorised_matches_scalar(geom: SheathGeometry, pts: list[tuple[float, float]]) -> None:
    xy = np.array([_target(geom, f, a) for f, a in pts])
    phi, kappa = arc_from_tip(geom, xy[:, 0], xy[:, 1])
    np.testing.assert_allclose(tip_position(geom, phi, kappa)[:, :2], xy, rtol=0, atol=1e-9)
    for i in range(len(pts)):
        _, k1 = arc_from_tip(geom, xy[i, 0], xy[i, 1])
        assert k1 == pytest.approx(kappa[i], rel=1e-9, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(geometries, st.floats(1.0 + 1e-9, 3.0), angles)
def test_unreachable_beyond_radius(geom: SheathGeometry, factor: float, ang: float) -> None:
    r = factor * geom.reachable_radius * (1 + 1e-9)
    with pytest.raises(UnreachableError, match="beyond the reachable radius"):
        arc_from_tip(geom, r * math.cos(ang), r * math.sin(ang))
    with pytest.raises(UnreachableError):
        input_from_tip(geom, [[0.0, 0.0], [r * math.cos(ang), r * math.sin(ang)]], "curvature")


def test_unreachable_message_names_target_and_radius() -> None:
    with pytest.raises(UnreachableError) as info:
        arc_from_tip(GEOM, [0.001, 0.030], [0.0, 0.0])
    msg = str(info.value)
    assert "x=30.0000 mm" in msg and f"{GEOM.reachable_radius * 1e3:.4f} mm" in msg
    assert "1 of 2 targets" in msg


@settings(max_examples=100, deadline=None)
@given(geometries)
def test_reachable_radius_is_the_maximum_of_rho(geom: SheathGeometry) -> None:
    kappa = np.linspace(0.0, math.pi / geom.arc_length, 4001)
    rho = lateral_offset(geom, kappa)
    assert geom.reachable_radius >= rho.max() - 1e-15
    inside = kappa <= geom.max_curvature
    assert np.all(np.diff(rho[inside]) > 0)  # monotonic on the workspace


def test_algorithm1_reference_agrees_and_can_diverge() -> None:
    for x, y in [(0.010, 0.0), (-0.004, 0.007), (0.0, 0.0), (0.012, -0.009)]:
        phi_ref, k_ref = arc_from_tip_algorithm1(GEOM, x, y)
        phi, k = arc_from_tip(GEOM, x, y)
        assert phi_ref == pytest.approx(float(phi), abs=1e-12)
        assert k_ref == pytest.approx(float(k), rel=1e-8, abs=1e-9)
    long_sheath = SheathGeometry(arc_length=0.06, link_length=0.01)
    with pytest.raises(Algorithm1DivergedError, match="G=4450"):
        arc_from_tip_algorithm1(long_sheath, 0.02, 0.0, max_iter=500)
    arc_from_tip(long_sheath, 0.02, 0.0)  # the bracketed solve handles it


# ---------------------------------------------------------------- round trips


@settings(max_examples=200, deadline=None)
@given(geometries, st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))
def test_pulley_arc_round_trip(geom: SheathGeometry, psi_x: float, psi_y: float) -> None:
    phi, kappa = arc_from_pulleys(geom, psi_x, psi_y)
    assert kappa >= 0
    px, py = pulleys_from_arc(geom, phi, kappa)
    assert px == pytest.approx(psi_x, abs=1e-12) and py == pytest.approx(psi_y, abs=1e-12)
    cx, cy = curvature_from_pulleys(geom, psi_x, psi_y)
    qx, qy = pulleys_from_curvature(geom, cx, cy)
    assert qx == pytest.approx(psi_x, abs=1e-12) and qy == pytest.approx(psi_y, abs=1e-12)
    phi2, k2 = arc_from_curvature(cx, cy)
    assert k2 == pytest.approx(kappa, rel=1e-12, abs=1e-12)
    c2 = curvature_from_arc(phi2, k2)
    np.testing.assert_allclose(c2, [cx, cy], atol=1e-9)
    for par in ("curvature", "arc"):
        u = input_from_pulleys(geom, [psi_x, psi_y], par)
        np.testing.assert_allclose(input_to_pulleys(geom, u, par), [psi_x, psi_y], atol=1e-12)
    # both parametrisations give the same tip
    np.testing.assert_allclose(tip_position(geom, phi, kappa), tip_position_curvature(geom, cx, cy), atol=1e-15)


# ---------------------------------------------------------------- Jacobians


def _fd(fun, u: np.ndarray, h: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    cols = []
    for j in range(2):
        du = np.zeros(2)
        du[j] = h[j]
        cols.append((fun(u + du) - fun(u - du)) / (2 * h[j]))
    return np.stack(cols, axis=-1)


def _assert_jac_close(jac: np.ndarray, fd: np.ndarray) -> None:
    scale = np.linalg.norm(jac)
    assert np.linalg.norm(jac - fd) <= 1e-6 * scale + 1e-13, (jac, fd)


@settings(max_examples=300, deadline=None)
@given(geometries, angles, st.floats(-1.0, 1.0))
def test_jacobian_arc_vs_central_differences(geom: SheathGeometry, phi: float, frac: float) -> None:
    kappa = frac * geom.max_curvature
    u = np.array([phi, kappa])
    h = np.array([1e-5, 1e-5 * geom.max_curvature])
    fd = _fd(lambda v: tip_position(geom, v[0], v[1]), u, h)
    _assert_jac_close(jacobian(geom, phi, kappa), fd)
    _assert_jac_close(input_jacobian(geom, u, "arc"), fd)


@settings(max_examples=300, deadline=None)
@given(geometries, unit, angles)
def test_jacobian_curvature_vs_central_differences(geom: SheathGeometry, frac: float, ang: float) -> None:
    k = frac * geom.max_curvature
    u = np.array([k * math.cos(ang), k * math.sin(ang)])
    h = np.full(2, 1e-5 * geom.max_curvature)
    fd = _fd(lambda v: tip_position_curvature(geom, v[0], v[1]), u, h)
    _assert_jac_close(jacobian_curvature(geom, u[0], u[1]), fd)
    _assert_jac_close(input_jacobian(geom, u, "curvature"), fd)


def test_jacobian_at_zero_exact() -> None:
    g0 = 0.5 * GEOM.arc_length**2 + GEOM.link_length * GEOM.arc_length
    np.testing.assert_allclose(jacobian_curvature(GEOM, 0.0, 0.0), [[g0, 0], [0, g0], [0, 0]], rtol=1e-15, atol=0)
    j = jacobian(GEOM, 0.4, 0.0)
    np.testing.assert_allclose(j, [[0, math.cos(0.4) * g0], [0, math.sin(0.4) * g0], [0, 0]], rtol=1e-15, atol=0)


# ---------------------------------------------------------------- continuity through 0


@settings(max_examples=200, deadline=None)
@given(geometries, angles, st.floats(1e-12, 1e-2))
def test_continuity_through_kappa_zero(geom: SheathGeometry, phi: float, eps: float) -> None:
    """Position and Jacobians are continuous across kappa = 0 (series/closed-form seam too)."""
    k = eps * geom.max_curvature
    p0 = tip_position(geom, phi, 0.0)
    for kk in (k, -k):
        assert np.linalg.norm(tip_position(geom, phi, kk) - p0) <= 2 * abs(kk) * geom.straight_length**2
    j_plus, j_minus, j0 = (jacobian(geom, phi, v) for v in (k, -k, 0.0))
    length = geom.straight_length
    g0 = 0.5 * geom.arc_length**2 + geom.link_length * geom.arc_length
    lipschitz = 2.0 * (g0 + length**3)  # bound on |d J / d kappa| near 0 (rho' + z'')
    assert np.linalg.norm(j_plus - j0) <= lipschitz * k
    assert np.linalg.norm(j_minus - j0) <= lipschitz * k
    c = k * np.array([math.cos(phi), math.sin(phi)])
    jc = jacobian_curvature(geom, *c)
    jc0 = jacobian_curvature(geom, 0.0, 0.0)
    jcm = jacobian_curvature(geom, *(-c))
    assert np.linalg.norm(jc - jc0) <= lipschitz * k
    assert np.linalg.norm(jcm - jc0) <= lipschitz * k


def test_series_seam_is_seamless() -> None:
    """The Taylor/closed-form switch at theta = 0.5 rad leaves no visible step."""
    theta_seam = 0.5
    k = theta_seam / GEOM.arc_length
    ks = k * (1 + np.array([-1e-9, 1e-9]))
    p = tip_position(GEOM, 0.0, ks)
    j = jacobian(GEOM, 0.0, ks)
    # the step between the two sides is consistent with the slope (no jump)
    slope = jacobian(GEOM, 0.0, k)[:, 1]
    np.testing.assert_allclose(p[1] - p[0], slope * (ks[1] - ks[0]), rtol=1e-5, atol=1e-17)
    np.testing.assert_allclose(j[1], j[0], rtol=1e-7, atol=1e-16)


@settings(max_examples=200, deadline=None)
@given(geometries, angles, st.floats(-1.2, 1.2))
def test_scalar_fast_path_matches_vectorised(geom: SheathGeometry, phi: float, frac: float) -> None:
    """Scalar inputs take a math-module fast path; it must agree with the array path."""
    k = frac * geom.max_curvature
    np.testing.assert_allclose(tip_position(geom, phi, k), tip_position(geom, [phi], [k])[0], rtol=1e-14, atol=1e-18)
    np.testing.assert_allclose(jacobian(geom, phi, k), jacobian(geom, [phi], [k])[0], rtol=1e-13, atol=1e-18)
    c = [k * math.cos(phi), k * math.sin(phi)]
    np.testing.assert_allclose(
        jacobian_curvature(geom, *c), jacobian_curvature(geom, [c[0]], [c[1]])[0], rtol=1e-13, atol=1e-18
    )


def test_tip_pose_equals_eq7_times_eq10() -> None:
    """H_t^0 = H_i^0 (eq. 7, printed matrix) . H_t^i (eq. 10)."""
    phi, k = 0.9, 45.0
    ell, lt = GEOM.arc_length, GEOM.link_length
    cp, sp, ct, st_ = math.cos(phi), math.sin(phi), math.cos(k * ell), math.sin(k * ell)
    h_i0 = np.array([
        [cp * ct, -sp, cp * st_, cp * (1 - ct) / k],
        [sp * ct, cp, sp * st_, sp * (1 - ct) / k],
        [-st_, 0, ct, st_ / k],
        [0, 0, 0, 1],
    ])
    h_ti = np.eye(4)
    h_ti[2, 3] = lt
    np.testing.assert_allclose(tip_pose(GEOM, phi, k), h_i0 @ h_ti, rtol=1e-13, atol=1e-16)
