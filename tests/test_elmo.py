"""The Elmo driver and the three-axis backend against fake drives on real pyserial ports (ptys)."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rads_core.config import RadsConfig, replace
from rads_core.hardware import Actuators, DriveFault
from server.hardware.backend import ActuatorFault, ElmoActuators, axis_specs, open_fake_rig
from server.hardware.elmo import (
    AxisScale,
    DriveStatus,
    ElmoDisconnected,
    ElmoDrive,
    ElmoError,
    ElmoProtocolError,
    ElmoTimeout,
    SoftLimitError,
    format_command,
)
from server.hardware.fake_elmo import MF_LIMIT_SWITCH, FakeElmoDrive, TrapezoidalAxis

# ---------------------------------------------------------------------------------- fixtures

#: Reply timeout in the tests [s]: long enough that a loaded 2-core machine does not make a
#: healthy fake miss it, short enough for the fault paths (which wait it out).
TIMEOUT = 0.2


class ManualClock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def fake() -> Iterator[FakeElmoDrive]:
    drive = FakeElmoDrive(software_limits=(-10_000, 10_000), name="fake-test")
    yield drive
    drive.close()


@pytest.fixture
def drive(fake: FakeElmoDrive) -> Iterator[ElmoDrive]:
    d = ElmoDrive.open(fake.port, name="pulley_x", baud=19200, timeout=TIMEOUT, retries=2)
    yield d
    d.close()


@pytest.fixture
def rig(cfg: RadsConfig) -> Iterator[tuple[ElmoActuators, list[FakeElmoDrive]]]:
    act, fakes = open_fake_rig(replace(cfg, hardware={"timeout": TIMEOUT}))
    yield act, fakes
    act.close()
    for f in fakes:
        f.close()


# ---------------------------------------------------------------------------------- formatting, units


def test_format_command() -> None:
    assert format_command("PA", value=1000) == "PA=1000"
    assert format_command("PX") == "PX"
    assert format_command("CA", 2, 1) == "CA[2]=1"
    assert format_command("SP", value=2.0) == "SP=2"
    with pytest.raises(ValueError, match="two capital letters"):
        format_command("pax")
    with pytest.raises(ValueError, match="finite"):
        format_command("PA", value=math.inf)


def test_pulley_and_stage_scales_match_config(cfg: RadsConfig) -> None:
    px, _, stage = axis_specs(cfg)
    hw = cfg.hardware
    # one pulley revolution = counts_per_rev * gear_ratio counts
    assert px.scale.to_counts(2 * math.pi) == hw.pulley_counts_per_rev * round(hw.pulley_gear_ratio)
    assert stage.scale.to_counts(0.001) == round(0.001 * hw.stage_counts_per_m)
    assert px.scale.unit == "rad" and stage.scale.unit == "m"


@given(
    value=st.floats(-10.0, 10.0, allow_nan=False),
    cpr=st.integers(1, 100_000),
    gear=st.floats(0.1, 500.0),
)
def test_scale_round_trip_within_half_a_count(value: float, cpr: int, gear: float) -> None:
    scale = AxisScale.pulley(cpr, gear)
    back = scale.from_counts(scale.to_counts(value))
    assert abs(back - value) <= 0.5 * scale.resolution * (1 + 1e-9)


def test_scale_rejects_bad_counts() -> None:
    with pytest.raises(ValueError, match="counts_per_unit"):
        AxisScale(0.0)


@settings(deadline=None, max_examples=30)
@given(
    target=st.floats(-5000.0, 5000.0),
    speed=st.floats(100.0, 20_000.0),
    accel=st.floats(1000.0, 200_000.0),
)
def test_trapezoidal_axis_respects_speed_and_reaches_target(target: float, speed: float, accel: float) -> None:
    clock = ManualClock()
    axis = TrapezoidalAxis(clock, dt=1e-3)
    axis.set_enabled(True)
    axis.begin(target, speed, accel, accel)
    t_needed = abs(target) / speed + 2 * speed / accel + 0.1
    for _ in range(200):
        clock.t += t_needed / 150
        assert abs(axis.velocity()) <= speed * (1 + 1e-9)
    assert axis.position() == pytest.approx(target, abs=0.5)
    assert axis.velocity() == 0.0


# ---------------------------------------------------------------------------------- the driver


def test_queries_and_moves(fake: FakeElmoDrive, drive: ElmoDrive) -> None:
    assert drive.motor_enabled() is False
    assert drive.unit_mode() == 5
    drive.set_unit_mode(5)
    drive.set_profile(50_000, 1_000_000)
    drive.motor_on()
    drive.move_absolute(1234)
    assert fake.log == ["MO", "UM", "UM=5", "SP=50000", "AC=1000000", "DC=1000000", "MO=1", "PA=1234", "BG"]
    status = drive.status()
    assert status == DriveStatus(sr=status.sr, mf=0, motor_on=True, faults=())
    assert drive.error_code() == 0


@settings(deadline=None, max_examples=40)
@given(value=st.integers(1, 10**9), mnemonic=st.sampled_from(["SP", "AC", "DC"]))
def test_assignments_read_back_through_the_protocol(value: int, mnemonic: str) -> None:
    fake = _SHARED.get("fake")
    if fake is None:
        fake = _SHARED["fake"] = FakeElmoDrive(name="fake-hypothesis")
        _SHARED["drive"] = ElmoDrive.open(fake.port, name="pulley_x", timeout=TIMEOUT)
    drive = _SHARED["drive"]
    drive.set(mnemonic, value)
    assert drive.query_int(mnemonic) == value
    assert fake.log[-2:] == [f"{mnemonic}={value}", mnemonic]


_SHARED: dict[str, object] = {}


@pytest.fixture(scope="module", autouse=True)
def _close_shared() -> Iterator[None]:
    yield
    if "drive" in _SHARED:
        _SHARED["drive"].close()  # type: ignore[attr-defined]
        _SHARED["fake"].close()  # type: ignore[attr-defined]
        _SHARED.clear()


def test_without_echo(cfg: RadsConfig) -> None:
    fake = FakeElmoDrive(echo=False)
    try:
        d = ElmoDrive.open(fake.port, name="pulley_y", timeout=TIMEOUT, echo=False)
        assert d.position() == 0
        d.close()
        # a driver expecting the RS-232 echo from a drive with EO=0 sees a wrong echo
        d = ElmoDrive.open(fake.port, name="pulley_y", timeout=TIMEOUT, echo=True, retries=0)
        with pytest.raises(ElmoProtocolError, match="wrong echo"):
            d.position()
        d.close()
    finally:
        fake.close()


def test_refused_command_carries_the_ec_code(fake: FakeElmoDrive, drive: ElmoDrive) -> None:
    with pytest.raises(ElmoError) as err:
        drive.command("BG")  # motor off
    assert err.value.code == 57 and err.value.axis == "pulley_x" and "motor must be on" in str(err.value)
    assert fake.log[-2:] == ["BG", "EC"]
    drive.motor_on()
    with pytest.raises(ElmoError, match="refused, error code 19"):
        drive.set_unit_mode(5)  # only with the motor off
    with pytest.raises(ElmoError) as err:
        drive.set("PA", 20_000)  # outside the drive's own software limits
    assert err.value.code == 22
    with pytest.raises(ElmoError) as err:
        drive.command("XY")
    assert err.value.code == 5
    # an ElmoError is a DriveFault, so the loop needs to catch only one type
    assert isinstance(err.value, DriveFault)


def test_inline_error_code_needs_no_ec_query(fake: FakeElmoDrive, drive: ElmoDrive) -> None:
    fake.inline_error_code = True
    with pytest.raises(ElmoError) as err:
        drive.command("BG")
    assert err.value.code == 57
    assert fake.log[-1] == "BG"
    assert drive.position() == 0  # the trailing ';' did not confuse the next exchange


def test_silent_drive_times_out_after_read_retries(fake: FakeElmoDrive, drive: ElmoDrive) -> None:
    fake.misbehave("silent")
    with pytest.raises(ElmoTimeout, match="not answering"):
        drive.position()
    assert fake.log.count("PX") == 3  # 1 + retries
    fake.behave()
    assert drive.position() == 0


@pytest.mark.parametrize(
    ("mode", "error", "match"),
    [
        ("partial", ElmoTimeout, "partial reply"),
        ("garbage", ElmoProtocolError, "garbage"),
        ("flood", ElmoProtocolError, "garbage reply"),
        ("bad_echo", ElmoProtocolError, "wrong echo"),
        ("silent", ElmoTimeout, "no echo"),
    ],
)
def test_read_fault_paths_are_retried_writes_are_not(
    fake: FakeElmoDrive, drive: ElmoDrive, mode: str, error: type[Exception], match: str
) -> None:
    # one bad reply: the read is retried and succeeds
    fake.misbehave(mode, count=1)
    assert drive.position() == 0
    assert drive.retried == 1
    # persistent: the read gives up after 1 + retries attempts with the typed error
    fake.misbehave(mode)
    with pytest.raises(error, match=match):
        drive.position()
    assert fake.log.count("PX") == 2 + 3  # 2 for the absorbed fault, then 1 + retries
    # a write is sent once, never retried
    n_before = fake.log.count("SP=1000")
    with pytest.raises((ElmoTimeout, ElmoProtocolError)):
        drive.set("SP", 1000)
    assert fake.log.count("SP=1000") == n_before + 1
    fake.behave()
    assert drive.position() == 0


def test_slow_reply_times_out_and_the_next_exchange_recovers(fake: FakeElmoDrive, drive: ElmoDrive) -> None:
    fake.misbehave("slow", count=1, delay=2.5 * TIMEOUT)
    with pytest.raises(ElmoTimeout, match="no reply"):
        drive.set("SP", 2000)
    assert fake.log.count("SP=2000") == 1
    # the late ';' is flushed or caught by the echo check, and reads retry past it
    assert drive.query_int("SP") == 2000


def test_disconnect_is_a_typed_error(fake: FakeElmoDrive, drive: ElmoDrive) -> None:
    fake.hangup()
    with pytest.raises(ElmoDisconnected, match="serial port failed"):
        drive.position()
    with pytest.raises(ElmoDisconnected):
        drive.motor_on()


def test_missing_port_is_a_clear_error() -> None:
    with pytest.raises(ElmoDisconnected, match="cannot open serial port '/dev/rads-no-such-port'"):
        ElmoDrive.open("/dev/rads-no-such-port", name="stage")


def test_hardware_limit_switch_latches_a_fault() -> None:
    clock = ManualClock()
    fake = FakeElmoDrive(TrapezoidalAxis(clock), hardware_limits=(-100, 100))
    try:
        d = ElmoDrive.open(fake.port, name="stage", timeout=TIMEOUT)
        d.motor_on()
        d.set_profile(1000, 100_000)
        d.move_absolute(500)
        clock.t += 1.0
        status = d.status()
        assert not status.motor_on
        assert status.mf & MF_LIMIT_SWITCH
        assert "hardware limit" in status.faults[0]
        d.close()
    finally:
        fake.close()


# ---------------------------------------------------------------------------------- the backend


def test_backend_is_an_actuators(rig: tuple[ElmoActuators, list[FakeElmoDrive]]) -> None:
    act, _ = rig
    assert isinstance(act, Actuators)


def test_enable_servo_measure_command_sequences(rig: tuple[ElmoActuators, list[FakeElmoDrive]], cfg: RadsConfig) -> None:
    act, fakes = rig
    act.enable()
    assert act.enabled
    px, _, stage = axis_specs(cfg)
    sp = px.scale.rate_to_counts(cfg.hardware.pulley_speed)
    ac = px.scale.rate_to_counts(cfg.hardware.pulley_accel)
    assert fakes[0].log == ["MO=0", "UM=5", f"SP={sp}", f"AC={ac}", f"DC={ac}", "MO=1", "MF", "PX"]
    assert fakes[2].log[2] == f"SP={stage.scale.rate_to_counts(cfg.limits.stage_speed_max)}"
    q = np.array([0.1, -0.05, 0.002])
    act.servo_jp(q)
    assert fakes[0].log[-2:] == [f"PA={round(0.1 * px.scale.counts_per_unit)}", "BG"]
    assert fakes[1].log[-2:] == [f"PA={round(-0.05 * px.scale.counts_per_unit)}", "BG"]
    assert fakes[2].log[-2:] == ["PA=2000", "BG"]  # 2 mm at 1e6 counts/m
    n = len(fakes[0].log)
    act.servo_jp(q)  # unchanged setpoint: nothing to send
    assert len(fakes[0].log) == n
    measured = act.measured_jp()
    assert fakes[0].log[-1] == "PX"
    assert measured.shape == (3,)
    assert np.all(np.abs(measured) <= np.abs(q) + 1e-9)


def test_soft_limits_refused_before_anything_is_sent(rig: tuple[ElmoActuators, list[FakeElmoDrive]], cfg: RadsConfig) -> None:
    act, fakes = rig
    act.enable()
    logs = [list(f.log) for f in fakes]
    with pytest.raises(SoftLimitError, match=r"axis pulley_y: setpoint 1\.5 rad is outside the software limits \[-1, 1\] rad; nothing was sent"):
        act.servo_jp([0.0, 1.5, 0.0])
    with pytest.raises(SoftLimitError, match="axis stage"):
        act.servo_jp([0.0, 0.0, cfg.limits.stage_travel * 1.01])
    with pytest.raises(SoftLimitError, match="nan"):
        act.servo_jp([math.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"shape \(3,\).*got shape \(2,\)"):
        act.servo_jp([0.0, 0.0])
    assert [list(f.log) for f in fakes] == logs
    assert act.enabled  # a refusal is not a fault
    act.servo_jp([0.0, 0.0, 0.0])


def _assert_tripped(act: ElmoActuators, fakes: list[FakeElmoDrive], axis: str, exc: ActuatorFault) -> None:
    assert exc.axis == axis
    assert isinstance(exc.cause, DriveFault)
    assert not act.enabled
    for f in fakes:
        if f.name != f"fake-{axis}":
            assert not f.motor_on, f"{f.name} still on"
    with pytest.raises(ActuatorFault, match="drives are disabled"):
        act.servo_jp([0.0, 0.0, 0.0])


@pytest.mark.parametrize("mode", ["silent", "partial", "garbage", "bad_echo"])
def test_backend_comm_fault_disables_all_motors(rig: tuple[ElmoActuators, list[FakeElmoDrive]], mode: str) -> None:
    act, fakes = rig
    act.enable()
    fakes[1].misbehave(mode)
    with pytest.raises(ActuatorFault, match="servo_jp failed: drive pulley_y") as err:
        act.servo_jp([0.01, 0.01, 0.0])
    assert "could not confirm MO=0 on pulley_y" in str(err.value)
    _assert_tripped(act, fakes, "pulley_y", err.value)
    fakes[1].behave()
    act.enable()  # the operator re-enables once the drive answers again
    assert act.enabled and act.fault is None
    assert all(f.motor_on for f in fakes)


def test_backend_read_fault_after_retries_trips(rig: tuple[ElmoActuators, list[FakeElmoDrive]]) -> None:
    act, fakes = rig
    act.enable()
    fakes[2].misbehave("garbage", count=1)
    act.measured_jp()  # one bad reply is absorbed by a retry
    assert act.enabled
    fakes[2].misbehave("garbage")
    with pytest.raises(ActuatorFault, match="measured_jp failed: drive stage: garbage reply") as err:
        act.measured_jp()
    _assert_tripped(act, fakes, "stage", err.value)


def test_backend_drive_fault_and_error_code(rig: tuple[ElmoActuators, list[FakeElmoDrive]]) -> None:
    act, fakes = rig
    act.enable()
    fakes[0].inject_fault(0x100, persistent=True)  # position tracking error, motor off
    with pytest.raises(ActuatorFault) as err:
        act.servo_jp([0.02, 0.0, 0.0])  # BG refused: motor must be on
    assert isinstance(err.value.cause, ElmoError) and err.value.cause.code == 57
    assert "all motors disabled" in str(err.value)
    assert not any(f.motor_on for f in fakes)
    with pytest.raises(ActuatorFault, match="error code 66") as err:
        act.enable()  # latched: MO=1 refused until the cause is removed
    assert not any(f.motor_on for f in fakes)
    fakes[0].clear_fault()
    act.enable()
    assert all(f.motor_on for f in fakes)


def test_backend_notices_a_drive_that_switched_itself_off(rig: tuple[ElmoActuators, list[FakeElmoDrive]]) -> None:
    act, fakes = rig
    act.enable()
    fakes[2].inject_fault(0x4)  # feedback loss
    with pytest.raises(ActuatorFault, match=r"drive stage: motor fault MF=0x00000004 \(feedback loss\)"):
        for _ in range(act.fault_check_every):
            act.measured_jp()
    assert not any(f.motor_on for f in fakes)


def test_backend_disconnect_trips_and_close_never_raises(rig: tuple[ElmoActuators, list[FakeElmoDrive]]) -> None:
    act, fakes = rig
    act.enable()
    fakes[0].hangup()
    with pytest.raises(ActuatorFault, match="drive pulley_x: serial port failed") as err:
        act.measured_jp()
    assert isinstance(err.value.cause, ElmoDisconnected)
    assert not fakes[1].motor_on and not fakes[2].motor_on
    act.disable()
    act.close()
    act.close()


def test_missing_device_is_a_clear_error_at_start(cfg: RadsConfig) -> None:
    fake = FakeElmoDrive()
    try:
        with pytest.raises(ActuatorFault, match="drive pulley_y: cannot open serial port '/dev/rads-missing'") as err:
            ElmoActuators.from_config(cfg, ports=[fake.port, "/dev/rads-missing", fake.port])
        assert err.value.axis == "pulley_y"
    finally:
        fake.close()
    bad = replace(cfg, hardware={"port_pulley_x": "/dev/rads-missing-x"})
    with pytest.raises(ActuatorFault, match="drive pulley_x: cannot open serial port '/dev/rads-missing-x'"):
        ElmoActuators.from_config(bad)


def test_cli_drives_status(capsys: pytest.CaptureFixture[str]) -> None:
    from server.cli import main

    fakes = [FakeElmoDrive(name=f"fake-cli-{i}") for i in range(3)]
    try:
        fakes[2].inject_fault(0x4)
        assert main(["drives", "status", "--ports", *[f.port for f in fakes]]) == 0
        out = capsys.readouterr().out
        assert "pulley_x" in out and "MO=0 UM=5 PX=0 (+0.0000 rad)" in out
        assert "stage" in out and "MF=0x00000004 (feedback loss)" in out
        assert all(f.log == ["MO", "UM", "PX", "VX", "SR", "MF"] for f in fakes)  # reads only
        assert main(["drives", "status", "--ports", fakes[0].port, fakes[1].port, "/dev/rads-none"]) == 1
        assert "cannot open serial port '/dev/rads-none'" in capsys.readouterr().out
    finally:
        for f in fakes:
            f.close()
