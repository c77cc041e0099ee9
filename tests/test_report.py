"""Report: Table-2 metrics on synthetic recordings with known error, plot/HTML files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rads_core.config import RadsConfig
from server.recording import Recording, SessionRecorder
from server.recording.report import (
    PLOT_NAMES,
    compute_metrics,
    error_metrics,
    make_report,
    phase_of,
)

T = 0.04
R = 0.006  # circle radius [m]
W = 0.002 / R  # 2 mm/s along the circle [rad/s]
OFFSET = np.array([0.0005, -0.0003])  # constant tip error [m]
DELAY = 5  # measurement delay [cycles] = 0.2 s


def circle(t: np.ndarray) -> np.ndarray:
    return np.stack([R * np.cos(W * t), R * np.sin(W * t)], axis=-1)


def write_circle(path: Path, *, n: int = 750, idle: int = 25, tip_fn=None, regions=None) -> Path:
    """Synthetic circle run: idle for ``idle`` cycles, then tracking with a known tip error."""
    t = T * np.arange(n)
    ref = circle(t)
    tip = tip_fn(t, ref) if tip_fn is not None else ref + OFFSET
    with SessionRecorder(path, queue_size=n + 10) as rec:
        if regions is not None:
            rec.event("regions", regions, t=0.0)
        for k in range(n):
            fields = {
                "t": t[k], "cycle": k, "mode": "idle" if k < idle else "tracking",
                "reference_x": ref[k, 0], "reference_y": ref[k, 1],
                "true_x": tip[k, 0], "true_y": tip[k, 1],
                "estimate_x": tip[k, 0] + 0.0001, "estimate_y": tip[k, 1],
                "time_total_ms": 4.0 + (k % 10) * 0.1, "time_mpc_ms": 2.0,
            }
            # a new frame every second cycle (12.5 fps), exposed DELAY cycles earlier;
            # the measurement equals the true tip at the exposure time; every 7th lost
            j = k - k % 2
            fields["frame_index"] = j // 2
            fields["frame_t_exposure"] = t[j] - DELAY * T
            if j >= DELAY and (j // 2) % 7:
                fields["measured_x"], fields["measured_y"] = tip[j - DELAY]
            rec.record(fields)
    return path


def test_known_error_against_true_measured_and_estimate(tmp_path: Path) -> None:
    with Recording(write_circle(tmp_path / "c.h5")) as rec:
        m = compute_metrics(rec, skip=2.0)
    assert m.cycles == 750 and m.tracking_cycles == 725
    assert m.evaluated_cycles == 725 - 50  # 2 s = 50 cycles of transient skipped
    true = m.errors["true"]
    assert true.eps_x_mm == pytest.approx(0.5, abs=1e-9)
    assert true.eps_y_mm == pytest.approx(0.3, abs=1e-9)
    assert true.eps_mm == pytest.approx(math.hypot(0.5, 0.3), abs=1e-9)
    assert true.std_mm == pytest.approx(0.0, abs=1e-9) and true.n == 675
    # measured: delayed by 0.2 s but compared at the exposure time -> the same error
    meas = m.errors["measured"]
    assert meas.eps_x_mm == pytest.approx(0.5, abs=1e-9)
    assert meas.eps_y_mm == pytest.approx(0.3, abs=1e-9)
    frames_eval = len({(k - k % 2) // 2 for k in range(75, 750)})
    assert meas.n == pytest.approx(frames_eval * 6 / 7, abs=2)  # one per new frame, 1/7 lost
    assert m.detection_rate == pytest.approx(6 / 7, abs=0.01)
    est = m.errors["estimate"]
    assert est.eps_x_mm == pytest.approx(0.6, abs=1e-9)
    # tip speed on a 6 mm circle at 2 mm/s: at most 2 mm/s per axis
    assert m.tip_speed_max_mm_s is not None
    assert max(m.tip_speed_max_mm_s) == pytest.approx(2.0, abs=0.01)
    assert m.loop_period_ms["p50"] == pytest.approx(40.0)
    assert m.stage_ms["total"]["max"] == pytest.approx(4.9)
    assert m.errors_projected == {} and m.max_intrusion_mm is None
    assert m.heart_rate_bpm == pytest.approx(42.155, abs=0.01)


def test_constrained_circle_projected_error_and_intrusion(tmp_path: Path) -> None:
    forbidden = {"1": [[0.004, -0.02], [0.03, -0.02], [0.03, 0.02], [0.004, 0.02]]}

    def perfect(t: np.ndarray, ref: np.ndarray) -> np.ndarray:
        return np.stack([np.minimum(ref[:, 0], 0.004), ref[:, 1]], axis=1)

    with Recording(write_circle(tmp_path / "a.h5", tip_fn=perfect, regions=forbidden)) as rec:
        m = compute_metrics(rec)
    assert m.errors_projected["true"].eps_mm == pytest.approx(0.0, abs=1e-12)
    assert m.errors["true"].max_mm == pytest.approx(2.0, abs=1e-3)  # 6 mm - 4 mm
    assert m.max_intrusion_mm == pytest.approx(0.0, abs=1e-12)

    def intruding(t: np.ndarray, ref: np.ndarray) -> np.ndarray:
        return np.stack([np.minimum(ref[:, 0], 0.0045), ref[:, 1]], axis=1)

    with Recording(write_circle(tmp_path / "b.h5", tip_fn=intruding, regions=forbidden)) as rec:
        m = compute_metrics(rec)
    assert m.max_intrusion_mm == pytest.approx(0.5, abs=1e-9)
    assert m.errors_projected["true"].max_mm == pytest.approx(0.5, abs=1e-9)


def test_report_files(tmp_path: Path) -> None:
    res = make_report(write_circle(tmp_path / "c.h5"), tmp_path / "out", skip=2.0)
    assert set(res.plots) == set(PLOT_NAMES)
    for p in res.plots.values():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
    page = res.html.read_text()
    assert page.count("data:image/png;base64,") == len(PLOT_NAMES)
    assert "0.500 ± 0.000" in page and "0.300 ± 0.000" in page  # eps_x, eps_y of the true tip
    assert "skipping 2 s" in page
    data = json.loads(res.metrics_json.read_text())
    assert data["errors"]["true"]["eps_mm"] == pytest.approx(math.hypot(0.5, 0.3))


def test_report_of_empty_and_hardware_recording(tmp_path: Path) -> None:
    with SessionRecorder(tmp_path / "e.h5") as rec:
        for k in range(5):
            rec.record({"t": T * k, "mode": "idle"})
    res = make_report(tmp_path / "e.h5", tmp_path / "out")
    assert res.metrics.errors == {} and res.metrics.evaluated_cycles == 0
    assert any("no true tip" in n for n in res.metrics.notes)
    assert all(p.is_file() for p in res.plots.values())


@settings(max_examples=50, deadline=None)
@given(
    tip=arrays(np.float64, (20, 2), elements=st.floats(-0.02, 0.02)),
    shift=arrays(np.float64, (2,), elements=st.floats(-0.01, 0.01)),
)
def test_error_metric_invariants(tip: np.ndarray, shift: np.ndarray) -> None:
    ref = np.zeros_like(tip)
    e = error_metrics(tip, ref, "x")
    assert e is not None
    moved = error_metrics(tip + shift, ref + shift, "x")
    assert moved is not None
    assert moved.eps_mm == pytest.approx(e.eps_mm, abs=1e-9)  # translation invariant
    # mean distance lies between the larger per-axis mean and their sum
    assert max(e.eps_x_mm, e.eps_y_mm) - 1e-9 <= e.eps_mm <= e.eps_x_mm + e.eps_y_mm + 1e-9
    assert e.eps_mm <= e.rms_mm + 1e-9 <= e.max_mm + 2e-9


@settings(max_examples=50, deadline=None)
@given(t=st.floats(0.0, 1e4), k=st.integers(0, 50))
def test_phase_is_periodic(t: float, k: int) -> None:
    cfg = RadsConfig()
    period = 2 * math.pi / (0.5 * (cfg.valve.omega_x + cfg.valve.omega_y))
    a, b = phase_of(np.array([t, t + k * period]), cfg)
    assert 0.0 <= a < 2 * math.pi
    assert math.cos(a) == pytest.approx(math.cos(b), abs=1e-6)
    assert math.sin(a) == pytest.approx(math.sin(b), abs=1e-6)


def test_error_metrics_bad_shapes() -> None:
    with pytest.raises(ValueError, match="tip shape"):
        error_metrics(np.zeros((3, 2)), np.zeros((4, 2)), "x")
    assert error_metrics(np.full((3, 2), np.nan), np.zeros((3, 2)), "x") is None


def test_simulation_target_is_desired_plus_true_valve(tmp_path: Path) -> None:
    """With a true valve recorded, errors are against r_d + true valve, not the model."""
    n = 200
    t = T * np.arange(n)
    model = np.stack([0.003 * np.sin(4.4 * t), 0.005 * np.cos(4.4 * t)], axis=1)
    true_valve = 1.1 * model  # the patient's valve moves 10 % more than the model
    with SessionRecorder(tmp_path / "v.h5", queue_size=n + 10) as rec:
        for k in range(n):
            tip = true_valve[k] + np.array([0.0002, 0.0])
            rec.record({"t": t[k], "mode": "tracking", "valve_enabled": 1,
                        "desired_x": 0.0, "desired_y": 0.0,
                        "reference_x": model[k, 0], "reference_y": model[k, 1],
                        "valve_x": model[k, 0], "valve_y": model[k, 1],
                        "true_valve_x": true_valve[k, 0], "true_valve_y": true_valve[k, 1],
                        "true_x": tip[0], "true_y": tip[1]})
    with Recording(tmp_path / "v.h5") as rec:
        m = compute_metrics(rec, skip=0.0)
    assert m.target == "desired + true valve"
    assert m.errors["true"].eps_x_mm == pytest.approx(0.2, abs=1e-9)
    assert m.errors["true"].eps_y_mm == pytest.approx(0.0, abs=1e-9)
