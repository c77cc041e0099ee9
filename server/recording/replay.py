"""Offline replay of a recording: re-run segmentation, or the whole loop, on recorded frames.

- :func:`compare_segmentation` runs B's :func:`rads_core.segmentation.segment_tip` on each
  stored frame, the way the loop does (one RANSAC generator seeded with
  ``segmentation.seed`` and consumed frame after frame; search window around the
  estimate the loop had at the frame's exposure time while the previous frame was found),
  and compares with the detection recorded in the same cycle. With ``frame_every = 1`` and
  the recorded configuration the result is identical; with another configuration (``rads
  replay --config``) it shows what a parameter change would have done on real data.
- :func:`run_offline_loop` runs L's :class:`server.loop.ControlService` on a simulated
  clock with a :class:`~server.recording.reader.ReplayFrameSource` (frames paced at their
  recorded times) and ideal actuators (:class:`IdealActuators`: the measured joints are the
  last command). It is an *open-loop* replay: the recorded frames do not react to the new
  commands, so it checks segmentation + EKF + controller on recorded data, not tracking.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rads_core.config import RadsConfig

from .reader import Recording, ReplayFrameSource
from .writer import SessionRecorder

__all__ = [
    "FrameComparison",
    "IdealActuators",
    "OfflineLoopResult",
    "SegmentationComparison",
    "compare_segmentation",
    "run_offline_loop",
]

MM = 1e3


@dataclass(frozen=True)
class FrameComparison:
    """One frame: recorded vs replayed detection (metres; NaN when not found)."""

    frame: int
    row: int
    recorded: tuple[float, float]
    replayed: tuple[float, float]
    inliers: int
    time_ms: float

    @property
    def recorded_found(self) -> bool:
        """Whether the loop found the tip in this frame."""
        return bool(np.isfinite(self.recorded).all())

    @property
    def replayed_found(self) -> bool:
        """Whether the replay found the tip."""
        return bool(np.isfinite(self.replayed).all())

    @property
    def difference_mm(self) -> float:
        """Distance between the two detections [mm] (NaN unless both found)."""
        d = np.subtract(self.replayed, self.recorded)
        return float(np.hypot(d[0], d[1]) * MM)


@dataclass(frozen=True)
class SegmentationComparison:
    """Summary of :func:`compare_segmentation`."""

    frames: int
    recorded_found: int
    replayed_found: int
    both_found: int
    found_agreement: float
    identical: int
    difference_mm: dict[str, float]
    mean_time_ms: float
    per_frame: list[FrameComparison] = field(repr=False)

    def format(self) -> str:
        """Human-readable multi-line summary."""
        d = self.difference_mm
        diff = (f"p50 {d['p50']:.4f}  p95 {d['p95']:.4f}  max {d['max']:.4f} mm"
                if d else "no frame found by both")
        return "\n".join([
            f"frames replayed         {self.frames}",
            f"found (recorded/replay) {self.recorded_found} / {self.replayed_found}",
            f"found status agrees     {self.found_agreement * 100:.1f} %",
            f"identical detections    {self.identical} of {self.both_found} found by both",
            f"position difference     {diff}",
            f"segmentation time       {self.mean_time_ms:.2f} ms mean per frame (this machine)",
        ])


def _window_rows(rec: Recording) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Cycle times and, per row, the first row of its tracking segment (EKF restart)."""
    t = rec.field("t").astype(float)
    mode = rec.field("mode")
    start = np.zeros(t.size, dtype=np.int64)
    s = 0
    for i in range(t.size):
        if mode[i] == "tracking" and (i == 0 or mode[i - 1] != "tracking"):
            s = i
        start[i] = s
    return t, start


def compare_segmentation(
    rec: Recording,
    cfg: RadsConfig | None = None,
    *,
    window: bool | None = None,
    limit: int | None = None,
    on_frame: Callable[[int, int], None] | None = None,
) -> SegmentationComparison:
    """Re-run the segmentation on every stored frame and compare with the recording.

    Parameters
    ----------
    rec : Recording
    cfg : RadsConfig, optional
        Segmentation/ultrasound/geometry parameters (default: the recorded configuration).
    window : bool, optional
        Search window around the recorded estimate at the exposure time (default
        ``cfg.loop.search_window``, as the loop); False: whole frame.
    limit : int, optional
        Replay only the first ``limit`` frames.
    on_frame : callable (i, n), optional
        Progress callback.
    """
    from rads_core.segmentation import segment_tip
    from rads_core.ultrasound import px_from_m

    cfg = cfg if cfg is not None else rec.config
    use_window = cfg.loop.search_window if window is None else bool(window)
    n = rec.n_frames if limit is None else min(rec.n_frames, int(limit))
    rows = rec.frame_table("row")
    texp = rec.frame_table("t_exposure").astype(float)
    mx, my = rec.field("measured_x"), rec.field("measured_y")
    ex, ey = rec.field("estimate_x"), rec.field("estimate_y")
    t, seg_start = _window_rows(rec)
    period = cfg.loop.period
    rng = np.random.default_rng(cfg.segmentation.seed)
    miss = 0
    out: list[FrameComparison] = []
    for i in range(n):
        row = int(rows[i])
        center = None
        if use_window and miss == 0 and row < t.size:
            lag = int(round((t[row] - texp[i]) / period)) if math.isfinite(texp[i]) else 0
            j = max(row - max(lag, 0), int(seg_start[row]))
            p = np.array([ex[j], ey[j]])
            if np.isfinite(p).all():
                center = px_from_m(cfg.ultrasound, p)
        t0 = time.perf_counter()
        det = segment_tip(rec.frame(i), cfg.segmentation, cfg.ultrasound,
                          cfg.geometry.sheath_radius, window_center_px=center, rng=rng)
        dt = (time.perf_counter() - t0) * 1e3
        found = det.found and det.x_m is not None and det.y_m is not None
        miss = 0 if found else miss + 1
        replayed = (float(det.x_m), float(det.y_m)) if found else (math.nan, math.nan)  # type: ignore[arg-type]
        recorded = (float(mx[row]), float(my[row])) if row < mx.size else (math.nan, math.nan)
        out.append(FrameComparison(i, row, recorded, replayed, int(det.inliers), dt))
        if on_frame is not None:
            on_frame(i, n)
    rf = np.array([c.recorded_found for c in out], dtype=bool)
    pf = np.array([c.replayed_found for c in out], dtype=bool)
    both = rf & pf
    diffs = np.array([c.difference_mm for c in out])[both] if out else np.zeros(0)
    stats = {}
    if diffs.size:
        stats = {"p50": float(np.percentile(diffs, 50)), "p95": float(np.percentile(diffs, 95)),
                 "max": float(diffs.max())}
    return SegmentationComparison(
        frames=len(out), recorded_found=int(rf.sum()), replayed_found=int(pf.sum()),
        both_found=int(both.sum()), found_agreement=float(np.mean(rf == pf)) if out else 1.0,
        identical=int(np.count_nonzero(diffs < 1e-9)), difference_mm=stats,
        mean_time_ms=float(np.mean([c.time_ms for c in out])) if out else 0.0, per_frame=out,
    )


class IdealActuators:
    """Drives that follow every command exactly (offline replay only).

    Implements :class:`rads_core.hardware.Actuators`; ``q = [psi_x, psi_y, z_stage]``.
    """

    def __init__(self, q0: NDArray[np.float64] | None = None) -> None:
        self._q = np.zeros(3) if q0 is None else np.asarray(q0, dtype=float).copy()
        self._enabled = False

    def enable(self) -> None:
        """Motor on."""
        self._enabled = True

    def disable(self) -> None:
        """Motor off."""
        self._enabled = False

    @property
    def enabled(self) -> bool:
        """Whether enabled."""
        return self._enabled

    def servo_jp(self, q: NDArray[np.float64]) -> None:
        """Take the setpoint as the new position."""
        self._q = np.asarray(q, dtype=float).reshape(3).copy()

    def measured_jp(self) -> NDArray[np.float64]:
        """The last setpoint."""
        return self._q.copy()

    def close(self) -> None:
        """Nothing to release."""
        self._enabled = False


@dataclass(frozen=True)
class OfflineLoopResult:
    """Summary of :func:`run_offline_loop` (estimates compared on common cycles)."""

    cycles: int
    tracking_cycles: int
    measured: int
    estimate_difference_mm: dict[str, float]
    measured_difference_mm: dict[str, float]
    cycle_ms: dict[str, float]
    output: Path | None

    def format(self) -> str:
        """Human-readable summary."""
        def pct(d: dict[str, float]) -> str:
            return (f"p50 {d['p50']:.3f}  p95 {d['p95']:.3f}  max {d['max']:.3f} mm"
                    if d else "-")
        c = self.cycle_ms
        lines = [
            f"cycles run              {self.cycles} ({self.tracking_cycles} tracking)",
            f"measurements            {self.measured}",
            f"estimate vs recorded    {pct(self.estimate_difference_mm)}",
            f"measured vs recorded    {pct(self.measured_difference_mm)}",
            (f"cycle compute time      p50 {c['p50']:.2f}  p99 {c['p99']:.2f} ms (this machine)"
             if c else "cycle compute time      -"),
        ]
        if self.output is not None:
            lines.append(f"offline recording       {self.output}")
        return "\n".join(lines)


def _pct(x: NDArray[np.float64], q: tuple[int, ...] = (50, 95)) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {}
    out = {f"p{k}": float(np.percentile(x, k)) for k in q}
    out["max"] = float(x.max())
    return out


def run_offline_loop(
    rec: Recording,
    cfg: RadsConfig | None = None,
    *,
    controller: str = "mpc",
    output: str | Path | None = None,
    on_cycle: Callable[[int, int], None] | None = None,
) -> OfflineLoopResult:
    """Re-run the whole control loop on the recorded frames (open loop, ideal drives).

    The recorded session's settings are re-applied: valve compensation as in the first
    tracking cycle, the recorded desired offset as a waypoint trajectory, and the last
    forbidden regions; then ``Start``. Runs as many cycles as the recording has.

    Parameters
    ----------
    rec : Recording
    cfg : RadsConfig, optional
        Configuration (default: the recorded one).
    controller : str
        ``mpc``, ``mpc-no-preview`` or ``pid``.
    output : path-like, optional
        Record the offline run there (then ``rads report`` it).
    on_cycle : callable (k, n), optional
        Progress callback.
    """
    from server.clock import SimClock
    from server.commands import AddRegion, SetTrajectory, SetValveCompensation, Start
    from server.loop import ControlService

    cfg = cfg if cfg is not None else rec.config
    t = rec.field("t").astype(float)
    mode = rec.field("mode")
    tracking = np.flatnonzero(mode == "tracking")
    first = int(tracking[0]) if tracking.size else 0
    clock = SimClock(float(t[0]) if t.size and np.isfinite(t[0]) else 0.0)
    frames = ReplayFrameSource(rec, speed=1.0, clock=clock.now,
                               origin=float(t[0]) if t.size else None)
    recorder = SessionRecorder(output, cfg, queue_size=4096, blocking=True,
                               metadata={"replay_of": rec.id}) if output else None
    svc = ControlService(cfg, IdealActuators(), frames, clock=clock, controller=controller,
                         recorder=recorder)
    snaps: list[Any] = []
    svc.add_listener(snaps.append)
    cmds: list[Any] = [SetValveCompensation(bool(rec.field("valve_enabled")[first]))]
    dx, dy = rec.field("desired_x"), rec.field("desired_y")
    seg = tracking[np.isfinite(dx[tracking]) & np.isfinite(dy[tracking])]
    if seg.size >= 2:
        step = max(1, seg.size // 200)
        pts = seg[::step]
        wps = tuple((float(t[i] - t[pts[0]]), float(dx[i]), float(dy[i])) for i in pts)
        cmds.append(SetTrajectory("waypoints", waypoints=wps))
    regions = [ev.data for ev in rec.events if ev.kind == "regions" and isinstance(ev.data, dict)]
    if regions:
        for rid, verts in regions[-1].items():
            cmds.append(AddRegion(tuple((float(x), float(y)) for x, y in verts), id=str(rid)))
    cmds.append(Start(source="replay"))
    n = rec.n_cycles
    try:
        # idle until the recorded first tracking cycle, then start
        for c in cmds[:-1]:
            svc.submit(c)
        if first:
            svc.run_steps(first)
        svc.submit(cmds[-1])
        for k in range(first, n):
            svc.run_steps(1)
            if on_cycle is not None:
                on_cycle(k, n)
    finally:
        svc.stop()
        frames.close()
        if recorder is not None:
            recorder.close()
    m = min(len(snaps), n)
    est = np.array([s.estimate[:2] for s in snaps[:m]], dtype=float).reshape(-1, 2)
    rec_est = np.stack([rec.field("estimate_x")[:m], rec.field("estimate_y")[:m]], axis=1)
    on = np.array([s.mode == "tracking" for s in snaps[:m]]) & (mode[:m] == "tracking")
    e_diff = np.hypot(*(est - rec_est).T) * MM
    meas = np.array([s.measured[:2] if s.measured is not None else (math.nan, math.nan)
                     for s in snaps[:m]], dtype=float).reshape(-1, 2)
    rec_meas = np.stack([rec.field("measured_x")[:m], rec.field("measured_y")[:m]], axis=1)
    m_diff = np.hypot(*(meas - rec_meas).T) * MM
    cyc = np.array([s.loop_stats.stage_ms.get("total", math.nan) for s in snaps], dtype=float)
    return OfflineLoopResult(
        cycles=len(snaps), tracking_cycles=int(on.sum()),
        measured=int(np.isfinite(meas).all(axis=1).sum()),
        estimate_difference_mm=_pct(e_diff[on]), measured_difference_mm=_pct(m_diff),
        cycle_ms=_pct(cyc, (50, 99)), output=Path(output) if output else None,
    )
