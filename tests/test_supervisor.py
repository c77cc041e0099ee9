"""Supervisor: state machine transitions, watchdogs, and the last-line safety clamp."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rads_core.config import RadsConfig, replace
from rads_core.kinematics import SheathGeometry, input_from_tip, input_to_tip
from rads_core.regions import ConvexRegion
from server.commands import CommandError, EStop, Hold, Reset, Start
from server.supervisor import Mode, Observation, SafetyClamp, Supervisor, check_mode_command

CFG = RadsConfig()
GEOM = SheathGeometry.from_config(CFG.geometry)


def _good() -> Observation:
    return Observation(new_frame=True, frame_age=0.0, tip_found=True, gated=False)


def _lost() -> Observation:
    return Observation(new_frame=True, frame_age=0.0, tip_found=False)


def _tracking(cfg: RadsConfig = CFG) -> Supervisor:
    sup = Supervisor(cfg.supervisor)
    sup.command(Start())
    assert sup.mode is Mode.TRACKING
    return sup


def test_mode_command_rules() -> None:
    check_mode_command(Mode.IDLE, Start())
    check_mode_command(Mode.FAULT, EStop())
    for mode in (Mode.ESTOP, Mode.FAULT):
        with pytest.raises(CommandError, match="reset first"):
            check_mode_command(mode, Start())
    with pytest.raises(CommandError, match="not tracking"):
        check_mode_command(Mode.IDLE, Hold())
    with pytest.raises(CommandError, match="use hold"):
        check_mode_command(Mode.TRACKING, Reset())


def test_lost_tip_hold_then_recover_after_good_frames() -> None:
    sup = _tracking()
    n = CFG.supervisor.lost_frames_hold
    for _ in range(n - 1):
        assert sup.observe(_lost()) is None
    tr = sup.observe(_lost())
    assert tr is not None and tr.target == "hold" and tr.cause == "lost_tip"
    assert sup.hold_reason == "lost_tip"
    for _ in range(CFG.supervisor.recover_frames - 1):
        assert sup.observe(_good()) is None
    tr = sup.observe(_good())
    assert tr is not None and tr.target == "tracking" and tr.cause == "recovered"
    # a good frame in between resets the lost counter
    for _ in range(n - 1):
        sup.observe(_lost())
    sup.observe(_good())
    for _ in range(n - 1):
        assert sup.observe(_lost()) is None
    assert sup.mode is Mode.TRACKING


def test_stay_held_needs_start() -> None:
    cfg = replace(CFG, supervisor={"stay_held": True})
    sup = _tracking(cfg)
    for _ in range(cfg.supervisor.lost_frames_hold):
        sup.observe(_lost())
    for _ in range(20):
        assert sup.observe(_good()) is None
    assert sup.mode is Mode.HOLD
    sup.command(Start())
    assert sup.mode is Mode.TRACKING


def test_frame_timeout_and_backwards_hold() -> None:
    sup = _tracking()
    tr = sup.observe(Observation(frame_age=CFG.supervisor.frame_timeout + 0.01))
    assert tr is not None and tr.cause == "frame_timeout"
    for _ in range(CFG.supervisor.recover_frames):
        sup.observe(_good())
    assert sup.mode is Mode.TRACKING
    tr = sup.observe(Observation(new_frame=True, frame_age=0.0, frame_backwards=True))
    assert tr is not None and tr.cause == "frame_time_backwards"


def test_overruns_hold_and_recover() -> None:
    sup = _tracking()
    for _ in range(CFG.supervisor.overruns_hold - 1):
        assert sup.observe(Observation(overrun=True)) is None
    assert sup.observe(Observation(overrun=False)) is None  # not in a row
    for _ in range(CFG.supervisor.overruns_hold):
        sup.observe(Observation(overrun=True))
    assert sup.mode is Mode.HOLD and sup.hold_reason == "overrun"
    for _ in range(CFG.supervisor.recover_frames):
        sup.observe(Observation())
    assert sup.mode is Mode.TRACKING


def test_holds_non_finite_divergence_qp() -> None:
    sup = _tracking()
    tr = sup.observe(Observation(finite=False))
    assert tr is not None and tr.cause == "non_finite"
    for _ in range(10):
        assert sup.observe(_good()) is None  # latched: needs Start
    sup.command(Start())
    for _ in range(CFG.supervisor.divergence_frames):
        sup.observe(Observation(new_frame=True, frame_age=0.0, tip_found=True, gated=True))
    assert sup.mode is Mode.HOLD and sup.hold_reason == "divergence"
    # the loop re-anchors the estimator; good frames then resume tracking by themselves
    for _ in range(CFG.supervisor.recover_frames):
        sup.observe(_good())
    assert sup.mode is Mode.TRACKING
    for _ in range(CFG.supervisor.qp_failures_hold):
        assert sup.mode is Mode.TRACKING
        sup.observe_control(qp_ok=False, finite=True)
    assert sup.hold_reason == "qp_failure"
    sup.command(Start())
    sup.observe_control(qp_ok=True, finite=False)
    assert sup.hold_reason == "non_finite"


def test_estop_only_reset_leaves_and_everything_is_logged() -> None:
    sup = _tracking()
    sup.command(EStop(source="viser"))
    assert sup.mode is Mode.ESTOP
    with pytest.raises(CommandError):
        sup.command(Start())
    assert sup.observe(_lost()) is None and sup.mode is Mode.ESTOP
    sup.command(Reset())
    assert sup.mode is Mode.IDLE
    sup.fault("drive", "x drive not answering")
    assert sup.mode is Mode.FAULT and sup.fault_message == "x drive not answering"
    with pytest.raises(CommandError):
        sup.command(Start())
    sup.command(Reset())
    causes = [(tr.source, tr.target, tr.cause) for tr in sup.transitions]
    assert causes == [
        ("idle", "tracking", "start"), ("tracking", "estop", "estop"), ("estop", "idle", "reset"),
        ("idle", "fault", "drive"), ("fault", "idle", "reset"),
    ]
    assert "viser" in sup.transitions[1].message


# ---------------------------------------------------------------------------- clamp


def _clamp() -> SafetyClamp:
    return SafetyClamp(GEOM, "curvature", CFG.loop.period)


def _u(x: float, y: float) -> np.ndarray:
    return np.asarray(input_from_tip(GEOM, np.array([x, y]), "curvature"))


def test_clamp_passes_a_safe_command_unchanged() -> None:
    c = _clamp()
    u0, u1 = _u(0.001, 0.0), _u(0.0015, 0.0)
    res = c.apply(u1, u0, np.zeros(2), [], 0.01, 0.02)
    assert not res.clamped
    np.testing.assert_array_equal(res.u, u1)
    assert c.counts["total"] == 0


def test_clamp_speed_box_region_counted() -> None:
    c = _clamp()
    u0 = _u(0.0, 0.0)
    res = c.apply(_u(0.005, 0.0), u0, np.zeros(2), [], 0.01, 0.02)  # 5 mm in one cycle
    assert res.kinds == ("speed",)
    np.testing.assert_allclose(res.p_cmd, [0.02 * 0.04, 0.0], atol=1e-9)
    p = input_to_tip(GEOM, res.u, "curvature")[:2]
    np.testing.assert_allclose(p, res.p_cmd, atol=1e-8)
    res = c.apply(_u(0.0098, 0.0), _u(0.0095, 0.0), np.array([0.001, 0.0]), [], 0.01, 0.02)
    assert res.kinds == ("box",)
    assert res.p_cmd[0] == pytest.approx(0.01)
    region = ConvexRegion(np.array([[0.002, -0.01], [0.01, -0.01], [0.01, 0.01], [0.002, 0.01]]))
    res = c.apply(_u(0.0025, 0.0), _u(0.0019, 0.0), np.zeros(2), [region.vertices], 0.01, 0.02)
    assert res.kinds == ("region",)
    assert res.p_cmd[0] == pytest.approx(0.002, abs=1e-9)
    assert c.counts == {"box": 1, "speed": 1, "region": 1, "unreachable": 0, "total": 3}


@settings(max_examples=150, deadline=None)
@given(
    prev=st.tuples(st.floats(-0.009, 0.009), st.floats(-0.009, 0.009)),
    step=st.tuples(st.floats(-0.004, 0.004), st.floats(-0.004, 0.004)),
    off=st.tuples(st.floats(-5e-4, 5e-4), st.floats(-5e-4, 5e-4)),
    cx=st.floats(-0.006, 0.006), cy=st.floats(-0.006, 0.006), half=st.floats(0.0005, 0.003),
)
def test_property_clamp_keeps_commanded_tip_out_of_regions(
    prev: tuple[float, float], step: tuple[float, float], off: tuple[float, float],
    cx: float, cy: float, half: float,
) -> None:
    """Whatever the controller asks, the commanded tip ends in the box, within the speed
    limit of the previous command and not inside the region (previous command outside)."""
    c = _clamp()
    offset = np.array(off)
    verts = np.array([[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half],
                      [cx - half, cy + half]])
    region = ConvexRegion(verts)
    p_prev = np.array(prev)
    if region.contains(p_prev) or np.any(np.abs(p_prev) > 0.01):
        return
    u_prev = _u(*(p_prev - offset))
    u_req = _u(*(np.clip(p_prev + np.array(step), -0.0105, 0.0105) - offset))
    res = c.apply(u_req, u_prev, offset, [region.vertices], 0.01, 0.02)
    p = np.asarray(input_to_tip(GEOM, res.u, "curvature"))[:2] + offset
    tol = c.position_tolerance + 1e-7
    assert np.all(np.abs(p) <= 0.01 + tol)
    assert float(region.intrusion_depth(p)) <= tol
    assert np.all(np.abs(p - p_prev) <= 0.02 * 0.04 * (1 + c.speed_tolerance) + 1e-7)
