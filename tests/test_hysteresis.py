"""Tests of the backlash compensator (eq. 50) and backlash identification."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rads_core.config import HysteresisConfig
from rads_core.hysteresis import (
    BacklashCompensator,
    BacklashIdentificationError,
    backlash_play,
    identify_backlash,
)
from rads_core.kinematics import SheathGeometry, arc_from_pulleys, tip_position

GEOM = SheathGeometry()
DT = 0.04


def _steps(draw_sizes: list[float], signs: list[bool], thr: float) -> np.ndarray:
    steps = np.array([(1 if s else -1) * (thr * DT * 1.01 + m) for m, s in zip(draw_sizes, signs, strict=True)])
    return np.concatenate([[0.0], np.cumsum(steps)])


plays = st.tuples(st.floats(-0.05, 0.05), st.floats(0.0, 0.08)).map(lambda cw: (cw[0] + cw[1] / 2, cw[0] - cw[1] / 2))


@settings(max_examples=150, deadline=None)
@given(
    plays,
    st.lists(st.tuples(st.floats(0.0, 0.1), st.booleans()), min_size=2, max_size=60),
)
def test_eq50_increment_form(play: tuple[float, float], moves: list[tuple[float, bool]]) -> None:
    """Output increments = command increments + sign(dpsi)(alpha+ - alpha-) on reversals only."""
    ap, am = play
    thr = 0.05
    cmd = _steps([m for m, _ in moves], [s for _, s in moves], thr)
    comp = BacklashCompensator(ap, am, thr)
    out = np.array([comp.apply([c], DT)[0] for c in cmd])
    d_cmd, d_out = np.diff(cmd), np.diff(out)
    extra = d_out - d_cmd
    sign = np.sign(d_cmd)
    # first accepted move: from the centre of the play to the contact (half the width)
    assert extra[0] == pytest.approx(sign[0] * (ap - am) / 2, abs=1e-12)
    reversal = sign[1:] != sign[:-1]
    np.testing.assert_allclose(extra[1:][reversal], sign[1:][reversal] * (ap - am), atol=1e-12)
    np.testing.assert_allclose(extra[1:][~reversal], 0.0, atol=1e-12)


@settings(max_examples=150, deadline=None)
@given(
    plays,
    st.lists(st.tuples(st.floats(0.0, 0.1), st.booleans()), min_size=1, max_size=60),
)
def test_compensation_cancels_the_play_exactly(play: tuple[float, float], moves: list[tuple[float, bool]]) -> None:
    """Motor = comp(cmd) driven through the backlash gives psi_e == cmd at every step."""
    ap, am = play
    cmd = _steps([m for m, _ in moves], [s for _, s in moves], 0.05)
    comp = BacklashCompensator(ap, am, 0.05)
    out = np.array([comp.apply([c], DT)[0] for c in cmd])
    psi_e = backlash_play(out, ap, am)
    np.testing.assert_allclose(psi_e, cmd, atol=1e-12)
    uncompensated = backlash_play(cmd, ap, am)
    # without compensation the play shows once the sweep is wide compared with it (a
    # narrow sweep of a few tiny steps can stay inside the play: hypothesis found one)
    if ap - am > 1e-3 and len(moves) > 3 and len({s for _, s in moves}) == 2 and np.ptp(cmd) > 2 * (ap - am):
        assert np.abs(uncompensated - cmd).max() > 0.25 * (ap - am)


def test_threshold_prevents_chatter() -> None:
    comp = BacklashCompensator([0.02, 0.02], [-0.02, -0.02], 0.05)
    comp.apply([0.0, 0.0], DT)
    comp.apply([0.1, 0.1], DT)  # moving up: offset alpha+
    rng = np.random.default_rng(0)
    outs = []
    for _ in range(200):  # dither with speed below the threshold: no switching
        cmd = 0.1 + rng.uniform(-1, 1, 2) * 0.049 * DT / 2
        outs.append(comp.apply(cmd, DT) - cmd)
    np.testing.assert_allclose(outs, 0.02, atol=1e-15)
    np.testing.assert_array_equal(comp.direction, [1.0, 1.0])
    out = comp.apply([0.0, 0.1], DT)  # a fast move down on x only switches x
    np.testing.assert_allclose(out - [0.0, 0.1], [-0.02, 0.02], atol=1e-15)


def test_reset_config_and_validation() -> None:
    comp = BacklashCompensator.from_config(HysteresisConfig())
    np.testing.assert_allclose(comp.width, [0.04, 0.04])
    comp.apply([0.0, 0.0], DT)
    comp.apply([0.2, -0.2], DT)
    np.testing.assert_array_equal(comp.direction, [1, -1])
    comp.reset()
    np.testing.assert_array_equal(comp.direction, [0, 0])
    np.testing.assert_allclose(comp.apply([0.2, -0.2], DT), [0.2, -0.2])
    off = BacklashCompensator.from_config(HysteresisConfig(enabled=False))
    for c in ([0.0, 0.0], [0.3, -0.1], [0.1, 0.2]):
        np.testing.assert_array_equal(off.apply(c, DT), c)
    with pytest.raises(ValueError, match="alpha_minus must be <= alpha_plus \\(pulley 1"):
        BacklashCompensator([0.02, 0.0], [-0.02, 0.01], 0.05)
    with pytest.raises(ValueError, match=r"psi_cmd: expected shape \(2,\), got \(3,\)"):
        comp.apply([0.0, 0.0, 0.0], DT)
    with pytest.raises(ValueError, match="dt: expected a finite value > 0"):
        comp.apply([0.0, 0.0], 0.0)
    with pytest.raises(ValueError, match="velocity_threshold"):
        BacklashCompensator(0.01, -0.01, -1.0)


def test_play_operator_modes() -> None:
    psi = np.array([0.0, 0.1, 0.2, 0.15, 0.1, 0.05, 0.1])
    pe = backlash_play(psi, 0.03, -0.03)
    # start centred (0), positive contact psi - 0.03, free on the way back, negative contact
    np.testing.assert_allclose(pe, [0.0, 0.07, 0.17, 0.17, 0.13, 0.08, 0.08], atol=1e-15)


# ------------------------------------------------- direction detector: reversal deadband

bands = st.floats(1e-4, 0.02)


@settings(max_examples=150, deadline=None)
@given(
    plays,
    bands,
    st.floats(-0.5, 0.5),
    st.sampled_from([-1.0, 1.0]),
    st.floats(0.0, 0.999),
    st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=200),
    st.floats(1e-3, 0.1),
)
def test_noise_within_deadband_never_toggles(
    play: tuple[float, float], band: float, level: float, approach: float,
    fraction: float, unit_noise: list[float], dt: float,
) -> None:
    """Dither of peak-to-peak span below the deadband around a constant command: no chatter.

    Whatever the dither's speed (``dt`` down to 1 ms): the direction set by the approach
    stays, and so does the output offset (the motor never jumps by the play width).
    """
    ap, am = play
    comp = BacklashCompensator(ap, am, 0.0, reversal_deadband=band)
    comp.apply([level - approach * 0.1], dt)
    comp.apply([level], dt)  # approach from below (+1) or above (-1)
    assert comp.direction[0] == approach
    half = 0.5 * fraction * band  # noise in [level - half, level + half]: span <= fraction * band
    offsets = []
    for u in unit_noise:
        cmd = level + half * u
        offsets.append(comp.apply([cmd], dt)[0] - cmd)
        assert comp.direction[0] == approach
    np.testing.assert_allclose(offsets, ap if approach > 0 else am, atol=1e-12)


def test_same_dither_chatters_without_deadband() -> None:
    """The contrast: with no deadband (and no speed gate) the dither toggles every step."""
    comp = BacklashCompensator(0.02, -0.02, 0.0)
    comp.apply([0.0], DT)
    comp.apply([0.1], DT)
    dirs = [comp.apply([0.1 + 0.0004 * (-1) ** k], DT) is not None and comp.direction[0] for k in range(20)]
    assert dirs == [-1.0 if k % 2 else 1.0 for k in range(20)]
    guarded = BacklashCompensator(0.02, -0.02, 0.0, reversal_deadband=0.001)
    guarded.apply([0.0], DT)
    guarded.apply([0.1], DT)
    for k in range(20):
        guarded.apply([0.1 + 0.0004 * (-1) ** k], DT)
        assert guarded.direction[0] == 1.0


@settings(max_examples=200, deadline=None)
@given(
    plays,
    bands,
    st.sampled_from([-1.0, 1.0]),
    st.lists(st.floats(1e-7, 0.05), min_size=1, max_size=40),
    st.lists(st.floats(1e-7, 0.05), min_size=1, max_size=400),
    st.floats(1e-3, 0.1),
)
def test_reversal_switches_within_deadband_of_the_extreme(
    play: tuple[float, float], band: float, sense: float,
    out_steps: list[float], back_steps: list[float], dt: float,
) -> None:
    """A reversal at any speed (steps 1e-7..0.05 rad, i.e. down to 1e-6 rad/s) switches
    on the first sample more than the deadband back from the extreme, never earlier."""
    ap, am = play
    comp = BacklashCompensator(ap, am, 0.0, reversal_deadband=band)
    comp.apply([0.0], dt)
    comp.apply([sense * 2 * band], dt)  # establish the direction ``sense``
    assert comp.direction[0] == sense
    cmd = sense * 2 * band
    for s in out_steps:  # keep going the same way, at any speed
        cmd += sense * s
        comp.apply([cmd], dt)
        assert comp.direction[0] == sense
    extreme = cmd
    assert comp.extreme[0] == pytest.approx(extreme, abs=0.0)
    switched_at = None
    for k, s in enumerate(back_steps):  # then come back, at any speed
        cmd -= sense * s
        comp.apply([cmd], dt)
        beyond = abs(extreme - cmd) > band
        if switched_at is None:
            assert comp.direction[0] == (-sense if beyond else sense), (k, extreme - cmd, band)
            if beyond:
                switched_at = k
                assert comp.extreme[0] == cmd  # the new extreme starts at the switch
    if abs(extreme - cmd) > band:
        assert switched_at is not None


@settings(max_examples=120, deadline=None)
@given(
    plays,
    bands,
    st.floats(0.005, 0.6),
    st.floats(0.005, 5.0),
    st.floats(0.0, 2 * math.pi),
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
    st.integers(0, 2**31 - 1),
)
def test_compensated_sine_sweep_tracks_within_deadband(
    play: tuple[float, float], band: float, amplitude: float, freq: float, phase: float,
    chirp: float, noise_fraction: float, seed: int,
) -> None:
    """Sine sweeps 0.005..5 Hz (optionally chirped up to 3x and with dither up to the
    deadband) through comp + the play: |psi_e - psi_cmd| <= deadband at every sample,
    and exactly 0 whenever the command is at a new extreme of the accepted direction."""
    ap, am = play
    t = np.arange(300) * DT
    f_t = freq * (1.0 + 2.0 * chirp * t / t[-1])  # instantaneous frequency
    cmd = amplitude * np.sin(phase + 2 * np.pi * np.cumsum(f_t) * DT)
    cmd += np.random.default_rng(seed).uniform(-0.5, 0.5, t.size) * noise_fraction * band
    comp = BacklashCompensator(ap, am, 0.0, reversal_deadband=band)
    out = np.empty_like(cmd)
    at_extreme = np.zeros(cmd.shape, dtype=bool)
    for k, c in enumerate(cmd):
        out[k] = comp.apply([c], DT)[0]
        at_extreme[k] = comp.direction[0] != 0 and comp.extreme[0] == c
    psi_e = backlash_play(out, ap, am)
    assert np.max(np.abs(psi_e - cmd)) <= band + 1e-12
    # exact (no lag at all) whenever the command is at a new extreme of the accepted
    # direction, including the sample of each accepted reversal
    np.testing.assert_allclose(psi_e[at_extreme], cmd[at_extreme], atol=1e-12)
    if amplitude > 4 * band:  # a real sweep: the detector has locked on to a direction
        assert at_extreme.any()


def test_velocity_gate_combined_with_deadband() -> None:
    """Both rules together: a switch needs the deadband passed AND a fast enough step."""
    comp = BacklashCompensator(0.02, -0.02, 0.05, reversal_deadband=0.003)  # gate: 0.002 rad/step
    comp.apply([0.0], DT)
    comp.apply([0.1], DT)
    comp.apply([0.0985], DT)  # fast, but only 1.5 mrad back: no switch
    assert comp.direction[0] == 1.0
    for c in (0.0975, 0.0965, 0.0955):  # past the deadband, but slow (1 mrad/step): no switch
        comp.apply([c], DT)
        assert comp.direction[0] == 1.0
    out = comp.apply([0.0930], DT)  # fast (2.5 mrad/step) and past the deadband: switch
    assert comp.direction[0] == -1.0
    assert out[0] == pytest.approx(0.0930 - 0.02)


def test_deadband_config_and_validation() -> None:
    cfg = HysteresisConfig()
    comp = BacklashCompensator.from_config(cfg)
    assert comp.reversal_deadband == cfg.reversal_deadband
    assert comp.velocity_threshold == cfg.velocity_threshold == 0.0
    assert 0.0 < cfg.reversal_deadband <= 0.1 * min(a - b for a, b in zip(cfg.alpha_plus, cfg.alpha_minus, strict=True))
    comp = BacklashCompensator.from_config(HysteresisConfig(reversal_deadband=0.01))
    assert comp.reversal_deadband == 0.01
    np.testing.assert_array_equal(comp.extreme, [np.nan, np.nan])
    comp.apply([0.0, 0.0], DT)
    comp.apply([0.005, -0.02], DT)  # x within the deadband of the start: still unknown
    np.testing.assert_array_equal(comp.direction, [0.0, -1.0])
    np.testing.assert_allclose(comp.apply([0.011, -0.02], DT), [0.031, -0.04])  # x 11 mrad up
    comp.reset()
    np.testing.assert_array_equal(comp.direction, [0.0, 0.0])
    with pytest.raises(ValueError, match="reversal_deadband: expected a finite value >= 0 rad, got -0.001"):
        BacklashCompensator(0.02, -0.02, 0.0, reversal_deadband=-0.001)
    with pytest.raises(ValueError, match="reversal_deadband"):
        HysteresisConfig(reversal_deadband=-1.0)


# ---------------------------------------------------------------- identification


def _sweep_tip(psi: np.ndarray, ap: float, am: float, axis: int, noise: float, seed: int) -> np.ndarray:
    """Tip coordinate measured during a one-pulley sweep through a true backlash."""
    pe = backlash_play(psi, ap, am)
    zeros = np.zeros_like(pe)
    px, py = (pe, zeros) if axis == 0 else (zeros, pe)
    phi, kappa = arc_from_pulleys(GEOM, px, py)
    tip = tip_position(GEOM, phi, kappa)[:, axis]
    return tip + np.random.default_rng(seed).normal(size=tip.shape) * noise


def _triangle(n: int, amplitude: float, cycles: float) -> np.ndarray:
    s = np.linspace(0.0, cycles, n)
    return amplitude * (4 * np.abs(s - np.floor(s + 0.5)) - 1)


def test_identify_recovers_simulated_backlash_two_pulleys() -> None:
    truth = {0: (0.030, -0.015), 1: (0.01, -0.04)}
    psi = np.stack([_triangle(500, 0.6, 3.0), _triangle(500, 0.5, 2.5)], axis=-1)
    tip = np.stack([_sweep_tip(psi[:, j], *truth[j], axis=j, noise=0.05e-3, seed=j) for j in range(2)], axis=-1)
    est = identify_backlash(psi, tip)
    np.testing.assert_allclose(est.alpha_plus, [0.030, 0.01], atol=2e-3)
    np.testing.assert_allclose(est.alpha_minus, [-0.015, -0.04], atol=2e-3)
    np.testing.assert_allclose(est.width, [0.045, 0.05], rtol=0.05)
    assert np.all(est.rms_residual < 0.07e-3)  # ~ the measurement noise
    assert np.all(est.rms_residual_no_backlash > 5 * est.rms_residual)
    assert np.all(est.reversals >= 4)
    cfg = HysteresisConfig(**est.as_config())
    assert cfg.alpha_plus == pytest.approx(tuple(est.alpha_plus))


@settings(max_examples=8, deadline=None)
@given(plays)
def test_identify_noise_free_property(play: tuple[float, float]) -> None:
    ap, am = play
    psi = _triangle(400, 0.5, 2.5)
    est = identify_backlash(psi, _sweep_tip(psi, ap, am, axis=0, noise=0.0, seed=0))
    assert est.alpha_plus[0] == pytest.approx(ap, abs=1e-3)
    assert est.alpha_minus[0] == pytest.approx(am, abs=1e-3)


def test_identify_errors() -> None:
    psi = _triangle(200, 0.5, 2.0)
    tip = _sweep_tip(psi, 0.02, -0.02, 0, 0.0, 0)
    with pytest.raises(BacklashIdentificationError, match="same shape"):
        identify_backlash(psi, tip[:-1])
    with pytest.raises(BacklashIdentificationError, match="pulley 0: the sweep has 0 direction reversal"):
        identify_backlash(np.linspace(0, 0.5, 200), tip)
    bad = tip.copy()
    bad[5] = math.nan
    with pytest.raises(BacklashIdentificationError, match="tip: 1 NaN"):
        identify_backlash(psi, bad)
    with pytest.raises(BacklashIdentificationError, match="too few samples"):
        identify_backlash(psi[:10], tip[:10])
