"""The XM430 emulator checked by an independent client (ROBOTIS `dynamixel_sdk`) and raw packets."""

from __future__ import annotations

from collections.abc import Iterator

import dynamixel_sdk as sdk
import pytest
import serial
from dynamixel_sdk import port_handler

from services.sim.xm430_emulator import XM430Emulator
from shared.protocols import dynamixel as dxl
from tests.support.wait import wait_for


@pytest.fixture
def servo() -> Iterator[XM430Emulator]:
    emu = XM430Emulator(initial_position_ticks=2048, speed_ticks_per_s=20000).start()
    yield emu
    emu.stop()


@pytest.fixture
def sdk_port(
    servo: XM430Emulator, monkeypatch: pytest.MonkeyPatch
) -> Iterator[tuple[sdk.PortHandler, sdk.PacketHandler]]:
    # The SDK's reply window is 2 x LATENCY_TIMER + 2 ms (34 ms): tight for an emulator thread on
    # a loaded two-core CI machine. Widen it as one would for a slow USB adapter.
    monkeypatch.setattr(port_handler, "LATENCY_TIMER", 100)
    port = sdk.PortHandler(servo.port)
    assert port.openPort()
    assert port.setBaudRate(57600)
    yield port, sdk.PacketHandler(2.0)
    port.closePort()


def test_sdk_pings_and_reads(sdk_port: tuple[sdk.PortHandler, sdk.PacketHandler]) -> None:
    port, packets = sdk_port
    model, result, error = packets.ping(port, 1)
    assert (model, result, error) == (1030, sdk.COMM_SUCCESS, 0)
    position, result, error = packets.read4ByteTxRx(port, 1, 132)
    assert (position, result, error) == (2048, sdk.COMM_SUCCESS, 0)
    mode, result, _ = packets.read1ByteTxRx(port, 1, 11)
    assert (mode, result) == (3, sdk.COMM_SUCCESS)


def test_sdk_writes_and_the_servo_moves(sdk_port: tuple[sdk.PortHandler, sdk.PacketHandler]) -> None:
    port, packets = sdk_port
    assert packets.write1ByteTxRx(port, 1, 11, 5) == (sdk.COMM_SUCCESS, 0)
    assert packets.write1ByteTxRx(port, 1, 64, 1) == (sdk.COMM_SUCCESS, 0)
    assert packets.write4ByteTxRx(port, 1, 116, 1000) == (sdk.COMM_SUCCESS, 0)
    wait_for(lambda: packets.read4ByteTxRx(port, 1, 132)[0] == 1000, what="goal reached")
    assert packets.read1ByteTxRx(port, 1, 122)[0] == 0


def test_eeprom_write_with_torque_on_is_access_error(
    sdk_port: tuple[sdk.PortHandler, sdk.PacketHandler],
) -> None:
    port, packets = sdk_port
    assert packets.write1ByteTxRx(port, 1, 64, 1) == (sdk.COMM_SUCCESS, 0)
    assert packets.write1ByteTxRx(port, 1, 11, 5) == (sdk.COMM_SUCCESS, dxl.StatusError.ACCESS)
    assert packets.read1ByteTxRx(port, 1, 11)[0] == 3
    assert packets.write1ByteTxRx(port, 1, 132, 0)[1] == dxl.StatusError.ACCESS  # read-only field


def test_goal_current_above_current_limit_is_refused(
    sdk_port: tuple[sdk.PortHandler, sdk.PacketHandler],
) -> None:
    port, packets = sdk_port
    assert packets.write2ByteTxRx(port, 1, 102, 2000)[1] == dxl.StatusError.DATA_LIMIT


def test_bad_crc_gets_no_reply(servo: XM430Emulator) -> None:
    with serial.Serial(servo.port, timeout=0.05) as ser:
        bad = bytearray(dxl.ping_packet(1))
        bad[-1] ^= 0x55
        ser.write(bytes(bad))
        assert ser.read(32) == b""
        ser.write(dxl.ping_packet(1))  # and the servo still answers a good packet afterwards
        parser = dxl.PacketParser()
        replies: list[dxl.Packet] = []

        def got_reply() -> bool:
            replies.extend(parser.feed(ser.read(ser.in_waiting or 1)))
            return bool(replies)

        wait_for(got_reply, what="ping reply")
        assert replies[0].is_status and replies[0].error == 0
    assert servo.crc_errors == 1


def test_bus_watchdog_drops_torque_and_locks_goals(
    sdk_port: tuple[sdk.PortHandler, sdk.PacketHandler], servo: XM430Emulator
) -> None:
    port, packets = sdk_port
    assert packets.write1ByteTxRx(port, 1, 64, 1) == (sdk.COMM_SUCCESS, 0)
    assert packets.write1ByteTxRx(port, 1, 98, 5) == (sdk.COMM_SUCCESS, 0)  # 100 ms
    wait_for(lambda: servo.read_field("torque_enable") == 0, what="watchdog trip")  # no packets meanwhile
    watchdog, _, _ = packets.read1ByteTxRx(port, 1, 98)
    assert watchdog == 0xFF  # -1: watchdog error
    assert packets.write4ByteTxRx(port, 1, 116, 100)[1] == dxl.StatusError.ACCESS
    assert packets.write1ByteTxRx(port, 1, 98, 0) == (sdk.COMM_SUCCESS, 0)  # clears it
    assert packets.write4ByteTxRx(port, 1, 116, 100) == (sdk.COMM_SUCCESS, 0)


def test_overload_latches_until_reboot(
    sdk_port: tuple[sdk.PortHandler, sdk.PacketHandler], servo: XM430Emulator
) -> None:
    port, packets = sdk_port
    assert packets.write1ByteTxRx(port, 1, 64, 1) == (sdk.COMM_SUCCESS, 0)
    servo.inject_overload()
    value, result, error = packets.read1ByteTxRx(port, 1, 70)
    assert result == sdk.COMM_SUCCESS and value & 0x20 and error & dxl.ALERT_BIT
    assert packets.read1ByteTxRx(port, 1, 64)[0] == 0
    assert packets.write1ByteTxRx(port, 1, 64, 1)[1] & 0x7F == dxl.StatusError.RESULT_FAIL
    assert packets.reboot(port, 1)[0] == sdk.COMM_SUCCESS  # answered (still alerting), then restarts
    assert packets.read1ByteTxRx(port, 1, 70) == (0, sdk.COMM_SUCCESS, 0)
    assert packets.write1ByteTxRx(port, 1, 64, 1) == (sdk.COMM_SUCCESS, 0)


def test_stall_against_obstacle_reports_current_limit(
    sdk_port: tuple[sdk.PortHandler, sdk.PacketHandler], servo: XM430Emulator
) -> None:
    port, packets = sdk_port
    servo.set_obstacle(lambda: 1500.0)
    assert packets.write1ByteTxRx(port, 1, 11, 5) == (sdk.COMM_SUCCESS, 0)
    assert packets.write2ByteTxRx(port, 1, 102, 100) == (sdk.COMM_SUCCESS, 0)
    assert packets.write1ByteTxRx(port, 1, 64, 1) == (sdk.COMM_SUCCESS, 0)
    assert packets.write4ByteTxRx(port, 1, 116, 1000) == (sdk.COMM_SUCCESS, 0)
    wait_for(lambda: packets.read4ByteTxRx(port, 1, 132)[0] == 1500, what="stall at the obstacle")
    current_raw, _, _ = packets.read2ByteTxRx(port, 1, 126)
    current = current_raw - 65536 if current_raw > 32767 else current_raw
    assert current == -100  # at the Goal Current limit, pushing toward lower ticks
    assert packets.read1ByteTxRx(port, 1, 122)[0] == 0
    assert packets.write4ByteTxRx(port, 1, 116, 2500) == (sdk.COMM_SUCCESS, 0)  # opening is free
    wait_for(lambda: packets.read4ByteTxRx(port, 1, 132)[0] == 2500, what="open past the obstacle side")


def test_stall_in_plain_position_mode_overloads() -> None:
    emu = XM430Emulator(obstacle=lambda: 1800.0, speed_ticks_per_s=20000, overload_after_s=0.1).start()
    try:
        with serial.Serial(emu.port, timeout=0.05) as ser:
            for packet in (
                dxl.write_packet(1, 64, b"\x01"),
                dxl.write_packet(1, 116, dxl.int_to_le(1000, 4)),
            ):
                ser.write(packet)  # position mode (3): nothing caps the push
                assert ser.read(11)
        wait_for(lambda: emu.read_field("hardware_error_status") & 0x20, what="overload latch")
        assert emu.read_field("torque_enable") == 0
        assert emu.position_ticks == 1800.0
    finally:
        emu.stop()
