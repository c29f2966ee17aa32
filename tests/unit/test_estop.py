"""Software e-stop latency: feed hold + jog cancel + gripper torque off, measured at the devices."""

from __future__ import annotations

import contextlib
import logging
import statistics
import threading
import time
from collections.abc import Iterator

import pytest

from services.motion.dynamixel_gripper import DynamixelGripper, DynamixelGripperConfig
from services.motion.estop import emergency_stop
from services.motion.grbl_driver import GrblConfig, GrblDriver
from services.sim.grbl_emulator import GrblEmulator, GrblEmulatorConfig
from services.sim.xm430_emulator import XM430Emulator
from shared.errors import DeviceError
from shared.protocols.grbl import FEED_HOLD, MachineState
from tests.support.wait import wait_for

log = logging.getLogger(__name__)
TRIALS = 40
# How long a trial's set-up may take to settle (fingers closing, gantry moving): a deadline for a
# condition, generous because the suite runs beside a CPU hog; the latency itself is what is asserted.
_SETTLE_S = 15.0


@pytest.fixture
def rig() -> Iterator[tuple[GrblEmulator, GrblDriver, XM430Emulator, DynamixelGripper]]:
    emu = GrblEmulator(GrblEmulatorConfig(homing_duration_s=0.05)).start()
    servo = XM430Emulator(initial_position_ticks=2900, speed_ticks_per_s=1500).start()
    drv = GrblDriver(GrblConfig(port=emu.port, banner_wait_s=0.05, command_timeout_s=1.0))
    gripper = DynamixelGripper(DynamixelGripperConfig(port=servo.port))
    drv.connect()
    gripper.connect()
    drv.home()
    yield emu, drv, servo, gripper
    gripper.close()
    drv.close()
    servo.stop()
    emu.stop()


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def test_estop_latency_under_100_ms(
    rig: tuple[GrblEmulator, GrblDriver, XM430Emulator, DynamixelGripper],
) -> None:
    emu, drv, servo, gripper = rig
    drv.move_to({"X": 2900.0}, feed_mm_per_min=6000, wait=False)  # long enough for every trial
    device_latency_s: list[float] = []
    call_s: list[float] = []
    for _ in range(TRIALS):
        gripper.enable_torque()
        gripper.open_fingers()
        closer = threading.Thread(target=_close_quietly, args=(gripper,), name="gripper-close", daemon=True)
        closer.start()
        wait_for(lambda: servo.read_field("moving") == 1, _SETTLE_S, what="fingers closing")
        if emu.state == MachineState.HOLD:
            drv.resume()
        wait_for(lambda: emu.state == MachineState.RUN, _SETTLE_S, what="gantry moving")
        holds_before = len(emu.snapshot_stats().realtime_at.get(FEED_HOLD[0], []))
        offs_before = len(servo.torque_off_at)
        started = time.monotonic()
        report = emergency_stop(drv, gripper)
        assert report.ok, report.errors

        def torque_seen(n: int = offs_before) -> bool:
            return len(servo.torque_off_at) > n

        def hold_seen(n: int = holds_before) -> bool:
            return len(emu.snapshot_stats().realtime_at.get(FEED_HOLD[0], [])) > n

        wait_for(torque_seen, _SETTLE_S, what="torque off at the servo")
        wait_for(hold_seen, _SETTLE_S, what="feed hold at the controller")
        hold_at = emu.snapshot_stats().realtime_at[FEED_HOLD[0]][holds_before]
        device_latency_s.append(max(hold_at, servo.torque_off_at[offs_before]) - started)
        call_s.append(report.total_s)
        closer.join(timeout=2.0)
        wait_for(lambda: emu.state == MachineState.HOLD, _SETTLE_S, what="gantry held")
    median, p99 = statistics.median(device_latency_s), percentile(device_latency_s, 0.99)
    log.warning(
        "e-stop latency over %d trials: devices median %.2f ms p99 %.2f ms; call median %.2f ms p99 %.2f ms",
        TRIALS,
        median * 1e3,
        p99 * 1e3,
        statistics.median(call_s) * 1e3,
        percentile(call_s, 0.99) * 1e3,
    )
    assert p99 < 0.100
    assert percentile(call_s, 0.99) < 0.100


def _close_quietly(gripper: DynamixelGripper) -> None:
    with contextlib.suppress(DeviceError):  # aborted by the e-stop, as intended
        gripper.close_fingers(timeout_s=2.0)


def test_estop_stops_what_it_can_and_reports_the_rest(
    rig: tuple[GrblEmulator, GrblDriver, XM430Emulator, DynamixelGripper],
) -> None:
    emu, drv, _servo, gripper = rig
    gripper.close()  # the gripper's port is gone
    drv.move_to({"X": 900.0}, feed_mm_per_min=6000, wait=False)
    wait_for(lambda: emu.state == MachineState.RUN, what="gantry moving")
    report = emergency_stop(drv, gripper)
    assert not report.ok and report.errors[0].startswith("gripper:")
    wait_for(lambda: emu.state == MachineState.HOLD, what="gantry held anyway")
