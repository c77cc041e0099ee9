"""Tests of the delayed-measurement EKF (rads_core.ekf)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rads_core.config import EkfConfig, RadsConfig, replace
from rads_core.ekf import DelayedEkf
from rads_core.kinematics import (
    SheathGeometry,
    input_from_tip,
    input_to_pulleys,
    input_to_tip,
)
from rads_core.plant import stage_setpoint
from rads_core.sim import SimWorld

GEOM = SheathGeometry()
T = 0.04


def _spd(P: np.ndarray) -> bool:
    if not np.allclose(P, P.T, rtol=0, atol=0):
        return False
    return bool(np.all(np.linalg.eigvalsh(P) > 0.0))


def _open_loop_run(
    compensate: bool, *, plant: dict | None = None, n: int = 250, seed: int = 11, param: str = "curvature"
) -> tuple[float, float]:
    """Drive a seeded world along a 1.4 s ellipse (~35 mm/s); return the mean estimate error
    against the true tip and the mean error of the open-loop model, both [m]."""
    cfg = replace(RadsConfig(), plant={"use_images": False, **(plant or {})})
    clock = [0.0]
    world = SimWorld(cfg, lambda: clock[0], seed=seed)
    world.enable()

    def target(t: float) -> np.ndarray:
        return np.array([6e-3 * np.cos(2 * np.pi * t / 1.4), 8e-3 * np.sin(2 * np.pi * t / 1.4)])

    u = input_from_tip(GEOM, target(0.0), param)
    world.plant.reset(np.r_[input_to_pulleys(GEOM, u, param), 0.0])
    ekf = DelayedEkf(cfg.ekf, GEOM, T, param, compensate_delay=compensate, u0=u)
    errs, model_errs = [], []
    last = -1
    for k in range(n):
        clock[0] = k * T
        frame = world.latest()
        if frame is not None and frame.index != last:
            last = frame.index
            if frame.position_m is not None:
                ekf.update(frame.position_m, int(round(frame.t_exposure / T)))
        est = ekf.estimate()
        true_xy = world.truth()["tip"][:2]
        if k >= 50:
            errs.append(np.linalg.norm(est.p[:2] - true_xy))
            model_errs.append(np.linalg.norm(input_to_tip(GEOM, u, param)[:2] - true_xy))
        u_next = input_from_tip(GEOM, target((k + 1) * T), param)
        psi = input_to_pulleys(GEOM, u_next, param)
        world.servo_jp(np.array([psi[0], psi[1], stage_setpoint(GEOM, est.p[2])]))
        ekf.predict(u_next - u)
        u = u_next
    return float(np.mean(errs)), float(np.mean(model_errs))


def test_delay_compensation_beats_uncompensated_on_same_seeded_run() -> None:
    e_comp, _ = _open_loop_run(True)
    e_plain, _ = _open_loop_run(False)
    assert e_comp < 0.6 * e_plain, (e_comp, e_plain)


def test_filter_beats_open_loop_model_without_backlash() -> None:
    # mismatch (3 %) and crosstalk, no backlash: the gain/bias states must learn the model error
    e_comp, e_model = _open_loop_run(True, plant={"backlash": (0.0, 0.0)})
    assert e_comp < 0.4 * e_model, (e_comp, e_model)
    assert e_comp < 0.2e-3


def test_arc_parametrisation_runs_and_beats_uncompensated() -> None:
    e_comp, _ = _open_loop_run(True, plant={"backlash": (0.0, 0.0)}, n=150, param="arc")
    e_plain, _ = _open_loop_run(False, plant={"backlash": (0.0, 0.0)}, n=150, param="arc")
    assert e_comp < 0.6 * e_plain, (e_comp, e_plain)


def _converged(cfg: EkfConfig, z: np.ndarray, n: int = 20) -> DelayedEkf:
    ekf = DelayedEkf(cfg, GEOM, T, "curvature")
    for _ in range(n):
        ekf.update(z, ekf.step)
        ekf.predict(np.zeros(2))
    return ekf


def test_gate_rejects_outlier_and_keeps_state() -> None:
    cfg = EkfConfig()
    z = np.array([1e-3, -0.5e-3])
    ekf = _converged(cfg, z)
    before = ekf.estimate()
    est = ekf.update(z + np.array([4e-3, 0.0]), ekf.step)
    assert est.gated and est.reason == "gated"
    assert est.nis > cfg.gate_chi2
    assert est.consecutive_gated == 1
    np.testing.assert_array_equal(est.p, before.p)
    np.testing.assert_array_equal(est.cov, before.cov)
    good = ekf.update(z, ekf.step)
    assert good.reason == "fused" and not good.gated and good.consecutive_gated == 0
    assert good.nis < cfg.gate_chi2


def test_missing_measurements_predict_only() -> None:
    ekf = _converged(EkfConfig(), np.zeros(2))
    a = np.array([2.0, -1.0])  # 1/m per step
    traces = [np.trace(ekf.estimate().p_cov)]
    u0 = ekf.estimate().u
    for _ in range(10):
        ekf.predict(a)
        traces.append(np.trace(ekf.estimate().p_cov))
    est = ekf.estimate()
    assert np.all(np.diff(traces) > 0), "uncertainty must grow without measurements"
    # with a (near) zero gain-error estimate the input follows the increments
    np.testing.assert_allclose(est.u, u0 + 10 * a, rtol=0, atol=0.05 * np.linalg.norm(10 * a))
    assert est.reason == "fused"  # last update outcome is kept
    z = est.p[:2] + 1e-4
    after = ekf.update(z, ekf.step)
    assert np.trace(after.p_cov) < traces[-1]


def test_delayed_fusion_equals_on_time_fusion() -> None:
    cfg = EkfConfig()
    rng = np.random.default_rng(3)
    a_seq = rng.normal(0.0, 3.0, size=(12, 2))
    z = np.array([1.5e-3, 0.7e-3])
    j = 4
    late = DelayedEkf(cfg, GEOM, T, "curvature")
    ontime = DelayedEkf(cfg, GEOM, T, "curvature")
    for k, a in enumerate(a_seq):
        if k == j:
            ontime.update(z, j)
        late.predict(a)
        ontime.predict(a)
    late.update(z, j)
    np.testing.assert_allclose(late.estimate().p, ontime.estimate().p, rtol=0, atol=1e-12)
    np.testing.assert_allclose(late.estimate().cov, ontime.estimate().cov, rtol=1e-9, atol=1e-18)


def test_out_of_order_measurements_give_the_same_estimate() -> None:
    cfg = EkfConfig()
    rng = np.random.default_rng(5)
    a_seq = rng.normal(0.0, 3.0, size=(10, 2))
    f1, f2 = DelayedEkf(cfg, GEOM, T), DelayedEkf(cfg, GEOM, T)
    for a in a_seq:
        f1.predict(a)
        f2.predict(a)
    p1 = input_to_tip(GEOM, np.sum(a_seq[:3], axis=0), "curvature")[:2] + 1e-4
    p2 = input_to_tip(GEOM, np.sum(a_seq[:7], axis=0), "curvature")[:2] - 1e-4
    f1.update(p1, 3)
    f1.update(p2, 7)
    f2.update(p2, 7)
    f2.update(p1, 3)
    np.testing.assert_allclose(f1.estimate().p, f2.estimate().p, rtol=0, atol=1e-12)


def test_uncompensated_filter_fuses_at_present_step() -> None:
    cfg = EkfConfig()
    f_plain = DelayedEkf(cfg, GEOM, T, compensate_delay=False)
    f_now = DelayedEkf(cfg, GEOM, T)
    for _ in range(8):
        f_plain.predict(np.array([1.0, 0.0]))
        f_now.predict(np.array([1.0, 0.0]))
    z = np.array([0.5e-3, 0.2e-3])
    f_plain.update(z, 2)  # exposure step ignored: treated as current
    f_now.update(z, f_now.step)
    np.testing.assert_allclose(f_plain.estimate().p, f_now.estimate().p, atol=1e-15)


def test_stale_future_and_bad_inputs() -> None:
    cfg = EkfConfig(history_frames=5)
    ekf = DelayedEkf(cfg, GEOM, T)
    for _ in range(10):
        ekf.predict(np.zeros(2))
    before = ekf.estimate()
    est = ekf.update(np.zeros(2), 2)
    assert est.reason == "stale"
    np.testing.assert_array_equal(est.cov, before.cov)
    assert ekf.update(np.array([np.nan, 0.0]), 9).reason == "non-finite"
    with pytest.raises(ValueError, match="future"):
        ekf.update(np.zeros(2), 11)
    with pytest.raises(ValueError, match=r"z_xy: expected shape \(2,\)"):
        ekf.update(np.zeros(3), 9)
    with pytest.raises(ValueError, match=r"a: expected shape \(2,\)"):
        ekf.predict(np.zeros((2, 1)))
    with pytest.raises(ValueError, match="a: increment must be finite"):
        ekf.predict(np.array([np.inf, 0.0]))
    with pytest.raises(ValueError, match="parametrisation"):
        DelayedEkf(cfg, GEOM, T, "polar")
    with pytest.raises(ValueError, match="period"):
        DelayedEkf(cfg, GEOM, 0.0)


def test_gain_state_can_be_switched_off() -> None:
    f = DelayedEkf(EkfConfig(estimate_gain=False), GEOM, T)
    assert f.n == 4 and f.estimate().cov.shape == (4, 4)
    np.testing.assert_array_equal(f.estimate().gain, np.eye(2))
    assert DelayedEkf(EkfConfig(), GEOM, T, "arc").n == 6
    assert DelayedEkf(EkfConfig(), GEOM, T, "curvature").n == 8


_op = st.tuples(
    st.sampled_from(["predict", "update", "outlier", "late"]),
    st.floats(-20.0, 20.0),
    st.floats(-20.0, 20.0),
    st.integers(0, 12),
)


@settings(max_examples=30, deadline=None)
@given(
    ops=st.lists(_op, min_size=1, max_size=40),
    param=st.sampled_from(["curvature", "arc"]),
    meas_std=st.floats(1e-5, 1e-3),
    straight=st.booleans(),
)
def test_covariance_stays_spd_under_random_sequences(ops, param, meas_std, straight) -> None:
    cfg = EkfConfig(measurement_std=meas_std, history_frames=10)
    # arc at kappa = 0 is the singular start (phi unobservable)
    u0 = np.zeros(2) if straight else np.array([0.4, 5.0])
    ekf = DelayedEkf(cfg, GEOM, T, param, u0=u0)
    assert _spd(ekf.estimate().cov)
    for kind, v1, v2, lag in ops:
        if kind == "predict":
            a = np.array([v1 * 0.05, v2]) if param == "arc" else np.array([v1, v2])
            ekf.predict(a)
        else:
            est = ekf.estimate()
            z = est.p[:2] + 1e-5 * np.array([v1, v2])
            if kind == "outlier":
                z = z + 1e-3 * np.array([v1, v2])
            step = max(ekf.step - lag, 0) if kind == "late" else ekf.step
            ekf.update(z, step)
        est = ekf.estimate()
        assert _spd(est.cov), est.cov
        assert np.all(np.isfinite(est.p))
        assert np.all(np.linalg.eigvalsh(est.p_cov) > 0.0)
