"""The grblHAL driver against the grblHAL emulator on a real pty."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import serial

from services.motion.errors import ControllerReset, GrblAlarm, MotionHeld
from services.motion.gantry import GantryEvent
from services.motion.grbl_driver import GrblConfig, GrblDriver
from services.sim.grbl_emulator import GrblEmulator, GrblEmulatorConfig
from shared.errors import BadInput, DeviceNotConnected, DeviceTimeout, UnsafeCommand
from shared.machine.limits import MachinePose
from shared.protocols.grbl import MachineState
from tests.support.wait import wait_for


def make_driver(emu: GrblEmulator, **overrides: object) -> GrblDriver:
    settings: dict[str, object] = {"port": emu.port, "banner_wait_s": 0.05, "command_timeout_s": 1.0}
    settings.update(overrides)
    driver = GrblDriver(GrblConfig.model_validate(settings))
    driver.connect()
    return driver


@pytest.fixture
def emulator() -> Iterator[GrblEmulator]:
    emu = GrblEmulator(GrblEmulatorConfig(homing_duration_s=0.05)).start()
    yield emu
    emu.stop()


@pytest.fixture
def driver(emulator: GrblEmulator) -> Iterator[GrblDriver]:
    drv = make_driver(emulator)
    yield drv
    drv.close()


@pytest.fixture
def homed(driver: GrblDriver) -> GrblDriver:
    driver.home()
    return driver


class RawPort:
    """A bare serial client, to check the emulator's own behaviour byte by byte."""

    def __init__(self, port: str) -> None:
        self.ser = serial.Serial(port, timeout=0.02)
        self.buf = b""

    def send(self, data: bytes) -> None:
        self.ser.write(data)

    def lines_until(self, done: Callable[[list[str]], bool], timeout_s: float = 2.0) -> list[str]:
        lines: list[str] = []
        deadline = time.monotonic() + timeout_s
        while not done(lines):
            if time.monotonic() > deadline:
                raise AssertionError(f"no expected reply, got {lines}")
            self.buf += self.ser.read(self.ser.in_waiting or 1)
            while b"\n" in self.buf:
                line, self.buf = self.buf.split(b"\n", 1)
                if line.strip():
                    lines.append(line.decode().strip())
        return lines

    def command(self, line: str) -> list[str]:
        self.send(line.encode() + b"\n")
        replies = self.lines_until(
            lambda ls: any(x == "ok" or x.startswith(("error:", "ALARM:")) for x in ls)
        )
        return [x for x in replies if not x.startswith("[MSG:")]

    def close(self) -> None:
        self.ser.close()


@pytest.fixture
def raw(emulator: GrblEmulator) -> Iterator[RawPort]:
    port = RawPort(emulator.port)
    yield port
    port.close()


def motion_lines(emu: GrblEmulator) -> list[str]:
    return [line for line in emu.snapshot_stats().lines if not line.startswith("$")]


# ---- handshake and safety -------------------------------------------------------------------


def test_handshake_reads_buffer_axes_and_settings(driver: GrblDriver) -> None:
    assert driver.rx_budget_bytes == 1023  # [OPT:…,35,1024,…] minus grbl's one free slot
    assert driver.settings[130] == "3000.000"
    status = driver.status()
    assert status.connected and not status.homed
    assert status.state == MachineState.ALARM  # homing lock after power-on
    assert set(status.position) == set("XYZABCU")


def test_motion_refused_before_homing(driver: GrblDriver, emulator: GrblEmulator) -> None:
    with pytest.raises(UnsafeCommand, match="not homed"):
        driver.move_to({"X": 10})
    with pytest.raises(UnsafeCommand):
        driver.jog({"X": 10}, feed_mm_per_min=1000)
    assert motion_lines(emulator) == []


def test_emulator_refuses_gcode_before_homing(raw: RawPort) -> None:
    assert raw.command("G1 X10 F1000")[-1] == "error:9"


def test_soft_limits_refused_before_a_byte_is_sent(homed: GrblDriver, emulator: GrblEmulator) -> None:
    before = emulator.snapshot_stats().lines
    for target in ({"X": 3000.5}, {"Y": -1.0}, {"Z": 600.0}, {"A": 181.0}, {"U": 40.0}):
        with pytest.raises(UnsafeCommand, match="outside"):
            homed.move_to(target)
    with pytest.raises(UnsafeCommand):
        homed.move_path([{"X": 10}, {"X": 5000}], feed_mm_per_min=1000)  # checked as a whole
    with pytest.raises(UnsafeCommand):
        homed.move_to({"X": 10}, feed_mm_per_min=1e6)
    assert emulator.snapshot_stats().lines == before


def test_emulator_enforces_its_own_soft_limits(raw: RawPort) -> None:
    assert raw.command("$H")[-1] == "ok"
    assert raw.command("$J=G90 X3100 F1000")[-1] == "error:15"
    reply = raw.command("G90 G1 X3100 F1000")
    assert reply[-1] == "ALARM:2"
    raw.send(b"\x18")
    assert any("Grbl" in line for line in raw.lines_until(lambda ls: any("Grbl" in x for x in ls)))


def test_move_takes_the_time_its_feed_implies(homed: GrblDriver, emulator: GrblEmulator) -> None:
    start = time.monotonic()
    homed.move_to({"X": 30.0}, feed_mm_per_min=6000, wait=False)  # 30 mm at 100 mm/s: 0.3 s
    wait_for(lambda: 0.0 < emulator.position()["X"] < 30.0, what="mid-move position")
    status = homed.wait_idle(timeout_s=5)
    assert time.monotonic() - start >= 0.3
    assert status.position["X"] == pytest.approx(30.0)
    assert emulator.position()["X"] == pytest.approx(30.0)


def test_full_pose_move_and_command_ids(homed: GrblDriver) -> None:
    ack = homed.move_to(
        MachinePose(120.0, 80.0, 450.0, 45.0, 0.0, 0.0), feed_mm_per_min=20000, command_id="cycle7-pre"
    )
    assert ack.command_id == "cycle7-pre"
    assert ack.line.startswith("G90 G1 X120.000 Y80.000 Z450.000 A45.000")
    pos = homed.status().position
    assert (pos["X"], pos["Y"], pos["Z"], pos["A"]) == pytest.approx((120.0, 80.0, 450.0, 45.0))


# ---- streaming ------------------------------------------------------------------------------


@pytest.mark.slow  # streams a thousand moves
def test_thousand_lines_one_ack_each_in_order_within_rx_budget(
    homed: GrblDriver, emulator: GrblEmulator
) -> None:
    targets = [{"X": 100.0 + 0.5 * i} for i in range(1000)]
    # From the first target, so that no line is longer than a segment and each goes as it is.
    homed.move_to({"X": 100.0}, feed_mm_per_min=20000)
    before = emulator.snapshot_stats()
    acks = homed.move_path(targets, feed_mm_per_min=20000, timeout_s=30)
    homed.wait_idle(timeout_s=30)
    stats = emulator.snapshot_stats()
    sent = [f"G90 G1 X{100.0 + 0.5 * i:.3f} F20000.0" for i in range(1000)]
    assert [a.line for a in acks] == sent
    assert len({a.command_id for a in acks}) == 1000
    assert all(a.acked_at_monotonic_s >= a.sent_at_monotonic_s for a in acks)
    assert all(x.acked_at_monotonic_s <= y.acked_at_monotonic_s for x, y in zip(acks, acks[1:], strict=False))
    assert stats.lines[len(before.lines) :] == sent  # each line received once, in order
    assert stats.oks_sent - before.oks_sent == 1000
    assert stats.rx_overruns == 0
    assert stats.max_rx_bytes <= 1023  # the controller never held more than its buffer
    assert stats.max_rx_bytes > 500  # and the stream did use the buffer (character counting)
    assert homed.status().position["X"] == pytest.approx(599.5)


def test_line_longer_than_80_chars_is_error_11(raw: RawPort) -> None:
    assert raw.command("X" * 81)[-1] == "error:11"
    assert raw.command("$X")[-1] == "ok"
    assert raw.command("G4 P0 (" + "c" * 72 + ")")[-1] == "ok"  # exactly 80 characters


def test_driver_refuses_overlong_lines_itself(homed: GrblDriver, emulator: GrblEmulator) -> None:
    before = emulator.snapshot_stats().lines
    with pytest.raises(BadInput):
        homed._submit("G4 P0 (" + "c" * 80 + ")")
    assert emulator.snapshot_stats().lines == before


def test_rx_overrun_is_recorded_and_reported(raw: RawPort, emulator: GrblEmulator) -> None:
    assert raw.command("$H")[-1] == "ok"
    raw.send(b"!")  # hold: blocks pile up in the planner, then the RX buffer fills
    line = b"G91 G1 X0.010 F100 (padding padding padding)\n"
    raw.send(line * 80)  # 3.7 kB at once, far past the 1023-byte buffer
    wait_for(lambda: emulator.snapshot_stats().rx_overruns > 0, what="an overrun")
    assert emulator.snapshot_stats().max_rx_bytes <= 1023
    raw.send(b"~")
    wait_for(lambda: emulator.state == MachineState.IDLE, what="the buffered lines to run")
    raw.send(b"\n")  # ends the damaged line: grbl rejects what is left of it
    raw.lines_until(lambda ls: "error:11" in ls)


# ---- real-time commands ---------------------------------------------------------------------


def test_jog_cancel_reaches_idle_within_half_a_second(homed: GrblDriver, emulator: GrblEmulator) -> None:
    homed.jog({"X": 2000.0}, feed_mm_per_min=6000)
    wait_for(lambda: homed.status().state == MachineState.JOG, what="jog state")
    start = time.monotonic()
    homed.jog_cancel()
    wait_for(lambda: homed.status().state == MachineState.IDLE, timeout_s=1.0, what="idle after jog cancel")
    assert time.monotonic() - start < 0.5
    x = emulator.position()["X"]
    assert 0.0 < x < 2000.0
    assert homed.wait_idle(timeout_s=2).position["X"] == pytest.approx(x, abs=0.01)


def test_feed_hold_and_resume(homed: GrblDriver, emulator: GrblEmulator) -> None:
    homed.move_to({"X": 60.0}, feed_mm_per_min=6000, wait=False)
    wait_for(lambda: emulator.position()["X"] > 1.0, what="motion")
    homed.feed_hold()
    wait_for(lambda: homed.status().state == MachineState.HOLD, what="hold")
    held_at = emulator.position()["X"]
    with pytest.raises(MotionHeld):
        homed.wait_idle(timeout_s=2)  # a fresh report still says Hold: no waiting forever
    assert emulator.position()["X"] == held_at < 60.0
    homed.resume()
    assert homed.wait_idle(timeout_s=5).position["X"] == pytest.approx(60.0)


def test_reset_while_moving_alarms_and_requires_rehoming(homed: GrblDriver, emulator: GrblEmulator) -> None:
    events: list[GantryEvent] = []
    homed.add_listener(events.append)
    homed.move_to({"X": 500.0}, feed_mm_per_min=6000, wait=False)
    wait_for(lambda: homed.status().state == MachineState.RUN, what="run")
    homed.soft_reset()
    assert 3 in emulator.snapshot_stats().alarms_sent
    assert any(e.kind == "alarm" and "ALARM:3" in e.detail for e in events)
    assert not homed.status().homed and not emulator.homed
    assert emulator.state == MachineState.ALARM
    with pytest.raises(UnsafeCommand, match="not homed"):
        homed.move_to({"X": 10.0})
    homed.home()
    homed.move_to({"X": 10.0}, feed_mm_per_min=20000)
    assert emulator.position()["X"] == pytest.approx(10.0)


def test_hard_limit_alarm_fails_motion_until_reset_and_homing(
    homed: GrblDriver, emulator: GrblEmulator
) -> None:
    homed.move_to({"X": 500.0}, feed_mm_per_min=6000, wait=False)
    wait_for(lambda: homed.status().state == MachineState.RUN, what="run")
    emulator.inject_alarm(1)
    with pytest.raises(GrblAlarm) as info:
        homed.wait_idle(timeout_s=2)
    assert info.value.alarm_code == 1
    assert homed.status().alarm_code == 1
    with pytest.raises(UnsafeCommand):
        homed.move_to({"X": 10.0})
    homed.home()  # resets first (grbl ignores $H until then), then homes
    homed.move_to({"X": 10.0}, feed_mm_per_min=20000)


def test_lost_ok_times_out_without_a_duplicate_send(emulator: GrblEmulator) -> None:
    drv = make_driver(emulator, command_timeout_s=0.3)
    try:
        drv.home()
        emulator.drop_next_ok()
        with pytest.raises(DeviceTimeout, match="not resent"):
            drv.move_to({"X": 12.0}, feed_mm_per_min=20000)
        drv.move_to({"X": 14.0}, feed_mm_per_min=20000)  # re-synchronises, then goes on
        lines = motion_lines(emulator)
        assert lines.count("G90 G1 X12.000 F20000.0") == 1
        assert lines.count("G90 G1 X14.000 F20000.0") == 1
        assert emulator.position()["X"] == pytest.approx(14.0)
    finally:
        drv.close()


def test_pty_closed_mid_move_reconnects_unhomed(emulator: GrblEmulator) -> None:
    drv = make_driver(
        emulator, reconnect_backoff_initial_s=0.05, reconnect_backoff_max_s=0.2, reconnect_attempts=20
    )
    events: list[str] = []
    drv.add_listener(lambda e: events.append(e.kind))
    try:
        drv.home()
        drv.move_to({"X": 800.0}, feed_mm_per_min=6000, wait=False)
        wait_for(lambda: drv.status().state == MachineState.RUN, what="run")
        emulator.unplug()
        with pytest.raises(DeviceNotConnected):
            drv.wait_idle(timeout_s=3)
        wait_for(lambda: "disconnected" in events, what="disconnect event")
        assert not drv.is_connected
        emulator.replug()
        wait_for(lambda: "reconnected" in events, timeout_s=5, what="reconnect")
        assert drv.is_connected and not drv.status().homed
        with pytest.raises(UnsafeCommand, match="not homed"):
            drv.move_to({"X": 10.0})
        drv.home()
        drv.move_to({"X": 10.0}, feed_mm_per_min=20000)
    finally:
        drv.close()


def test_unexpected_banner_fails_in_flight_and_never_resumes(
    homed: GrblDriver, emulator: GrblEmulator
) -> None:
    homed.move_to({"X": 600.0}, feed_mm_per_min=6000, wait=False)
    wait_for(lambda: emulator.position()["X"] > 1.0, what="motion")
    emulator.power_cycle()
    with pytest.raises(ControllerReset, match="unexpected"):
        homed.wait_idle(timeout_s=2)
    # Counted once the driver has seen the reset: the streamer may have sent a segment of the
    # move before the banner reached it, never one after.
    before = len(emulator.snapshot_stats().lines)
    assert not homed.status().homed
    with pytest.raises(UnsafeCommand):
        homed.move_to({"X": 600.0})
    wait_for(lambda: homed.status().state == MachineState.ALARM, what="fresh status")
    assert len(emulator.snapshot_stats().lines) == before  # nothing was re-sent


def test_stale_status_refuses_motion(emulator: GrblEmulator) -> None:
    drv = make_driver(emulator, status_max_age_s=0.3)
    try:
        drv.home()
        emulator.mute_status()
        wait_for(lambda: drv.status().age_s > 0.3, what="stale status")
        with pytest.raises(UnsafeCommand, match="old"):
            drv.move_to({"X": 10.0})
    finally:
        drv.close()


def test_push_lines_are_never_taken_as_acks(emulator: GrblEmulator) -> None:
    drv = make_driver(emulator, command_timeout_s=0.5)
    try:
        drv.home()
        emulator.drop_next_ok()
        outcome: list[BaseException | None] = []

        def move() -> None:
            try:
                drv.move_to({"X": 5.0}, feed_mm_per_min=20000, wait=False)
                outcome.append(None)
            except BaseException as exc:  # noqa: BLE001 - handed to the test thread
                outcome.append(exc)

        mover = threading.Thread(target=move, name="mover")
        mover.start()
        wait_for(lambda: "G90 G1 X5.000 F20000.0" in emulator.snapshot_stats().lines, what="line sent")
        for line in (
            "[MSG:Pgm End]",
            "[GC:G1 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]",
            "$10=511",
            "[OPT:V,15,128]",
        ):
            emulator.push(line)
        mover.join(timeout=3.0)
        assert isinstance(outcome[0], DeviceTimeout)  # status reports arrived meanwhile too
    finally:
        drv.close()


def test_settings_are_send_response(homed: GrblDriver, emulator: GrblEmulator) -> None:
    ack = homed.write_setting(110, 25000.0)
    assert ack.line == "$110=25000.000"
    assert homed.settings[110] == "25000.000"
    with pytest.raises(BadInput):
        homed.write_setting(1, "5\n$H")


# ---- bounded queue: what a dead host leaves the controller to run ---------------------------


def queued_mm(emu: GrblEmulator) -> float:
    """Travel the emulator has accepted and not yet run (the block running and the planner)."""
    return emu._call(lambda: math.dist(emu._position(time.monotonic()), emu._planned_end()))


def test_long_move_is_streamed_with_a_bounded_queue_and_no_stutter(
    homed: GrblDriver, emulator: GrblEmulator
) -> None:
    cfg = homed.config
    before = len(emulator.snapshot_stats().lines)
    start = time.monotonic()
    homed.move_to({"X": 1500.0}, feed_mm_per_min=15000, wait=False)  # 1500 mm at 250 mm/s: 6 s
    peak, dry = 0.0, 0
    while emulator.position()["X"] < 1499.0 and time.monotonic() - start < 20:
        peak = max(peak, queued_mm(emulator))
        dry += emulator.state == MachineState.IDLE  # the queue ran out mid-move
        time.sleep(0.01)
    status = homed.wait_idle(timeout_s=20)
    elapsed = time.monotonic() - start
    lines = emulator.snapshot_stats().lines[before:]
    assert status.position["X"] == pytest.approx(1500.0)
    assert len(lines) == math.ceil(1500.0 / cfg.max_segment_mm) and lines[-1] == "G90 G1 X1500.000 F15000.0"
    assert cfg.max_queued_travel_mm - cfg.max_segment_mm - 1.0 < peak <= cfg.max_queued_travel_mm + 1e-6
    assert dry == 0, f"the machine stopped {dry} times waiting for segments"
    assert elapsed < 6.0 * 1.25, f"{elapsed:.2f} s for a 6 s move"


def test_hold_keeps_the_rest_of_a_streamed_move_for_a_resume(homed: GrblDriver, emulator: GrblEmulator) -> None:
    homed.move_to({"X": 900.0}, feed_mm_per_min=15000, wait=False)
    wait_for(lambda: emulator.position()["X"] > 100.0, what="motion")
    homed.stop()
    wait_for(lambda: homed.status().state == MachineState.HOLD, what="hold")
    sent = len(emulator.snapshot_stats().lines)
    with pytest.raises(MotionHeld):
        homed.wait_idle(timeout_s=2)
    assert len(emulator.snapshot_stats().lines) == sent  # nothing more is sent while held
    assert queued_mm(emulator) <= homed.config.max_queued_travel_mm + 1e-6
    homed.resume()
    assert homed.wait_idle(timeout_s=10).position["X"] == pytest.approx(900.0)


_DRIVER_THEN_DIE = """
import sys
from services.motion.grbl_driver import GrblConfig, GrblDriver
driver = GrblDriver(GrblConfig(port=sys.argv[1], banner_wait_s=0.05))
driver.connect()
driver.home()
driver.move_to({"X": 2900.0}, feed_mm_per_min=15000, wait=False)
print("moving", flush=True)
sys.stdin.read()  # until the test kills this process
"""


def test_a_driver_process_killed_mid_move_leaves_at_most_the_bound(emulator: GrblEmulator) -> None:
    """SIGKILL of the host process (no stop byte, no close): the controller runs what it has
    queued and stops, within `max_queued_travel_mm`, far short of the 2900 mm target."""
    bound = GrblConfig(port="unused").max_queued_travel_mm
    root = Path(__file__).resolve().parents[2]
    with subprocess.Popen(
        [sys.executable, "-c", _DRIVER_THEN_DIE, emulator.port],
        cwd=root, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(root)},
    ) as child:
        try:
            assert child.stdout is not None and child.stdout.readline().strip() == "moving"
            wait_for(lambda: emulator.position()["X"] > 600.0, timeout_s=10, what="the move under way")
            at_kill = emulator.position()["X"]
            os.kill(child.pid, signal.SIGKILL)
            child.wait(timeout=5)
        finally:
            if child.poll() is None:
                child.kill()
    wait_for(lambda: emulator.state == MachineState.IDLE, timeout_s=5, what="the controller to stop")
    travelled = emulator.position()["X"] - at_kill
    print(f"travel after the kill: {travelled:.1f} mm (bound {bound} mm)")
    assert 0.0 <= travelled <= bound + 1e-6, f"{travelled:.1f} mm after the kill (bound {bound} mm)"


def test_an_empty_path_sends_nothing(homed: GrblDriver, emulator: GrblEmulator) -> None:
    before = motion_lines(emulator)
    assert homed.move_path([], feed_mm_per_min=6000) == []
    assert motion_lines(emulator) == before
