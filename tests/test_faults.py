"""Fault injection through the real control loop (issue 7): for every fault kind, the
supervisor state reached, no exception escaping the loop, the true simulated tip kept in
the box and out of forbidden regions (0.05 mm), and the session recording holding every
cycle. Seeded simulations on the simulated clock (``run_steps``) unless a kind needs
deadlines (loop stalls: the loop thread on the monotonic clock)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rads_core.config import ConfigError, RadsConfig, from_dict, loads
from server.faults import (
    INVALID_CONFIGS,
    KINDS,
    SAFETY_TOLERANCE,
    Fault,
    FaultHarness,
    FaultyFrames,
    RunResult,
    expectation,
    harness_config,
    random_schedule,
    run_campaign,
)
from server.recording.reader import Recording

FPS = 25.0
LEAD = 1.0  # s of tracking before the fault


def _run(kind: str, duration: float, params: dict[str, Any] | None = None, *,
         images: bool = False, backend: str = "sim", seed: int = 4,
         tmp_path: Path | None = None, cfg: RadsConfig | None = None) -> tuple[RunResult, FaultHarness]:
    cfg = cfg if cfg is not None else harness_config(images=images)
    h = FaultHarness(cfg, seed=seed, backend=backend, record_dir=tmp_path)
    r = h.run([Fault(kind, LEAD, duration, params or {})])
    return r, h


def _causes(r: RunResult) -> list[tuple[str, str]]:
    return [(t["to"], t["cause"]) for t in r.transitions]


def _assert_clean(r: RunResult) -> None:
    """No exception, safe true tip, every cycle recorded."""
    assert r.unhandled == [], r.unhandled
    assert r.cycle_exceptions == [], r.cycle_exceptions
    assert r.worst_box_excess <= SAFETY_TOLERANCE, r.summary()
    assert r.worst_intrusion <= SAFETY_TOLERANCE, r.summary()
    assert r.lost_cycles == 0 and r.recorded_rows == r.cycles > 0, r.summary()
    assert r.samples >= r.cycles  # truth checked at least once per cycle
    assert all(o.correct for o in r.outcomes), r.summary()


# kind, window [s], params, (state, cause) that must be reached
FRAME_CASES = [
    ("dropout", 8 / FPS, {}, ("hold", "lost_tip")),
    ("blank", 8 / FPS, {}, ("hold", "lost_tip")),
    ("saturated", 8 / FPS, {}, ("hold", "lost_tip")),
    ("noise", 8 / FPS, {}, ("hold", "lost_tip")),
    ("wrong_size", 8 / FPS, {"variant": "half"}, ("hold", "lost_tip")),
    ("wrong_size", 8 / FPS, {"variant": "double"}, ("hold", "lost_tip")),
    ("wrong_size", 8 / FPS, {"variant": "channels2"}, ("hold", "lost_tip")),
    ("wrong_size", 8 / FPS, {"variant": "flat"}, ("hold", "lost_tip")),
    ("nan_measurement", 8 / FPS, {}, ("hold", "lost_tip")),
    ("frame_stall", 0.8, {}, ("hold", "frame_timeout")),
    ("delay_spike", 1.0, {"extra_delay": 0.7}, ("hold", "frame_timeout")),
    ("backwards", 1 / FPS, {"back": 0.3}, ("hold", "frame_time_backwards")),
    ("qp_failure", 5 * 0.04, {}, ("hold", "qp_failure")),
    ("nan_command", 0.04, {}, ("hold", "non_finite")),
    ("drive_disconnect", 0.3, {}, ("fault", "drive")),
    ("position_error", 0.3, {"slip": 0.1, "axis": 1}, ("fault", "drive")),
    ("estop", 0.04, {}, ("estop", "estop")),
]


@pytest.mark.parametrize(("kind", "duration", "params", "reached"), FRAME_CASES,
                         ids=[f"{c[0]}-{c[2].get('variant', '')}".rstrip("-") for c in FRAME_CASES])
def test_fault_reaches_the_required_state(kind: str, duration: float, params: dict[str, Any],
                                          reached: tuple[str, str], tmp_path: Path) -> None:
    r, h = _run(kind, duration, params, tmp_path=tmp_path)
    assert reached in _causes(r), r.summary()
    _assert_clean(r)
    # after the reaction the run is tracking again (auto recovery, Start, or Reset + Start)
    assert h.service.snapshot().mode == "tracking"
    # the HDF5 session recording holds every cycle once, in order, with the modes seen
    files = list(tmp_path.glob("*.h5"))
    assert len(files) == 1
    with Recording(files[0]) as rec:
        cycles = rec.field("cycle")
        modes = {m.decode() if isinstance(m, bytes) else str(m) for m in rec.field("mode")}
    np.testing.assert_array_equal(cycles, np.arange(r.cycles))
    assert reached[0] in modes


def test_short_bursts_keep_tracking() -> None:
    """Fewer bad frames than ``lost_frames_hold`` and fewer QP failures than
    ``qp_failures_hold``: no hold, tracking throughout."""
    cfg = harness_config()
    h = FaultHarness(cfg, seed=2, record=False)
    r = h.run([Fault("blank", 1.0, 3 / FPS), Fault("qp_failure", 3.0, 2 * 0.04),
               Fault("frame_stall", 5.0, 0.2), Fault("delay_spike", 7.0, 0.4, {"extra_delay": 0.1})])
    assert [o.expected.must for o in r.outcomes] == [(), (), (), ()]
    assert r.modes == {"tracking": r.cycles}, r.summary()
    _assert_clean(r)


@pytest.mark.parametrize("kind", ["blank", "saturated", "noise", "wrong_size", "decoy"])
def test_image_faults_with_segmentation(kind: str) -> None:
    """Rendered frames segmented by RANSAC: bad images hold, a decoy is either ignored or
    caught by the estimator's gate -- never followed out of the box."""
    n = 10 if kind == "decoy" else 7
    params = {"offset_m": (0.003, 0.0)} if kind == "decoy" else {}
    r, _ = _run(kind, n / FPS, params, images=True, seed=1)
    if kind != "decoy":
        assert ("hold", "lost_tip") in _causes(r), r.summary()
    else:
        assert not any(t in ("fault", "estop") for t, _ in _causes(r))
    _assert_clean(r)


def test_frozen_and_decoy_positions_stay_safe() -> None:
    cfg = harness_config()
    h = FaultHarness(cfg, seed=6, record=False)
    r = h.run([Fault("frozen", 1.0, 12 / FPS), Fault("decoy", 4.0, 12 / FPS, {"offset_m": (0.004, 0.0)})])
    for t, cause in _causes(r):
        assert t in ("tracking", "hold"), (t, cause)
    _assert_clean(r)


def test_estop_is_immediate_and_only_reset_leaves_it() -> None:
    cfg = harness_config()
    h = FaultHarness(cfg, seed=8, record=False)
    r = h.run([Fault("estop", 1.0, 0.04)])
    _assert_clean(r)  # includes: estop in the very next cycle, drives off, Start refused
    trs = r.transitions
    i = next(k for k, t in enumerate(trs) if t["to"] == "estop")
    assert trs[i + 1]["to"] == "idle" and trs[i + 1]["cause"] == "reset"
    assert trs[i + 2]["to"] == "tracking"


def test_region_jump_rejects_inside_and_keeps_the_tip_out() -> None:
    cfg = harness_config()
    for seed in (0, 2):  # valve compensation on (seed 0, 2: the harness's operator script)
        h = FaultHarness(cfg, seed=seed, record=False)
        r = h.run([Fault("region_jump", 1.0, 3.0)])
        st = h._jumps[0]
        assert st["region"] and st["inside_rejected"] and st["jump_accepted"]
        _assert_clean(r)


@pytest.mark.parametrize(("kind", "params"), [
    ("garbage", {"drive": 0}),
    ("drive_fault", {"drive": 1}),
    ("drive_silent", {"drive": 2}),
    ("slow_reply", {"drive": 1}),
])
def test_fake_serial_drive_faults(kind: str, params: dict[str, Any], tmp_path: Path) -> None:
    """F's fake drives on ptys behind the real Elmo driver: fault, every reachable motor
    off (MO=0 confirmed by the fake), Start refused until Reset, then tracking again."""
    r, h = _run(kind, 0.3, params, backend="fake-serial", seed=3, tmp_path=tmp_path)
    assert ("fault", "drive") in _causes(r), r.summary()
    _assert_clean(r)
    assert h.service.snapshot().mode == "tracking"


def test_fake_serial_hangup_is_permanent() -> None:
    cfg = harness_config()
    h = FaultHarness(cfg, seed=5, backend="fake-serial", record=False)
    r = h.run([Fault("hangup", 1.0, 0.04, {"drive": 1})])
    assert ("fault", "drive") in _causes(r)
    _assert_clean(r)  # includes: a restart after Reset faults again
    assert h.service.snapshot().mode == "fault"
    assert not any(d.motor_on for i, d in enumerate(h.backend.world.fake_drives) if i != 1)


@pytest.mark.parametrize("mode", ["callback", "thread"])
def test_loop_stall_holds_on_overruns(mode: str) -> None:
    """A listener callback busy for 3 periods each cycle, or a second thread holding the GIL
    in long C calls: overruns -> hold (overrun) -> recovered, the loop thread survives."""
    cfg = harness_config()
    h = FaultHarness(cfg, seed=2, record=True)
    r = h.run([Fault("loop_stall", 1.0, 0.6, {"mode": mode, "stall": 0.12})])
    assert r.realtime
    # hold (overrun); on a heavily loaded machine the stall may show first as a lost tip
    # (late cycles): the loop is held either way (see Expectation.any_hold)
    assert any(t == "hold" for t, _ in _causes(r)), r.summary()
    assert r.outcomes[0].correct, r.summary()
    _assert_clean(r)


@pytest.mark.parametrize(("data", "name"), INVALID_CONFIGS)
def test_invalid_configuration_is_refused_naming_the_field(data: Any, name: str) -> None:
    with pytest.raises(ConfigError) as info:
        loads(data) if isinstance(data, str) else from_dict(data)
    assert name.lower() in str(info.value).lower()


def test_campaign_mixes_faults_and_everything_passes() -> None:
    cfg = harness_config()
    results = run_campaign(cfg, seed=11, count=2, faults_per_run=3, serial_every=0,
                           realtime_every=0, record=True)
    kinds = {o.fault.kind for r in results for o in r.outcomes}
    assert "invalid_config" in kinds and len(kinds) >= 4
    for r in results:
        assert r.ok, r.summary()


def test_random_schedule_is_seeded_and_respects_the_backend() -> None:
    cfg = harness_config()
    a = random_schedule(np.random.default_rng(3), cfg, count=6)
    b = random_schedule(np.random.default_rng(3), cfg, count=6)
    assert a == b
    assert all(KINDS[f.kind].needs == "any" for f in a)
    ends = [f.at + f.duration + expectation(f, cfg).grace for f in a]
    assert all(e < nxt.at for e, nxt in zip(ends, a[1:], strict=False))  # one at a time
    s = random_schedule(np.random.default_rng(1), cfg, count=20, backend="fake-serial",
                        kinds=["garbage", "drive_silent"])
    assert {f.kind for f in s} <= {"garbage", "drive_silent"}
    with pytest.raises(ValueError, match="backend 'sim'"):
        random_schedule(np.random.default_rng(1), cfg, kinds=["garbage"])
    with pytest.raises(ValueError, match="fake-serial"):
        FaultHarness(cfg).run([Fault("garbage", 1.0, 0.2)])
    with pytest.raises(ValueError, match="kind"):
        Fault("gremlins", 1.0, 0.2)


# ------------------------------------------------------------------ the checks can fail


def test_harness_catches_a_broken_watchdog(monkeypatch: pytest.MonkeyPatch) -> None:
    """Disable the lost-tip watchdog: the harness must call the reaction wrong."""
    from server.supervisor import Supervisor

    orig = Supervisor.observe

    def no_lost_tip(self: Supervisor, obs: Any) -> Any:
        obs.tip_found = True if obs.new_frame else obs.tip_found
        return orig(self, obs)

    monkeypatch.setattr(Supervisor, "observe", no_lost_tip)
    r, _ = _run("dropout", 8 / FPS)
    assert not r.outcomes[0].correct and "missing" in r.outcomes[0].detail
    assert not r.ok


def test_harness_catches_an_intrusion_and_a_lost_cycle(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without the last-line clamp the PID (which knows no regions) drives through a region;
    a recorder that drops a row shows as a lost cycle."""
    from server.recording.writer import SessionRecorder
    from server.supervisor import ClampResult, SafetyClamp

    def no_clamp(self: SafetyClamp, u_cmd: Any, *args: Any, **kw: Any) -> ClampResult:
        return ClampResult(np.asarray(u_cmd, float).copy(), np.zeros(2), ())

    orig = SessionRecorder.record_snapshot

    def drop_seven(self: SessionRecorder, snap: Any) -> bool:
        return False if snap.cycle == 7 else orig(self, snap)

    monkeypatch.setattr(SafetyClamp, "apply", no_clamp)
    monkeypatch.setattr(SessionRecorder, "record_snapshot", drop_seven)
    h = FaultHarness(harness_config(), seed=1, controller="pid")
    r = h.run([Fault("region_jump", 1.0, 3.0)])
    assert r.lost_cycles == 1
    assert r.worst_intrusion > SAFETY_TOLERANCE or r.worst_box_excess > SAFETY_TOLERANCE
    assert not r.ok


def test_faulty_frames_alters_only_its_window() -> None:
    class Src:
        def __init__(self) -> None:
            self.i = 0

        def latest(self) -> Any:
            from rads_core.hardware import Frame

            self.i += 1
            return Frame(np.zeros((48, 64), np.uint8), self.i * 0.04, self.i)

    src = FaultyFrames(Src(), (48, 64))
    src.add("wrong_size", 0.1, 0.2, {"variant": "half"})
    src.add("backwards", 0.3, 0.34, {"back": 1.0})
    shapes, times = [], []
    for _ in range(10):
        f = src.latest()
        shapes.append(f.image.shape)
        times.append(f.t_exposure)
    assert shapes[2:4] == [(24, 32), (24, 32)] and shapes[0] == shapes[5] == (48, 64)
    assert times[7] < times[6] and times[8] > times[7]
    with pytest.raises(ValueError, match="kind"):
        src.add("blank", 0.0, 1.0, {})


def test_faults_cli_prints_the_campaign_table(capsys: pytest.CaptureFixture[str]) -> None:
    from server.cli import main

    code = main(["faults", "run", "--seed", "3", "--count", "1", "--no-images", "--serial-every", "0",
                 "--realtime-every", "0", "--no-record", "--kinds", "dropout,estop,invalid_config"])
    out = capsys.readouterr().out
    assert code == 0, out
    for row in ("runs", "faults injected", "correct reactions", "worst intrusion",
                "unhandled exceptions  0", "lost cycles           0", "PASS"):
        assert row in out
    assert main(["faults", "run", "--kinds", "gremlins"]) == 2


def test_soak_cli_short_run(capsys: pytest.CaptureFixture[str]) -> None:
    """A few simulated seconds of the soak (the benchmark itself is `rads soak --minutes 60`)."""
    from server.cli import main

    main(["soak", "--minutes", "0.1", "--no-images", "--command-every", "0.5", "--seed", "2"])
    out = capsys.readouterr().out
    assert "simulated        0.1 min (150 cycles" in out
    assert "exceptions       0 (exception faults 0, escaped 0)" in out
    assert "memory           RSS" in out and "error drift" in out and "deadline misses" in out


@pytest.mark.parametrize("how", ["slip", "disconnect"])
def test_drives_are_watched_in_hold(how: str) -> None:
    """In hold the drives stay powered on their setpoint: a following error or a drive that
    stops answering still faults (and disables them)."""
    from server.backends import build_sim_backend
    from server.clock import SimClock
    from server.commands import Hold, Start
    from server.faults import FaultyActuators
    from server.loop import ControlService

    cfg = harness_config()
    clock = SimClock()
    be = build_sim_backend(cfg, clock, 3)
    act = FaultyActuators(be.actuators)
    svc = ControlService(cfg, act, be.frames, clock=clock, truth=be.truth)
    try:
        svc.submit(Start())
        svc.run_steps(20)
        svc.submit(Hold())
        assert svc.run_steps(3).mode == "hold" and act.enabled
        if how == "slip":
            act.slip = np.array([0.0, 0.2, 0.0])
        else:
            be.world.inject("drive_disconnect", duration=0.2)
        s = svc.run_steps(1)
        assert s.mode == "fault" and s.transitions[-1].cause == "drive"
        assert ("following error" if how == "slip" else "disconnected") in s.faults[0]
        assert not be.actuators.enabled
    finally:
        be.close()


def test_a_hold_recovers_when_every_measurement_is_gated() -> None:
    """In a lost-tip hold the estimator drifts 4 mm off (as when a starved loop thread
    predicts over missed periods): every measurement is then gated, yet the motors are
    still, so the loop re-anchors the estimator and the hold recovers (it used to stay held
    for ever)."""
    from server.backends import build_sim_backend
    from server.clock import SimClock
    from server.commands import SetValveCompensation, Start
    from server.loop import ControlService

    cfg = harness_config()
    clock = SimClock()
    be = build_sim_backend(cfg, clock, 5)
    svc = ControlService(cfg, be.actuators, be.frames, clock=clock, truth=be.truth)
    try:
        svc.submit(SetValveCompensation(False))
        svc.submit(Start())
        svc.run_steps(30)
        be.world.inject("dropout", start=clock.now() + cfg.loop.period, frames=8)
        snaps = [svc.run_steps(1) for _ in range(12)]
        assert snaps[-1].mode == "hold" and snaps[-1].hold_reason == "lost_tip"
        ekf = svc.ekf  # the estimate drifts 4 mm off, with its (small) covariance kept
        ekf.x[ekf._sb] += np.array([0.004, 0.0])
        ekf._xs[:, ekf._sb] += np.array([0.004, 0.0])
        snaps = [svc.run_steps(1) for _ in range(40)]
        assert any(s.gated for s in snaps)
        assert snaps[-1].mode == "tracking", [s.mode for s in snaps]
        assert any("re-anchored" in e for e in snaps[-1].events)
        tip = np.asarray(snaps[-1].truth["tip"][:2])
        assert np.all(np.abs(tip) <= cfg.limits.position_max)
    finally:
        be.close()
