"""OpenIGTLink bridge: a real pyigtl client receives TRANSFORM and IMAGE with correct content;
publishing without a client never blocks; the PLUS frame source reads IMAGE messages."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pyigtl
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rads_core.config import RadsConfig, replace
from rads_core.hardware import Frame, FrameSource
from rads_core.kinematics import SheathGeometry, curvature_from_tip, tip_position_curvature
from rads_core.ultrasound import m_from_px
from server.igtl import (
    IgtlBridge,
    IgtlError,
    IgtlFrameSource,
    IgtlServer,
    image_to_probe_mm,
    tip_to_probe,
)

WAIT = 10.0  # generous bound for the network threads on a loaded machine (not a timing assertion)


def _until(cond: Callable[[], Any], what: str, step: Callable[[], None] | None = None) -> Any:
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        if step is not None:
            step()
        value = cond()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"gave up waiting for {what}")


@pytest.fixture
def bridge(cfg: RadsConfig) -> Iterator[IgtlBridge]:
    b = IgtlBridge(cfg.igtl, cfg.ultrasound, SheathGeometry.from_config(cfg.geometry), port=0)
    yield b
    b.close()


def _image(cfg: RadsConfig, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (cfg.ultrasound.height_px, cfg.ultrasound.width_px), dtype=np.uint8)


def test_client_receives_transform_and_image(bridge: IgtlBridge, cfg: RadsConfig) -> None:
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=bridge.port)
    try:
        _until(lambda: bridge.connected, "the client to connect")
        img = _image(cfg)
        xy = (0.003, -0.004)
        got: dict[str, Any] = {}
        k = [0]

        def step() -> None:
            bridge.publish(xy, Frame(img, t_exposure=1.0, index=k[0]))
            k[0] += 1
            for m in client.get_latest_messages():
                got[m.device_name] = m

        _until(lambda: {"SheathTipToProbe", "Image_Reference"} <= set(got), "both messages", step)
        tf, im = got["SheathTipToProbe"], got["Image_Reference"]
        assert tf.message_type == "TRANSFORM" and im.message_type == "IMAGE"

        # TRANSFORM: tip at (3, -4) mm in the image plane, rotation of the bent tip
        geom = SheathGeometry.from_config(cfg.geometry)
        expected = tip_to_probe(geom, xy)
        np.testing.assert_allclose(tf.matrix[:3, 3], [3.0, -4.0, 0.0], atol=1e-4)
        np.testing.assert_allclose(tf.matrix[:3, :3], expected[:3, :3], atol=1e-6)
        # the tip axis (rotation z column) leans towards the tip offset
        assert tf.matrix[0, 2] > 0 and tf.matrix[1, 2] < 0

        # IMAGE: same pixels, spacing 0.12 mm, pixels where m_from_px puts them
        assert im.image.shape == (1, img.shape[0], img.shape[1])
        np.testing.assert_array_equal(im.image[0], img)
        m = np.asarray(im.ijk_to_world_matrix)
        spacing = cfg.ultrasound.pixel_spacing * 1e3
        np.testing.assert_allclose(np.linalg.norm(m[:3, 0]), spacing, rtol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(m[:3, 1]), spacing, rtol=1e-6)
        for col, row in [(0, 0), (320, 240), (17, 400)]:
            world = m @ np.array([col, row, 0.0, 1.0])
            np.testing.assert_allclose(world[:2], m_from_px(cfg.ultrasound, np.array([col, row])) * 1e3, atol=1e-3)
        assert im.world_coordinate_system == "ras"
    finally:
        client.stop()


def test_device_names_from_config(cfg: RadsConfig) -> None:
    cfg2 = replace(cfg, igtl={"tip_device": "TipToUS", "image_device": "US"})
    b = IgtlBridge(cfg2.igtl, cfg2.ultrasound, SheathGeometry.from_config(cfg2.geometry), port=0)
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=b.port)
    try:
        _until(lambda: b.connected, "the client to connect")
        got: dict[str, Any] = {}
        k = [0]

        def step() -> None:
            b.publish((0.0, 0.0), Frame(_image(cfg2), 0.0, k[0]))
            k[0] += 1
            for m in client.get_latest_messages():
                got[m.device_name] = m

        _until(lambda: {"TipToUS", "US"} <= set(got), "TipToUS and US", step)
        np.testing.assert_allclose(got["TipToUS"].matrix, np.eye(4), atol=1e-6)
    finally:
        client.stop()
        b.close()


def test_publish_without_client_never_queues(bridge: IgtlBridge, cfg: RadsConfig) -> None:
    img = _image(cfg)
    for k in range(2000):
        bridge.publish((0.001, 0.0), Frame(img, 0.0, k))
    _until(lambda: bridge.stats["skipped_no_client"] > 0, "the publisher thread to run")
    assert not bridge.connected
    assert len(bridge._server.outgoing_messages) == 0
    assert bridge.stats["sent_transforms"] == 0 and bridge.stats["sent_images"] == 0
    assert bridge.stats["errors"] == 0


def test_client_disconnect_ends_the_session_and_a_new_client_gets_data(bridge: IgtlBridge) -> None:
    first = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=bridge.port)
    _until(lambda: bridge.connected, "the first client")
    first.stop()
    _until(lambda: not bridge.connected, "the session to end on EOF")
    second = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=bridge.port)
    try:
        _until(lambda: bridge._server.sessions == 2 and bridge.connected, "the second client")
        got: list[Any] = []

        def step() -> None:
            bridge.publish((0.002, 0.001))
            got.extend(second.get_latest_messages())

        _until(lambda: got, "a TRANSFORM on the second client", step)
        np.testing.assert_allclose(got[-1].matrix[:2, 3], [2.0, 1.0], atol=1e-4)
    finally:
        second.stop()


def test_snapshot_listener_uses_estimate_and_frame(bridge: IgtlBridge, cfg: RadsConfig) -> None:
    class Snap:
        estimate = (0.001, 0.002, 0.025)
        frame = Frame(_image(cfg, 3), 0.0, 5)

    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=bridge.port)
    try:
        _until(lambda: bridge.connected, "the client")
        got: dict[str, Any] = {}

        def step() -> None:
            bridge.publish_snapshot(Snap())
            for m in client.get_latest_messages():
                got[m.device_name] = m

        _until(lambda: {"SheathTipToProbe", "Image_Reference"} <= set(got), "both messages", step)
        np.testing.assert_allclose(got["SheathTipToProbe"].matrix[:3, 3], [1.0, 2.0, 0.0], atol=1e-4)
        np.testing.assert_array_equal(got["Image_Reference"].image[0], Snap.frame.image)
    finally:
        client.stop()


def test_port_in_use_is_a_clear_error(bridge: IgtlBridge, cfg: RadsConfig) -> None:
    with pytest.raises(IgtlError, match=f"cannot listen on 127.0.0.1:{bridge.port}"):
        IgtlServer("127.0.0.1", bridge.port)


def test_plus_frame_source(cfg: RadsConfig) -> None:
    """A PLUS-like server sends Image_Reference; the source turns it into Frames."""
    server = IgtlServer("127.0.0.1", 0)
    server.start()
    try:
        t_loop = [100.0]
        src = IgtlFrameSource("127.0.0.1", server.bound_port, clock=lambda: t_loop[0])
        assert isinstance(src, FrameSource)
        _until(lambda: server.is_connected(), "the source to connect")
        assert src.latest() is None
        img = _image(cfg, 1)
        spacing = np.diag([0.2, 0.2, 1.0, 1.0])

        def step() -> None:
            server.send_message(pyigtl.ImageMessage(img[np.newaxis], ijk_to_world_matrix=spacing,
                                                    device_name="Image_Reference"), wait=False)
            server.send_message(pyigtl.ImageMessage(np.zeros((1, 4, 4), np.uint8), device_name="Other"), wait=False)

        frame = _until(src.latest, "a frame from the PLUS server", step)
        np.testing.assert_array_equal(frame.image, img)
        assert frame.t_exposure <= 100.0
        assert src.spacing_mm == pytest.approx((0.2, 0.2))
        # RGB frames are converted to grayscale
        rgb = np.stack([img, img, img], axis=-1)[np.newaxis]
        first = frame.index

        def step_rgb() -> None:
            server.send_message(pyigtl.ImageMessage(rgb, device_name="Image_Reference"), wait=False)

        f2 = _until(lambda: (lambda f: f if f is not None and f.index > first else None)(src.latest()), "an RGB frame", step_rgb)
        np.testing.assert_array_equal(f2.image, img)
        # no new message: the same frame again (never blocks)
        assert src.latest() is f2 or src.latest().index >= f2.index
        src.close()
    finally:
        server.stop()


def test_missing_plus_server_is_a_clear_error() -> None:
    server = IgtlServer("127.0.0.1", 0)  # find a free port, then free it
    port = server.bound_port
    server.stop()
    with pytest.raises(IgtlError, match=f"no OpenIGTLink server at 127.0.0.1:{port}"):
        IgtlFrameSource("127.0.0.1", port, connect_timeout=0.2)


@given(st.floats(-0.008, 0.008), st.floats(-0.008, 0.008))
def test_tip_to_probe_is_a_rigid_transform_pointing_along_the_tip(x: float, y: float) -> None:
    geom = SheathGeometry.from_config(RadsConfig().geometry)
    pose = tip_to_probe(geom, (x, y))
    rot = pose[:3, :3]
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-9)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    np.testing.assert_allclose(pose[:2, 3], [x, y])
    # the tip z axis is the tangent of the link: dp/dl points the same way as the arc's end
    cx, cy = curvature_from_tip(geom, x, y)
    tip = tip_position_curvature(geom, cx, cy)
    lateral = np.hypot(tip[0], tip[1])
    if lateral > 1e-6:
        assert np.dot(rot[:2, 2], tip[:2]) >= 0


def test_image_geometry_matches_m_from_px(cfg: RadsConfig) -> None:
    m = image_to_probe_mm(cfg.ultrasound)
    px = np.array([[0.0, 0.0], [639.0, 479.0], [320.0, 240.0]])
    world = (m @ np.c_[px, np.zeros(3), np.ones(3)].T).T
    np.testing.assert_allclose(world[:, :2], m_from_px(cfg.ultrasound, px) * 1e3, atol=1e-9)
    assert np.linalg.det(m[:3, :3]) > 0


def test_loop_publishes_its_estimate_through_attach_igtl(cfg: RadsConfig) -> None:
    """The control loop (simulated, positions mode) with the bridge attached as a listener:
    the client's TRANSFORM is one of the loop's published estimates, in mm."""
    from server.backends import build_sim_backend
    from server.clock import SimClock
    from server.commands import SetDesired, Start
    from server.igtl import attach_igtl
    from server.loop import ControlService

    assert attach_igtl(cfg, object()) is None  # off by default
    on = replace(cfg, igtl={"enabled": True}, plant={"use_images": False})
    clock = SimClock(0.0)
    backend = build_sim_backend(on, clock, 0)
    svc = ControlService(on, backend.actuators, backend.frames, clock=clock, beats=backend.beats,
                         truth=backend.truth)
    bridge = attach_igtl(on, svc, host="127.0.0.1", port=0)
    assert bridge is not None
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=bridge.port)
    try:
        _until(lambda: bridge.connected, "the client")
        assert svc.submit(SetDesired(0.003, 0.002)).accepted and svc.submit(Start(source="test")).accepted
        estimates: list[np.ndarray] = []
        got: list[Any] = []

        def step() -> None:
            s = svc.run_steps(1)
            estimates.append(np.asarray(s.estimate[:2]) * 1e3)
            got.extend(m for m in client.get_latest_messages() if m.device_name == "SheathTipToProbe")

        _until(lambda: len(estimates) > 60 and got, "TRANSFORMs from the loop", step)
        received = np.asarray(got[-1].matrix)[:2, 3]
        gaps = np.min(np.linalg.norm(np.asarray(estimates) - received, axis=1))
        assert gaps < 1e-3  # mm: float32 on the wire
        assert np.linalg.norm(received) > 1.0  # the tip moved towards (3, 2) mm
    finally:
        client.stop()
        bridge.close()
        svc.stop()
        backend.close()
