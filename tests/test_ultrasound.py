"""Image <-> base-frame mapping and the synthetic B-mode renderer."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rads_core.config import RadsConfig, UltrasoundConfig
from rads_core.ultrasound import UltrasoundRenderer, m_from_px, px_from_m, render_frame

CFG = RadsConfig()
US = CFG.ultrasound
R_SHEATH = CFG.geometry.sheath_radius


@pytest.fixture(scope="module")
def renderer() -> UltrasoundRenderer:
    return UltrasoundRenderer(US, R_SHEATH, seed=5)


finite = st.floats(-0.05, 0.05, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(x=finite, y=finite, spacing=st.floats(1e-5, 1e-3), ox=st.floats(-500, 500), oy=st.floats(-500, 500))
def test_px_m_round_trip(x: float, y: float, spacing: float, ox: float, oy: float) -> None:
    us = UltrasoundConfig(pixel_spacing=spacing, origin_x_px=ox, origin_y_px=oy)
    xy = np.array([x, y])
    px = px_from_m(us, xy)
    np.testing.assert_allclose(m_from_px(us, px), xy, atol=1e-12)


def test_mapping_axes_and_origin() -> None:
    # origin = straight-sheath pixel; x = +columns, y = -rows (toward the transducer)
    np.testing.assert_allclose(px_from_m(US, [0.0, 0.0]), [US.origin_x_px, US.origin_y_px])
    s = US.pixel_spacing
    np.testing.assert_allclose(px_from_m(US, [s, 0.0]), [US.origin_x_px + 1, US.origin_y_px])
    np.testing.assert_allclose(px_from_m(US, [0.0, s]), [US.origin_x_px, US.origin_y_px - 1])
    # right-handed with z out of the image: x cross y = z, x -> right, y -> up on screen
    ex = px_from_m(US, [s, 0]) - px_from_m(US, [0, 0])
    ey = px_from_m(US, [0, s]) - px_from_m(US, [0, 0])
    # on screen (col right, row down) a counter-clockwise turn from x to y has negative
    # cross product in (col, row) coordinates
    assert ex[0] * ey[1] - ex[1] * ey[0] < 0


def test_mapping_batches_and_bad_shape() -> None:
    pts = np.zeros((4, 3, 2))
    assert px_from_m(US, pts).shape == (4, 3, 2)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\).*\(3,\)"):
        px_from_m(US, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="px"):
        m_from_px(US, 5.0)


def test_render_is_seeded_and_shaped(renderer: UltrasoundRenderer) -> None:
    a, ta = renderer.render([0.002, -0.003], rng=np.random.default_rng(7), speed_m_s=0.01)
    b, tb = renderer.render([0.002, -0.003], rng=np.random.default_rng(7), speed_m_s=0.01)
    c, _ = renderer.render([0.002, -0.003], rng=np.random.default_rng(8), speed_m_s=0.01)
    assert a.shape == (US.height_px, US.width_px) and a.dtype == np.uint8
    assert np.array_equal(a, b) and ta.gain == tb.gain
    assert not np.array_equal(a, c)
    np.testing.assert_allclose(ta.tip_px, px_from_m(US, [0.002, -0.003]))
    assert ta.radius_px == pytest.approx(R_SHEATH / US.pixel_spacing)


def _arc_and_shadow(img: np.ndarray, cx: float, cy: float, r: float) -> tuple[float, float]:
    """Mean gray on the wall facing the transducer and in the shadow behind the sheath."""
    rows, cols = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    d = np.hypot(cols - cx, rows - cy)
    wall = (d < r - 0.5) & (d > r - 3.5) & (rows < cy - 0.7 * r)
    shadow = (np.abs(cols - cx) < 0.5 * r) & (rows > cy + 1.5 * r) & (rows < cy + 3 * r)
    return float(img[wall].mean()), float(img[shadow].mean())


def test_bright_arc_facing_transducer_and_shadow(renderer: UltrasoundRenderer) -> None:
    img, t = renderer.render([0.0, 0.0], rng=np.random.default_rng(1), clutter=False)
    cx, cy = t.tip_px
    wall, shadow = _arc_and_shadow(img, cx, cy, t.radius_px)
    rows, cols = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    side = (np.abs(cols - cx) > 3 * t.radius_px) & (np.abs(rows - (cy + 2 * t.radius_px)) < t.radius_px)
    background = float(img[side].mean())
    assert wall > 150 > background + 50
    assert shadow < background - 5
    # the far (bottom) wall is not bright: the arc faces the transducer only
    d = np.hypot(cols - cx, rows - cy)
    bottom = (d < t.radius_px - 0.5) & (d > t.radius_px - 3.5) & (rows > cy + 0.7 * t.radius_px)
    assert float(img[bottom].mean()) < wall / 3


def test_no_sheath_frame(renderer: UltrasoundRenderer) -> None:
    img, t = renderer.render([0.0, 0.0], rng=np.random.default_rng(1), clutter=False, sheath_visible=False)
    wall, _ = _arc_and_shadow(img, *t.tip_px, t.radius_px)
    assert not t.sheath_visible and t.visibility == 0.0
    assert wall < 80


def test_fading_with_out_of_plane_distance_and_speed(renderer: UltrasoundRenderer) -> None:
    def wall_at(**kw: float) -> tuple[float, float]:
        img, t = renderer.render([0.0, 0.0], rng=np.random.default_rng(2), clutter=False, **kw)
        return _arc_and_shadow(img, *t.tip_px, t.radius_px)[0], t.visibility

    vis_z = [wall_at(out_of_plane_m=z)[1] for z in (0.0, 0.3e-3, 0.6e-3, 1.0e-3)]
    assert vis_z[0] == 1.0 and all(a > b for a, b in zip(vis_z, vis_z[1:], strict=False))
    # half the slice thickness off plane: half contrast (Gaussian beam, FWHM = thickness)
    assert wall_at(out_of_plane_m=US.slice_thickness / 2)[1] == pytest.approx(0.5, abs=1e-9)
    assert wall_at(out_of_plane_m=-0.4e-3)[1] == pytest.approx(wall_at(out_of_plane_m=0.4e-3)[1])
    vis_v = [wall_at(speed_m_s=v)[1] for v in (0.0, 0.01, 0.02, 0.04)]
    assert vis_v[2] == pytest.approx(0.5) and vis_v[3] < 0.1
    walls = [wall_at(speed_m_s=np.array([v, 0.0]))[0] for v in (0.0, 0.02, 0.04)]
    assert walls[0] > walls[1] > walls[2]


def test_clutter_is_drawn_and_counted(renderer: UltrasoundRenderer) -> None:
    counts = [renderer.render([0, 0], rng=np.random.default_rng(s))[1].n_clutter for s in range(10)]
    assert sum(counts) > 0
    us = dataclasses.replace(US, clutter_blobs=0.0, clutter_lines=0.0)
    r0 = UltrasoundRenderer(us, R_SHEATH, seed=1, bank_size=1)
    assert r0.render([0, 0], rng=np.random.default_rng(0))[1].n_clutter == 0


def test_rows_below_imaging_depth_are_black(renderer: UltrasoundRenderer) -> None:
    img, _ = renderer.render([0.0, 0.0], rng=np.random.default_rng(3))
    depth_row = int(np.ceil(US.depth / US.pixel_spacing))
    assert img[depth_row + 1 :].max() == 0
    assert img[: depth_row - 1].mean() > 10


def test_render_frame_function_and_errors(renderer: UltrasoundRenderer) -> None:
    img, t = render_frame(US, R_SHEATH, [0.001, 0.001], rng=np.random.default_rng(0))
    assert img.shape == (US.height_px, US.width_px) and t.sheath_visible
    img2, _ = render_frame(US, R_SHEATH, [0.001, 0.001], rng=np.random.default_rng(0), renderer=renderer)
    assert img2.shape == img.shape
    with pytest.raises(ValueError, match="renderer"):
        render_frame(US, 0.003, [0, 0], rng=np.random.default_rng(0), renderer=renderer)
    with pytest.raises(ValueError, match="tip_xy_m"):
        renderer.render([0.0, 0.0, 0.0], rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="tip_xy_m"):
        renderer.render([np.nan, 0.0], rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="speed_m_s"):
        renderer.render([0.0, 0.0], rng=np.random.default_rng(0), speed_m_s=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="sheath_radius"):
        UltrasoundRenderer(US, -1.0)


def test_tip_partly_outside_image_does_not_fail(renderer: UltrasoundRenderer) -> None:
    for tip in ([-0.0395, 0.0], [0.0, 0.0285], [0.05, 0.05]):
        img, t = renderer.render(tip, rng=np.random.default_rng(0))
        assert img.shape == (US.height_px, US.width_px)
