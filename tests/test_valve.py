"""Tests of the valve motion model (eqs. 31-32, Table 1) and its fit."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rads_core.config import ValveConfig, loads
from rads_core.valve import MIN_SAMPLES, ValveFitError, ValveModel, fit_valve_model

TABLE1 = ValveModel.from_config(ValveConfig())
REPO_ROOT = Path(__file__).resolve().parents[1]
DATA_DIR = REPO_ROOT.parent / "shared" / "data" / "heart-surface-motion"


def _heart_data(name: str) -> np.ndarray:
    """POI x/y [mm] of a heart-surface recording; fails (never skips) when data is missing."""
    path = DATA_DIR / name
    if not path.is_file():
        pytest.fail(
            f"real heart-surface data missing: expected {path} (the shared/ data directory "
            "must sit beside the repository: <repo>/../shared/data/heart-surface-motion)"
        )
    data = np.genfromtxt(path, delimiter=",", names=True)
    return np.stack([data["poi_x"], data["poi_y"]], axis=-1)


# ---------------------------------------------------------------- the model


def test_table1_summary_matches_design_section3() -> None:
    assert TABLE1.omega == pytest.approx(4.4145, abs=1e-12)
    assert round(TABLE1.heart_rate_bpm, 1) == 42.2
    s = TABLE1.summary()
    assert (round(s.x_range[0] * 1e3, 2), round(s.x_range[1] * 1e3, 2)) == (-3.69, 3.10)
    assert (round(s.y_range[0] * 1e3, 2), round(s.y_range[1] * 1e3, 2)) == (-5.94, 6.31)
    np.testing.assert_array_equal(np.round(s.peak_speed * 1e3, 1), [21.0, 42.1])
    np.testing.assert_array_equal(np.round(s.peak_acceleration * 1e3), [124, 262])


def test_table1_coefficients_in_metres() -> None:
    np.testing.assert_allclose(TABLE1.x_coefficients * 1e3, [0.0547, -1.7850, -2.4530, -0.5737, -0.7064])
    np.testing.assert_allclose(TABLE1.y_coefficients * 1e3, [0.3157, -3.7290, -2.7090, -2.4190, 0.4965])
    # eq. (31) at t = 0: a0 + a1 + a2
    np.testing.assert_allclose(TABLE1.position(0.0), [(0.0547 - 1.7850 - 0.5737) * 1e-3, (0.3157 - 3.7290 - 2.4190) * 1e-3])


coefs = st.lists(st.floats(-5e-3, 5e-3), min_size=5, max_size=5)


@settings(max_examples=100, deadline=None)
@given(coefs, coefs, st.floats(1.0, 20.0), st.floats(-50.0, 50.0))
def test_analytic_derivatives_vs_central_differences(cx: list[float], cy: list[float], w: float, t: float) -> None:
    m = ValveModel(np.array(cx), np.array(cy), w)
    h = 1e-5 / w
    v_fd = (m.position(t + h) - m.position(t - h)) / (2 * h)
    a_fd = (m.velocity(t + h) - m.velocity(t - h)) / (2 * h)
    scale_v = 1e-3 * w + 1e-12
    np.testing.assert_allclose(m.velocity(t), v_fd, rtol=0, atol=1e-6 * scale_v * 30)
    np.testing.assert_allclose(m.acceleration(t), a_fd, rtol=0, atol=1e-6 * scale_v * w * 30)
    np.testing.assert_allclose(m.position(t + m.period), m.position(t), rtol=0, atol=1e-13)


def test_shapes_and_validation() -> None:
    t = np.zeros((3, 4))
    assert TABLE1.position(t).shape == (3, 4, 2)
    assert TABLE1.velocity(t).shape == (3, 4, 2)
    assert TABLE1.acceleration(0.5).shape == (2,)
    with pytest.raises(ValueError, match=r"x_coefficients: expected 5 coefficients.*got shape \(4,\)"):
        ValveModel(np.zeros(4), np.zeros(5), 4.0)
    with pytest.raises(ValueError, match="omega"):
        ValveModel(np.zeros(5), np.zeros(5), 0.0)
    with pytest.raises(ValueError, match="y_coefficients: coefficients must be finite"):
        ValveModel(np.zeros(5), np.array([0, 0, math.nan, 0, 0]), 4.0)


def test_config_round_trip() -> None:
    cfg = TABLE1.to_config()
    assert ValveModel.from_config(cfg) == TABLE1
    assert ValveModel.from_config(loads("[valve]\nomega_x = 5.0\nomega_y = 6.0\n").valve).omega == 5.5


# ---------------------------------------------------------------- fitting


def _matched_noise(model: ValveModel, r2: np.ndarray) -> np.ndarray:
    """Noise std per axis giving an expected R^2 of ``r2`` (R^2 = var_s / (var_s + sigma^2))."""
    c = model.coefficients
    var_signal = 0.5 * (c[1] ** 2 + c[2] ** 2 + c[3] ** 2 + c[4] ** 2)
    return np.sqrt(var_signal * (1.0 / r2 - 1.0))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_noisy_table1_fit_recovers_omega_and_paper_r2(seed: int) -> None:
    rng = np.random.default_rng(seed)
    target = np.array([0.86, 0.97])
    sigma = _matched_noise(TABLE1, target)
    t = np.arange(400) / 25.0  # 16 s at the image rate S_r = 25 Hz
    xy = TABLE1.position(t) + rng.normal(size=(t.size, 2)) * sigma
    fit = fit_valve_model(t, xy)
    assert fit.model.omega == pytest.approx(TABLE1.omega, rel=0.01)
    assert fit.heart_rate_bpm == pytest.approx(42.2, abs=0.4)
    np.testing.assert_allclose(fit.r2, target, atol=0.03)
    np.testing.assert_allclose(fit.omega_axes, [TABLE1.omega] * 2, rtol=0.01)
    np.testing.assert_allclose(fit.rmse, sigma, rtol=0.15)


@settings(max_examples=12, deadline=None)
@given(
    st.floats(2.0, 15.0),
    st.floats(-100.0, 100.0),
    st.integers(0, 2**32 - 1),
)
def test_noise_free_fit_is_exact(w: float, t0: float, seed: int) -> None:
    """Irregular sampling, arbitrary time origin: the fit reproduces the generating model."""
    rng = np.random.default_rng(seed)
    cx = rng.uniform(-3e-3, 3e-3, 5)
    cy = rng.uniform(-3e-3, 3e-3, 5)
    cx[1] = 3e-3  # keep a dominant fundamental so omega is identifiable
    cy[2] = 3e-3
    true = ValveModel(cx, cy, w)
    n = 300
    period = 2 * math.pi / w
    t = t0 + np.sort(rng.uniform(0.0, 8 * period, n))
    t[1:] += np.arange(1, n) * 1e-9  # strictly increasing
    fit = fit_valve_model(t, true.position(t), rate_bounds_bpm=(5.0, 300.0))
    assert fit.model.omega == pytest.approx(w, rel=1e-7)
    np.testing.assert_allclose(fit.model.coefficients, true.coefficients, rtol=0, atol=1e-9)
    assert np.all(fit.r2 > 1 - 1e-10)


def test_fit_errors_are_clear() -> None:
    t = np.arange(40) / 25.0
    xy = TABLE1.position(t)
    with pytest.raises(ValveFitError, match=f"too few samples: 5 \\(need at least {MIN_SAMPLES}"):
        fit_valve_model(t[:5], xy[:5])
    bad_t = t.copy()
    bad_t[7] = bad_t[6]
    with pytest.raises(ValveFitError, match=r"strictly increasing: t\[7\]"):
        fit_valve_model(bad_t, xy)
    nan_xy = xy.copy()
    nan_xy[9, 1] = math.nan
    with pytest.raises(ValveFitError, match="xy: 1 NaN/inf value\\(s\\), first in sample 9"):
        fit_valve_model(t, nan_xy)
    nan_t = t.copy()
    nan_t[3] = math.inf
    with pytest.raises(ValveFitError, match="t: 1 NaN/inf"):
        fit_valve_model(nan_t, xy)
    with pytest.raises(ValveFitError, match=r"xy: expected shape \(n, 2\), got \(40, 3\)"):
        fit_valve_model(t, np.zeros((40, 3)))
    with pytest.raises(ValveFitError, match=r"t: expected shape \(n,\), got \(40, 1\)"):
        fit_valve_model(t[:, None], xy)
    with pytest.raises(ValveFitError, match="t has 40 samples but xy has 39"):
        fit_valve_model(t, xy[:-1])
    with pytest.raises(ValveFitError, match="x: samples do not vary"):
        fit_valve_model(t, np.c_[np.zeros(40), xy[:, 1]])
    with pytest.raises(ValveFitError, match="no admissible heart rate"):
        fit_valve_model(t[:20], xy[:20], rate_bounds_bpm=(20.0, 40.0))  # 0.76 s of data


# ---------------------------------------------------------------- real data


def test_fit_real_phantom_heart_surface_period() -> None:
    """Beating-heart phantom (ST-LSTM data): recovered period ~16.78 samples.

    The recording's sampling rate is not published; we ASSUME 25 Hz (the image rate of
    our system), so periods are checked in samples, which does not depend on the choice.
    """
    xy_mm = _heart_data("measuresPhantom.csv")
    rate = 25.0  # assumed sampling rate [Hz]
    t = np.arange(xy_mm.shape[0]) / rate
    fit = fit_valve_model(t, xy_mm * 1e-3)
    period_samples = fit.model.period * rate
    assert period_samples == pytest.approx(16.78, rel=0.01)
    np.testing.assert_allclose(2 * math.pi / fit.omega_axes * rate, 16.78, rtol=0.01)
    assert np.all(fit.r2 > 0.9)  # almost strictly periodic, two harmonics suffice


def test_fit_real_in_vivo_cardiac_period_despite_respiration() -> None:
    """In vivo recording: cardiac fundamental ~30.1 samples with respiration (~150 samples).

    The search band (default 20..300 BPM at the assumed 25 Hz: 5..75 samples per beat)
    excludes the respiratory component, which stays in the residual (low R^2).
    """
    xy_mm = _heart_data("measuresInvivo.csv")
    t = np.arange(xy_mm.shape[0]) / 25.0
    fit = fit_valve_model(t, xy_mm * 1e-3)
    assert fit.model.period * 25.0 == pytest.approx(30.1, rel=0.03)
