"""A half-duplex Dynamixel Protocol 2.0 bus on a serial port: one transaction at a time.

Each transaction writes one instruction packet and waits for the matching status packet (or
none, for broadcasts). Idempotent instructions are retried a bounded number of times after a
missing reply; a nonzero status error raises `DynamixelStatusError`. The alert bit (hardware
fault) is returned for the caller to act on. A port that fails (a pulled cable: pyserial raises
`termios.error`, which is not an OSError, as well as SerialException / OSError) closes the bus, so
`is_open` turns false and the owner's reconnect loop takes over.
"""

from __future__ import annotations

import logging
import termios
import threading
import time
from collections.abc import Callable

import serial

from services.motion.errors import DynamixelStatusError
from shared.errors import DeviceNotConnected, DeviceTimeout
from shared.protocols import dynamixel as dxl

__all__ = ["DynamixelBus", "PORT_ERRORS"]

log = logging.getLogger(__name__)

# What a serial port that has gone away raises through pyserial. TypeError / AttributeError: its
# fd vanished under a concurrent close().
PORT_ERRORS: tuple[type[Exception], ...] = (
    serial.SerialException, OSError, termios.error, TypeError, AttributeError,
)
_OPEN_ERRORS: tuple[type[Exception], ...] = (*PORT_ERRORS, ValueError)


class DynamixelBus:
    def __init__(
        self,
        port: str,
        baudrate: int = 57600,
        *,
        reply_timeout_s: float = 0.05,
        retries: int = 1,
        serial_factory: Callable[[str, int], serial.Serial] | None = None,
    ) -> None:
        self.port = port
        self.baudrate = baudrate
        self.reply_timeout_s = reply_timeout_s
        self.retries = retries
        self._factory = serial_factory or _open_serial
        self._serial: serial.Serial | None = None
        self._lock = threading.Lock()
        self._parser = dxl.PacketParser()
        self.last_activity_s = 0.0  # monotonic time of the last transaction (bus watchdog keep-alive)

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    def open(self) -> None:
        if self._serial is not None:
            return
        try:
            self._serial = self._factory(self.port, self.baudrate)
        except _OPEN_ERRORS as exc:
            raise DeviceNotConnected(f"cannot open Dynamixel port {self.port}: {exc}") from exc

    def close(self) -> None:
        with self._lock:
            ser, self._serial = self._serial, None
        if ser is not None:
            try:
                ser.close()
            except PORT_ERRORS as exc:
                log.debug("closing %s: %s", self.port, exc)

    def _lost(self, ser: serial.Serial, exc: BaseException) -> DeviceNotConnected:
        """The port failed under a transaction (caller holds the lock): drop it, say why."""
        if self._serial is ser:
            self._serial = None
        try:
            ser.close()
        except PORT_ERRORS as close_exc:
            log.debug("closing lost port %s: %s", self.port, close_exc)
        log.error("Dynamixel bus %s lost: %s", self.port, exc)
        return DeviceNotConnected(f"Dynamixel bus {self.port} failed: {type(exc).__name__}: {exc}")

    def transact(
        self,
        dxl_id: int,
        packet: bytes,
        *,
        retry: bool = True,
        timeout_s: float | None = None,
    ) -> dxl.Packet | None:
        """Send `packet`; return the status from `dxl_id` (None for a broadcast)."""
        timeout = self.reply_timeout_s if timeout_s is None else timeout_s
        attempts = 1 + (self.retries if retry else 0)
        with self._lock:
            ser = self._serial
            if ser is None:
                raise DeviceNotConnected(f"Dynamixel bus {self.port} is not open")
            for attempt in range(1, attempts + 1):
                try:
                    status = self._once(ser, dxl_id, packet, timeout)
                except PORT_ERRORS as exc:
                    raise self._lost(ser, exc) from exc
                if status is not None or dxl_id == dxl.BROADCAST_ID:
                    break
                log.info("Dynamixel id %d: no reply (attempt %d/%d)", dxl_id, attempt, attempts)
            else:
                raise DeviceTimeout(f"Dynamixel id {dxl_id} did not answer on {self.port} ({attempts} tries)")
        if status is not None and status.error_number:
            number = status.error_number
            raise DynamixelStatusError(dxl_id, number, dxl.STATUS_ERROR_TEXT.get(number, f"error {number}"))
        return status

    def _once(self, ser: serial.Serial, dxl_id: int, packet: bytes, timeout_s: float) -> dxl.Packet | None:
        """One write and its reply; port failures propagate (PORT_ERRORS) for `transact`."""
        # Stale bytes (a late reply to an earlier, timed-out request) would be mistaken for ours.
        ser.reset_input_buffer()
        self._parser.reset()
        ser.write(packet)
        self.last_activity_s = time.monotonic()
        if dxl_id == dxl.BROADCAST_ID:
            return None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            data = ser.read(ser.in_waiting or 1)
            for reply in self._parser.feed(data):
                if reply.is_status and reply.dxl_id == dxl_id:
                    return reply
        return None

    # convenience ---------------------------------------------------------------------------

    def ping(self, dxl_id: int) -> tuple[int, int]:
        """(model number, firmware version)."""
        status = self.transact(dxl_id, dxl.ping_packet(dxl_id))
        assert status is not None
        if len(status.params) < 3:
            raise DeviceTimeout(f"Dynamixel id {dxl_id}: short PING reply")
        return dxl.le_to_int(status.params[:2]), status.params[2]

    def read(self, dxl_id: int, address: int, length: int) -> dxl.Packet:
        status = self.transact(dxl_id, dxl.read_packet(dxl_id, address, length))
        assert status is not None
        if len(status.params) != length:
            raise DeviceTimeout(
                f"Dynamixel id {dxl_id}: READ {address} returned {len(status.params)} of {length} bytes"
            )
        return status

    def write(
        self, dxl_id: int, address: int, data: bytes, *, timeout_s: float | None = None
    ) -> dxl.Packet | None:
        return self.transact(dxl_id, dxl.write_packet(dxl_id, address, data), timeout_s=timeout_s)

    def write_int(self, dxl_id: int, address: int, value: int, size: int) -> dxl.Packet | None:
        return self.write(dxl_id, address, dxl.int_to_le(value, size))

    def reboot(self, dxl_id: int) -> None:
        # Not retried: a second REBOOT could land while the servo is starting up.
        self.transact(dxl_id, dxl.reboot_packet(dxl_id), retry=False)


def _open_serial(port: str, baudrate: int) -> serial.Serial:
    # exclusive: a second process (a second motion service before its duplicate-gantry check
    # has run) cannot open the same servo bus and interleave packets with ours.
    return serial.Serial(port, baudrate, timeout=0.01, write_timeout=0.5, exclusive=True)
