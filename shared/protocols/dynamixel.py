"""ROBOTIS Dynamixel Protocol 2.0 codec: packet encoding, CRC-16, byte stuffing, stream parsing.

Packet: ``FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAMS… | CRC_L CRC_H``. LEN counts the
(stuffed) instruction and parameters plus the two CRC bytes; the CRC covers everything before it.
Status packets are instruction 0x55 whose first parameter is the error byte. Used by both the
gripper driver and the XM430 emulator.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from shared.errors import DeviceError

__all__ = [
    "HEADER",
    "BROADCAST_ID",
    "ALERT_BIT",
    "MAX_PACKET_LENGTH",
    "Instruction",
    "StatusError",
    "STATUS_ERROR_TEXT",
    "DynamixelDecodeError",
    "Packet",
    "crc16",
    "stuff",
    "unstuff",
    "encode_packet",
    "encode_status",
    "ping_packet",
    "read_packet",
    "write_packet",
    "reboot_packet",
    "decode_frame",
    "PacketParser",
    "int_to_le",
    "le_to_int",
]

HEADER = b"\xff\xff\xfd\x00"
_HEADER3 = HEADER[:3]
BROADCAST_ID = 0xFE
# Bit 7 of a status error byte: the device has a hardware fault (read Hardware Error Status).
ALERT_BIT = 0x80
# Longest LEN we accept; anything larger is line noise that happens to look like a header.
MAX_PACKET_LENGTH = 1024


class Instruction(enum.IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    BULK_READ = 0x92
    BULK_WRITE = 0x93


class StatusError(enum.IntEnum):
    """The error number in bits 0–6 of a status packet's error byte (ROBOTIS numbering)."""

    NONE = 0x00
    RESULT_FAIL = 0x01
    INSTRUCTION = 0x02
    CRC = 0x03
    DATA_RANGE = 0x04
    DATA_LENGTH = 0x05
    DATA_LIMIT = 0x06
    ACCESS = 0x07


STATUS_ERROR_TEXT: dict[int, str] = {
    StatusError.NONE: "no error",
    StatusError.RESULT_FAIL: "result fail: the instruction could not be processed",
    StatusError.INSTRUCTION: "instruction error: undefined instruction or ACTION without REG_WRITE",
    StatusError.CRC: "CRC error: the packet's CRC does not match",
    StatusError.DATA_RANGE: "data range error: the data is too long or outside the address range",
    StatusError.DATA_LENGTH: "data length error: the data is shorter than the field",
    StatusError.DATA_LIMIT: "data limit error: the value is outside the field's limits",
    StatusError.ACCESS: "access error: read-only field, or EEPROM write with torque on",
}


class DynamixelDecodeError(DeviceError):
    """Bytes that claim to be a Dynamixel packet but are not a valid one."""

    code = "dynamixel_decode_error"


def _make_crc_table() -> tuple[int, ...]:
    # The ROBOTIS table: CRC-16 with polynomial 0x8005, MSB first, initial value 0, no final XOR.
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _make_crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """ROBOTIS CRC-16 of `data` (table algorithm of the Protocol 2.0 manual)."""
    for byte in bytes(data):
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert an extra 0xFD after every ``FF FF FD`` in instruction+parameters.

    Without it a parameter run could look like a packet header to a receiver resynchronising.
    """
    out = bytearray()
    for i, byte in enumerate(body):
        out.append(byte)
        if byte == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Inverse of `stuff`: ``FF FF FD FD`` → ``FF FF FD``."""
    out = bytearray()
    i = 0
    n = len(body)
    while i < n:
        byte = body[i]
        out.append(byte)
        if (
            byte == 0xFD
            and len(out) >= 3
            and out[-2] == 0xFF
            and out[-3] == 0xFF
            and i + 1 < n
            and body[i + 1] == 0xFD
        ):
            i += 2
        else:
            i += 1
    return bytes(out)


def int_to_le(value: int, size: int) -> bytes:
    """`value` as `size` little-endian bytes; negative values in two's complement."""
    return (value & ((1 << (8 * size)) - 1)).to_bytes(size, "little")


def le_to_int(data: bytes, *, signed: bool = False) -> int:
    return int.from_bytes(data, "little", signed=signed)


@dataclass(frozen=True)
class Packet:
    """One decoded packet. `error` is set for status packets only (and `params` then excludes it)."""

    dxl_id: int
    instruction: int
    params: bytes = b""
    error: int | None = None

    @property
    def is_status(self) -> bool:
        return self.instruction == Instruction.STATUS

    @property
    def alert(self) -> bool:
        """The device reports a hardware fault (Hardware Error Status is nonzero)."""
        return self.error is not None and bool(self.error & ALERT_BIT)

    @property
    def error_number(self) -> int:
        return 0 if self.error is None else self.error & 0x7F


def encode_packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete, stuffed packet with its CRC."""
    if not 0 <= dxl_id <= 0xFE:
        raise ValueError(f"Dynamixel id must be 0..254, got {dxl_id}")
    body = stuff(bytes([instruction]) + bytes(params))
    length = len(body) + 2
    if length > 0xFFFF:
        raise ValueError(f"packet too long: {length} bytes")
    head = HEADER + bytes([dxl_id]) + int_to_le(length, 2) + body
    return head + int_to_le(crc16(head), 2)


def encode_status(dxl_id: int, error: int = 0, params: bytes = b"") -> bytes:
    """A status (reply) packet: instruction 0x55, the error byte, then the parameters."""
    return encode_packet(dxl_id, Instruction.STATUS, bytes([error & 0xFF]) + bytes(params))


def ping_packet(dxl_id: int) -> bytes:
    return encode_packet(dxl_id, Instruction.PING)


def read_packet(dxl_id: int, address: int, length: int) -> bytes:
    """READ `length` bytes from control-table `address`."""
    return encode_packet(dxl_id, Instruction.READ, int_to_le(address, 2) + int_to_le(length, 2))


def write_packet(dxl_id: int, address: int, data: bytes) -> bytes:
    """WRITE `data` (already little-endian) to control-table `address`."""
    return encode_packet(dxl_id, Instruction.WRITE, int_to_le(address, 2) + bytes(data))


def reboot_packet(dxl_id: int) -> bytes:
    return encode_packet(dxl_id, Instruction.REBOOT)


def _packet_from_body(dxl_id: int, body: bytes) -> Packet:
    if not body:
        raise DynamixelDecodeError("packet without an instruction byte")
    instruction = body[0]
    if instruction == Instruction.STATUS:
        if len(body) < 2:
            raise DynamixelDecodeError("status packet without an error byte")
        return Packet(dxl_id, instruction, bytes(body[2:]), body[1])
    return Packet(dxl_id, instruction, bytes(body[1:]))


def decode_frame(frame: bytes) -> Packet:
    """Decode exactly one complete packet (header through CRC)."""
    if len(frame) < 10 or frame[:4] != HEADER:
        raise DynamixelDecodeError(f"not a Dynamixel 2.0 packet: {frame[:8].hex(' ')}")
    length = le_to_int(frame[5:7])
    if len(frame) != 7 + length:
        raise DynamixelDecodeError(f"LEN {length} does not match frame size {len(frame)}")
    expected = le_to_int(frame[-2:])
    actual = crc16(frame[:-2])
    if expected != actual:
        raise DynamixelDecodeError(f"CRC mismatch: packet says {expected:04X}, computed {actual:04X}")
    return _packet_from_body(frame[4], unstuff(frame[7:-2]))


class PacketParser:
    """Finds packets in a byte stream fed in arbitrary chunks; drops noise and bad-CRC packets.

    A bad CRC is dropped silently, as a servo does (the sender then times out); the counters let a
    driver or a test see it.
    """

    def __init__(self, max_length: int = MAX_PACKET_LENGTH) -> None:
        self._buf = bytearray()
        self._max_length = max_length
        self.crc_errors = 0
        self.discarded_bytes = 0

    def reset(self) -> None:
        self._buf.clear()

    def feed(self, data: bytes) -> list[Packet]:
        self._buf += data
        packets: list[Packet] = []
        buf = self._buf
        while True:
            start = buf.find(_HEADER3)
            if start < 0:
                # Keep a possible partial header (FF or FF FF) for the next chunk.
                keep = 2 if buf.endswith(b"\xff\xff") else 1 if buf.endswith(b"\xff") else 0
                self.discarded_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if start:
                self.discarded_bytes += start
                del buf[:start]
            if len(buf) < 7:
                break
            length = buf[5] | (buf[6] << 8)
            if buf[3] != 0x00 or length < 3 or length > self._max_length:
                self._skip_one()
                continue
            total = 7 + length
            if len(buf) < total:
                break
            frame = bytes(buf[:total])
            if crc16(frame[:-2]) != le_to_int(frame[-2:]):
                self.crc_errors += 1
                self._skip_one()
                continue
            body = unstuff(frame[7:-2])
            del buf[:total]
            try:
                packets.append(_packet_from_body(frame[4], body))
            except DynamixelDecodeError:
                self.discarded_bytes += total
        return packets

    def _skip_one(self) -> None:
        # Resynchronise: the real packet, if any, starts after this false header.
        self.discarded_bytes += 1
        del self._buf[:1]
