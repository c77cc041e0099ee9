"""Tests of the simulation world (rads_core.sim): protocols, frames, delay, faults."""

from __future__ import annotations

import numpy as np
import pytest

from rads_core.config import RadsConfig, replace
from rads_core.hardware import Actuators, BeatSource, DriveFault, FrameSource
from rads_core.kinematics import SheathGeometry, input_from_tip, input_to_pulleys
from rads_core.segmentation import segment_tip
from rads_core.sim import FAULT_KINDS, SimFrame, SimWorld

T = 0.04
GEOM = SheathGeometry()


class Clock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _world(seed: int = 0, **sections: dict) -> tuple[SimWorld, Clock]:
    plant = {"use_images": False, **sections.pop("plant", {})}
    cfg = replace(RadsConfig(), plant=plant, **sections)
    clock = Clock()
    return SimWorld(cfg, clock, seed=seed), clock


def _pulleys(x: float, y: float) -> np.ndarray:
    return input_to_pulleys(GEOM, input_from_tip(GEOM, np.array([x, y]), "curvature"), "curvature")


def _run(world: SimWorld, clock: Clock, n: int = 60) -> list[tuple]:
    out = []
    world.enable()
    for k in range(n):
        clock.t = k * T
        f = world.latest()
        psi = _pulleys(5e-3 * np.sin(k * 0.15), 4e-3 * np.cos(k * 0.1))
        world.servo_jp(np.r_[psi, 0.0])
        tr = world.truth()
        out.append((
            None if f is None else f.index,
            None if f is None or f.position_m is None else tuple(f.position_m),
            tuple(tr["tip"]), tuple(tr["valve"]), world.last_beat(),
        ))
    return out


def test_world_implements_the_hardware_protocols() -> None:
    world, _ = _world()
    assert isinstance(world, Actuators)
    assert isinstance(world, FrameSource)
    assert isinstance(world, BeatSource)


def test_determinism_for_a_fixed_seed() -> None:
    a = _run(*_world(seed=7, heart={"noise": 2e-4, "beat_variability": 0.1}))
    b = _run(*_world(seed=7, heart={"noise": 2e-4, "beat_variability": 0.1}))
    c = _run(*_world(seed=8, heart={"noise": 2e-4, "beat_variability": 0.1}))
    assert a == b
    assert a != c


def test_frame_delay_equals_config() -> None:
    for delay in (0.2, 0.1):
        world, clock = _world(ultrasound={"delay": delay})
        seen = 0
        for k in range(1, 200):
            clock.t = k * 0.013  # off the frame grid on purpose
            f = world.latest()
            if f is None:
                assert clock.t < delay
                continue
            seen += 1
            age = clock.t - f.t_exposure
            assert delay - 1e-9 <= age < delay + world.frame_period + 1e-9
            assert f.t_exposure == pytest.approx(f.index * world.frame_period)
        assert seen > 150


def test_dropout_rate_roughly_as_configured() -> None:
    world, clock = _world(plant={"dropout_rate": 0.3})
    n, missing = 0, 0
    last = -1
    for k in range(600):
        clock.t = k * T
        f = world.latest()
        if f is not None and f.index != last:
            last = f.index
            n += 1
            missing += f.position_m is None
    assert n > 550
    assert 0.24 < missing / n < 0.36  # binomial std ~0.019


def test_position_frames_carry_noisy_true_tip() -> None:
    world, clock = _world(seed=3)
    world.enable()
    world.servo_jp(np.r_[_pulleys(3e-3, -2e-3), 0.0])
    errs = []
    for k in range(10, 80):
        clock.t = k * T
        f = world.latest()
        assert isinstance(f, SimFrame) and f.image.size == 0
        if f.position_m is not None:
            errs.append(f.position_m - f.truth_tip_m)
    errs_arr = np.array(errs)
    std = world.cfg.plant.position_noise
    assert 0.5 * std < errs_arr.std() < 2.5 * std
    assert np.linalg.norm(errs_arr.mean(axis=0)) < std


def test_image_frames_render_the_true_tip() -> None:
    cfg = RadsConfig()
    clock = Clock()
    world = SimWorld(cfg, clock, seed=2)
    world.enable()
    world.servo_jp(np.r_[_pulleys(4e-3, 3e-3), 0.0])
    clock.t = 1.0
    f = world.latest()
    assert f is not None and f.image.shape == (cfg.ultrasound.height_px, cfg.ultrasound.width_px)
    assert f.image.dtype == np.uint8 and f.position_m is None
    det = segment_tip(f.image, cfg.segmentation, cfg.ultrasound, cfg.geometry.sheath_radius,
                      rng=np.random.default_rng(0))
    assert det.found
    assert np.hypot(det.x_m - f.truth_tip_m[0], det.y_m - f.truth_tip_m[1]) < 0.5e-3
    assert world.latest() is f  # same newest frame: the cached object, not re-rendered


def test_actuators_enable_disable_and_close() -> None:
    world, clock = _world()
    q = np.array([0.2, -0.1, 0.002])
    world.servo_jp(q)  # disabled: ignored
    assert world.stats["ignored_commands"] == 1
    clock.t = 0.5
    np.testing.assert_array_equal(world.measured_jp(), np.zeros(3))
    world.enable()
    assert world.enabled
    world.servo_jp(q)
    clock.t = 1.0
    np.testing.assert_allclose(world.measured_jp(), q, atol=1e-6)
    world.disable()
    held = world.measured_jp()
    world.servo_jp(np.zeros(3))
    clock.t = 1.5
    np.testing.assert_array_equal(world.measured_jp(), held)
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        world.enable()
        world.servo_jp(np.zeros(2))
    world.close()
    world.disable()  # never raises
    with pytest.raises(DriveFault):
        world.measured_jp()


def test_beats_and_truth() -> None:
    world, clock = _world(heart={"rate_scale": 1.2})
    assert world.last_beat() == 0.0
    clock.t = 3.0
    beats = world.heart.beat_times(3.0)
    assert world.last_beat() == pytest.approx(beats[-1])
    np.testing.assert_allclose(np.diff(beats), world.valve_model.period / 1.2)
    tr = world.truth()
    assert set(tr) >= {"tip", "valve", "stage_z", "out_of_plane", "t"}
    assert tr["tip"].shape == (3,) and tr["valve"].shape == (2,)
    np.testing.assert_allclose(tr["valve"], world.heart.position(3.0))
    assert abs(tr["out_of_plane"]) < 1e-12  # straight, stage 0: in the calibrated plane


def test_drive_disconnect_fault_window() -> None:
    world, clock = _world()
    world.enable()
    world.inject("drive_disconnect", start=0.2, duration=0.3)
    clock.t = 0.1
    world.measured_jp()
    clock.t = 0.3
    with pytest.raises(DriveFault):
        world.servo_jp(np.zeros(3))
    with pytest.raises(DriveFault):
        world.measured_jp()
    clock.t = 0.6
    world.measured_jp()


def _frames(world: SimWorld, clock: Clock, t0: float, t1: float) -> list[SimFrame]:
    out: list[SimFrame] = []
    for k in range(int(round(t0 / T)), int(round(t1 / T))):
        clock.t = k * T
        f = world.latest()
        if f is not None and (not out or f.index != out[-1].index):
            out.append(f)
    return out


def test_frame_faults() -> None:
    world, clock = _world(plant={"dropout_rate": 0.0})
    world.enable()
    world.servo_jp(np.r_[_pulleys(2e-3, 2e-3), 0.0])
    _frames(world, clock, 0.0, 1.0)
    world.inject("frame_drop", frames=5)
    frames = _frames(world, clock, 1.0, 2.0)
    gaps = np.diff([f.index for f in frames])
    assert gaps.max() == 6  # five frames never delivered
    world.inject("dropout", frames=3)
    frames = _frames(world, clock, 2.0, 3.0)
    assert sum(f.position_m is None for f in frames) == 3
    assert all("dropout" in f.fault for f in frames if f.position_m is None)
    world.inject("decoy", frames=2, xy_m=(-5e-3, 5e-3))
    frames = _frames(world, clock, 3.0, 4.0)
    decoys = [f for f in frames if "decoy" in f.fault]
    assert len(decoys) == 2
    for f in decoys:
        np.testing.assert_allclose(f.position_m, [-5e-3, 5e-3])
    world.inject("frozen", frames=4)
    frames = _frames(world, clock, 4.0, 5.0)
    frozen = [f for f in frames if "frozen" in f.fault]
    assert len(frozen) == 4
    assert len({tuple(f.position_m) for f in frozen}) == 1
    assert len({f.index for f in frozen}) == 4
    world.inject("delay_spike", frames=3, extra_delay=0.2)
    clock.t = 5.0
    ages = []
    for k in range(125, 150):
        clock.t = k * T
        f = world.latest()
        ages.append(clock.t - f.t_exposure)
    # the spiked frames arrive after newer ones: the delivered frame ages by 3 periods
    assert max(ages) == pytest.approx(world.cfg.ultrasound.delay + 3 * T)


def test_blank_saturated_noise_images() -> None:
    cfg = replace(RadsConfig(), plant={"dropout_rate": 0.0})
    clock = Clock()
    world = SimWorld(cfg, clock, seed=1)
    clock.t = 1.0
    for kind, check in (("blank", lambda im: im.max() == 0), ("saturated", lambda im: im.min() == 255),
                        ("noise", lambda im: 100 < im.mean() < 155)):
        world.inject(kind, frames=1)
        t_start = clock.t
        seen = False
        for k in range(1, 15):
            clock.t = t_start + k * T
            f = world.latest()
            if kind in f.fault:
                assert check(f.image)
                seen = True
        assert seen, kind
        world.clear()


def test_inject_rejects_bad_requests() -> None:
    world, _ = _world()
    with pytest.raises(ValueError, match="kind"):
        world.inject("earthquake")
    with pytest.raises(ValueError, match="unknown parameter"):
        world.inject("dropout", extra_delay=1.0)
    with pytest.raises(ValueError, match="xy_m"):
        world.inject("decoy", xy_m=(1.0,))
    with pytest.raises(ValueError, match="duration or frames"):
        world.inject("dropout", duration=1.0, frames=2)
    assert set(FAULT_KINDS) >= {"dropout", "drive_disconnect", "decoy"}
    fid = world.inject("blank")
    assert world.active_faults() == ["blank"]
    world.clear(fid)
    assert world.active_faults() == []


def test_time_origin_is_the_clock_at_construction() -> None:
    cfg = replace(RadsConfig(), plant={"use_images": False})
    clock = Clock(1000.0)  # e.g. a monotonic clock
    world = SimWorld(cfg, clock, seed=0)
    clock.t = 1000.5
    f = world.latest()
    assert f is not None and f.t_exposure == pytest.approx(1000.0 + f.index * world.frame_period)
    assert 1000.5 - f.t_exposure >= cfg.ultrasound.delay - 1e-9
    assert world.last_beat() == pytest.approx(1000.0)
    assert world.truth()["t"] == 1000.5


def test_calls_from_another_thread_are_serialised() -> None:
    import threading

    world, clock = _world()
    world.enable()
    errors: list[BaseException] = []

    def reader() -> None:
        try:
            for _ in range(300):
                tr = world.truth()
                assert np.all(np.isfinite(tr["tip"]))
                world.active_faults()
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    th = threading.Thread(target=reader)
    th.start()
    for k in range(300):
        clock.t = k * T
        world.latest()
        world.servo_jp(np.r_[_pulleys(3e-3 * np.sin(k * 0.1), 0.0), 0.0])
    th.join()
    assert not errors, errors
    assert world.stats["frames_exposed"] == int(round(299 * T / world.frame_period)) + 1
