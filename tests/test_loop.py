"""ControlService: the cycle, determinism, commands at the cycle boundary, the supervisor in
the loop (lost tip, E-stop, exceptions, drive faults), the loop thread."""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import numpy as np
import pytest

from rads_core.config import RadsConfig, replace
from server.backends import Backend, build_sim_backend
from server.clock import MonotonicClock, SimClock
from server.commands import (
    AddRegion,
    EStop,
    Hold,
    RemoveRegion,
    Reset,
    SetDesired,
    SetLimits,
    SetTrajectory,
    SetValveCompensation,
    Start,
)
from server.loop import STAGES, ControlService, Snapshot


def _cfg(images: bool = False, **sections: dict[str, Any]) -> RadsConfig:
    cfg = replace(RadsConfig(), plant={"use_images": images, "dropout_rate": 0.0})
    return replace(cfg, **sections) if sections else cfg


def _service(cfg: RadsConfig, seed: int = 3, controller: str = "mpc",
             **kw: Any) -> tuple[ControlService, Backend, SimClock]:
    clock = SimClock()
    be = build_sim_backend(cfg, clock, seed)
    svc = ControlService(cfg, be.actuators, be.frames, clock=clock, beats=be.beats,
                         controller=controller, truth=be.truth, **kw)
    return svc, be, clock


def _series(svc: ControlService, n: int) -> list[Snapshot]:
    out = []
    for _ in range(n):
        out.append(svc.run_steps(1))
    return out


def test_tracks_a_desired_point_and_snapshot_is_complete() -> None:
    cfg = _cfg()
    svc, be, _ = _service(cfg)
    assert svc.submit(SetValveCompensation(False)).accepted
    assert svc.submit(SetDesired(0.004, -0.003)).accepted
    assert svc.submit(Start()).accepted
    snaps = _series(svc, 75)
    s = snaps[-1]
    assert s.mode == "tracking"
    tip = np.asarray(s.truth["tip"])
    assert np.hypot(tip[0] - 0.004, tip[1] + 0.003) < 0.3e-3
    assert s.reference == pytest.approx((0.004, -0.003))
    assert s.command is not None and len(s.command) == 3
    # axial stage moves forward as the tip bends back (keeps it in the image plane)
    assert s.command[2] > 0
    assert abs(s.truth["out_of_plane"]) < 1e-3
    assert set(s.loop_stats.stage_ms) == set(STAGES)
    assert s.loop_stats.cycles == 75
    assert [t.cycle for t in s.transitions] == [0]
    json.dumps(s.to_dict())  # JSON-able, no NaN objects
    assert s.measured is not None and s.estimate is not None
    be.close()


def test_deterministic_for_a_seed_with_images() -> None:
    cfg = _cfg(images=True)
    runs = []
    for _ in range(2):
        svc, be, _ = _service(cfg, seed=11)
        svc.submit(SetDesired(0.002, 0.001))
        svc.submit(Start())
        snaps = _series(svc, 20)
        runs.append(np.array([s.command for s in snaps[1:]] + [s.estimate for s in snaps[1:]],
                             dtype=float))
        be.close()
    np.testing.assert_array_equal(runs[0], runs[1])
    svc, be, _ = _service(cfg, seed=12)
    svc.submit(SetDesired(0.002, 0.001))
    svc.submit(Start())
    other = np.array([s.estimate for s in _series(svc, 20)[1:]], dtype=float)
    assert not np.array_equal(other, runs[0][19:])


def test_commands_take_effect_at_the_cycle_boundary() -> None:
    svc, be, _ = _service(_cfg())
    svc.submit(Start())
    svc.run_steps(3)
    before = svc.snapshot()
    res = svc.submit(SetDesired(0.003, 0.0))
    assert res.accepted
    assert svc.snapshot() is before and svc.settings.desired == (0.0, 0.0)
    after = svc.run_steps(1)
    assert after.desired == (0.003, 0.0)
    res = svc.submit(AddRegion(((0.006, -0.001), (0.008, -0.001), (0.008, 0.001), (0.006, 0.001))))
    assert res.accepted and res.region_id == "r1"
    assert svc.run_steps(1).regions.keys() == {"r1"}
    be.close()


def test_rejected_commands_change_nothing() -> None:
    svc, be, _ = _service(_cfg())
    svc.submit(AddRegion(((0.004, -0.002), (0.006, -0.002), (0.006, 0.002), (0.004, 0.002)), id="a"))
    svc.run_steps(2)
    settings = svc.settings
    bad = [
        SetDesired(0.005, 0.0),                 # inside region "a"
        SetDesired(0.02, 0.0),                  # outside the box
        SetLimits(speed_max=1.0),               # beyond the configured limit
        RemoveRegion("nope"),
        AddRegion(((0, 0), (1e-3, 0))),
        SetTrajectory("circle", radius=0.02, speed=0.002),
        Hold(),                                 # not tracking
    ]
    results = [svc.submit(c) for c in bad]
    assert not any(r.accepted for r in results)
    assert results[0].region_id == "a" and "a" in results[0].message
    assert results[1].field == "x"
    svc.run_steps(2)
    assert svc.settings is settings
    assert svc.snapshot().mode == "idle"
    assert not [e for e in svc.snapshot().events if "rejected" in e]
    be.close()


def test_pending_commands_validate_in_order() -> None:
    """A command is validated against the settings as they will be after the queued ones."""
    svc, be, _ = _service(_cfg())
    assert svc.submit(SetLimits(position_max=0.005)).accepted
    assert not svc.submit(SetDesired(0.007, 0.0)).accepted
    assert svc.submit(AddRegion(((0.001, 0.001), (0.002, 0.001), (0.002, 0.002)))).region_id == "r1"
    assert svc.submit(AddRegion(((0.003, 0.001), (0.004, 0.001), (0.004, 0.002)))).region_id == "r2"
    assert svc.submit(RemoveRegion("r1")).accepted
    s = svc.run_steps(1)
    assert set(s.regions) == {"r2"} and s.limits.position_max == 0.005
    be.close()


def test_lost_tip_holds_then_recovers() -> None:
    svc, be, _ = _service(_cfg())
    svc.submit(SetDesired(0.002, 0.0))
    svc.submit(Start())
    svc.run_steps(30)
    be.world.inject("dropout", frames=10)
    snaps = _series(svc, 40)
    modes = [s.mode for s in snaps]
    assert "hold" in modes and modes[-1] == "tracking"
    causes = [(t.target, t.cause) for t in snaps[-1].transitions]
    assert ("hold", "lost_tip") in causes and ("tracking", "recovered") in causes
    # in hold no new setpoint is sent
    held = [s for s in snaps if s.mode == "hold"]
    assert held and all(s.command is None for s in held)
    be.close()


def test_estop_disables_within_one_cycle_and_needs_reset() -> None:
    svc, be, _ = _service(_cfg())
    svc.submit(Start())
    svc.run_steps(5)
    assert be.actuators.enabled
    assert svc.submit(EStop(source="test")).accepted
    s = svc.run_steps(1)
    assert s.mode == "estop" and not be.actuators.enabled and s.command is None
    r = svc.submit(Start())
    assert not r.accepted and "reset" in r.message
    assert svc.submit(Reset()).accepted
    assert svc.run_steps(1).mode == "idle"
    assert svc.submit(Start()).accepted
    assert svc.run_steps(1).mode == "tracking" and be.actuators.enabled
    be.close()


def test_drive_disconnect_is_a_fault_needing_reset() -> None:
    svc, be, _ = _service(_cfg())
    svc.submit(Start())
    svc.run_steps(5)
    be.world.inject("drive_disconnect", duration=0.2)
    s = svc.run_steps(1)
    assert s.mode == "fault"
    assert any("disconnected" in f for f in s.faults)
    assert s.transitions[-1].cause == "drive"
    svc.run_steps(10)  # fault is latched even after the drive answers again
    assert svc.snapshot().mode == "fault"
    svc.submit(Reset())
    svc.submit(Start())
    assert svc.run_steps(2).mode == "tracking"
    be.close()


class _Flaky:
    """Actuators wrapper raising a given exception on the n-th servo_jp."""

    def __init__(self, inner: Any, at: int, exc: BaseException) -> None:
        self.inner, self.at, self.exc, self.calls = inner, at, exc, 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    @property
    def enabled(self) -> bool:
        return self.inner.enabled

    def servo_jp(self, q: Any) -> None:
        self.calls += 1
        if self.calls == self.at:
            raise self.exc
        self.inner.servo_jp(q)


def test_exception_in_a_cycle_becomes_fault_and_thread_survives() -> None:
    cfg = _cfg()
    clock = MonotonicClock()
    be = build_sim_backend(cfg, clock, 5)
    act = _Flaky(be.actuators, at=5, exc=ZeroDivisionError("boom"))
    svc = ControlService(cfg, act, be.frames, clock=clock, truth=be.truth)
    svc.submit(Start())
    svc.start()
    try:
        deadline = time.monotonic() + 10.0
        while svc.snapshot().mode != "fault" and time.monotonic() < deadline:
            time.sleep(0.01)
        s = svc.snapshot()
        assert s.mode == "fault"
        assert any("ZeroDivisionError: boom" in f for f in s.faults)
        assert s.transitions[-1].cause == "exception"
        assert not be.actuators.enabled
        c0 = s.cycle
        time.sleep(0.2)
        assert svc.running and svc.snapshot().cycle > c0
        # a command from another thread, applied by the loop thread
        results: list[Any] = []
        th = threading.Thread(target=lambda: results.append(svc.submit(Reset())))
        th.start()
        th.join()
        assert results[0].accepted
        deadline = time.monotonic() + 5.0
        while svc.snapshot().mode != "idle" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert svc.snapshot().mode == "idle"
        assert svc.snapshot().loop_stats.rate > 0
    finally:
        svc.stop()
        be.close()
    assert not svc.running


def test_non_finite_controller_output_holds() -> None:
    svc, be, _ = _service(_cfg())
    svc.submit(Start())
    svc.run_steps(3)
    orig = svc.controller.compute

    def bad(inp: Any) -> Any:
        out = orig(inp)
        return type(out)(a=np.array([np.nan, 0.0]), u_next=out.u_next, ok=True, status="x")

    svc.controller.compute = bad  # type: ignore[method-assign]
    s = svc.run_steps(1)
    assert s.mode == "hold" and s.hold_reason == "non_finite" and s.command is None
    svc.controller.compute = orig  # type: ignore[method-assign]
    svc.run_steps(10)
    assert svc.snapshot().mode == "hold"  # latched
    svc.submit(Start())
    assert svc.run_steps(1).mode == "tracking"
    be.close()


def test_clamp_keeps_the_true_tip_out_of_a_region_even_for_the_pid() -> None:
    """The PID knows no regions: the last-line clamp alone keeps it out."""
    cfg = _cfg(loop={"region_margin": 0.0003})
    svc, be, _ = _service(cfg, controller="pid")
    svc.submit(SetValveCompensation(False))
    svc.submit(AddRegion(((0.003, -0.01), (0.01, -0.01), (0.01, 0.01), (0.003, 0.01)), id="wall"))
    svc.submit(SetTrajectory("waypoints", waypoints=((0.0, 0.0, 0.0), (0.5, 0.006, 0.0))))
    svc.submit(Start())
    snaps = _series(svc, 100)
    assert snaps[-1].clamp_counts["region"] > 0
    worst = max(s.truth["tip"][0] for s in snaps) - 0.003
    assert worst < 0.05e-3
    be.close()


class _Recorder:
    def __init__(self) -> None:
        self.cycles: list[int] = []

    def record_snapshot(self, snap: Snapshot) -> None:
        self.cycles.append(snap.cycle)
        if snap.cycle == 3:
            raise OSError("disk full")


def test_recorder_gets_every_cycle_and_its_errors_are_not_fatal() -> None:
    rec = _Recorder()
    svc, be, _ = _service(_cfg(), recorder=rec)
    svc.submit(Start())
    svc.run_steps(8)
    assert rec.cycles == list(range(8))
    assert svc.snapshot().mode == "tracking"
    assert any("disk full" in e for e in svc.snapshot().events)
    be.close()


def test_pid_and_no_preview_controllers_run() -> None:
    for ctl in ("pid", "mpc-no-preview"):
        svc, be, _ = _service(_cfg(), controller=ctl)
        svc.submit(SetValveCompensation(False))
        svc.submit(SetDesired(0.003, 0.002))
        svc.submit(Start())
        s = svc.run_steps(100)
        tip = np.asarray(s.truth["tip"])
        assert s.controller == ctl and s.mode == "tracking"
        assert np.hypot(tip[0] - 0.003, tip[1] - 0.002) < 0.4e-3
        be.close()
    with pytest.raises(ValueError, match="controller"):
        _service(_cfg(), controller="lqr")


def test_run_steps_refused_while_thread_runs() -> None:
    cfg = _cfg()
    clock = MonotonicClock()
    be = build_sim_backend(cfg, clock, 1)
    svc = ControlService(cfg, be.actuators, be.frames, clock=clock)
    svc.start()
    try:
        with pytest.raises(RuntimeError, match="thread"):
            svc.run_steps(1)
    finally:
        svc.stop()
        be.close()


class _Slipping:
    """Actuators wrapper whose encoders lag the setpoint by ``err`` on psi_x."""

    def __init__(self, inner: Any, err: float) -> None:
        self.inner, self.err = inner, err

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    @property
    def enabled(self) -> bool:
        return self.inner.enabled

    def measured_jp(self) -> np.ndarray:
        q = np.asarray(self.inner.measured_jp(), dtype=float).copy()
        q[0] += self.err
        return q


def test_following_error_beyond_tolerance_is_a_fault() -> None:
    cfg = _cfg()
    clock = SimClock()
    be = build_sim_backend(cfg, clock, 2)
    act = _Slipping(be.actuators, err=0.0)
    svc = ControlService(cfg, act, be.frames, clock=clock, truth=be.truth)
    svc.submit(Start())
    svc.run_steps(5)
    assert svc.snapshot().mode == "tracking"
    act.err = 2 * cfg.supervisor.position_error_tolerance
    s = svc.run_steps(1)
    assert s.mode == "fault" and "following error of joint psi_x" in s.faults[0]
    assert not be.actuators.enabled
    be.close()


def test_loop_stall_overruns_hold_then_recover() -> None:
    """A listener holding the loop thread (a stall) makes cycles overrun: hold, then recover."""
    cfg = _cfg()
    clock = MonotonicClock()
    be = build_sim_backend(cfg, clock, 4)
    svc = ControlService(cfg, be.actuators, be.frames, clock=clock, truth=be.truth)
    stall = {"on": False}
    svc.add_listener(lambda snap: time.sleep(0.1) if stall["on"] else None)
    svc.submit(Start())
    svc.start()
    try:
        deadline = time.monotonic() + 10
        while svc.snapshot().mode != "tracking" and time.monotonic() < deadline:
            time.sleep(0.01)
        stall["on"] = True
        while svc.snapshot().mode != "hold" and time.monotonic() < deadline:
            time.sleep(0.01)
        stall["on"] = False
        s = svc.snapshot()
        assert s.mode == "hold" and s.hold_reason == "overrun"
        assert s.loop_stats.overruns >= cfg.supervisor.overruns_hold
        while svc.snapshot().mode != "tracking" and time.monotonic() < deadline + 5:
            time.sleep(0.01)
        causes = [t.cause for t in svc.snapshot().transitions]
        assert causes[-2:] == ["overrun", "recovered"]
        assert svc.running
    finally:
        svc.stop()
        be.close()
