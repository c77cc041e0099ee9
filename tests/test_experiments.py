"""Experiments end to end in short configurations, metrics, JSON shape, CLI, plot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rads_core.config import RadsConfig
from rads_core.regions import ConvexRegion
from server.cli import main
from server.experiments import (
    CASES,
    CONSTRAINT_REGION,
    RunResult,
    compute_metrics,
    project_allowed,
    run_experiment,
    run_once,
)

CFG = RadsConfig()


def test_project_allowed_moves_only_points_inside() -> None:
    reg = ConvexRegion(np.array(CONSTRAINT_REGION))
    p = np.array([[0.006, 0.001], [0.003, -0.002], [0.004, 0.0]])
    q = project_allowed(p, [reg])
    np.testing.assert_allclose(q, [[0.004, 0.001], [0.003, -0.002], [0.004, 0.0]], atol=1e-15)


def test_metrics_skip_the_transient_and_use_projection() -> None:
    t = np.arange(10) * 0.04
    tip = np.zeros((10, 3))
    tip[:, 0] = 0.001  # 1 mm off in x
    tip[:2, 0] = 0.05  # transient, skipped
    target = np.zeros((10, 2))
    run = RunResult(
        case="circle", controller="mpc", seed=0, t=t, true_tip=tip, target=target,
        target_projected=target, measured_t=t[5:], measured=np.full((5, 2), 0.002),
        measured_target=np.zeros((5, 2)), intrusion=np.r_[1.0, 1.0, np.zeros(8)],
        cycle_time=np.zeros(10), modes=["tracking"] * 10, regions=[], clamp_counts={},
        transitions=[], skip=0.08,
    )
    m = compute_metrics(run)
    assert m.samples == 8 and m.eps_x == pytest.approx(0.001) and m.eps_y == 0.0
    assert m.eps == pytest.approx(0.001) and m.max_intrusion == 0.0
    assert m.meas_eps == pytest.approx(np.hypot(0.002, 0.002))


@pytest.mark.parametrize("case", sorted(CASES))
def test_each_case_runs_end_to_end_without_images(case: str) -> None:
    run = run_once(case, CFG, seed=1, duration=4.0, skip=1.5, images=False)
    m = compute_metrics(run)
    assert run.modes[-1] == "tracking"
    assert m.samples == pytest.approx(63, abs=1)
    assert np.isfinite(m.eps) and np.isfinite(m.meas_eps)
    if case == "ahv":
        # the valve moves +-6 mm; following it must do far better than standing still
        still = float(np.mean(np.hypot(*run.target[run.t >= 1.5].T)))
        assert m.eps < 0.5 * still
    else:
        assert m.eps < 0.3e-3
    if case == "constrained-circle":
        # after the transient; the first rush from the centre to the circle (which starts
        # inside the region) may overshoot by the model mismatch, but stays small
        assert run.regions and m.max_intrusion < 0.05e-3
        assert np.max(run.true_tip[:, 0]) < 0.004 + 0.2e-3
    else:
        assert m.max_intrusion == 0.0


def test_ahv_with_images_short() -> None:
    run = run_once("ahv", CFG, seed=2, duration=3.0, skip=1.5, images=True)
    m = compute_metrics(run)
    assert m.measured_samples > 30
    assert m.eps < 1.5e-3


def test_experiment_is_deterministic_and_json_has_the_issue_shape() -> None:
    a = run_experiment("circle", CFG, repetitions=2, seed=5, duration=3.0, skip=1.0, images=False)
    b = run_experiment("circle", CFG, repetitions=2, seed=5, duration=3.0, skip=1.0, images=False)
    ja, jb = a.to_json(), b.to_json()
    assert ja["eps_mm"] == jb["eps_mm"] and ja["per_repetition"] == jb["per_repetition"]
    assert ja["per_repetition"][0]["eps_mm"] != ja["per_repetition"][1]["eps_mm"]
    for key in ("case", "controller", "repetitions", "eps_x_mm", "eps_y_mm", "eps_mm",
                "max_intrusion_mm", "loop_ms", "settings"):
        assert key in ja
    assert set(ja["eps_mm"]) == {"mean", "std"} and set(ja["loop_ms"]) == {"p50", "p99"}
    assert ja["repetitions"] == 2 and ja["settings"]["transient_skipped_cycles"] == 25
    assert ja["settings"]["images"] is False


def test_mpc_preview_beats_no_preview_on_the_valve() -> None:
    res = {ctl: compute_metrics(run_once("ahv", CFG, seed=3, controller=ctl, duration=5.0,
                                         skip=2.0, images=False)).eps
           for ctl in ("mpc", "mpc-no-preview", "pid")}
    assert res["mpc"] < 0.8 * res["mpc-no-preview"]
    assert res["mpc"] < 0.5 * res["pid"]


def test_cli_json_stdout_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "fig9.png"
    code = main(["experiment", "constrained-circle", "-n", "1", "--duration", "3", "--skip", "1",
                 "--no-images", "--json", "-", "--plot", str(png)])
    out = capsys.readouterr()
    assert code == 0
    doc = json.loads(out.out)
    assert doc["case"] == "constrained-circle" and doc["controller"] == "mpc"
    assert "eps_x [mm]" in out.err  # the table goes to stderr with --json -
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_cli_compare_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_json = tmp_path / "cmp.json"
    code = main(["experiment", "compare", "-n", "1", "--duration", "2", "--skip", "1",
                 "--no-images", "--cases", "circle", "--json", str(out_json)])
    assert code == 0
    table = capsys.readouterr().out
    for ctl in ("mpc", "mpc-no-preview", "pid"):
        assert ctl in table
    doc = json.loads(out_json.read_text())
    assert [r["controller"] for r in doc["compare"]] == ["mpc", "mpc-no-preview", "pid"]
    assert main(["experiment", "circle", "--repetitions", "0"]) == 2
    assert "--repetitions" in capsys.readouterr().err
    assert main(["experiment", "ahv", "--duration", "1", "--skip", "2"]) == 2


def test_ecg_beat_rephasing_helps_when_the_heart_is_faster_than_the_model() -> None:
    """True heart 10% faster than the a-priori valve model: re-phasing on the ECG beats
    (heart.beat_trigger) keeps the MPC's preview in phase."""
    from rads_core.config import replace

    eps = {}
    for trigger in (False, True):
        cfg = replace(CFG, heart={"rate_scale": 1.1, "beat_trigger": trigger})
        eps[trigger] = compute_metrics(run_once("ahv", cfg, seed=4, duration=8.0, skip=3.0,
                                                images=False)).eps
    assert eps[True] < 0.5 * eps[False]
    assert eps[True] < 1.2e-3
