"""Frame sources: image files, directories, video files (round trip), live capture thread."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from rads_core.config import HardwareConfig, UltrasoundConfig
from rads_core.hardware import FrameSource
from server.capture import CaptureError, CaptureSource, capture_from_config, parse_device
from server.frames import (
    DirectorySource,
    FrameSourceError,
    ImageFilesSource,
    VideoFileSource,
    list_images,
    open_frame_source,
)


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _level_image(level: int, shape: tuple[int, int] = (48, 64)) -> np.ndarray:
    img = np.full(shape, level, np.uint8)
    cv2.putText(img, str(level), (2, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, 255 - level, 2)
    return img


@pytest.fixture
def image_dir(tmp_path: Path) -> Path:
    d = tmp_path / "frames"
    d.mkdir()
    for i, name in enumerate(["f1.png", "f2.png", "f10.png", "f3.jpg", "f4.bmp"]):
        cv2.imwrite(str(d / name), _level_image(20 + 40 * i))
    (d / "notes.txt").write_text("not an image")
    return d


def _write_video(path: Path, levels: list[int], fps: float = 25.0) -> None:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (64, 48), False)
    assert w.isOpened()
    for lv in levels:
        w.write(_level_image(lv))
    w.release()


def test_directory_natural_order_and_unpaced_reading(image_dir: Path) -> None:
    assert [p.name for p in list_images(image_dir)] == ["f1.png", "f2.png", "f3.jpg", "f4.bmp", "f10.png"]
    src = DirectorySource(image_dir, paced=False, clock=FakeClock())
    assert isinstance(src, FrameSource) and len(src) == 5
    means = []
    for k in range(5):
        f = src.latest()
        assert f is not None and f.index == k and f.image.dtype == np.uint8 and f.image.ndim == 2
        means.append(f.image[40:, 40:].mean())
    assert src.latest() is None and src.exhausted
    # f1, f2, f3, f4, f10 were written with levels 20, 60, 140, 180, 100
    np.testing.assert_allclose(means, [20, 60, 140, 180, 100], atol=3)
    assert [f.index for f in src] == [0, 1, 2, 3, 4]  # iteration is independent of latest()


def test_unpaced_loop_keeps_counting(image_dir: Path) -> None:
    src = DirectorySource(image_dir, paced=False, loop=True, fps=10.0, clock=FakeClock())
    frames = [src.latest() for _ in range(12)]
    assert [f.index for f in frames if f] == list(range(12))
    assert np.array_equal(frames[0].image, frames[5].image)
    assert frames[11].t_exposure == pytest.approx(100.0 + 11 / 10.0)


def test_paced_directory_follows_the_clock(image_dir: Path) -> None:
    clock = FakeClock()
    src = DirectorySource(image_dir, fps=25.0, clock=clock)
    f0 = src.latest()
    assert f0 is not None and f0.index == 0 and f0.t_exposure == 100.0
    clock.t += 0.039
    assert src.latest() is f0  # not yet due: same frame
    clock.t += 0.002
    f1 = src.latest()
    assert f1 is not None and f1.index == 1 and f1.t_exposure == pytest.approx(100.04)
    clock.t = 100.0 + 3.5 / 25  # frame 2 was skipped: the newest is 3
    assert src.latest().index == 3
    clock.t = 110.0
    last = src.latest()
    assert last.index == 4 and src.exhausted
    looped = DirectorySource(image_dir, fps=25.0, loop=True, clock=clock)
    looped.latest()
    clock.t += 7 / 25
    f = looped.latest()
    assert f.index == 7 and np.array_equal(f.image, looped.latest().image)


def test_image_files_errors_and_unreadable(tmp_path: Path, image_dir: Path) -> None:
    with pytest.raises(FrameSourceError, match="no image files"):
        ImageFilesSource([])
    with pytest.raises(FrameSourceError, match="missing.png"):
        ImageFilesSource([tmp_path / "missing.png"])
    with pytest.raises(FrameSourceError, match="not a directory"):
        DirectorySource(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FrameSourceError, match="no image files"):
        DirectorySource(empty)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"this is not a png")
    good = image_dir / "f1.png"
    src = ImageFilesSource([good, bad], paced=False)
    a, b = src.latest(), src.latest()
    assert a.image.shape == b.image.shape and b.image.max() == 0  # blank frame, stream goes on
    assert src.unreadable == [bad]
    with pytest.raises(ValueError, match="fps"):
        ImageFilesSource([good], fps=0.0)


def test_colour_files_are_gray(tmp_path: Path) -> None:
    p = tmp_path / "c.png"
    cv2.imwrite(str(p), np.dstack([np.full((8, 8), v, np.uint8) for v in (10, 100, 200)]))
    f = ImageFilesSource([p], paced=False).latest()
    assert f.image.shape == (8, 8)


def test_video_file_round_trip(tmp_path: Path) -> None:
    levels = [10 + 20 * i for i in range(12)]
    path = tmp_path / "clip.avi"
    _write_video(path, levels, fps=25.0)
    src = VideoFileSource(path, paced=False, clock=FakeClock())
    assert src.fps == pytest.approx(25.0) and len(src) == 12
    got = []
    while (f := src.latest()) is not None:
        assert f.image.shape == (48, 64) and f.image.dtype == np.uint8
        got.append(f)
    assert [f.index for f in got] == list(range(12))
    np.testing.assert_allclose([f.image[40:, 40:].mean() for f in got], levels, atol=4)
    assert got[3].t_exposure == pytest.approx(100.0 + 3 / 25)
    src.close()
    assert src.latest() is None


def test_video_file_paced_skips_and_loops(tmp_path: Path) -> None:
    levels = [10 + 20 * i for i in range(10)]
    path = tmp_path / "clip.avi"
    _write_video(path, levels, fps=20.0)
    clock = FakeClock()
    src = VideoFileSource(path, clock=clock)
    assert src.latest().index == 0
    clock.t += 5.2 / 20
    f = src.latest()
    assert f.index == 5 and abs(f.image[40:, 40:].mean() - levels[5]) < 4
    clock.t += 100
    assert src.latest().index == 9 and src.exhausted
    looped = VideoFileSource(path, clock=clock, loop=True)
    looped.latest()
    clock.t += 13.1 / 20
    f = looped.latest()
    assert f.index == 13 and abs(f.image[40:, 40:].mean() - levels[3]) < 4
    with pytest.raises(FrameSourceError, match="no such video"):
        VideoFileSource(tmp_path / "missing.avi")
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(FrameSourceError, match="junk.avi"):
        VideoFileSource(junk)


def test_open_frame_source_dispatch(tmp_path: Path, image_dir: Path) -> None:
    vid = tmp_path / "v.avi"
    _write_video(vid, [50, 60])
    assert isinstance(open_frame_source(image_dir), DirectorySource)
    assert isinstance(open_frame_source(image_dir / "f1.png"), ImageFilesSource)
    assert isinstance(open_frame_source(vid), VideoFileSource)
    with pytest.raises(FrameSourceError, match="no such file"):
        open_frame_source(tmp_path / "nothing")
    odd = tmp_path / "data.xyz"
    odd.write_bytes(b"garbage")
    with pytest.raises(FrameSourceError, match="not an image, video or directory"):
        open_frame_source(odd)


# ------------------------------------------------------------------------------ capture
class FakeCapture:
    """A VideoCapture stand-in: ``n`` BGR frames with value = counter, then nothing."""

    def __init__(self, n: int, opened: bool = True, shape: tuple[int, int] = (120, 160)) -> None:
        self.n, self.opened, self.shape = n, opened, shape
        self.count = 0
        self.released = False
        self.props: dict[int, float] = {}
        self.done = threading.Event()

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return self.opened

    def set(self, prop: int, value: float) -> bool:
        self.props[prop] = value
        return True

    def read(self) -> tuple[bool, np.ndarray | None]:
        if self.count >= self.n:
            self.done.set()
            time.sleep(0.005)
            return False, None
        img = np.full((*self.shape, 3), self.count % 256, np.uint8)
        self.count += 1
        return True, img

    def release(self) -> None:
        self.released = True


def _wait(cond, timeout: float = 5.0) -> bool:  # noqa: ANN001
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def test_capture_keeps_only_the_newest_and_detects_a_stall() -> None:
    fake = FakeCapture(50)
    src = CaptureSource(0, capture_factory=lambda dev: fake, stall_timeout=0.05, crop=(10, 20, 100, 50))
    try:
        assert isinstance(src, FrameSource)
        assert fake.props.get(cv2.CAP_PROP_BUFFERSIZE) == 1
        assert fake.done.wait(5.0)
        f = src.latest()
        assert f is not None and f.index == 49 and int(f.image[0, 0]) == 49  # newest only
        assert f.image.shape == (50, 100)  # cropped sector, gray
        assert _wait(lambda: src.stalled)  # no new frame for > stall_timeout
        assert src.error == "device delivered no frame" and not src.ended
        assert src.frames_grabbed == 50
    finally:
        src.close()
    assert fake.released


def test_capture_scale_delay_and_open_error() -> None:
    clock = FakeClock()
    fake = FakeCapture(3)
    with CaptureSource("0", capture_factory=lambda dev: fake, scale=(80, 60), clock=clock, exposure_delay=0.2) as src:
        assert _wait(lambda: src.latest() is not None)
        f = src.latest()
        assert f.image.shape == (60, 80) and f.t_exposure == pytest.approx(99.8)
    with pytest.raises(CaptureError, match="cannot open capture device 3"):
        CaptureSource(3, capture_factory=lambda dev: FakeCapture(1, opened=False))
    with pytest.raises(CaptureError, match="crop"):
        CaptureSource(0, crop=(0, 0, 10, 0), capture_factory=lambda dev: FakeCapture(1))
    with pytest.raises(CaptureError, match="scale"):
        CaptureSource(0, scale=(0, 10), capture_factory=lambda dev: FakeCapture(1))
    assert parse_device("0") == 0 and parse_device("rtsp://x/y") == "rtsp://x/y" and parse_device(2) == 2


def test_capture_crop_outside_picture_is_reported() -> None:
    fake = FakeCapture(5)
    with CaptureSource(0, crop=(500, 500, 10, 10), capture_factory=lambda dev: fake) as src:
        assert _wait(lambda: src.error is not None and "outside" in src.error)
        assert src.latest() is None


def test_capture_from_a_real_video_file(tmp_path: Path) -> None:
    path = tmp_path / "grab.avi"
    _write_video(path, [30, 60, 90, 120])
    hw = HardwareConfig(capture_device=str(path), crop=(0, 0, 32, 24))
    us = UltrasoundConfig(width_px=64, height_px=48)
    src = capture_from_config(hw, us)
    try:
        assert _wait(lambda: src.ended)
        f = src.latest()
        assert f is not None and f.index == 3 and f.image.shape == (48, 64)  # crop, then resize
        assert src.stalled
    finally:
        src.close()
    with pytest.raises(CaptureError, match="missing.avi"):
        CaptureSource(str(tmp_path / "missing.avi"))


def test_synthetic_source_renders_the_provider_tip_with_delay() -> None:
    from rads_core.config import RadsConfig
    from rads_core.segmentation import segment_tip
    from server.frames import SyntheticSource

    cfg = RadsConfig()
    clock = FakeClock()
    src = SyntheticSource(cfg.ultrasound, cfg.geometry.sheath_radius,
                          lambda t: (0.004 * np.sin(t), -0.003), clock=clock, seed=3)
    assert isinstance(src, FrameSource)
    assert src.latest() is None  # nothing exposed long enough ago yet (delay 0.2 s)
    clock.t += 0.2 + 3.5 / 25
    f = src.latest()
    assert f is not None and f.index == 3 and f.t_exposure == pytest.approx(100.0 + 3 / 25)
    assert src.latest() is f
    det = segment_tip(f.image, cfg.segmentation, cfg.ultrasound, cfg.geometry.sheath_radius)
    assert det.found
    assert det.x_m == pytest.approx(0.004 * np.sin(f.t_exposure), abs=0.15e-3)
    assert det.y_m == pytest.approx(-0.003, abs=0.15e-3)
    src.close()
    assert src.latest() is None
