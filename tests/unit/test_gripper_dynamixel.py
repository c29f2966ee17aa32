"""The XM430 gripper driver against the XM430 emulator: HELD vs EMPTY, faults, e-stop latch."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from services.motion.dynamixel_gripper import DynamixelGripper, DynamixelGripperConfig
from services.motion.errors import GripperOverload
from services.motion.gripper import GripOutcome
from services.sim.xm430_emulator import XM430Emulator
from shared.errors import DeviceTimeout, UnsafeCommand
from tests.support.wait import wait_for


class Leaf:
    """The simulated world's answer to "where do the fingers meet something?"."""

    def __init__(self) -> None:
        self.contact_ticks: float | None = None

    def __call__(self) -> float | None:
        return self.contact_ticks


@pytest.fixture
def leaf() -> Leaf:
    return Leaf()


@pytest.fixture
def servo(leaf: Leaf) -> Iterator[XM430Emulator]:
    emu = XM430Emulator(initial_position_ticks=2900, obstacle=leaf, speed_ticks_per_s=20000).start()
    yield emu
    emu.stop()


def make_gripper(servo: XM430Emulator, **overrides: object) -> DynamixelGripper:
    settings: dict[str, object] = {"port": servo.port}
    settings.update(overrides)
    gripper = DynamixelGripper(DynamixelGripperConfig.model_validate(settings))
    gripper.connect()
    return gripper


@pytest.fixture
def gripper(servo: XM430Emulator) -> Iterator[DynamixelGripper]:
    g = make_gripper(servo)
    yield g
    g.close()


def test_connect_sets_current_based_position_mode(gripper: DynamixelGripper, servo: XM430Emulator) -> None:
    assert servo.read_field("operating_mode") == 5
    assert servo.read_field("torque_enable") == 1
    assert servo.read_field("goal_current") == round(250 / 2.69)


def test_close_on_a_leaf_is_held(gripper: DynamixelGripper, servo: XM430Emulator, leaf: Leaf) -> None:
    leaf.contact_ticks = 1600.0
    result = gripper.close_fingers()
    assert result.outcome == GripOutcome.HELD and result.held
    assert result.position_ticks == 1600
    assert result.shortfall_ticks == 500
    assert abs(result.current_ma) == pytest.approx(result.goal_current_ma)
    assert servo.read_field("moving") == 0


def test_close_on_nothing_is_empty(gripper: DynamixelGripper, leaf: Leaf) -> None:
    leaf.contact_ticks = None
    result = gripper.close_fingers()
    assert result.outcome == GripOutcome.EMPTY
    assert abs(result.position_ticks - 1100) <= 25
    assert abs(result.current_ma) < 0.5 * result.goal_current_ma


def test_open_after_hold_releases(gripper: DynamixelGripper, leaf: Leaf) -> None:
    leaf.contact_ticks = 1700.0
    assert gripper.close_fingers().held
    reading = gripper.open_fingers()
    assert reading.position_ticks == 2900 and not reading.moving


def test_torque_off_latches_until_enabled(gripper: DynamixelGripper, servo: XM430Emulator) -> None:
    elapsed_s = gripper.torque_off()
    assert elapsed_s < 0.1
    assert servo.read_field("torque_enable") == 0
    with pytest.raises(UnsafeCommand, match="torque is off"):
        gripper.close_fingers()
    gripper.enable_torque()
    assert gripper.close_fingers().outcome == GripOutcome.EMPTY


def test_overload_is_raised_and_cleared_by_reboot(gripper: DynamixelGripper, servo: XM430Emulator) -> None:
    servo.inject_overload()
    with pytest.raises(GripperOverload):
        gripper.close_fingers()
    gripper.clear_fault()
    assert servo.read_field("hardware_error_status") == 0
    assert servo.read_field("torque_enable") == 1
    assert gripper.close_fingers().outcome == GripOutcome.EMPTY


def test_keepalive_holds_off_the_bus_watchdog(servo: XM430Emulator) -> None:
    g = make_gripper(servo, bus_watchdog_ms=100)
    try:
        seen = servo.packets_seen
        wait_for(lambda: servo.packets_seen >= seen + 8, what="keep-alive traffic")  # > 4 watchdog periods
        assert servo.read_field("torque_enable") == 1
        assert servo.read_field("bus_watchdog") == 5
    finally:
        g.close()
    # With the host gone, the servo protects itself.
    wait_for(lambda: servo.read_field("torque_enable") == 0, what="watchdog trip")
    assert servo.read_field("bus_watchdog") == -1


def test_wrong_id_times_out(servo: XM430Emulator) -> None:
    g = DynamixelGripper(DynamixelGripperConfig(port=servo.port, dxl_id=7))
    with pytest.raises(DeviceTimeout):
        g.connect()
    assert not g.is_connected
