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
    if ap - am > 1e-3 and len(moves) > 3 and len({s for _, s in moves}) == 2:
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
