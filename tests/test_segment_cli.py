"""`rads ultrasound render` and `rads segment`: the dataset, the JSON contract, the table."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from server.cli import main
from server.cli.segment import KEYS

CONTRACT = ["file", "frame", "found", "x_px", "y_px", "radius_px", "x_mm", "y_mm",
            "inliers", "confidence", "ms", "reason"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("us") / "ds"
    rc = main(["ultrasound", "render", "--out", str(out), "--count", "12", "--seed", "4",
               "--empty-fraction", "0.25", "--no-progress"])
    assert rc == 0
    return out


def _truth(d: Path) -> dict[str, dict[str, str]]:
    with open(d / "truth.csv", newline="") as fh:
        return {r["file"]: r for r in csv.DictReader(fh)}


def _json_lines(capsys: pytest.CaptureFixture[str], argv: list[str]) -> list[dict]:
    capsys.readouterr()
    assert main(argv) == 0
    out = capsys.readouterr().out
    return [json.loads(line) for line in out.splitlines() if line.strip()]


def test_render_writes_pngs_and_truth(dataset: Path, tmp_path: Path) -> None:
    truth = _truth(dataset)
    assert len(truth) == 12 and len(list(dataset.glob("frame_*.png"))) == 12
    row = truth["frame_0000.png"]
    assert list(row) == ["file", "index", "sheath_visible", "x_mm", "y_mm", "x_px", "y_px",
                         "radius_px", "visibility", "out_of_plane_mm", "speed_mm_s", "gain", "n_clutter"]
    assert {r["sheath_visible"] for r in truth.values()} == {"0", "1"}
    img = cv2.imread(str(dataset / "frame_0000.png"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (480, 640) and img.dtype == np.uint8
    # x_px/y_px follow the documented mapping: col = 320 + x/0.12 mm, row = 240 - y/0.12 mm
    assert float(row["x_px"]) == pytest.approx(320 + float(row["x_mm"]) / 0.12, abs=1e-2)
    assert float(row["y_px"]) == pytest.approx(240 - float(row["y_mm"]) / 0.12, abs=1e-2)
    # rerunnable: the same seed gives identical files
    again = tmp_path / "again"
    assert main(["ultrasound", "render", "--out", str(again), "--count", "3", "--seed", "4",
                 "--empty-fraction", "0.25", "--no-progress"]) == 0
    for name in ("frame_0000.png", "frame_0002.png"):
        assert (again / name).read_bytes() == (dataset / name).read_bytes()


def test_segment_json_contract(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    recs = _json_lines(capsys, ["segment", str(dataset), "--json", "--no-progress"])
    truth = _truth(dataset)
    assert list(KEYS) == CONTRACT
    assert len(recs) == 12
    for i, rec in enumerate(recs):
        assert list(rec) == CONTRACT  # exact keys, in order
        name = Path(rec["file"]).name
        assert rec["frame"] == i and name == f"frame_{i:04d}.png"
        assert isinstance(rec["found"], bool) and isinstance(rec["ms"], float) and rec["ms"] >= 0
        t = truth[name]
        if rec["found"]:
            assert rec["reason"] is None
            for k in ("x_px", "y_px", "radius_px", "x_mm", "y_mm", "confidence"):
                assert isinstance(rec[k], float)
            assert isinstance(rec["inliers"], int) and rec["inliers"] > 0
            err = np.hypot(rec["x_mm"] - float(t["x_mm"]), rec["y_mm"] - float(t["y_mm"]))
            assert err < 0.25
            assert rec["x_mm"] == pytest.approx((rec["x_px"] - 320) * 0.12, abs=1e-3)
            assert rec["y_mm"] == pytest.approx((240 - rec["y_px"]) * 0.12, abs=1e-3)
        else:
            assert isinstance(rec["reason"], str) and rec["reason"]
            for k in ("x_px", "y_px", "radius_px", "x_mm", "y_mm", "inliers", "confidence"):
                assert rec[k] is None
        assert rec["found"] == (t["sheath_visible"] == "1")


def test_segment_video_and_image_inputs(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    vid = tmp_path / "seq.avi"
    w = cv2.VideoWriter(str(vid), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (640, 480), False)
    names = [f"frame_{i:04d}.png" for i in range(4)]
    for n in names:
        w.write(cv2.imread(str(dataset / n), cv2.IMREAD_GRAYSCALE))
    w.release()
    recs = _json_lines(capsys, ["segment", str(vid), str(dataset / names[1]), "--json", "--track",
                                "--iterations", "400", "--no-progress"])
    assert [r["frame"] for r in recs] == [0, 1, 2, 3, 0]
    assert [r["file"] for r in recs] == [str(vid)] * 4 + [str(dataset / names[1])]
    truth = _truth(dataset)
    for rec, n in zip(recs[:4], names, strict=True):
        assert rec["found"] == (truth[n]["sheath_visible"] == "1")


def test_segment_mm_per_px_and_unreadable(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    name = next(n for n, r in _truth(dataset).items() if r["sheath_visible"] == "1")
    recs = _json_lines(capsys, ["segment", str(dataset / name), "--json", "--mm-per-px", "0.06"])
    assert recs[0]["found"] is False and recs[0]["reason"] == "radius out of band"
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png")
    recs = _json_lines(capsys, ["segment", str(bad), "--json"])
    assert recs[0]["reason"] == "unreadable image" and recs[0]["found"] is False


def test_segment_table_and_summary(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert main(["segment", str(dataset), "--no-progress"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["file", "frame", "found"]
    assert sum(1 for line in lines if "frame_00" in line) == 12
    visible = sum(r["sheath_visible"] == "1" for r in _truth(dataset).values())
    assert f"frames: 12   found: {visible} " in out
    assert "not found:" in out and "iterations 800" in out


def test_segment_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str], dataset: Path) -> None:
    assert main(["segment", str(tmp_path / "missing.png")]) == 2
    assert "no such file or directory" in capsys.readouterr().err
    assert main(["segment", str(dataset), "--iterations", "0"]) == 2
    assert "--iterations" in capsys.readouterr().err
    assert main(["segment", str(dataset), "--mm-per-px", "-1"]) == 2
    assert "--mm-per-px" in capsys.readouterr().err
    junk = tmp_path / "junk.dat"
    junk.write_bytes(b"\x00\x01")
    assert main(["segment", str(junk)]) == 2
    assert "not an image, video or directory" in capsys.readouterr().err
    assert main(["ultrasound", "render", "--out", str(tmp_path / "x"), "--count", "0"]) == 2
