"""``--backend fake-serial`` and ``--backend serial``: the real Elmo driver over real pyserial
ports (ptys) to fake drives, the simulator's physics and ultrasound behind them, the loop on
top; and the serial builder's start-up errors."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pyigtl
import pytest

from rads_core.config import RadsConfig, replace
from rads_core.hardware import Actuators, BeatSource, DriveFault, FrameSource
from rads_core.kinematics import SheathGeometry, input_from_pulleys, input_to_tip
from rads_core.plant import stage_setpoint
from rads_core.segmentation import segment_tip
from rads_core.ultrasound import px_from_m
from server.backends import BUILDERS, Backend, build_fake_serial_backend, build_serial_backend
from server.clock import MonotonicClock, SimClock
from server.commands import SetTrajectory, SetValveCompensation, Start
from server.hardware.backend import ActuatorFault, ElmoActuators, axis_specs
from server.hardware.fake_elmo import FakeElmoDrive
from server.igtl import IgtlError, IgtlServer
from server.loop import ControlService

RADIUS = 0.006
SPEED = 0.002


@pytest.fixture
def positions_cfg(cfg: RadsConfig) -> RadsConfig:
    """Noisy positions instead of rendered frames (fast)."""
    return replace(cfg, plant={"use_images": False})


@pytest.fixture
def fake_serial(positions_cfg: RadsConfig) -> Iterator[tuple[Backend, SimClock]]:
    clock = SimClock(0.0)
    backend = build_fake_serial_backend(positions_cfg, clock, seed=0)
    yield backend, clock
    backend.close()


def test_builders_are_registered() -> None:
    assert BUILDERS["fake-serial"] is build_fake_serial_backend
    assert BUILDERS["serial"] is build_serial_backend


def test_fake_serial_backend_is_the_real_driver_on_ptys(fake_serial: tuple[Backend, SimClock]) -> None:
    backend, clock = fake_serial
    assert backend.name == "fake-serial"
    assert isinstance(backend.actuators, ElmoActuators)
    assert isinstance(backend.actuators, Actuators)
    assert isinstance(backend.frames, FrameSource) and isinstance(backend.beats, BeatSource)
    ports = [d._port.port for d in backend.actuators.drives]
    assert all(p.startswith("/dev/pts/") for p in ports)
    assert ports == [f.port for f in backend.world.fake_drives]


def test_setpoints_move_the_simulated_plant(fake_serial: tuple[Backend, SimClock], positions_cfg: RadsConfig) -> None:
    backend, clock = fake_serial
    act = backend.actuators
    act.enable()
    assert backend.world.enabled
    q = np.array([0.2, -0.1, 0.003])
    act.servo_jp(q)
    assert [f.log[-2:] for f in backend.world.fake_drives][2] == ["PA=3000", "BG"]
    clock.sleep_until(clock.now() + 1.0)
    truth = backend.truth()
    specs = axis_specs(positions_cfg)
    np.testing.assert_allclose(truth["motor"], q, atol=max(s.scale.resolution for s in specs),
                               err_msg=f"world enabled={backend.world.enabled} stats={backend.world.stats} "
                                       f"logs={[f.log for f in backend.world.fake_drives]} errors={[f.errors for f in backend.world.fake_drives]}")
    # the driver reads back what the plant did, quantised to encoder counts
    np.testing.assert_allclose(act.measured_jp(), truth["motor"], atol=1e-4)
    # the tip the drives imply: bent towards +x, -y
    assert truth["tip"][0] > 0 and truth["tip"][1] < 0


def test_frames_show_the_tip_the_fake_drives_imply(cfg: RadsConfig) -> None:
    clock = SimClock(0.0)
    backend = build_fake_serial_backend(replace(cfg, plant={"dropout_rate": 0.0}), clock, seed=3)
    try:
        geom = SheathGeometry.from_config(cfg.geometry)
        psi = np.array([0.15, 0.1])
        p_z = float(input_to_tip(geom, input_from_pulleys(geom, psi, "curvature"), "curvature")[2])
        backend.actuators.enable()
        # the stage keeps the bent tip in the image plane, as the loop does
        backend.actuators.servo_jp(np.array([psi[0], psi[1], stage_setpoint(geom, p_z)]))
        clock.sleep_until(1.0)
        frame = backend.frames.latest()
        assert frame is not None and frame.image.shape == (cfg.ultrasound.height_px, cfg.ultrasound.width_px)
        assert abs(frame.out_of_plane_m) < 0.5e-3
        truth_xy = np.asarray(frame.truth_tip_m)
        assert np.linalg.norm(truth_xy) > 0.004  # really bent, not the straight pose
        # the frame shows the tip of the plant the fake drives moved (at rest by now)
        np.testing.assert_allclose(truth_xy, backend.truth()["tip"][:2], atol=1e-5)
        # ... and the segmentation finds it there (searching around it, as the loop does)
        det = segment_tip(frame.image, cfg.segmentation, cfg.ultrasound, cfg.geometry.sheath_radius,
                          window_center_px=px_from_m(cfg.ultrasound, truth_xy), seed=0)
        assert det.found, det.reason
        assert np.hypot(det.x_m - truth_xy[0], det.y_m - truth_xy[1]) < 0.5e-3
    finally:
        backend.close()


def _tracking_run(backend: Backend, clock: SimClock, cfg: RadsConfig, n: int) -> tuple[ControlService, list]:
    svc = ControlService(cfg, backend.actuators, backend.frames, clock=clock, beats=backend.beats,
                         truth=backend.truth)
    for c in (SetValveCompensation(False), SetTrajectory("circle", radius=RADIUS, speed=SPEED), Start(source="test")):
        assert svc.submit(c).accepted
    snaps = [svc.run_steps(1) for _ in range(n)]
    return svc, snaps


@pytest.mark.parametrize("images", [False, True], ids=["positions", "images"])
def test_loop_tracks_a_circle_on_fake_serial(cfg: RadsConfig, images: bool) -> None:
    """One revolution of the paper's circle (6 mm at 2 mm/s), simulated time; with images the
    frames are rendered from the fake drives' positions and segmented by the loop."""
    rcfg = replace(cfg, plant={"use_images": images})
    clock = SimClock(0.0)
    backend = build_fake_serial_backend(rcfg, clock, seed=0)
    skip = 50
    n = skip + int(round(2 * np.pi * RADIUS / SPEED / rcfg.loop.period))  # one revolution
    try:
        svc, snaps = _tracking_run(backend, clock, rcfg, n)
        svc.stop()
    finally:
        backend.close()
    if images:
        assert sum(s.measured is not None for s in snaps) > 0.8 * n  # the loop segmented the frames
    assert {s.mode for s in snaps} == {"tracking"}, [t for s in snaps[-1:] for t in s.transitions]
    tips = np.array([s.truth["tip"][:2] for s in snaps[skip:]])
    desired = np.array([s.desired for s in snaps[skip:]])
    err = np.linalg.norm(tips - desired, axis=1)
    assert err.mean() < 0.3e-3, f"mean error {err.mean() * 1e3:.3f} mm"
    # the tip really went round the 6 mm circle
    assert np.ptp(tips[:, 0]) > 1.8 * RADIUS * 0.95 and np.ptp(tips[:, 1]) > 1.8 * RADIUS * 0.95
    # ... driven through the serial protocol
    log = backend.world.fake_drives[0].log
    assert log.count("BG") > n // 2 and log.count("PX") >= n


def test_drive_that_stops_answering_faults_the_loop(fake_serial: tuple[Backend, SimClock], positions_cfg: RadsConfig) -> None:
    backend, clock = fake_serial
    svc, snaps = _tracking_run(backend, clock, positions_cfg, 20)
    assert snaps[-1].mode == "tracking"
    fakes = backend.world.fake_drives
    fakes[1].misbehave("silent")
    snaps = [svc.run_steps(1) for _ in range(3)]
    svc.stop()
    assert snaps[-1].mode == "fault"
    assert any("pulley_y" in f for f in snaps[-1].faults + snaps[-1].events)
    assert not fakes[0].motor_on and not fakes[2].motor_on
    assert not backend.world.enabled  # the plant's drives are off too


def test_world_drive_disconnect_reaches_the_driver_as_a_timeout(fake_serial: tuple[Backend, SimClock]) -> None:
    backend, clock = fake_serial
    act = backend.actuators
    act.enable()
    backend.world.inject("drive_disconnect", duration=1.0)
    with pytest.raises(ActuatorFault, match="not answering"):
        act.measured_jp()
    assert backend.world.fake_drives[0].errors  # the fake saw the plant's DriveFault
    clock.sleep_until(clock.now() + 2.0)
    backend.truth()  # integrate the jump in simulated time outside the drives' replies
    act.enable()  # the window is over: re-enable works
    assert act.enabled


# ------------------------------------------------------------------------------ serial


def test_serial_backend_missing_port_is_a_clear_error_at_start(cfg: RadsConfig) -> None:
    bad = replace(cfg, hardware={"port_pulley_x": "/dev/rads-missing-x"})
    with pytest.raises(ActuatorFault, match="drive pulley_x: cannot open serial port '/dev/rads-missing-x'"):
        build_serial_backend(bad, MonotonicClock())


def test_serial_backend_refuses_a_simulated_clock(cfg: RadsConfig) -> None:
    with pytest.raises(ValueError, match="real clock"):
        build_serial_backend(cfg, SimClock(0.0))


@pytest.fixture
def pty_drives() -> Iterator[list[FakeElmoDrive]]:
    fakes = [FakeElmoDrive(name=f"fake-{i}") for i in range(3)]
    yield fakes
    for f in fakes:
        f.close()


def _serial_cfg(cfg: RadsConfig, fakes: list[FakeElmoDrive], device: str) -> RadsConfig:
    return replace(cfg, hardware={"port_pulley_x": fakes[0].port, "port_pulley_y": fakes[1].port,
                                  "port_stage": fakes[2].port, "capture_device": device})


def test_serial_backend_end_to_end_with_plus_frames(cfg: RadsConfig, pty_drives: list[FakeElmoDrive]) -> None:
    """Configured ports (ptys here) + frames from a PLUS-like OpenIGTLink server."""
    plus = IgtlServer("127.0.0.1", 0)
    plus.start()
    try:
        scfg = _serial_cfg(cfg, pty_drives, f"igtl://127.0.0.1:{plus.bound_port}")
        backend = build_serial_backend(scfg, MonotonicClock())
        try:
            act = backend.actuators
            act.enable()
            assert all(f.motor_on for f in pty_drives)
            act.servo_jp([0.01, 0.0, 0.001])
            assert pty_drives[2].log[-2:] == ["PA=1000", "BG"]
            img = np.full((48, 64), 77, np.uint8)
            deadline = time.monotonic() + 10.0
            frame = None
            while frame is None and time.monotonic() < deadline:
                plus.send_message(pyigtl.ImageMessage(img[np.newaxis], device_name="Image_Reference"), wait=False)
                time.sleep(0.02)
                frame = backend.frames.latest()
            assert frame is not None
            np.testing.assert_array_equal(frame.image, img)
        finally:
            backend.close()
        assert not any(f.motor_on for f in pty_drives)  # close switches the motors off
    finally:
        plus.stop()


def test_serial_backend_missing_frame_device_closes_the_drives(cfg: RadsConfig, pty_drives: list[FakeElmoDrive]) -> None:
    probe = IgtlServer("127.0.0.1", 0)
    port = probe.bound_port
    probe.stop()
    scfg = _serial_cfg(cfg, pty_drives, f"igtl://127.0.0.1:{port}")
    with pytest.raises(IgtlError, match="no OpenIGTLink server"):
        build_serial_backend(scfg, MonotonicClock())
    assert pty_drives[0].log[-1] == "MO=0"  # the drives were switched off and released


def test_drive_fault_is_a_drivefault_for_the_loop() -> None:
    assert issubclass(ActuatorFault, DriveFault)


def _write_video(path: str, n: int, size: tuple[int, int] = (160, 120)) -> None:
    import cv2

    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 25.0, size)
    assert writer.isOpened()
    for k in range(n):
        img = np.full((size[1], size[0], 3), 40 + 4 * k, np.uint8)
        writer.write(img)
    writer.release()


def test_serial_backend_with_opencv_capture_and_stall_fault(cfg: RadsConfig, pty_drives: list[FakeElmoDrive],
                                                           tmp_path) -> None:
    """A video file as the capture device: frames arrive resized to [ultrasound]; when the
    stream stops, latest() raises FrameStall (the loop's fault), it does not hang."""
    from server.hardware.stall import FrameStall

    video = str(tmp_path / "grab.avi")
    _write_video(video, 10)
    scfg = replace(_serial_cfg(cfg, pty_drives, video), supervisor={"frame_timeout": 0.05})
    backend = build_serial_backend(scfg, MonotonicClock())
    try:
        frame = backend.frames.latest()
        assert frame is not None
        assert frame.image.shape == (cfg.ultrasound.height_px, cfg.ultrasound.width_px)
        deadline = time.monotonic() + 20.0
        with pytest.raises(FrameStall, match=f"capture device '{video}' stalled: no new frame"):
            while time.monotonic() < deadline:
                backend.frames.latest()
                time.sleep(0.01)
    finally:
        backend.close()


def test_serial_backend_missing_capture_device_is_a_clear_error(cfg: RadsConfig, pty_drives: list[FakeElmoDrive],
                                                               tmp_path) -> None:
    from server.capture import CaptureError

    scfg = _serial_cfg(cfg, pty_drives, str(tmp_path / "no-such-grabber.avi"))
    with pytest.raises(CaptureError, match="no-such-grabber"):
        build_serial_backend(scfg, MonotonicClock())
    assert pty_drives[1].log[-1] == "MO=0"


def test_stall_guard_raises_only_after_the_timeout() -> None:
    from rads_core.hardware import Frame
    from server.hardware.stall import FrameStall, StallGuard

    class Source:
        frame: Frame | None = None
        error = "read failed"

        def latest(self) -> Frame | None:
            return self.frame

        def close(self) -> None:
            pass

    t = [0.0]
    src = Source()
    guard = StallGuard(src, "grabber", 1.0, lambda: t[0])
    assert isinstance(guard, FrameSource)
    t[0] = 0.9
    assert guard.latest() is None
    src.frame = Frame(np.zeros((2, 2), np.uint8), 0.9, 0)
    t[0] = 1.5
    assert guard.latest() is src.frame  # a new frame resets the timer
    t[0] = 2.4
    assert guard.latest() is src.frame
    t[0] = 2.6
    with pytest.raises(FrameStall, match=r"grabber stalled: no new frame for 1\.10 s \(limit 1 s\); last error: read failed"):
        guard.latest()
    t[0] = 3.0
    assert guard.latest() is src.frame  # reported once per stall
    src.frame = Frame(np.zeros((2, 2), np.uint8), 3.0, 1)
    assert guard.latest() is src.frame  # a new frame re-arms the guard
    t[0] = 4.5
    with pytest.raises(FrameStall):
        guard.latest()
