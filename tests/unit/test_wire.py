"""The wire codec: round trips, refusals (only ever BadInput), zero copy, speed (printed)."""

from __future__ import annotations

import json
import math
import struct
import time
from typing import Any, ClassVar

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from shared.errors import BadInput
from shared.wire import MAGIC, EncodedImage, decode, encode, read_schema, schema_of


class Frame(BaseModel):
    SCHEMA: ClassVar[str] = "leafgrasp.test_frame/1"

    frame_id: str
    exposure_s: float = 0.01
    tags: list[str] = []


class FrameV2(BaseModel):
    SCHEMA: ClassVar[str] = "leafgrasp.test_frame/2"

    frame_id: str


class Other(BaseModel):
    SCHEMA: ClassVar[str] = "leafgrasp.other/1"

    frame_id: str


class NoSchema(BaseModel):
    frame_id: str


class SchemaAsField(BaseModel):
    SCHEMA: str = "leafgrasp.oops/1"


FUZZ = settings(max_examples=300, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])

RNG = np.random.default_rng(7)


def _message_bytes(message: BaseModel, entries: list[dict[str, Any]], body: bytes) -> bytes:
    """A hand-built wire message, to feed decode headers that encode would never write."""
    header = json.dumps(
        {"schema": schema_of(type(message)), "model": message.model_dump(), "arrays": entries}
    )
    raw = header.encode()
    return struct.pack("<4sI", MAGIC, len(raw)) + raw + body


# ------------------------------------------------------------------------------------------
# Round trips


@pytest.mark.parametrize(
    "arr",
    [
        np.array(3.5),  # 0-d
        np.array(7, dtype=np.int64),
        np.zeros((0,), np.float32),
        np.zeros((0, 3), np.float64),
        np.zeros((2, 0, 5), np.uint16),
        np.arange(10, dtype=np.int8),
        RNG.random((4, 5, 6)).astype(np.float32),
        RNG.random((2, 3, 4, 5)),
        RNG.integers(0, 2, (7, 9)).astype(bool),
        RNG.integers(-(2**62), 2**62, (3, 3)),
        RNG.integers(0, 2**32, (5,), dtype=np.uint32),
        RNG.random((6,)).astype(np.float16),
        (RNG.random((3,)) + 1j * RNG.random((3,))).astype(np.complex64),
    ],
    ids=lambda a: f"{a.dtype}{list(a.shape)}",
)
def test_raw_arrays_round_trip_dtype_and_shape(arr: np.ndarray) -> None:
    msg, arrays = decode(encode(Frame(frame_id="f1"), {"a": arr}), Frame)
    assert msg == Frame(frame_id="f1")
    out = arrays["a"]
    assert out.dtype == arr.dtype
    assert out.shape == arr.shape
    np.testing.assert_array_equal(out, arr)


def test_several_arrays_keep_names_and_alignment() -> None:
    arrays = {f"a{i}": RNG.random((i + 1, 3)).astype(np.float32) for i in range(5)}
    data = encode(Frame(frame_id="x", tags=["a", "ü"]), arrays)
    msg, out = decode(data, Frame)
    assert msg.tags == ["a", "ü"]
    assert out.keys() == arrays.keys()
    for name, arr in arrays.items():
        np.testing.assert_array_equal(out[name], arr)
        # The body and each array start on 64-byte boundaries of the message.
        base = np.frombuffer(data, np.uint8).ctypes.data
        assert (out[name].ctypes.data - base) % 64 == 0
        assert out[name].flags.aligned


@pytest.mark.parametrize(
    "view",
    [
        lambda a: a[:, ::2],
        lambda a: a.T,
        lambda a: np.asfortranarray(a),
        lambda a: a[::-1],
        lambda a: a.astype(a.dtype.newbyteorder(">")),
    ],
    ids=["strided", "transposed", "fortran", "reversed", "big-endian"],
)
def test_non_contiguous_and_big_endian_input(view: Any) -> None:
    src = view(RNG.random((6, 8)).astype(np.float32))
    _, out = decode(encode(Frame(frame_id="f"), {"a": src}), Frame)
    assert out["a"].dtype == np.dtype("<f4")
    assert out["a"].flags.c_contiguous
    np.testing.assert_array_equal(out["a"], src)


def test_decoded_arrays_are_zero_copy_views() -> None:
    arr = RNG.random((100, 100)).astype(np.float32)
    data = encode(Frame(frame_id="f"), {"a": arr})
    _, out = decode(data, Frame)
    start = np.frombuffer(data, np.uint8).ctypes.data
    assert start <= out["a"].ctypes.data < start + len(data)
    assert not out["a"].flags.writeable  # bytes are immutable: a view cannot be written
    _, writable = decode(bytearray(data), Frame)
    assert writable["a"].flags.writeable
    _, from_view = decode(memoryview(data), Frame)
    np.testing.assert_array_equal(from_view["a"], arr)


def test_nan_in_model_round_trips() -> None:
    msg, _ = decode(encode(Frame(frame_id="f", exposure_s=math.nan)), Frame)
    assert math.isnan(msg.exposure_s)


def test_png_images_are_lossless() -> None:
    bgr = RNG.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    labels = RNG.integers(0, 60000, (48, 64), dtype=np.uint16)
    gray = RNG.integers(0, 256, (48, 64, 1), dtype=np.uint8)
    rgba = RNG.integers(0, 256, (48, 64, 4), dtype=np.uint8)
    images = {
        "bgr": EncodedImage(bgr),
        "labels": EncodedImage(labels, "png"),
        "gray": EncodedImage(gray),
        "rgba": EncodedImage(rgba),
    }
    data = encode(Frame(frame_id="f"), {"depth": np.ones((2, 2), np.float32)}, images)
    header = json.loads(data[8 : 8 + struct.unpack_from("<I", data, 4)[0]])
    assert {e["name"]: e["encoding"] for e in header["arrays"]} == {
        "depth": "raw",
        "bgr": "png",
        "labels": "png",
        "gray": "png",
        "rgba": "png",
    }
    _, out = decode(data, Frame)
    sources: dict[str, np.ndarray] = {"bgr": bgr, "labels": labels, "gray": gray, "rgba": rgba}
    for name, src in sources.items():
        assert out[name].dtype == src.dtype and out[name].shape == src.shape
        np.testing.assert_array_equal(out[name], src)


def test_jpeg_images_are_close_and_smaller() -> None:
    yy, xx = np.mgrid[0:120, 0:160]
    smooth = np.stack([xx, yy, (xx + yy) // 2], axis=-1).astype(np.uint8)
    data = encode(Frame(frame_id="f"), images={"left": EncodedImage(smooth, "jpeg", quality=95)})
    assert len(data) < smooth.nbytes
    _, out = decode(data, Frame)
    assert out["left"].shape == smooth.shape and out["left"].dtype == np.uint8
    assert np.abs(out["left"].astype(int) - smooth).mean() < 3


@pytest.mark.parametrize(
    "image",
    [
        EncodedImage(np.zeros((4, 4), np.uint16), "jpeg"),
        EncodedImage(np.zeros((4, 4), np.float32), "png"),
        EncodedImage(np.zeros((4, 4, 2), np.uint8), "png"),
        EncodedImage(np.zeros((0, 4), np.uint8), "png"),
        EncodedImage(np.zeros((4, 4), np.uint8), "jpeg", quality=101),
        EncodedImage(np.zeros((4, 4), np.uint8), "gif"),  # type: ignore[arg-type]
    ],
    ids=["jpeg16", "png-float", "png-2ch", "empty", "quality", "gif"],
)
def test_unencodable_images_are_bad_input(image: EncodedImage) -> None:
    with pytest.raises(BadInput):
        encode(Frame(frame_id="f"), images={"img": image})


def test_encode_refusals() -> None:
    with pytest.raises(BadInput, match="ClassVar"):
        encode(SchemaAsField())
    with pytest.raises(BadInput, match="SCHEMA"):
        encode(NoSchema(frame_id="f"))
    with pytest.raises(BadInput, match="twice"):
        encode(Frame(frame_id="f"), {"a": np.zeros(2)}, {"a": EncodedImage(np.zeros((2, 2), np.uint8))})
    with pytest.raises(BadInput, match="dtype"):
        encode(Frame(frame_id="f"), {"a": np.array(["x"], dtype=object)})
    with pytest.raises(BadInput, match="dtype"):
        encode(Frame(frame_id="f"), {"a": np.array(["abc"])})
    with pytest.raises(BadInput, match="numpy"):
        encode(Frame(frame_id="f"), {"a": [1, 2, 3]})  # type: ignore[dict-item]


def test_schema_names() -> None:
    assert schema_of(Frame) == "leafgrasp.test_frame/1"
    assert read_schema(encode(Other(frame_id="o"))) == "leafgrasp.other/1"


# ------------------------------------------------------------------------------------------
# Refusals on decode


def test_schema_mismatch_is_bad_input() -> None:
    data = encode(Frame(frame_id="f"))
    with pytest.raises(BadInput, match="does not match"):
        decode(data, Other)
    with pytest.raises(BadInput, match="does not match"):
        decode(data, FrameV2)  # same name, another version
    with pytest.raises(BadInput):
        decode(data, NoSchema)


def test_model_that_does_not_validate_is_bad_input() -> None:
    data = _message_bytes(Other(frame_id="x"), [], b"")
    with pytest.raises(BadInput):
        decode(data.replace(b'"frame_id"', b'"frameid_"'), Other)


def test_every_truncation_is_bad_input() -> None:
    data = encode(Frame(frame_id="f"), {"a": np.arange(5, dtype=np.int16), "b": np.ones(3)})
    for cut in range(len(data)):
        with pytest.raises(BadInput):
            decode(data[:cut], Frame)
    decode(data, Frame)  # the whole message is fine


@pytest.mark.parametrize(
    "entry",
    [
        {"dtype": "|O"},
        {"dtype": ">f4"},
        {"dtype": "<U4", "nbytes": 16},
        {"dtype": "not-a-dtype"},
        {"dtype": "float32"},  # not a dtype.str
        {"shape": [4]},  # 24 bytes are not 4 float64
        {"shape": [-1, 2]},
        {"shape": [2**40, 2**40]},
        {"shape": [1] * 70, "nbytes": 4},
        {"offset": -8},
        {"offset": 10**6},
        {"nbytes": 10**9},
        {"encoding": "zstd"},
        {"encoding": "png"},  # the bytes are no PNG
        {"extra": 1},
        {"name": 5},
    ],
)
def test_malformed_array_entries_are_bad_input(entry: dict[str, Any]) -> None:
    good = {"name": "a", "dtype": "<f8", "shape": [3], "offset": 0, "nbytes": 24, "encoding": "raw"}
    decode(_message_bytes(Frame(frame_id="f"), [good], bytes(24)), Frame)
    bad = {**good, **entry}
    with pytest.raises(BadInput):
        decode(_message_bytes(Frame(frame_id="f"), [bad], bytes(24)), Frame)


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"LGW",
        b"XXXX\x00\x00\x00\x00",
        MAGIC + struct.pack("<I", 0),
        MAGIC + struct.pack("<I", 2**32 - 1) + b"{}",
        MAGIC + struct.pack("<I", 2) + b"{}",
        MAGIC + struct.pack("<I", 2) + b"[]",
        MAGIC + struct.pack("<I", 4) + b"\xff\xfe{}",
        MAGIC + struct.pack("<I", 2000) + b"[" * 1000 + b"]" * 1000,
        MAGIC + struct.pack("<I", 5) + b"NaN  ",
    ],
)
def test_garbage_is_bad_input(data: bytes) -> None:
    with pytest.raises(BadInput):
        decode(data, Frame)


def test_non_bytes_input_is_bad_input() -> None:
    with pytest.raises(BadInput):
        decode("LGW1....", Frame)  # type: ignore[arg-type]
    with pytest.raises(BadInput):
        decode(np.zeros((4, 4), np.uint8)[:, ::2].data, Frame)


@FUZZ
@given(st.binary(max_size=512))
def test_fuzz_random_bytes_only_bad_input(data: bytes) -> None:
    with pytest.raises(BadInput):
        decode(data, Frame)


@FUZZ
@given(st.binary(max_size=256), st.integers(0, 300))
def test_fuzz_random_header_after_magic_only_bad_input(tail: bytes, length: int) -> None:
    with pytest.raises(BadInput):
        decode(MAGIC + struct.pack("<I", length) + tail, Frame)


_VALID = encode(
    Frame(frame_id="f", tags=["x"]),
    {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.array(True)},
    {"img": EncodedImage(np.arange(64, dtype=np.uint8).reshape(8, 8))},
)


@FUZZ
@given(st.lists(st.tuples(st.integers(0, len(_VALID) - 1), st.integers(0, 255)), min_size=1, max_size=8))
def test_fuzz_mutated_message_decodes_or_is_bad_input(edits: list[tuple[int, int]]) -> None:
    data = bytearray(_VALID)
    for pos, value in edits:
        data[pos] = value
    try:
        msg, arrays = decode(bytes(data), Frame)
    except BadInput:
        return
    assert isinstance(msg, Frame)
    assert all(isinstance(a, np.ndarray) for a in arrays.values())


# ------------------------------------------------------------------------------------------
# Speed (printed, not asserted: the machine's load decides the numbers)


def test_speed_stereo_pair_print() -> None:
    left = RNG.integers(0, 256, (1080, 1440, 3), dtype=np.uint8)
    right = RNG.integers(0, 256, (1080, 1440, 3), dtype=np.uint8)
    header = Frame(frame_id="pair")
    single: list[float] = []
    pair_enc: list[float] = []
    pair_dec: list[float] = []
    for _ in range(15):
        t0 = time.perf_counter()
        one = encode(header, {"left": left})
        decode(one, Frame)
        t1 = time.perf_counter()
        data = encode(header, {"left": left, "right": right})
        t2 = time.perf_counter()
        _, out = decode(data, Frame)
        t3 = time.perf_counter()
        single.append(t1 - t0)
        pair_enc.append(t2 - t1)
        pair_dec.append(t3 - t2)
    np.testing.assert_array_equal(out["right"], right)
    print(
        f"\nwire: 4.7 MB frame encode+decode median {np.median(single) * 1e3:.2f} ms; "
        f"1440x1080x3 uint8 pair ({len(data) / 1e6:.1f} MB) encode {np.median(pair_enc) * 1e3:.2f} ms, "
        f"decode {np.median(pair_dec) * 1e3:.3f} ms"
    )


def test_forged_png_size_is_refused_before_decoding() -> None:
    data = bytearray(
        encode(Frame(frame_id="f"), images={"labels": EncodedImage(np.zeros((8, 8), np.uint16))})
    )
    ihdr = data.index(b"\x89PNG\r\n\x1a\n") + 16
    data[ihdr : ihdr + 8] = struct.pack(">II", 60000, 60000)  # would be a 7 GB image
    with pytest.raises(BadInput, match="PNG size"):
        decode(bytes(data), Frame)


# ------------------------------------------------------------------------------------------
# Decompression bombs: caps on pixels per image and decoded bytes per message


def _png_of_zeros(width: int, height: int) -> bytes:
    """A grey 8-bit PNG of zeros, written without ever holding the decoded image."""
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    packer = zlib.compressobj(9)
    row = bytes(width + 1)  # filter byte 0 + the row
    idat = b"".join(packer.compress(row) for _ in range(height)) + packer.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _image_message(name: str, png: bytes, shape: list[int], dtype: str = "|u1", encoding: str = "png") -> bytes:
    entry = {"name": name, "dtype": dtype, "shape": shape, "offset": 0, "nbytes": len(png), "encoding": encoding}
    return _message_bytes(Frame(frame_id="bomb"), [entry], png)


def test_the_probes_97_kb_png_that_decodes_to_100_mb_is_refused_before_decoding() -> None:
    bomb = _image_message("left", _png_of_zeros(10_000, 10_000), [10_000, 10_000])
    assert len(bomb) < 150_000  # ~97 KB on the wire, 100 MB decoded
    t0 = time.perf_counter()
    with pytest.raises(BadInput, match="100000000 pixels"):
        decode(bomb, Frame)
    assert time.perf_counter() - t0 < 0.5  # refused from the header, not after decoding
    # The same image under caps raised for it decodes: the cap is what refused it.
    _, arrays = decode(bomb, Frame, max_image_pixels=10**8, max_decoded_bytes=10**9)
    assert arrays["left"].shape == (10_000, 10_000)


def test_the_decoded_bytes_of_all_images_of_a_message_are_capped() -> None:
    small = encode(Frame(frame_id="ok"), images={"a": EncodedImage(np.zeros((600, 800, 3), np.uint8))})
    decode(small, Frame)  # 0.5 Mpx: fine
    png = _png_of_zeros(6000, 6000)  # 36 Mpx grey, 1 byte/px (its IHDR says so)
    entry = {"dtype": "|u1", "shape": [6000, 6000], "nbytes": len(png), "encoding": "png"}
    entries = [{**entry, "name": "a", "offset": 0}, {**entry, "name": "b", "offset": 0}]
    two = _message_bytes(Frame(frame_id="two"), entries, png)
    caps = {"max_image_pixels": 6000 * 6000}
    with pytest.raises(BadInput, match="could decode to 72000000 bytes"):
        decode(two, Frame, **caps)  # 2 × 36 MB > 64 MiB
    decode(two, Frame, **caps, max_decoded_bytes=72_000_000)  # the budget, not the data, refused it


def test_a_jpeg_whose_frame_header_disagrees_with_the_declared_shape_is_refused() -> None:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.zeros((480, 640, 3), np.uint8))
    assert ok
    jpeg = buf.tobytes()
    decode(_image_message("a", jpeg, [480, 640, 3], encoding="jpeg"), Frame)  # true shape
    with pytest.raises(BadInput, match="JPEG size does not match"):
        decode(_image_message("a", jpeg, [48, 64, 3], encoding="jpeg"), Frame)
    with pytest.raises(BadInput, match="JPEG size does not match"):
        decode(_image_message("a", b"\xff\xd8" + b"\x00" * 100, [48, 64, 3], encoding="jpeg"), Frame)


def test_a_scene_larger_than_its_cap_is_refused(small_scenes: Any) -> None:
    from services.perception.pipeline import Perception
    from shared.scene_wire import decode_scene, encode_scene

    g = small_scenes[0]
    scene = Perception().perceive(g.pair.left_bgr, g.pair.right_bgr, g.calibration, scene_id=g.name)
    payload = encode_scene(scene)
    h, w = scene.info.calibration.height, scene.info.calibration.width
    assert decode_scene(payload).info.scene_id == g.name
    with pytest.raises(BadInput, match="more than the"):
        decode_scene(payload, max_pixels=h * w - 1)


@pytest.mark.parametrize("dtype", ["01u1", "u1,", "(2)", "bogus"])
def test_a_dtype_numpy_cannot_parse_is_bad_input(dtype: str) -> None:
    """numpy hands some dtype strings to Python's parser (SyntaxError, ValueError): still BadInput."""
    from shared.wire import _ArrayEntry, _decode_array

    entry = _ArrayEntry(name="a", dtype=dtype, shape=(1,), offset=0, nbytes=1, encoding="raw")
    with pytest.raises(BadInput):
        _decode_array(entry, memoryview(b"\0"))
