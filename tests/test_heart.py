"""Tests of the true valve motion and the beat-phase tracker (rads_core.heart)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rads_core.config import HeartConfig, ValveConfig
from rads_core.heart import BeatPhaseTracker, TrueValveMotion
from rads_core.valve import ValveModel

MODEL = ValveModel.from_config(ValveConfig())
T_MODEL = MODEL.period


def test_default_heart_equals_the_valve_model() -> None:
    heart = TrueValveMotion(MODEL, HeartConfig(), seed=1)
    t = np.linspace(0.0, 10.0, 1001)
    np.testing.assert_allclose(heart.position(t), MODEL.position(t), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.diff(heart.beat_times(10.0)), T_MODEL, rtol=1e-12)
    assert heart.beat_times(10.0)[0] == 0.0


@pytest.mark.parametrize("rate_scale", [0.7, 1.0, 1.5])
def test_rate_scale_changes_the_period(rate_scale: float) -> None:
    heart = TrueValveMotion(MODEL, HeartConfig(rate_scale=rate_scale), seed=0)
    period = T_MODEL / rate_scale
    beats = heart.beat_times(20.0)
    np.testing.assert_allclose(np.diff(beats), period, rtol=1e-12)
    t = np.linspace(0.3, 5.0, 200)
    np.testing.assert_allclose(heart.position(t + period), heart.position(t), atol=1e-12)
    np.testing.assert_allclose(heart.position(t), MODEL.position(t * rate_scale), atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(
    variability=st.floats(0.0, 0.3),
    rate=st.floats(0.5, 2.0),
    phase=st.floats(-6.0, 6.0),
    seed=st.integers(0, 1000),
)
def test_beat_times_are_consistent(variability, rate, phase, seed) -> None:
    heart = TrueValveMotion(
        MODEL, HeartConfig(rate_scale=rate, beat_variability=variability, phase=phase), seed=seed
    )
    mean = T_MODEL / rate
    beats = heart.beat_times(30.0)
    assert np.all(beats >= 0.0) and np.all(beats <= 30.0)
    gaps = np.diff(beats)
    assert np.all(gaps >= 0.5 * mean - 1e-12) and np.all(gaps <= 1.5 * mean + 1e-12)
    assert beats[0] < 1.5 * mean + 1e-12
    # the model phase is 0 (mod 2 pi) at every R-wave
    theta = heart.phase(beats)
    np.testing.assert_allclose(np.mod(theta + 1e-9, 2 * math.pi), 1e-9, atol=1e-7)
    for tq in (0.0, beats[2] - 1e-6, beats[2], beats[2] + 0.1, 29.9):
        last = heart.last_beat(tq)
        earlier = beats[beats <= tq]
        assert last == (earlier[-1] if earlier.size else None)
    # the same seed gives the same beats, queried in another order
    again = TrueValveMotion(
        MODEL, HeartConfig(rate_scale=rate, beat_variability=variability, phase=phase), seed=seed
    )
    again.last_beat(3.0)
    np.testing.assert_array_equal(again.beat_times(30.0), beats)


def test_phase_offset_and_amplitude_scale() -> None:
    phase = 1.3
    heart = TrueValveMotion(MODEL, HeartConfig(phase=phase, amplitude_scale=0.5), seed=0)
    a0 = np.array([MODEL.x_coefficients[0], MODEL.y_coefficients[0]])
    t = np.linspace(0.0, 4.0, 101)
    expected = a0 + 0.5 * (MODEL.position(t + phase / MODEL.omega) - a0)
    np.testing.assert_allclose(heart.position(t), expected, atol=1e-12)
    assert heart.last_beat(0.01) is None or heart.last_beat(0.01) >= 0.0


def test_noise_is_smooth_seeded_and_query_independent() -> None:
    cfg = HeartConfig(noise=0.3e-3, noise_time_constant=0.05)
    a = TrueValveMotion(MODEL, cfg, seed=4)
    b = TrueValveMotion(MODEL, cfg, seed=4)
    t = np.linspace(0.0, 20.0, 4001)
    pa = a.position(t)
    pb = np.concatenate([b.position(t[:1000]), b.position(t[1000:])])
    np.testing.assert_array_equal(pa, pb)
    n = pa - MODEL.position(t)
    assert 0.15e-3 < float(np.std(n)) < 0.5e-3
    assert not np.allclose(TrueValveMotion(MODEL, cfg, seed=5).position(t), pa)


def test_tracker_without_beats_is_the_plain_model() -> None:
    tracker = BeatPhaseTracker(MODEL)
    t = np.linspace(0.0, 3.0, 50)
    np.testing.assert_allclose(tracker.position(t), MODEL.position(t))
    assert not tracker.observe(None)
    assert tracker.period_estimate == T_MODEL


def test_tracker_rephases_and_rescales_to_a_different_patient() -> None:
    cfg = HeartConfig(rate_scale=1.25, phase=2.0, beat_variability=0.03)
    heart = TrueValveMotion(MODEL, cfg, seed=2)
    tracker = BeatPhaseTracker(MODEL, n_beats=3)
    dt = 0.04
    err_tracker, err_model = [], []
    for k in range(int(20.0 / dt)):
        t = k * dt
        tracker.observe(heart.last_beat(t))
        if t > 6.0:
            truth = heart.position(t)
            err_tracker.append(np.linalg.norm(tracker.position(t) - truth))
            err_model.append(np.linalg.norm(MODEL.position(t) - truth))
    assert tracker.beats_seen > 10
    assert tracker.rate_scale_estimate == pytest.approx(1.25, rel=0.05)
    assert np.mean(err_tracker) < 0.25 * np.mean(err_model)
    assert np.mean(err_tracker) < 1.0e-3


def test_tracker_ignores_a_missed_beat_interval() -> None:
    tracker = BeatPhaseTracker(MODEL, n_beats=3)
    for tb in (0.0, 1.0, 2.0, 3.0):
        tracker.observe(tb)
    assert tracker.period_estimate == pytest.approx(1.0)
    tracker.observe(5.0)  # one beat missed: a 2 s interval
    assert tracker.period_estimate == pytest.approx(1.0)
    assert tracker.rejected_intervals == 1
    assert tracker.last_beat == 5.0  # but it still re-phases
    assert not tracker.observe(5.0)  # idempotent
    np.testing.assert_allclose(tracker.model_time(5.5), 0.5 * T_MODEL)


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="n_beats"):
        BeatPhaseTracker(MODEL, n_beats=0)
    with pytest.raises(TypeError, match="HeartConfig"):
        TrueValveMotion(MODEL, ValveConfig(), seed=0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="finite"):
        TrueValveMotion(MODEL, HeartConfig(), seed=0).position(np.array([0.0, np.nan]))
