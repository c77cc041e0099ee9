"""Tip segmentation: accuracy on seeded synthetic frames, failure reasons, conversions."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rads_core.config import RadsConfig
from rads_core.segmentation import REASONS, as_gray_u8, circle_from_triples, fit_circle, segment_tip
from rads_core.ultrasound import UltrasoundRenderer, m_from_px

CFG = RadsConfig()
SEG, US = CFG.segmentation, CFG.ultrasound
R_SHEATH = CFG.geometry.sheath_radius
R_PX = R_SHEATH / US.pixel_spacing


@pytest.fixture(scope="module")
def renderer() -> UltrasoundRenderer:
    return UltrasoundRenderer(US, R_SHEATH, seed=11)


def seg(img: np.ndarray, **kw: object):  # noqa: ANN201 - test helper
    return segment_tip(img, SEG, US, R_SHEATH, **kw)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------- geometry
@settings(max_examples=80, deadline=None)
@given(
    cx=st.floats(-500, 500), cy=st.floats(-500, 500), r=st.floats(1.0, 200.0),
    angles=st.lists(st.floats(0, 2 * np.pi), min_size=3, max_size=3, unique=True),
)
def test_circle_from_triples_recovers_circle(cx: float, cy: float, r: float, angles: list[float]) -> None:
    a = np.sort(np.array(angles))
    # well-separated points only (near-coincident points are ill-conditioned by nature)
    gaps = np.diff(np.concatenate([a, [a[0] + 2 * np.pi]]))
    if gaps.min() < 0.2:
        return
    pts = np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])
    ccx, ccy, rr = circle_from_triples(pts[None, 0], pts[None, 1], pts[None, 2])
    np.testing.assert_allclose([ccx[0], ccy[0], rr[0]], [cx, cy, r], atol=1e-6 * (1 + r + abs(cx) + abs(cy)))


def test_circle_from_collinear_or_repeated_points_is_nan() -> None:
    p = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    cx, cy, r = circle_from_triples(p[None, 0], p[None, 1], p[None, 2])
    assert np.isnan(cx[0]) and np.isnan(r[0])
    cx, _, _ = circle_from_triples(p[None, 0], p[None, 0], p[None, 2])
    assert np.isnan(cx[0])


@settings(max_examples=40, deadline=None)
@given(cx=st.floats(-100, 100), cy=st.floats(-100, 100), r=st.floats(5, 60), seed=st.integers(0, 1000))
def test_fit_circle_least_squares_on_half_circle(cx: float, cy: float, r: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = rng.uniform(0, np.pi, 60)
    pts = np.column_stack([cx + r * np.cos(t), cy - r * np.sin(t)])
    fit = fit_circle(pts)
    np.testing.assert_allclose(fit, [cx, cy, r], atol=1e-6 * (1 + r))
    # geometric refinement from a perturbed start converges to the same circle
    fit2 = fit_circle(pts + rng.normal(0, 0.2, pts.shape), init=(cx + 2, cy - 2, r + 1))
    assert np.hypot(fit2[0] - cx, fit2[1] - cy) < 0.3 and abs(fit2[2] - r) < 0.3


# ---------------------------------------------------------------------------- accuracy
def _dataset(renderer: UltrasoundRenderer, n: int, seed: int, visible: bool = True):  # noqa: ANN202
    rng = np.random.default_rng(seed)
    for _ in range(n):
        tip = rng.uniform(-CFG.limits.position_max, CFG.limits.position_max, 2)
        yield renderer.render(tip, rng=rng, speed_m_s=rng.uniform(0, 0.012), sheath_visible=visible)


def test_accuracy_and_detection_on_seeded_synthetic_frames(renderer: UltrasoundRenderer) -> None:
    errors, found = [], 0
    frames = list(_dataset(renderer, 60, seed=21))
    for i, (img, truth) in enumerate(frames):
        det = seg(img, seed=i)
        if det.found:
            found += 1
            errors.append(np.hypot(det.x_m - truth.tip_xy_m[0], det.y_m - truth.tip_xy_m[1]))
            assert det.reason == "" and det.inliers >= SEG.min_inliers and 0 < det.confidence <= 1
            assert abs(det.radius_px - R_PX) <= SEG.radius_tolerance * R_PX
    err_mm = np.array(errors) * 1e3
    assert found >= 59  # >= 98 % of 60 (target 99 % measured by `rads bench segmentation`)
    assert err_mm.mean() <= 0.10
    assert np.percentile(err_mm, 95) <= 0.25


def test_false_detections_on_frames_without_the_sheath(renderer: UltrasoundRenderer) -> None:
    false = sum(seg(img, seed=i).found for i, (img, _) in enumerate(_dataset(renderer, 60, 22, False)))
    assert false <= 1


def test_same_frame_and_seed_give_the_same_answer(renderer: UltrasoundRenderer) -> None:
    img, _ = renderer.render([0.003, 0.004], rng=np.random.default_rng(3))
    a, b = seg(img, seed=5), seg(img, seed=5)
    assert (a.x_px, a.y_px, a.radius_px, a.inliers) == (b.x_px, b.y_px, b.radius_px, b.inliers)
    c = seg(img, rng=np.random.default_rng(5))
    assert (c.x_px, c.y_px) == (a.x_px, a.y_px)


def test_metric_position_uses_the_image_mapping(renderer: UltrasoundRenderer) -> None:
    img, _ = renderer.render([-0.004, 0.006], rng=np.random.default_rng(4))
    det = seg(img)
    assert det.found
    np.testing.assert_allclose([det.x_m, det.y_m], m_from_px(US, [det.x_px, det.y_px]))
    assert set(det.timings) == {"blur", "edges", "ransac", "refine", "total"}
    assert all(v >= 0 for v in det.timings.values())


def test_paper_uniform_sampling_also_works(renderer: UltrasoundRenderer) -> None:
    cfg = dataclasses.replace(SEG, sampling="uniform", iterations=3000)
    img, truth = renderer.render([0.002, -0.002], rng=np.random.default_rng(9))
    det = segment_tip(img, cfg, US, R_SHEATH)
    assert det.found and np.hypot(det.x_px - truth.tip_px[0], det.y_px - truth.tip_px[1]) < 1.5


# ---------------------------------------------------------------------------- window
def test_search_window_and_fallback(renderer: UltrasoundRenderer) -> None:
    img, truth = renderer.render([0.005, 0.002], rng=np.random.default_rng(6))
    near = seg(img, window_center_px=truth.tip_px + [4.0, -3.0])
    assert near.found and near.window
    assert np.hypot(near.x_px - truth.tip_px[0], near.y_px - truth.tip_px[1]) < 1.5
    far = seg(img, window_center_px=truth.tip_px + [-200.0, 0.0])  # wrong prediction
    assert far.found and not far.window
    assert np.hypot(far.x_px - truth.tip_px[0], far.y_px - truth.tip_px[1]) < 1.5
    off = seg(img, window_center_px=[-5000.0, -5000.0])  # window outside the image
    assert off.found and not off.window
    with pytest.raises(ValueError, match="window_center_px"):
        seg(img, window_center_px=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="window_center_px"):
        seg(img, window_center_px=[np.nan, 2.0])


def test_window_never_accepts_a_centre_outside_it(renderer: UltrasoundRenderer) -> None:
    img, truth = renderer.render([0.0, 0.0], rng=np.random.default_rng(7))
    cfg = dataclasses.replace(SEG, window_radius=0.0005)  # 4 px
    det = segment_tip(img, cfg, US, R_SHEATH, window_center_px=truth.tip_px + [25.0, 0.0])
    # the true tip is 25 px away: not in the window -> found only by the full-frame fallback
    assert det.found and not det.window


# ---------------------------------------------------------------------------- reasons
def _dark(h: int = 480, w: int = 640) -> np.ndarray:
    return np.full((h, w), 20, np.uint8)


def test_reason_blank_frame() -> None:
    for img in (np.zeros((480, 640), np.uint8), np.full((480, 640), 128, np.uint8)):
        det = seg(img)
        assert not det.found and det.reason == "blank frame" and det.x_px is None
        assert "total" in det.timings


def test_reason_saturated_frame() -> None:
    assert seg(np.full((480, 640), 255, np.uint8)).reason == "saturated frame"
    img = np.full((480, 640), 255, np.uint8)
    img[:20] = 0  # a few dark rows: still saturated (> 90 % at full scale)
    assert seg(img).reason == "saturated frame"


def test_reason_frame_too_small() -> None:
    assert seg(np.random.default_rng(0).integers(0, 255, (10, 10), dtype=np.uint8)).reason == "frame too small"
    assert seg(np.zeros((0, 0), np.uint8)).reason == "frame too small"


def test_reason_no_edges() -> None:
    ramp = np.tile(np.linspace(10, 200, 640), (480, 1)).astype(np.uint8)
    assert seg(ramp).reason == "no edges"


def test_reason_radius_out_of_band() -> None:
    big = _dark()
    cv2.circle(big, (320, 240), 60, 230, 4)  # a ring far larger than the sheath
    det = seg(big)
    assert not det.found and det.reason == "radius out of band"
    small = _dark()
    cv2.circle(small, (320, 240), 6, 230, -1)  # a blob far smaller
    det = seg(small)  # near-collinear edge pixels may give in-band circles: either reason
    assert not det.found and det.reason in ("radius out of band", "no consensus")


def test_reason_no_consensus_short_arc_and_far_side() -> None:
    short = _dark()
    cv2.ellipse(short, (320, 240), (int(R_PX), int(R_PX)), 0, 255, 285, 230, 4)  # 30 deg on top
    det = seg(short)
    assert not det.found and det.reason == "no consensus"
    far = _dark()
    # a half ring on the side facing away from the transducer (below the centre)
    cv2.ellipse(far, (320, 240), (int(R_PX), int(R_PX)), 0, 0, 180, 230, 4)
    assert seg(far).reason == "no consensus"
    near = _dark()
    cv2.ellipse(near, (320, 240), (int(R_PX), int(R_PX)), 0, 180, 360, 230, 4)  # facing half
    det = seg(near)
    assert det.found and abs(det.x_px - 320) < 1.0 and abs(det.y_px - 240) < 1.0


def test_reasons_are_listed() -> None:
    assert {"blank frame", "saturated frame", "frame too small", "no edges",
            "radius out of band", "no consensus"} == set(REASONS)


# ---------------------------------------------------------------------------- conversions
def test_dtype_and_colour_conversions_give_the_same_result(renderer: UltrasoundRenderer) -> None:
    img, _ = renderer.render([0.001, -0.002], rng=np.random.default_rng(8))
    ref = seg(img)
    assert ref.found
    variants = [
        img.astype(np.float64) / 255.0,
        img.astype(np.float32),
        img.astype(np.uint16) * 257,
        np.dstack([img, img, img]),
        np.dstack([img, img, img, np.full_like(img, 255)]),
        img[:, :, None],
        img.tolist(),
        np.asfortranarray(img),
    ]
    for v in variants:
        det = seg(v)  # type: ignore[arg-type]
        assert det.found and (det.x_px, det.y_px) == (ref.x_px, ref.y_px)


def test_odd_inputs_do_not_raise() -> None:
    nan_img = np.full((480, 640), np.nan)
    assert seg(nan_img).reason == "blank frame"
    assert seg(np.zeros((480, 640), bool)).reason == "blank frame"
    assert seg(np.ones((480, 640), bool)).reason == "saturated frame"
    assert seg(np.full((480, 640), -5.0)).reason == "blank frame"
    assert as_gray_u8(np.array([[300, 0]], np.int32)).tolist() == [[255, 0]]


@pytest.mark.parametrize("shape", [(10,), (5, 5, 2), (2, 3, 4, 5), (4, 4, 5), ()])
def test_wrong_shape_is_a_clear_error(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match=r"image: expected shape .*got " + str(shape).replace("(", r"\(").replace(")", r"\)")):
        seg(np.zeros(shape, np.uint8))


def test_non_numeric_dtype_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="numeric dtype"):
        seg(np.full((20, 20), "a"))


def test_wrong_pixel_spacing_reports_radius_out_of_band(renderer: UltrasoundRenderer) -> None:
    img, truth = renderer.render([0.0, 0.002], rng=np.random.default_rng(12))
    us_wrong = dataclasses.replace(US, pixel_spacing=US.pixel_spacing / 2)  # expects 42 px
    det = segment_tip(img, SEG, us_wrong, R_SHEATH)
    assert not det.found and det.reason == "radius out of band"
    assert det.radius_px == pytest.approx(truth.radius_px, abs=3.0)


def test_early_stop_gives_the_same_answer_with_fewer_hypotheses(renderer: UltrasoundRenderer) -> None:
    img, truth = renderer.render([0.001, 0.003], rng=np.random.default_rng(13))
    full = segment_tip(img, dataclasses.replace(SEG, early_stop=0.0), US, R_SHEATH,
                       window_center_px=truth.tip_px)
    early = segment_tip(img, dataclasses.replace(SEG, early_stop=0.999), US, R_SHEATH,
                        window_center_px=truth.tip_px)
    assert full.found and early.found and full.window and early.window
    assert np.hypot(full.x_px - early.x_px, full.y_px - early.y_px) < 0.2
    assert full.ransac_px is not None and len(full.ransac_px) == 3
    assert full.hypotheses == SEG.iterations > early.hypotheses > 0


@settings(max_examples=40, deadline=None)
@given(
    h=st.integers(1, 300), w=st.integers(1, 400), seed=st.integers(0, 2**16),
    kind=st.sampled_from(["uint8", "float", "uint16", "bgr", "sparse"]),
)
def test_never_raises_for_any_image_of_a_valid_shape(h: int, w: int, seed: int, kind: str) -> None:
    rng = np.random.default_rng(seed)
    if kind == "uint8":
        img = rng.integers(0, 256, (h, w), dtype=np.uint8)
    elif kind == "float":
        img = rng.normal(0.5, 2.0, (h, w))
    elif kind == "uint16":
        img = rng.integers(0, 65536, (h, w), dtype=np.uint16)
    elif kind == "bgr":
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    else:
        img = (rng.random((h, w)) > 0.97).astype(np.uint8) * 255
    det = segment_tip(img, SEG, US, R_SHEATH, window_center_px=[w / 2, h / 2])
    assert det.found or det.reason in REASONS
    assert det.timings["total"] >= 0
