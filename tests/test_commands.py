"""The command layer: validation, rejection changes nothing, trajectories, parsing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rads_core.config import RadsConfig
from server.commands import (
    AddRegion,
    CommandError,
    ControlSettings,
    EStop,
    RemoveRegion,
    SetDesired,
    SetLimits,
    SetTrajectory,
    SetValveCompensation,
    Start,
    apply_settings_command,
    command_from_dict,
)

CFG = RadsConfig()
SQUARE = ((0.004, -0.002), (0.006, -0.002), (0.006, 0.002), (0.004, 0.002))


def _s() -> ControlSettings:
    return ControlSettings.from_config(CFG)


def test_initial_settings_follow_config() -> None:
    s = _s()
    assert s.desired == (0.0, 0.0)
    assert s.valve_enabled
    assert s.position_max == CFG.limits.position_max
    assert s.speed_max == CFG.limits.speed_max
    assert s.regions == {}


def test_set_desired_and_box() -> None:
    s = apply_settings_command(_s(), SetDesired(0.003, -0.004), CFG)
    assert s.desired == (0.003, -0.004)
    with pytest.raises(CommandError) as e:
        apply_settings_command(s, SetDesired(0.0, 0.0105), CFG)
    assert e.value.field == "y"
    assert "outside the tip box" in e.value.message
    for bad in (math.nan, math.inf, "1", True, None):
        with pytest.raises(CommandError) as e:
            apply_settings_command(s, SetDesired(bad, 0.0), CFG)  # type: ignore[arg-type]
        assert e.value.field == "x"


def test_desired_inside_region_is_rejected_with_region_id() -> None:
    s = apply_settings_command(_s(), AddRegion(SQUARE, id="aorta"), CFG)
    with pytest.raises(CommandError) as e:
        apply_settings_command(s, SetDesired(0.005, 0.0), CFG)
    assert "aorta" in e.value.message
    # on the boundary is allowed (contains() is strict)
    assert apply_settings_command(s, SetDesired(0.004, 0.0), CFG).desired == (0.004, 0.0)


def test_regions_add_remove_ids() -> None:
    s = _s()
    s1 = apply_settings_command(s, AddRegion(SQUARE), CFG)
    s2 = apply_settings_command(s1, AddRegion(tuple((x - 0.01, y) for x, y in SQUARE)), CFG)
    assert sorted(s2.regions) == ["r1", "r2"]
    # counter-clockwise copy from check_polygon, either input winding accepted
    s3 = apply_settings_command(s2, AddRegion(tuple(reversed(SQUARE)), id="cw"), CFG)
    v = s3.regions["cw"]
    area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
    assert area > 0
    with pytest.raises(CommandError) as e:
        apply_settings_command(s3, AddRegion(SQUARE, id="cw"), CFG)
    assert e.value.field == "id"
    s4 = apply_settings_command(s3, RemoveRegion("r1"), CFG)
    assert sorted(s4.regions) == ["cw", "r2"]
    with pytest.raises(CommandError) as e:
        apply_settings_command(s4, RemoveRegion("r1"), CFG)
    assert "no region 'r1'" in e.value.message
    # the original settings objects are untouched
    assert sorted(s3.regions) == ["cw", "r1", "r2"]
    assert s.regions == {}


@pytest.mark.parametrize("verts, word", [
    (((0, 0), (1e-3, 0)), "vert"),                                         # too few
    (((0, 0), (1e-3, 0), (1e-3, 1e-3), (5e-4, 2e-4), (0, 1e-3)), "convex"),  # non-convex
    (((0, 0), (1e-3, 0), (math.nan, 1e-3)), "finite"),
    (((0, 0), (1e-3, 0), (2e-3, 0)), "area"),                              # collinear
])
def test_bad_polygons_rejected_by_check_polygon(verts: tuple, word: str) -> None:
    with pytest.raises(CommandError) as e:
        apply_settings_command(_s(), AddRegion(verts), CFG)
    assert e.value.field == "vertices"
    assert word in e.value.message.lower()


def test_limits_never_beyond_config() -> None:
    s = apply_settings_command(_s(), SetLimits(position_max=0.005, speed_max=0.01), CFG)
    assert (s.position_max, s.speed_max) == (0.005, 0.01)
    s = apply_settings_command(s, SetLimits(position_max=CFG.limits.position_max), CFG)
    assert s.position_max == CFG.limits.position_max and s.speed_max == 0.01
    for kw, field in (({"position_max": 0.0101}, "position_max"), ({"speed_max": 0.03}, "speed_max"),
                      ({"speed_max": 0.0}, "speed_max"), ({"position_max": -1.0}, "position_max"),
                      ({"speed_max": math.nan}, "speed_max")):
        with pytest.raises(CommandError) as e:
            apply_settings_command(s, SetLimits(**kw), CFG)
        assert e.value.field == field


def test_limits_cannot_strand_the_held_desired_point() -> None:
    s = apply_settings_command(_s(), SetDesired(0.008, 0.0), CFG)
    with pytest.raises(CommandError) as e:
        apply_settings_command(s, SetLimits(position_max=0.005), CFG)
    assert e.value.field == "position_max"


def test_circle_trajectory() -> None:
    s = apply_settings_command(_s(), SetTrajectory("circle", radius=0.006, speed=0.002), CFG,
                               now=3.0)
    assert s.trajectory is not None
    p = s.desired_at(np.array([3.0, 3.0 + math.pi * 0.006 / 0.002]))
    np.testing.assert_allclose(p, [[0.006, 0.0], [-0.006, 0.0]], atol=1e-12)
    # constant speed 2 mm/s
    t = 3.0 + np.linspace(0, 5, 501)
    v = np.linalg.norm(np.diff(s.desired_at(t), axis=0), axis=1) / np.diff(t)
    np.testing.assert_allclose(v, 0.002, rtol=1e-4)
    with pytest.raises(CommandError) as e:
        apply_settings_command(_s(), SetTrajectory("circle", radius=0.011, speed=0.002), CFG)
    assert e.value.field == "radius"
    with pytest.raises(CommandError) as e:
        apply_settings_command(_s(), SetTrajectory("circle", radius=0.005, speed=0.05), CFG)
    assert e.value.field == "speed"
    with pytest.raises(CommandError) as e:
        apply_settings_command(_s(), SetTrajectory("spiral"), CFG)
    assert e.value.field == "kind"


def test_waypoints_trajectory_and_stop() -> None:
    wp = ((0.0, 0.0, 0.0), (1.0, 0.002, 0.0), (2.0, 0.002, 0.002))
    s = apply_settings_command(_s(), SetTrajectory("waypoints", waypoints=wp), CFG, now=10.0)
    np.testing.assert_allclose(s.desired_at(np.array([10.5, 11.5, 20.0])),
                               [[0.001, 0.0], [0.002, 0.001], [0.002, 0.002]])
    stopped = apply_settings_command(s, SetTrajectory("none"), CFG, now=10.5)
    assert stopped.trajectory is None and stopped.desired == pytest.approx((0.001, 0.0))
    rep = apply_settings_command(_s(), SetTrajectory("waypoints", waypoints=wp, repeat=True),
                                 CFG, now=0.0)
    np.testing.assert_allclose(rep.desired_at(2.5), rep.desired_at(0.5))
    for bad, word in (
        (((1.0, 0, 0), (1.0, 0.001, 0)), "increase"),
        (((0.0, 0, 0), (0.01, 0.005, 0)), "speed limit"),
        (((0.0, 0.02, 0),), "tip box"),
        (((0.0, 0, math.nan),), "non-finite"),
        (((0.0, 0.0),), "shape"),
    ):
        with pytest.raises(CommandError) as e:
            apply_settings_command(_s(), SetTrajectory("waypoints", waypoints=bad), CFG)
        assert e.value.field == "waypoints" and word in e.value.message


def test_set_desired_stops_trajectory_and_valve_switch() -> None:
    s = apply_settings_command(_s(), SetTrajectory("circle", radius=0.003, speed=0.002), CFG)
    s = apply_settings_command(s, SetDesired(0.001, 0.001), CFG)
    assert s.trajectory is None
    s = apply_settings_command(s, SetValveCompensation(False), CFG)
    assert not s.valve_enabled
    with pytest.raises(CommandError):
        apply_settings_command(s, SetValveCompensation("yes"), CFG)  # type: ignore[arg-type]


def test_command_from_dict() -> None:
    assert command_from_dict({"type": "set_desired", "x": 0.001, "y": 0.0}) == SetDesired(0.001, 0.0)
    assert command_from_dict({"type": "estop"}) == EStop()
    assert command_from_dict({"type": "start", "source": "viser"}) == Start("viser")
    reg = command_from_dict({"type": "add_region", "vertices": [list(v) for v in SQUARE]})
    assert isinstance(reg, AddRegion) and reg.vertices == SQUARE
    with pytest.raises(CommandError) as e:
        command_from_dict({"type": "fly"})
    assert e.value.field == "type"
    with pytest.raises(CommandError) as e:
        command_from_dict({"type": "set_desired", "x": 0.0, "z": 1.0})
    assert e.value.field == "z"
    with pytest.raises(CommandError):
        command_from_dict({"type": "set_desired", "x": 0.0})
    with pytest.raises(CommandError):
        command_from_dict({"type": "add_region", "vertices": 5})


@settings(max_examples=60, deadline=None)
@given(x=st.floats(-0.02, 0.02), y=st.floats(-0.02, 0.02),
       pmax=st.floats(0.001, 0.01))
def test_property_desired_accepted_iff_inside_box(x: float, y: float, pmax: float) -> None:
    s = apply_settings_command(_s(), SetLimits(position_max=pmax), CFG)
    inside = abs(x) <= pmax + 1e-12 and abs(y) <= pmax + 1e-12
    try:
        s2 = apply_settings_command(s, SetDesired(x, y), CFG)
    except CommandError:
        assert not inside
        return
    assert inside and s2.desired == (x, y)
