"""A ROBOTIS XM430 servo emulator (Protocol 2.0) on a real pty, for the gripper driver and tests.

It holds the XM430 control table (EEPROM and RAM areas), answers PING / READ / WRITE / REBOOT
with real status packets, ignores packets with a bad CRC (as the servo does), refuses EEPROM
writes while torque is on (Access Error), runs the bus watchdog and the overload latch, and moves
the horn toward its goal at a finite speed. In current-based position mode an `obstacle`
callback (the simulated world: a leaf between the fingers) returns the position in ticks where
the fingers meet something, or None; pressing against it stalls the horn there with Present
Current at the Goal Current limit and Moving = 0.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from services.sim.pty_link import PtyEmulator
from shared.protocols import dynamixel as dxl

__all__ = ["XM430Emulator", "XM430Field", "XM430_FIELDS", "Obstacle"]

log = logging.getLogger(__name__)

Obstacle = Callable[[], float | None]


@dataclass(frozen=True)
class XM430Field:
    address: int
    size: int
    writable: bool
    default: int = 0
    signed: bool = False

    @property
    def eeprom(self) -> bool:
        return self.address < 64


# Addresses, sizes and defaults from the XM430 e-manual control table.
XM430_FIELDS: dict[str, XM430Field] = {
    "model_number": XM430Field(0, 2, False, 1030),
    "model_information": XM430Field(2, 4, False, 0),
    "firmware_version": XM430Field(6, 1, False, 38),
    "id": XM430Field(7, 1, True, 1),
    "baud_rate": XM430Field(8, 1, True, 1),
    "return_delay_time": XM430Field(9, 1, True, 250),
    "drive_mode": XM430Field(10, 1, True, 0),
    "operating_mode": XM430Field(11, 1, True, 3),
    "secondary_id": XM430Field(12, 1, True, 255),
    "protocol_type": XM430Field(13, 1, True, 2),
    "homing_offset": XM430Field(20, 4, True, 0, True),
    "moving_threshold": XM430Field(24, 4, True, 10),
    "temperature_limit": XM430Field(31, 1, True, 80),
    "max_voltage_limit": XM430Field(32, 2, True, 160),
    "min_voltage_limit": XM430Field(34, 2, True, 95),
    "pwm_limit": XM430Field(36, 2, True, 885),
    "current_limit": XM430Field(38, 2, True, 1193),
    "velocity_limit": XM430Field(44, 4, True, 200),
    "max_position_limit": XM430Field(48, 4, True, 4095),
    "min_position_limit": XM430Field(52, 4, True, 0),
    "shutdown": XM430Field(63, 1, True, 52),
    "torque_enable": XM430Field(64, 1, True, 0),
    "led": XM430Field(65, 1, True, 0),
    "status_return_level": XM430Field(68, 1, True, 2),
    "registered_instruction": XM430Field(69, 1, False, 0),
    "hardware_error_status": XM430Field(70, 1, False, 0),
    "velocity_i_gain": XM430Field(76, 2, True, 1920),
    "velocity_p_gain": XM430Field(78, 2, True, 100),
    "position_d_gain": XM430Field(80, 2, True, 0),
    "position_i_gain": XM430Field(82, 2, True, 0),
    "position_p_gain": XM430Field(84, 2, True, 800),
    "feedforward_2nd_gain": XM430Field(88, 2, True, 0),
    "feedforward_1st_gain": XM430Field(90, 2, True, 0),
    "bus_watchdog": XM430Field(98, 1, True, 0, True),
    "goal_pwm": XM430Field(100, 2, True, 885, True),
    "goal_current": XM430Field(102, 2, True, 1193, True),
    "goal_velocity": XM430Field(104, 4, True, 0, True),
    "profile_acceleration": XM430Field(108, 4, True, 0),
    "profile_velocity": XM430Field(112, 4, True, 0),
    "goal_position": XM430Field(116, 4, True, 0, True),
    "realtime_tick": XM430Field(120, 2, False, 0),
    "moving": XM430Field(122, 1, False, 0),
    "moving_status": XM430Field(123, 1, False, 0),
    "present_pwm": XM430Field(124, 2, False, 0, True),
    "present_current": XM430Field(126, 2, False, 0, True),
    "present_velocity": XM430Field(128, 4, False, 0, True),
    "present_position": XM430Field(132, 4, False, 0, True),
    "velocity_trajectory": XM430Field(136, 4, False, 0, True),
    "position_trajectory": XM430Field(140, 4, False, 0, True),
    "present_input_voltage": XM430Field(144, 2, False, 120),
    "present_temperature": XM430Field(146, 1, False, 30),
}
_TABLE_SIZE = 147
_BY_ADDRESS: dict[int, XM430Field] = {}
for _f in XM430_FIELDS.values():
    for _a in range(_f.address, _f.address + _f.size):
        _BY_ADDRESS[_a] = _f
_GOAL_ADDRESSES = {100, 102, 104, 116}  # read-only after a bus watchdog error
_OVERLOAD_BIT = 0x20
_VALID_MODES = {0, 1, 3, 4, 5, 16}
_RPM_PER_UNIT = 0.229
_TICKS_PER_REV = 4096


class XM430Emulator(PtyEmulator):
    """One XM430 on its own pty; `start()`, open `port` with any Protocol 2.0 client, `stop()`."""

    def __init__(
        self,
        *,
        dxl_id: int = 1,
        initial_position_ticks: float = 2048.0,
        obstacle: Obstacle | None = None,
        speed_ticks_per_s: float | None = None,
        overload_after_s: float = 1.0,
        name: str = "xm430",
    ) -> None:
        # A stall at Current Limit (plain position mode) for this long trips the overload latch.
        self._overload_after_s = overload_after_s
        super().__init__(name, calls_name="xm430")
        self._obstacle = obstacle or (lambda: None)
        self._speed_override = speed_ticks_per_s
        self._parser = dxl.PacketParser()
        self._table = bytearray(_TABLE_SIZE)
        for f in XM430_FIELDS.values():
            self._put(f, f.default)
        self._put(XM430_FIELDS["id"], dxl_id)
        self._pos = float(initial_position_ticks)
        self._put(XM430_FIELDS["goal_position"], round(self._pos))
        self._contact_side = 0.0
        self._stalled = False
        self._stall_since: float | None = None
        self._last_packet_at = time.monotonic()
        self._last_step_at = time.monotonic()
        self.crc_errors = 0
        self.packets_seen = 0
        self.torque_off_at: list[float] = []  # monotonic times of every torque-off write, for latency tests
        self._sync_present()

    # ---- test hooks ------------------------------------------------------------------------

    def set_obstacle(self, obstacle: Obstacle | None) -> None:
        def hook() -> None:
            self._obstacle = obstacle or (lambda: None)

        self._call(hook)

    def inject_overload(self) -> None:
        """Latch an overload (Hardware Error Status bit 5): torque drops until a REBOOT."""

        def hook() -> None:
            self._put_name("hardware_error_status", self._get_name("hardware_error_status") | _OVERLOAD_BIT)
            self._torque_off()

        self._call(hook)

    def unplug(self) -> None:
        """Pull the cable: the pty disappears and the client's port fails (as a USB adapter's)."""
        self._call(self._link.unplug)

    def replug(self) -> None:
        """Plug back in: a new pty behind the same `port`; the servo powers up (torque off)."""

        def hook() -> None:
            self._link.plug()
            self._reboot()

        self._call(hook)

    def read_field(self, name: str) -> int:
        return self._call(lambda: self._get_name(name))

    @property
    def position_ticks(self) -> float:
        return self._call(lambda: self._pos)

    # ---- thread ----------------------------------------------------------------------------

    def _wait_s(self, now: float) -> float:
        return 0.002 if self._get_name("moving") else 0.02

    def _turn(self) -> None:
        now = time.monotonic()
        self._step(now)
        self._check_overload(now)
        data = self._link.read()
        if data:
            crc_before = self._parser.crc_errors
            for packet in self._parser.feed(data):
                self._handle(packet, time.monotonic())
            self.crc_errors += self._parser.crc_errors - crc_before
        self._watchdog(time.monotonic())

    # ---- control table ---------------------------------------------------------------------

    def _put(self, f: XM430Field, value: int) -> None:
        self._table[f.address : f.address + f.size] = dxl.int_to_le(value, f.size)

    def _get(self, f: XM430Field) -> int:
        return dxl.le_to_int(bytes(self._table[f.address : f.address + f.size]), signed=f.signed)

    def _put_name(self, name: str, value: int) -> None:
        self._put(XM430_FIELDS[name], value)

    def _get_name(self, name: str) -> int:
        return self._get(XM430_FIELDS[name])

    def _reboot(self) -> None:
        """Power-on state: RAM back to defaults (EEPROM kept), faults cleared, torque off."""
        for f in XM430_FIELDS.values():
            if not f.eeprom:
                self._put(f, f.default)
        self._put_name("goal_position", round(self._pos))
        self._stalled = False
        self._sync_present()

    # ---- physics ---------------------------------------------------------------------------

    def _speed(self) -> float:
        if self._speed_override is not None:
            return self._speed_override
        units = self._get_name("profile_velocity") or self._get_name("velocity_limit")
        return max(1.0, units * _RPM_PER_UNIT / 60.0 * _TICKS_PER_REV)

    def _torque_off(self) -> None:
        self._put_name("torque_enable", 0)
        self._stalled = False
        self._sync_present()

    def _step(self, now: float) -> None:
        dt = now - self._last_step_at
        self._last_step_at = now
        if not self._get_name("torque_enable"):
            self._sync_present()
            return
        goal = float(self._get_name("goal_position"))
        direction = (goal > self._pos) - (goal < self._pos)
        obstacle = self._obstacle()
        if obstacle is not None and direction:
            side = (self._pos > obstacle) - (self._pos < obstacle)
            if side:
                self._contact_side = float(side)
            goal_side = (goal > obstacle) - (goal < obstacle)
            if side == 0 and goal_side == -self._contact_side:
                # Pressing into the object: the current loop saturates, the horn stays put.
                self._stalled = True
                self._sync_present(direction)
                return
            if side and goal_side != side:
                new_pos = self._pos + direction * min(abs(goal - self._pos), self._speed() * dt)
                if (new_pos > obstacle) - (new_pos < obstacle) != side:
                    self._pos = obstacle
                    self._stalled = True
                    self._sync_present(direction)
                    return
        self._stalled = False
        if direction:
            self._pos += direction * min(abs(goal - self._pos), self._speed() * dt)
        self._sync_present(direction)

    def _sync_present(self, direction: int = 0) -> None:
        torque = bool(self._get_name("torque_enable"))
        goal = float(self._get_name("goal_position"))
        goal_current = self._get_name("goal_current")
        at_goal = abs(goal - self._pos) < 0.5
        if not torque or at_goal:
            current, moving, velocity = 0, 0, 0
        elif self._stalled:
            # Current-based position mode caps the push at Goal Current; plain position mode
            # pushes up to Current Limit (and, held there, trips the overload latch in _step).
            limit = abs(goal_current) if self._mode_current_based() else self._get_name("current_limit")
            current, moving, velocity = direction * limit, 0, 0
        else:
            # Free motion draws a small share of the limit.
            units = self._speed() * 60.0 / (_TICKS_PER_REV * _RPM_PER_UNIT)
            current, moving, velocity = (
                direction * max(1, abs(goal_current) // 10),
                1,
                direction * round(units),
            )
        self._put_name("present_position", round(self._pos))
        self._put_name("present_current", current)
        self._put_name("present_velocity", velocity)
        self._put_name("moving", moving)
        self._put_name("moving_status", 0x01 if at_goal and torque else 0x00)
        self._put_name("position_trajectory", round(goal if torque else self._pos))
        self._put_name("realtime_tick", int(time.monotonic() * 1000) % 32768)

    def _mode_current_based(self) -> bool:
        return self._get_name("operating_mode") == 5

    def _check_overload(self, now: float) -> None:
        if not self._stalled or self._mode_current_based():
            self._stall_since = None
            return
        if self._stall_since is None:
            self._stall_since = now
        elif now - self._stall_since > self._overload_after_s:
            log.info(
                "xm430 %s: stalled at the current limit for %.1f s; overload", self._name, self._overload_after_s
            )
            self._put_name("hardware_error_status", self._get_name("hardware_error_status") | _OVERLOAD_BIT)
            self._torque_off()
            self._stall_since = None

    def _watchdog(self, now: float) -> None:
        value = self._get_name("bus_watchdog")
        if value > 0 and self._get_name("torque_enable") and now - self._last_packet_at > value * 0.020:
            log.info("xm430 %s: bus watchdog expired after %d ms; torque off", self._name, value * 20)
            self._torque_off()
            self._put_name("bus_watchdog", -1)

    # ---- packets ---------------------------------------------------------------------------

    def _reply(self, packet: dxl.Packet, error: int, params: bytes = b"") -> None:
        level = self._get_name("status_return_level")
        if packet.dxl_id == dxl.BROADCAST_ID and packet.instruction != dxl.Instruction.PING:
            return
        if packet.instruction != dxl.Instruction.PING and (
            level == 0 or (level == 1 and packet.instruction != dxl.Instruction.READ)
        ):
            return
        if self._get_name("hardware_error_status"):
            error |= dxl.ALERT_BIT
        self._link.write(dxl.encode_status(self._get_name("id"), error, params))

    def _handle(self, packet: dxl.Packet, now: float) -> None:
        if packet.is_status:
            return
        my_id = self._get_name("id")
        if packet.dxl_id not in (my_id, dxl.BROADCAST_ID):
            return
        self.packets_seen += 1
        self._last_packet_at = now
        self._step(now)
        inst = packet.instruction
        if inst == dxl.Instruction.PING:
            params = dxl.int_to_le(self._get_name("model_number"), 2) + bytes(
                [self._get_name("firmware_version")]
            )
            self._reply(packet, 0, params)
        elif inst == dxl.Instruction.READ:
            self._read(packet)
        elif inst == dxl.Instruction.WRITE:
            self._write(packet, now)
        elif inst == dxl.Instruction.REBOOT:
            self._reply(packet, 0)
            self._reboot()
        else:
            self._reply(packet, dxl.StatusError.INSTRUCTION)

    def _read(self, packet: dxl.Packet) -> None:
        if len(packet.params) != 4:
            self._reply(packet, dxl.StatusError.DATA_LENGTH)
            return
        address = dxl.le_to_int(packet.params[:2])
        length = dxl.le_to_int(packet.params[2:])
        if length == 0 or address + length > _TABLE_SIZE:
            self._reply(packet, dxl.StatusError.DATA_RANGE)
            return
        self._reply(packet, 0, bytes(self._table[address : address + length]))

    def _write(self, packet: dxl.Packet, now: float) -> None:
        if len(packet.params) < 3:
            self._reply(packet, dxl.StatusError.DATA_LENGTH)
            return
        address = dxl.le_to_int(packet.params[:2])
        data = packet.params[2:]
        error = self._check_write(address, data)
        if error:
            self._reply(packet, error)
            return
        torque_was_on = bool(self._get_name("torque_enable"))
        self._table[address : address + len(data)] = data
        if address <= 64 < address + len(data):
            goal_in_packet = address <= 116 < address + len(data)
            if self._get_name("torque_enable") and not torque_was_on and not goal_in_packet:
                # Torque on holds the horn where it is rather than jumping to a stale goal.
                self._put_name("goal_position", round(self._pos))
            elif not self._get_name("torque_enable"):
                self.torque_off_at.append(now)
                self._stalled = False
        self._step(now)
        self._reply(packet, 0)

    def _check_write(self, address: int, data: bytes) -> int:
        if address + len(data) > _TABLE_SIZE:
            return dxl.StatusError.DATA_RANGE
        fields = []
        for a in range(address, address + len(data)):
            f = _BY_ADDRESS.get(a)
            if f is None:
                continue
            if f not in fields:
                fields.append(f)
        torque_on = bool(self._get_name("torque_enable"))
        watchdog_error = self._get_name("bus_watchdog") == -1
        for f in fields:
            if not f.writable:
                return dxl.StatusError.ACCESS
            if f.eeprom and torque_on:
                return dxl.StatusError.ACCESS
            if watchdog_error and f.address in _GOAL_ADDRESSES:
                return dxl.StatusError.ACCESS
            if f.address < address or f.address + f.size > address + len(data):
                continue  # partial write of a field: accepted, no value check
            offset = f.address - address
            value = dxl.le_to_int(data[offset : offset + f.size], signed=f.signed)
            if f.address == 64:
                if value not in (0, 1):
                    return dxl.StatusError.DATA_RANGE
                if value == 1 and self._get_name("hardware_error_status"):
                    return dxl.StatusError.RESULT_FAIL  # a latched fault keeps torque off until REBOOT
            elif self._out_of_limits(f.address, value):
                return dxl.StatusError.DATA_LIMIT
        return 0

    def _out_of_limits(self, address: int, value: int) -> bool:
        if address == 11:
            return value not in _VALID_MODES
        if address == 102:
            return abs(value) > self._get_name("current_limit")
        if address == 98:
            return not -1 <= value <= 127
        return False
