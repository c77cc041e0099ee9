"""Replay: recorded frames reproduce segmentation and the whole loop; the CLI commands."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from rads_core.config import RadsConfig, dumps, replace
from rads_core.segmentation import segment_tip
from rads_core.ultrasound import UltrasoundRenderer
from server.cli import main
from server.recording import Recording, ReplayFrameSource, SessionRecorder
from server.recording.replay import compare_segmentation, run_offline_loop


@pytest.fixture(scope="module")
def sim_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short simulated valve-tracking session with every frame recorded."""
    from server.backends import build_sim_backend
    from server.clock import SimClock
    from server.commands import SetValveCompensation, Start
    from server.loop import ControlService

    path = tmp_path_factory.mktemp("rec") / "sim.h5"
    cfg = replace(RadsConfig(), plant={"seed": 5}, segmentation={"seed": 5},
                  recording={"frame_every": 1})
    clock = SimClock(0.0)
    backend = build_sim_backend(cfg, clock, 5)
    rec = SessionRecorder(path, cfg, queue_size=1000, blocking=True)
    svc = ControlService(cfg, backend.actuators, backend.frames, clock=clock,
                         beats=backend.beats, truth=backend.truth, recorder=rec)
    for c in (SetValveCompensation(True), Start(source="test")):
        assert svc.submit(c).accepted
    try:
        svc.run_steps(50)
    finally:
        svc.stop()
        backend.close()
    assert rec.close().dropped_records == 0
    return path


def test_segmentation_replay_reproduces_the_loop(sim_recording: Path) -> None:
    with Recording(sim_recording) as rec:
        cmp = compare_segmentation(rec)
        assert cmp.frames == rec.n_frames > 30
        assert cmp.recorded_found > 0.8 * cmp.frames
        assert cmp.found_agreement == 1.0
        assert cmp.identical == cmp.both_found == cmp.recorded_found
        # a different segmentation configuration changes results on the same frames
        other = replace(rec.config, segmentation={"seed": 6, "iterations": 20})
        cmp2 = compare_segmentation(rec, other, window=False)
        assert cmp2.identical < cmp.identical


def test_replay_source_feeds_segmentation_like_the_original_frames(tmp_path: Path) -> None:
    """Frames rendered by B's renderer, recorded, replayed: same detections bit for bit."""
    cfg = RadsConfig()
    renderer = UltrasoundRenderer(cfg.ultrasound, cfg.geometry.sheath_radius, seed=1, bank_size=2)
    rng = np.random.default_rng(2)
    tips = [(0.002 * np.cos(k / 3), 0.003 * np.sin(k / 3)) for k in range(8)]
    images = [renderer.render(tip, rng=rng)[0] for tip in tips]
    originals = [segment_tip(im, cfg.segmentation, cfg.ultrasound, cfg.geometry.sheath_radius,
                             seed=k) for k, im in enumerate(images)]
    with SessionRecorder(tmp_path / "r.h5", cfg, blocking=True) as rec:
        for k, (im, det) in enumerate(zip(images, originals, strict=True)):
            rec.record({"t": 0.04 * k, "frame_index": k, "measured_x": det.x_m,
                        "measured_y": det.y_m}, im)
    src = ReplayFrameSource(tmp_path / "r.h5", speed=None)
    k = 0
    while (frame := src.latest()) is not None:
        det = segment_tip(frame.image, cfg.segmentation, cfg.ultrasound,
                          cfg.geometry.sheath_radius, seed=k)
        assert det.found == originals[k].found
        assert (det.x_m, det.y_m, det.inliers) == (originals[k].x_m, originals[k].y_m,
                                                   originals[k].inliers)
        k += 1
    src.close()
    assert k == len(images) and sum(d.found for d in originals) >= 6


def test_offline_loop_reproduces_the_recorded_run(sim_recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "offline.h5"
    with Recording(sim_recording) as rec:
        res = run_offline_loop(rec, output=out)
        assert res.cycles == rec.n_cycles
        assert res.tracking_cycles == int(np.sum(rec.field("mode") == "tracking"))
        assert res.estimate_difference_mm["max"] < 1e-9
        assert res.measured_difference_mm["max"] < 1e-9
        with Recording(out) as off:
            assert off.attrs["replay_of"] == rec.id
            np.testing.assert_array_equal(off.field("psi_x"), rec.field("psi_x"))
            np.testing.assert_array_equal(off.field("measured_x"), rec.field("measured_x"))


def test_cli_replay_and_report(sim_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "cmp.csv"
    assert main(["replay", str(sim_recording), "--limit", "10", "--csv", str(csv),
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    m = re.search(r"identical detections\s+(\d+) of (\d+)", out)
    assert m is not None and int(m.group(1)) == int(m.group(2)) > 5
    assert len(csv.read_text().splitlines()) == 11
    assert main(["report", str(sim_recording), "--out", str(tmp_path / "rep"), "--skip", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "eps_x [mm]" in out and (tmp_path / "rep" / "report.html").is_file()
    assert "against desired + true valve" in out
    # a different config file is accepted; bad inputs are clean errors
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text(dumps(replace(RadsConfig(), segmentation={"iterations": 50})))
    assert main(["replay", str(sim_recording), "--limit", "3", "--config", str(cfg_file),
                 "--full-frame", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["report", str(tmp_path / "missing.h5")]) == 2
    assert "no such recording" in capsys.readouterr().err
    assert main(["replay", str(sim_recording), "--limit", "0"]) == 2
