"""Dynamixel Protocol 2.0 codec: the ROBOTIS manual's vectors, stuffing, CRC, stream parsing."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared.protocols import dynamixel as dxl

PING = bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E")
PING_STATUS = bytes.fromhex("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D")
READ_132_4 = bytes.fromhex("FF FF FD 00 01 07 00 02 84 00 04 00 1D 15")
WRITE_512_TO_116 = bytes.fromhex("FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89")


def test_manual_vectors_encode() -> None:
    assert dxl.ping_packet(1) == PING
    assert dxl.encode_status(1, 0, bytes([0x06, 0x04, 0x26])) == PING_STATUS
    assert dxl.read_packet(1, 132, 4) == READ_132_4
    assert dxl.write_packet(1, 116, dxl.int_to_le(512, 4)) == WRITE_512_TO_116


def test_manual_vectors_decode() -> None:
    status = dxl.decode_frame(PING_STATUS)
    assert status.is_status and status.error == 0 and not status.alert
    assert dxl.le_to_int(status.params[:2]) == 1030 and status.params[2] == 0x26
    write = dxl.decode_frame(WRITE_512_TO_116)
    assert write.instruction == dxl.Instruction.WRITE
    assert dxl.le_to_int(write.params[:2]) == 116 and dxl.le_to_int(write.params[2:]) == 512


def test_crc_matches_vector() -> None:
    assert dxl.crc16(PING[:-2]) == 0x4E19


def test_stuffing_inserts_and_counts_in_length() -> None:
    params = bytes([0xFF, 0xFF, 0xFD, 0x01])
    packet = dxl.encode_packet(1, dxl.Instruction.WRITE, params)
    body = packet[7:-2]
    assert body == bytes([0x03, 0xFF, 0xFF, 0xFD, 0xFD, 0x01])
    assert dxl.le_to_int(packet[5:7]) == len(body) + 2
    assert dxl.decode_frame(packet).params == params


@given(st.binary(max_size=64))
def test_stuff_round_trip(body: bytes) -> None:
    stuffed = dxl.stuff(body)
    assert dxl.unstuff(stuffed) == body
    # No header can appear inside a stuffed body: every FF FF FD is followed by FD.
    for i in range(len(stuffed) - 3):
        if stuffed[i : i + 3] == b"\xff\xff\xfd":
            assert stuffed[i + 3] == 0xFD


@given(st.integers(0, 252), st.sampled_from(list(dxl.Instruction)), st.binary(min_size=1, max_size=40), st.integers(1, 7))
def test_parser_finds_packets_in_any_chunking(
    dxl_id: int, instruction: int, params: bytes, chunk: int
) -> None:
    packet = dxl.encode_packet(dxl_id, instruction, params)
    stream = b"\x00\xff\x13" + packet + b"\xff\xff" + packet
    parser = dxl.PacketParser()
    found = []
    for i in range(0, len(stream), chunk):
        found += parser.feed(stream[i : i + chunk])
    assert len(found) == 2
    for p in found:
        assert p.dxl_id == dxl_id and p.instruction == instruction
        expected = params[1:] if instruction == dxl.Instruction.STATUS else params
        assert p.params == expected


def test_parser_drops_bad_crc_and_resynchronises() -> None:
    bad = bytearray(READ_132_4)
    bad[-1] ^= 0xFF
    parser = dxl.PacketParser()
    found = parser.feed(bytes(bad) + PING)
    assert [p.instruction for p in found] == [dxl.Instruction.PING]
    assert parser.crc_errors == 1


def test_decode_rejects_bad_crc() -> None:
    bad = bytearray(PING)
    bad[-2] ^= 1
    with pytest.raises(dxl.DynamixelDecodeError):
        dxl.decode_frame(bytes(bad))


def test_alert_bit_and_error_number() -> None:
    status = dxl.decode_frame(dxl.encode_status(1, dxl.ALERT_BIT | dxl.StatusError.ACCESS))
    assert status.alert and status.error_number == dxl.StatusError.ACCESS


def test_negative_values_round_trip() -> None:
    assert dxl.le_to_int(dxl.int_to_le(-5, 4), signed=True) == -5
