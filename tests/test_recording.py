"""Session recorder and reader: round trip, drops, crash safety, frame replay."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rads_core.config import RadsConfig, loads, replace
from rads_core.hardware import Frame, FrameSource
from server.recording import (
    CYCLE_FIELDS,
    FieldSpec,
    Recording,
    RecordingError,
    RecordingFormatError,
    ReplayFrameSource,
    SessionRecorder,
    record_from_snapshot,
)

MODES = ("idle", "tracking", "hold", "estop", "fault")


def synthetic_rows(n: int, seed: int = 0) -> list[dict[str, object]]:
    """Cycle records with every schema field set to a seeded random value."""
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(n):
        row: dict[str, object] = {}
        for spec in CYCLE_FIELDS:
            kind = np.dtype(spec.dtype).kind
            if spec.name == "t":
                row["t"] = 0.04 * k
            elif spec.name in ("cycle", "frame_index"):
                row[spec.name] = k
            elif spec.name == "mode":
                row["mode"] = MODES[int(rng.integers(len(MODES)))]
            elif spec.name == "faults":
                row["faults"] = "" if k % 3 else f"lost tip; frame timeout {k}"
            elif kind == "f":
                row[spec.name] = float(rng.normal()) * 1e-3 if k % 5 else math.nan
            else:
                row[spec.name] = int(rng.integers(0, 2))
        rows.append(row)
    return rows


def test_round_trip_every_field_and_frame(tmp_path: Path) -> None:
    cfg = replace(RadsConfig(), mpc={"horizon": 20})
    rows = synthetic_rows(300)
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, (60, 80), dtype=np.uint8) for _ in rows]
    with SessionRecorder(tmp_path / "r.h5", cfg, queue_size=1000, frame_every=1, blocking=True,
                         metadata={"experiment": "unit"}) as rec:
        for row, img in zip(rows, images, strict=True):
            assert rec.record(row, img)
    stats = rec.stats
    assert (stats.rows, stats.frames, stats.dropped_records, stats.bad_values) == (300, 300, 0, 0)
    with Recording(tmp_path / "r.h5") as r:
        assert r.complete
        assert r.config == cfg
        assert r.attrs["experiment"] == "unit"
        assert r.n_cycles == 300 and r.n_frames == 300
        assert [s.name for s in r.schema] == [s.name for s in CYCLE_FIELDS]
        for spec in CYCLE_FIELDS:
            got = r.field(spec.name)
            want = np.array([row[spec.name] for row in rows], dtype=object)
            if np.dtype(spec.dtype).kind == "f":
                np.testing.assert_array_equal(got, want.astype(float))  # NaN == NaN here
            elif np.dtype(spec.dtype).kind == "S":
                assert list(got) == list(want)
            else:
                assert got.tolist() == want.astype(int).tolist()
        for i in (0, 17, 299):
            np.testing.assert_array_equal(r.frame(i), images[i])
        np.testing.assert_array_equal(r.frame_table("row"), np.arange(300))
        np.testing.assert_array_equal(r.frame_table("t"), 0.04 * np.arange(300))
        assert r.status["dropped_records"] == 0 and r.status["closed"] == 1
        assert r.field("t").dtype == np.float64
    # a standard HDF5 reader sees the documented layout with units
    with h5py.File(tmp_path / "r.h5", "r") as f:
        assert f["cycles/measured_x"].attrs["unit"] == "m"
        assert f["cycles/time_total_ms"].attrs["unit"] == "ms"
        assert f["frames/images"].compression == "gzip"
        assert f["frames/images"].chunks == (1, 60, 80)
        assert loads(f.attrs["config_toml"]).mpc.horizon == 20


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(values=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=1, max_size=40))
def test_float_columns_store_exact_bits(tmp_path: Path, values: list[float]) -> None:
    path = tmp_path / f"f{abs(hash(tuple(map(repr, values))))}.h5"
    with SessionRecorder(path, queue_size=100) as rec:
        for k, v in enumerate(values):
            rec.record({"t": float(k), "slack": v})
    with Recording(path) as r:
        np.testing.assert_array_equal(r.field("slack"), np.array(values))
    path.unlink()


def test_unknown_field_rejected_and_extra_fields_stored(tmp_path: Path) -> None:
    with SessionRecorder(tmp_path / "a.h5") as rec:
        with pytest.raises(RecordingError, match=r"unknown recording field\(s\) \['mesured_x'\]"):
            rec.record({"t": 0.0, "mesured_x": 1.0})
    extra = (FieldSpec("qp_iterations", "i8", "1", "OSQP iterations", -1),)
    with SessionRecorder(tmp_path / "b.h5", extra_fields=extra) as rec:
        rec.record({"t": 0.0, "qp_iterations": 42})
        rec.record({"t": 0.04})
    with Recording(tmp_path / "b.h5") as r:
        assert r.field("qp_iterations").tolist() == [42, -1]
        assert math.isnan(r.field("measured_x")[1])  # missing -> fill
        assert r.field("frame_index").tolist() == [-1, -1]
    with pytest.raises(RecordingError, match="declared twice"):
        SessionRecorder(tmp_path / "c.h5", extra_fields=(FieldSpec("t", "f8", "s", "", 0.0),))
    with pytest.raises(RecordingError, match="already exists"):
        SessionRecorder(tmp_path / "b.h5")


def test_bad_values_become_fill_and_are_counted(tmp_path: Path) -> None:
    with SessionRecorder(tmp_path / "a.h5") as rec:
        rec.record({"t": 0.0, "measured_x": "oops", "cycle": math.inf, "clamped": True,
                    "mode": "tracking", "inliers": np.int32(7), "slack": np.float32(0.5)})
    assert rec.stats.bad_values == 2
    with Recording(tmp_path / "a.h5") as r:
        assert math.isnan(r.field("measured_x")[0])
        assert r.field("cycle").tolist() == [-1]
        assert r.field("clamped").tolist() == [1]
        assert r.field("inliers").tolist() == [7]
        assert r.field("slack").tolist() == [0.5]
        assert r.status["bad_values"] == 2


def test_full_queue_drops_and_counts_without_blocking(tmp_path: Path) -> None:
    gate = threading.Event()
    entered = threading.Event()

    class SlowRecorder(SessionRecorder):
        def _write(self, *args, **kwargs):  # type: ignore[no-untyped-def]
            entered.set()
            gate.wait(10)
            return super()._write(*args, **kwargs)

    rec = SlowRecorder(tmp_path / "a.h5", queue_size=4, flush_interval=0.05, frame_lag_limit=60.0)
    assert rec.record({"t": 0.0}, np.zeros((8, 8), np.uint8))
    assert entered.wait(10)  # the writer thread is now stuck in its first write
    results = [rec.record({"t": 0.04 * (k + 1)}, np.zeros((8, 8), np.uint8)) for k in range(10)]
    assert results == [True] * 4 + [False] * 6
    assert rec.stats.dropped_records == 6 and rec.stats.dropped_frames == 6
    gate.set()
    stats = rec.close()
    assert stats.rows == 5 and stats.frames == 5 and stats.dropped_records == 6
    with Recording(tmp_path / "a.h5") as r:
        assert r.n_cycles == 5
        assert r.status["dropped_records"] == 6


def test_frame_every_dedup_and_shape_rejection(tmp_path: Path) -> None:
    cfg = replace(RadsConfig(), recording={"frame_every": 3})
    img = np.zeros((16, 24), np.uint8)
    with SessionRecorder(tmp_path / "a.h5", cfg, queue_size=200, blocking=True) as rec:
        for k in range(30):
            # each frame is used by two cycles (same index): stored at most once
            frame = Frame(image=img + (k // 2), t_exposure=0.04 * (k // 2) - 0.2, index=k // 2)
            rec.record({"t": 0.04 * k, "cycle": k}, frame)
        # the 16th new frame is due (every 3rd) but has the wrong shape
        rec.record({"t": 9.0}, Frame(np.zeros((5, 5), np.uint8), 8.8, 100))
    assert rec.stats.rejected_frames == 1
    with Recording(tmp_path / "a.h5") as r:
        assert r.frame_table("index").tolist() == [0, 3, 6, 9, 12]
        assert r.frame_table("row").tolist() == [0, 6, 12, 18, 24]
        np.testing.assert_allclose(r.frame_table("t_exposure"), 0.04 * np.array([0, 3, 6, 9, 12]) - 0.2)
        assert int(r.frame(2)[0, 0]) == 6
        assert r.field("frame_index")[:4].tolist() == [0, 0, 1, 1]
    with SessionRecorder(tmp_path / "b.h5", frame_every=0) as rec:
        rec.record({"t": 0.0}, img)
    with Recording(tmp_path / "b.h5") as r:
        assert r.n_frames == 0 and r.n_cycles == 1
    with SessionRecorder(tmp_path / "c.h5", frame_every=1, blocking=True) as rec:
        rec.record({"t": 0.0}, np.zeros((16, 24), np.float32))  # wrong dtype
        rec.record({"t": 0.04}, np.zeros((2, 16, 24), np.uint8))  # not 2-D
        rec.record({"t": 0.08}, img)
    assert rec.stats.rejected_frames == 2 and rec.stats.frames == 1
    with Recording(tmp_path / "c.h5") as r:
        assert r.frame_table("row").tolist() == [2] and r.frame_shape == (16, 24)


def test_events_regions_from_snapshots(tmp_path: Path) -> None:
    sq = [[0.004, -0.01], [0.02, -0.01], [0.02, 0.01], [0.004, 0.01]]
    snaps = []
    for k in range(6):
        regions = {"1": np.array(sq)} if k >= 2 else {}
        snaps.append(SimpleNamespace(
            t=0.04 * k, cycle=k, mode=SimpleNamespace(value="tracking"),
            measured=None if k == 3 else (0.001 * k, -0.001), estimate=(0.001, 0.002, 0.025),
            reference=(0.0, 0.001), desired=(0.0, 0.0), valve_enabled=True, regions=regions,
            limits={"position_max": 0.01, "speed_max": 0.02},
            loop_stats={"stage_ms": {"segmentation": 3.0, "ekf": 0.1, "mpc": 1.5, "total": 5.0}},
            faults=("lost tip",) if k == 3 else (),
            frame=Frame(np.full((8, 8), k, np.uint8), 0.04 * k - 0.2, k),
            detection=SimpleNamespace(inliers=30, confidence=0.9),
            truth={"tip": np.array([0.0011, -0.0009, 0.0249])},
        ))
    fields, frame = record_from_snapshot(snaps[3])
    assert fields["mode"] == "tracking" and "measured_x" not in fields
    assert fields["faults"] == "lost tip" and fields["time_mpc_ms"] == 1.5
    assert fields["true_z"] == pytest.approx(0.0249) and fields["frame_index"] == 3
    assert frame is snaps[3].frame
    with SessionRecorder(tmp_path / "a.h5", queue_size=100, blocking=True) as rec:
        for s in snaps:
            rec.record_snapshot(s)
    with Recording(tmp_path / "a.h5") as r:
        kinds = [(e.kind, e.t) for e in r.events]
        assert kinds == [("regions", 0.0), ("limits", 0.0), ("regions", pytest.approx(0.08))]
        assert len(r.regions()) == 1
        np.testing.assert_array_equal(r.regions()[0], np.array(sq))
        assert r.field("valve_enabled").tolist() == [1] * 6
        assert np.isnan(r.field("measured_x")[3]) and r.field("measured_x")[4] == 0.004
        assert r.n_frames == 6


CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from server.recording import SessionRecorder
    rec = SessionRecorder(sys.argv[1], queue_size=10000, flush_interval=0.2,
                          frame_lag_limit=1e9)
    img = np.arange(48 * 64, dtype=np.uint32).reshape(48, 64).astype(np.uint8)
    k = 0
    reported = 0
    while True:
        rec.record({"t": 0.01 * k, "cycle": k, "slack": k * 1e-6}, img)
        k += 1
        rows = rec.stats.rows
        if rows != reported:
            reported = rows
            print(rows, flush=True)  # rows the writer has flushed to the file so far
        time.sleep(0.002)
    """
)


def test_sigkilled_writer_leaves_readable_file(tmp_path: Path) -> None:
    path = tmp_path / "killed.h5"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE,
                            text=True, env=env)
    try:
        flushed = []
        assert proc.stdout is not None
        for line in proc.stdout:
            flushed.append(int(line))
            if len(flushed) >= 4:  # several flushes happened
                break
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    last_flushed = flushed[-1]
    with Recording(path) as r:
        assert not r.complete
        n = r.n_cycles
        # everything flushed before the kill is there (the writer flushes every 0.2 s)
        assert n >= last_flushed > 0
        np.testing.assert_array_equal(r.field("cycle"), np.arange(n))
        np.testing.assert_allclose(r.field("t"), 0.01 * np.arange(n))
        np.testing.assert_allclose(r.field("slack"), 1e-6 * np.arange(n))
        assert r.n_frames >= last_flushed
        want = np.arange(48 * 64, dtype=np.uint32).reshape(48, 64).astype(np.uint8)
        np.testing.assert_array_equal(r.frame(r.n_frames - 1), want)
        assert r.status["rows"] >= last_flushed


def test_reader_rejects_non_recordings(tmp_path: Path) -> None:
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = [1, 2, 3]
    with pytest.raises(RecordingFormatError, match="not a rads-recording file"):
        Recording(tmp_path / "other.h5")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(RecordingFormatError, match="cannot open as HDF5"):
        Recording(tmp_path / "junk.h5")
    with pytest.raises(RecordingFormatError, match="no such recording"):
        Recording(tmp_path / "missing.h5")


def _frames_file(tmp_path: Path, n: int = 10) -> Path:
    path = tmp_path / "frames.h5"
    with SessionRecorder(path, queue_size=100, blocking=True) as rec:
        for k in range(n):
            rec.record({"t": 1.0 + 0.04 * k, "frame_index": k, "frame_t_exposure": 0.8 + 0.04 * k},
                       np.full((4, 6), k, np.uint8))
    return path


def test_replay_as_fast_as_asked(tmp_path: Path) -> None:
    src = ReplayFrameSource(_frames_file(tmp_path), speed=None)
    assert isinstance(src, FrameSource)
    frames = []
    while (f := src.latest()) is not None:
        frames.append(f)
    assert [int(f.image[0, 0]) for f in frames] == list(range(10))
    assert [f.index for f in frames] == list(range(10))
    np.testing.assert_allclose([f.t_exposure for f in frames], 0.8 + 0.04 * np.arange(10))
    assert src.exhausted
    src.close()
    looped = ReplayFrameSource(_frames_file(tmp_path / "b"), speed=None, loop=True)
    got = [looped.latest() for _ in range(25)]
    assert [int(f.image[0, 0]) for f in got if f] == [k % 10 for k in range(25)]
    assert [f.index for f in got if f] == list(range(25))
    ts = np.array([f.t_exposure for f in got if f])
    assert np.all(np.diff(ts) > 0)  # times keep increasing across loops
    looped.close()


def test_replay_paced_on_a_given_clock(tmp_path: Path) -> None:
    now = [100.0]
    src = ReplayFrameSource(_frames_file(tmp_path), speed=2.0, clock=lambda: now[0])
    f0 = src.latest()
    assert f0 is not None and int(f0.image[0, 0]) == 0
    assert f0.t_exposure == pytest.approx(100.0 - 0.2 / 2.0)  # recorded delay, scaled
    now[0] += 0.05  # 0.1 s of recording at speed 2
    f1 = src.latest()
    assert f1 is not None and int(f1.image[0, 0]) == 2 and f1.index == 1
    assert src.latest().index == 1  # same frame again until the next is due
    now[0] += 10.0
    assert int(src.latest().image[0, 0]) == 9 and src.exhausted
    with pytest.raises(ValueError, match="speed must be > 0"):
        ReplayFrameSource(_frames_file(tmp_path / "c"), speed=0.0)


def test_recording_a_simulated_run_reads_back_the_snapshots(tmp_path: Path) -> None:
    from server.backends import build_sim_backend
    from server.clock import SimClock
    from server.commands import SetTrajectory, SetValveCompensation, Start
    from server.loop import ControlService

    cfg = replace(RadsConfig(), plant={"seed": 3}, segmentation={"seed": 3},
                  recording={"frame_every": 2})
    clock = SimClock(0.0)
    backend = build_sim_backend(cfg, clock, 3)
    rec = SessionRecorder(tmp_path / "sim.h5", cfg, queue_size=1000, blocking=True)
    svc = ControlService(cfg, backend.actuators, backend.frames, clock=clock,
                         beats=backend.beats, truth=backend.truth, recorder=rec)
    snaps = []
    svc.add_listener(snaps.append)
    for c in (SetValveCompensation(False), SetTrajectory("circle", radius=0.006, speed=0.002),
              Start(source="test")):
        assert svc.submit(c).accepted
    try:
        svc.run_steps(60)
    finally:
        svc.stop()
        backend.close()
    stats = rec.close()
    assert stats.dropped_records == 0 and stats.bad_values == 0 and stats.error is None
    with Recording(tmp_path / "sim.h5") as r:
        assert r.n_cycles == len(snaps) == 60
        assert r.field("cycle").tolist() == [s.cycle for s in snaps]
        assert r.field("t").tolist() == [s.t for s in snaps]
        assert list(r.field("mode")) == [s.mode for s in snaps]
        assert "tracking" in set(r.field("mode"))
        est = np.array([s.estimate for s in snaps])
        np.testing.assert_array_equal(r.field("estimate_x"), est[:, 0])
        np.testing.assert_array_equal(r.field("estimate_z"), est[:, 2])
        meas = np.array([s.measured if s.measured is not None else (np.nan, np.nan) for s in snaps])
        np.testing.assert_array_equal(r.field("measured_y"), meas[:, 1])
        tip = np.array([s.truth["tip"] for s in snaps])
        np.testing.assert_array_equal(r.field("true_x"), tip[:, 0])
        cmd = np.array([s.command if s.command is not None else (np.nan,) * 3 for s in snaps])
        np.testing.assert_array_equal(r.field("psi_x"), cmd[:, 0])
        np.testing.assert_array_equal(r.field("stage_z"), cmd[:, 2])
        np.testing.assert_array_equal(r.field("time_total_ms"),
                                      [s.loop_stats.stage_ms["total"] for s in snaps])
        # frames: every 2nd new frame, bit-identical to what the loop saw
        seen = {}
        for s in snaps:
            if s.frame is not None:
                seen.setdefault(s.frame.index, s.frame.image)
        new_indices = sorted(seen)
        assert r.frame_table("index").tolist() == new_indices[::2]
        for i, idx in enumerate(r.frame_table("index")):
            np.testing.assert_array_equal(r.frame(i), seen[int(idx)])


def test_open_session_recorder_follows_the_config(tmp_path: Path) -> None:
    from server.recording import open_session_recorder

    cfg = replace(RadsConfig(), recording={"directory": str(tmp_path / "recs"), "queue_size": 7,
                                           "flush_interval": 0.1, "compression_level": 0})
    assert open_session_recorder(cfg) is None
    rec = open_session_recorder(replace(cfg, recording={"enabled": True}), prefix="exp")
    assert rec is not None
    assert rec.path.parent == tmp_path / "recs" and rec.id.startswith("exp-")
    assert rec._queue.maxsize == 7 and rec.flush_interval == 0.1
    rec.record({"t": 0.0}, np.ones((4, 4), np.uint8))
    rec.close()
    with h5py.File(rec.path, "r") as f:
        assert f["frames/images"].compression is None
        assert f["frames/images"][0].tolist() == np.ones((4, 4)).tolist()
    with pytest.raises(RecordingError, match="flush_interval"):
        SessionRecorder(tmp_path / "x.h5", flush_interval=2.0)
    # file problems are OSErrors too (what `rads serve` catches)
    with pytest.raises(OSError, match="already exists"):
        SessionRecorder(rec.path)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(OSError):
        open_session_recorder(replace(cfg, recording={"enabled": True,
                                                      "directory": str(tmp_path / "afile")}))


def test_first_frames_arriving_after_the_first_flush_set_the_frame_shape(tmp_path: Path) -> None:
    rec = SessionRecorder(tmp_path / "late.h5", flush_interval=0.02, queue_size=100,
                          blocking=True)
    try:
        for k in range(5):
            rec.record({"t": 0.04 * k})  # no frames yet (e.g. the grabber is still starting)
        for _ in range(500):  # bounded wait for the first flush (SWMR on, provisional shape)
            if rec.stats.rows == 5:
                break
            threading.Event().wait(0.01)
        assert rec.stats.rows == 5
        with Recording(tmp_path / "late.h5") as r:
            assert r.frame_shape == (480, 640)  # provisional: the configured image size
        for k in range(5, 8):
            rec.record({"t": 0.04 * k}, np.full((30, 50), k, np.uint8))
    finally:
        stats = rec.close()
    assert stats.rejected_frames == 0 and stats.error is None
    with Recording(tmp_path / "late.h5") as r:
        assert r.frame_shape == (30, 50) and r.n_frames == 3 and r.n_cycles == 8
        assert [int(r.frame(i)[0, 0]) for i in range(3)] == [5, 6, 7]
        assert r.frame_table("row").tolist() == [5, 6, 7]


def test_a_failing_writer_reports_and_keeps_draining(tmp_path: Path) -> None:
    class BrokenRecorder(SessionRecorder):
        def _write(self, *args, **kwargs):  # type: ignore[no-untyped-def]
            raise OSError("disk full")

    rec = BrokenRecorder(tmp_path / "b.h5", queue_size=4, flush_interval=0.02)
    accepted = 0
    for k in range(40):  # far more than the queue holds: never blocks, never raises
        accepted += rec.record({"t": 0.04 * k}, np.zeros((4, 4), np.uint8))
        threading.Event().wait(0.002)
    stats = rec.close()
    assert stats.error == "OSError: disk full"
    assert stats.rows == 0
    assert stats.rows + stats.dropped_records == 40  # every record is accounted for
    assert stats.dropped_frames == 40 and accepted >= 1


def test_frames_are_shed_when_the_writer_falls_behind(tmp_path: Path) -> None:
    """Records that waited too long keep their row but lose their frame (counted)."""
    gate = threading.Event()
    entered = threading.Event()

    class SlowRecorder(SessionRecorder):
        def _write(self, *args, **kwargs):  # type: ignore[no-untyped-def]
            entered.set()
            gate.wait(10)
            return super()._write(*args, **kwargs)

    rec = SlowRecorder(tmp_path / "a.h5", queue_size=50, flush_interval=0.05,
                       frame_lag_limit=0.0)  # any wait counts as "behind"
    rec.record({"t": 0.0}, np.zeros((8, 8), np.uint8))
    assert entered.wait(10)
    for k in range(10):
        assert rec.record({"t": 0.04 * (k + 1)}, np.zeros((8, 8), np.uint8))
    threading.Event().wait(0.01)  # they now wait in the queue behind the stuck write
    gate.set()
    stats = rec.close()
    assert stats.rows == 11 and stats.dropped_records == 0
    assert stats.frames + stats.dropped_frames == 11 and stats.dropped_frames >= 10
    with Recording(tmp_path / "a.h5") as r:
        assert r.n_cycles == 11 and r.status["dropped_frames"] == stats.dropped_frames


def test_blocking_mode_never_drops(tmp_path: Path) -> None:
    with SessionRecorder(tmp_path / "b.h5", queue_size=1, blocking=True) as rec:
        for k in range(50):
            assert rec.record({"t": 0.04 * k}, np.full((8, 8), k, np.uint8))
    assert (rec.stats.rows, rec.stats.frames, rec.stats.dropped_records,
            rec.stats.dropped_frames) == (50, 50, 0, 0)
