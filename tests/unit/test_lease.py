"""Heartbeat lease: expiry holds motion (feed hold + jog cancel; a soft reset while homing) and reports; never resumes."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

from services.motion.errors import LeaseExpired, MotionHeld
from services.motion.grbl_driver import GrblConfig, GrblDriver
from services.motion.lease import HeartbeatLease, LeaseExpiry, hold_motion_on_expiry
from services.sim.grbl_emulator import GrblEmulator, GrblEmulatorConfig
from shared.protocols.grbl import FEED_HOLD, JOG_CANCEL, SOFT_RESET, MachineState
from tests.support.wait import wait_for


def test_expiry_fires_once_and_latches() -> None:
    fired: list[LeaseExpiry] = []
    done = threading.Event()

    def on_expire(info: LeaseExpiry) -> None:
        fired.append(info)
        done.set()

    lease = HeartbeatLease(0.05, on_expire, name="job-1").start()
    assert done.wait(2.0)
    assert lease.expired and not lease.active
    assert len(fired) == 1 and fired[0].name == "job-1" and fired[0].late_by_s >= 0
    with pytest.raises(LeaseExpired):
        lease.renew()
    lease.release()
    assert len(fired) == 1


def test_renewed_lease_does_not_expire() -> None:
    fired = threading.Event()
    with HeartbeatLease(0.2, lambda _info: fired.set()) as lease:
        pace = threading.Event()
        deadline = time.monotonic() + 0.6  # three periods
        while time.monotonic() < deadline:
            lease.renew()
            pace.wait(0.02)  # the job runner's heartbeat cadence, well inside the period
        assert not lease.expired
    assert not fired.is_set()


@pytest.fixture
def homed_gantry() -> Iterator[tuple[GrblEmulator, GrblDriver]]:
    emu = GrblEmulator(GrblEmulatorConfig(homing_duration_s=0.05)).start()
    drv = GrblDriver(GrblConfig(port=emu.port, banner_wait_s=0.05, command_timeout_s=1.0))
    drv.connect()
    drv.home()
    yield emu, drv
    drv.close()
    emu.stop()


def test_expiry_mid_job_holds_the_gantry(homed_gantry: tuple[GrblEmulator, GrblDriver]) -> None:
    emu, drv = homed_gantry
    reports: list[LeaseExpiry] = []
    reported = threading.Event()

    def report(info: LeaseExpiry) -> None:
        reports.append(info)
        reported.set()

    drv.move_to({"X": 900.0}, feed_mm_per_min=6000, wait=False)
    wait_for(lambda: emu.state == MachineState.RUN, what="motion")
    lease = HeartbeatLease(0.15, hold_motion_on_expiry(drv, report), name="job-2").start()
    assert reported.wait(2.0)  # the planner side "went quiet": nobody renewed
    assert reports[0].hold_errors == ()
    wait_for(lambda: emu.state == MachineState.HOLD, what="hold")
    realtime = emu.snapshot_stats().realtime_at
    assert FEED_HOLD[0] in realtime and JOG_CANCEL[0] in realtime
    x = emu.position()["X"]
    assert 0 < x < 900.0
    with pytest.raises(MotionHeld):
        drv.wait_idle(timeout_s=2)
    assert emu.position()["X"] == x  # held, and nothing resumed it
    lease.release()


def test_expiry_during_a_jog_cancels_it(homed_gantry: tuple[GrblEmulator, GrblDriver]) -> None:
    emu, drv = homed_gantry
    reported = threading.Event()
    drv.jog({"Y": 1400.0}, feed_mm_per_min=6000)
    wait_for(lambda: emu.state == MachineState.JOG, what="jog")
    lease = HeartbeatLease(0.1, hold_motion_on_expiry(drv, lambda _i: reported.set())).start()
    assert reported.wait(2.0)
    wait_for(lambda: emu.state == MachineState.IDLE, what="jog cancelled")
    assert 0 < emu.position()["Y"] < 1400.0
    lease.release()


def test_expiry_during_homing_soft_resets_and_requires_homing_again() -> None:
    """grbl ignores a feed hold in its Home state: an expiry mid-homing takes the e-stop's path
    (soft reset, ALARM:6), so the homing cycle really stops and the machine is left unhomed."""
    emu = GrblEmulator(GrblEmulatorConfig(homing_duration_s=5.0)).start()
    drv = GrblDriver(GrblConfig(port=emu.port, banner_wait_s=0.05, command_timeout_s=1.0))
    drv.connect()
    homing_error: list[BaseException] = []

    def home() -> None:
        try:
            drv.home(timeout_s=10.0)
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread
            homing_error.append(exc)

    homer = threading.Thread(target=home, name="homing")
    homer.start()
    reports: list[LeaseExpiry] = []
    reported = threading.Event()
    try:
        wait_for(lambda: emu.state == MachineState.HOME, what="homing")
        lease = HeartbeatLease(0.1, hold_motion_on_expiry(drv, lambda i: (reports.append(i), reported.set())),
                               name="job-homing").start()
        assert reported.wait(2.0)
        assert reports[0].hold_action == "soft reset (homing)" and reports[0].hold_errors == ()
        wait_for(lambda: emu.state == MachineState.ALARM, what="alarm after the reset")
        assert SOFT_RESET[0] in emu.snapshot_stats().realtime_at
        assert 6 in emu.snapshot_stats().alarms_sent and not emu.homed  # homing aborted, not finished
        homer.join(5.0)
        assert homing_error, "homing must fail once the controller was reset"
        lease.release()
    finally:
        homer.join(5.0)
        drv.close()
        emu.stop()
