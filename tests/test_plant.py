"""Tests of the simulated plant (rads_core.plant)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rads_core.config import LimitsConfig, PlantConfig
from rads_core.kinematics import SheathGeometry, input_from_tip, input_to_pulleys, input_to_tip
from rads_core.plant import SimulatedPlant, stage_setpoint, true_geometry, z_plane

GEOM = SheathGeometry()
DT = 0.002


def _ideal() -> PlantConfig:
    return PlantConfig(
        backlash=(0.0, 0.0), mismatch_arc=0.0, mismatch_link=0.0, mismatch_tendon=0.0, crosstalk=0.0
    )


def _settle(plant: SimulatedPlant, seconds: float = 0.5) -> None:
    for _ in range(int(seconds / DT)):
        plant.step(DT)


@settings(max_examples=25, deadline=None)
@given(
    targets=st.lists(
        st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-0.08, 0.08)),
        min_size=1, max_size=6,
    ),
    steps=st.integers(5, 60),
)
def test_motors_respect_speed_acceleration_and_travel(targets, steps) -> None:
    cfg, lim = PlantConfig(), LimitsConfig()
    plant = SimulatedPlant(GEOM, cfg, lim)
    vmax = np.array([cfg.motor_speed_max, cfg.motor_speed_max, lim.stage_speed_max])
    amax = np.array([cfg.motor_accel_max, cfg.motor_accel_max, lim.stage_accel_max])
    v_prev = plant.velocity.copy()
    for q in targets:
        plant.command(np.array(q))
        assert abs(plant.setpoint[2]) <= lim.stage_travel
        for _ in range(steps):
            m_prev = plant.motor.copy()
            plant.step(DT)
            v = (plant.motor - m_prev) / DT
            assert np.all(np.abs(v) <= vmax * (1 + 1e-9))
            assert np.all(np.abs(plant.velocity - v_prev) <= amax * DT * (1 + 1e-9) + 1e-12)
            assert abs(plant.motor[2]) <= lim.stage_travel + 1e-15
            v_prev = plant.velocity.copy()


def test_motor_reaches_setpoint_without_large_overshoot() -> None:
    plant = SimulatedPlant(GEOM, PlantConfig(), LimitsConfig())
    q = np.array([0.5, -0.3, 0.01])
    plant.command(q)
    peak = np.zeros(3)
    for _ in range(500):
        plant.step(DT)
        peak = np.maximum(peak, np.abs(plant.motor))
    np.testing.assert_allclose(plant.motor, q, atol=1e-6)
    assert np.all(peak <= np.abs(q) * 1.01 + 1e-9)


def test_speed_limit_governs_a_long_move() -> None:
    cfg = PlantConfig(motor_speed_max=2.0)
    plant = SimulatedPlant(GEOM, cfg, LimitsConfig())
    plant.command(np.array([1.0, 0.0, 0.0]))
    _settle(plant, 0.25)
    # 0.25 s at <= 2 rad/s cannot get further than 0.5 rad
    assert 0.3 < plant.motor[0] <= 0.5 + 1e-12


@settings(max_examples=40, deadline=None)
@given(
    motion=st.lists(st.floats(-0.5, 0.5), min_size=1, max_size=30),
    width=st.floats(0.0, 0.2),
)
def test_backlash_play_invariants(motion, width) -> None:
    # fast motors: each setpoint is reached within the 20 substeps
    cfg = PlantConfig(backlash=(width, 0.0), motor_speed_max=1000.0, motor_accel_max=1e5, motor_lag=0.0)
    plant = SimulatedPlant(GEOM, cfg, LimitsConfig())
    for m in motion:
        before, start = plant.tendon[0], plant.motor[0]
        plant.command(np.array([m, 0.0, 0.0]))
        plant.run(20, DT)
        assert plant.motor[0] == pytest.approx(m, abs=1e-9)
        assert abs(plant.tendon[0] - plant.motor[0]) <= width / 2 + 1e-12
        if max(abs(before - start), abs(before - m)) <= width / 2 - 1e-6:
            # the motor moved inside the dead band around the tendon: nothing moved
            assert plant.tendon[0] == before
        assert plant.tendon[1] == plant.motor[1]  # zero play on y


def test_backlash_dead_band_on_reversal() -> None:
    width = 0.04
    plant = SimulatedPlant(GEOM, PlantConfig(backlash=(width, width)), LimitsConfig())
    plant.command(np.array([0.2, 0.0, 0.0]))
    _settle(plant)
    # (the accel-limited profile may overshoot by a fraction of a milliradian)
    np.testing.assert_allclose(plant.tendon[0], 0.2 - width / 2, atol=5e-4)
    tendon_before = plant.tendon[0]
    tip_before = plant.tip_sheath()
    # reverse by less than the play: the tendon (and the tip) do not move
    plant.command(np.array([0.2 - 0.8 * width, 0.0, 0.0]))
    _settle(plant)
    assert plant.tendon[0] == tendon_before
    np.testing.assert_allclose(plant.tip_sheath(), tip_before, atol=1e-15)
    # beyond the play the tendon follows with the offset +w/2
    plant.command(np.array([0.1, 0.0, 0.0]))
    _settle(plant)
    np.testing.assert_allclose(plant.tendon[0], 0.1 + width / 2, atol=5e-4)
    assert plant.tendon[0] - plant.motor[0] == pytest.approx(width / 2, abs=1e-12)


def test_mismatch_makes_true_tip_differ_from_model() -> None:
    u = input_from_tip(GEOM, np.array([8e-3, -4e-3]), "curvature")
    psi = input_to_pulleys(GEOM, u, "curvature")
    ideal = SimulatedPlant(GEOM, _ideal(), LimitsConfig())
    ideal.reset(np.r_[psi, 0.0])
    np.testing.assert_allclose(ideal.tip_sheath(), input_to_tip(GEOM, u, "curvature"), atol=1e-12)
    np.testing.assert_allclose(ideal.model_tip_of_motor(), ideal.tip_sheath(), atol=1e-12)
    real = SimulatedPlant(GEOM, PlantConfig(backlash=(0.0, 0.0)), LimitsConfig())
    real.reset(np.r_[psi, 0.0])
    err = np.linalg.norm(real.tip_sheath()[:2] - input_to_tip(GEOM, u, "curvature")[:2])
    assert 0.1e-3 < err < 1.5e-3, err
    tg = true_geometry(GEOM, PlantConfig())
    assert tg.arc_length == pytest.approx(GEOM.arc_length * 1.03)
    assert tg.link_length == pytest.approx(GEOM.link_length * 1.03)
    assert tg.tendon_offset == pytest.approx(GEOM.tendon_offset * 0.97)


def test_crosstalk_couples_the_tendon_pairs() -> None:
    cfg = PlantConfig(backlash=(0.0, 0.0), mismatch_arc=0.0, mismatch_link=0.0,
                      mismatch_tendon=0.0, crosstalk=0.05)
    plant = SimulatedPlant(GEOM, cfg, LimitsConfig())
    plant.reset(np.array([0.1, 0.0, 0.0]))
    np.testing.assert_allclose(plant.effective_angles, [0.1, 0.005])
    assert plant.tip_sheath()[1] > 1e-5  # only x commanded, y moved
    assert plant.tip_sheath()[0] > 0.0  # +psi_x bends to +x


def test_stage_moves_the_whole_sheath_and_plane_distance() -> None:
    plant = SimulatedPlant(GEOM, PlantConfig(), LimitsConfig())
    assert plant.out_of_plane() == pytest.approx(0.0, abs=1e-15)  # straight: calibrated plane
    plant.command(np.array([0.0, 0.0, 0.004]))
    _settle(plant)
    np.testing.assert_allclose(plant.tip_world()[2] - plant.tip_sheath()[2], 0.004, atol=1e-9)
    assert plant.out_of_plane() == pytest.approx(0.004, abs=1e-9)
    assert z_plane(GEOM, PlantConfig(z_plane_offset=1e-3)) == pytest.approx(
        true_geometry(GEOM, PlantConfig()).straight_length + 1e-3
    )


def test_stage_setpoint_keeps_the_bent_tip_in_plane() -> None:
    plant = SimulatedPlant(GEOM, _ideal(), LimitsConfig())
    u = input_from_tip(GEOM, np.array([9e-3, 0.0]), "curvature")
    p_z = float(input_to_tip(GEOM, u, "curvature")[2])
    assert GEOM.straight_length - p_z > 2e-3  # the bent tip drops by mm
    plant.command(np.r_[input_to_pulleys(GEOM, u, "curvature"), stage_setpoint(GEOM, p_z)])
    _settle(plant)
    assert abs(plant.out_of_plane()) < 1e-8


def test_bad_commands_raise_clear_errors() -> None:
    plant = SimulatedPlant(GEOM, PlantConfig(), LimitsConfig())
    with pytest.raises(ValueError, match=r"q: expected .* shape \(3,\), got shape \(2,\)"):
        plant.command(np.zeros(2))
    with pytest.raises(ValueError, match="q: joint setpoint must be finite"):
        plant.command(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="dt"):
        plant.step(0.0)
