"""The one wire codec of LeafGrasp: a pydantic model plus named numpy arrays in one byte string.

Layout (all integers little-endian)::

    b"LGW1" | uint32 header length | UTF-8 JSON header (space-padded) | body

The header is ``{"schema": "leafgrasp.<name>/<version>", "model": {...}, "arrays": [...]}``;
each array entry is ``{"name", "dtype", "shape", "offset", "nbytes", "encoding"}`` where
``offset`` counts from the start of the body, ``dtype`` is numpy's ``dtype.str`` of the decoded
array (always little-endian or byte-order free) and ``encoding`` is ``raw`` (C-order bytes),
``png`` or ``jpeg`` (the bytes of an image file, decoded with OpenCV). The header is padded so the
body, and every raw array in it, starts on a 64-byte boundary. No base64, no pickle.

Every message model declares ``SCHEMA: ClassVar[str] = "leafgrasp.<name>/<version>"``; `decode`
refuses any other schema. Decoded raw arrays are zero-copy, read-only views on the input bytes
(writable when the input is a ``bytearray``): ``.copy()`` one before changing it.

Images are the one place where a few bytes can become many: `decode` caps each image's pixels
(`MAX_IMAGE_PIXELS`) and the bytes all of a message's images may decode to (`MAX_DECODED_BYTES`,
counted per pixel from the image's own header: PNG colour type and depth, JPEG components), and
checks a PNG's IHDR and a JPEG's frame header against the declared shape, all before OpenCV
allocates anything.
"""

from __future__ import annotations

import json
import re
import struct
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import cv2
import numpy as np
import pydantic
from pydantic_core import PydanticSerializationError

from shared.errors import BadInput

__all__ = [
    "jpeg_frame",
    "MAGIC",
    "MAX_DECODED_BYTES",
    "MAX_IMAGE_PIXELS",
    "EncodedImage",
    "decode",
    "encode",
    "read_schema",
    "schema_of",
]

MAGIC = b"LGW1"
_PREFIX = struct.Struct("<4sI")
_ALIGN = 64
# A header is a few KB at most (per-leaf properties); anything bigger is garbage or an attack.
_MAX_HEADER_BYTES = 16 * 1024 * 1024
_SCHEMA_RE = re.compile(r"^leafgrasp\.[a-z][a-z0-9_.\-]*/[1-9][0-9]*$")
# A 1440×1080 stereo pair is 1.6 Mpx per image and 9.3 MB decoded: these leave room for 4K
# cameras and refuse a 97 KB PNG that would become 100 MB.
MAX_IMAGE_PIXELS = 16 * 1024 * 1024
MAX_DECODED_BYTES = 64 * 1024 * 1024
# Bytes per pixel OpenCV may allocate when an image's own header cannot be read: 16-bit RGBA
# PNG, 4-channel (CMYK) JPEG.
_WORST_BYTES_PER_PIXEL = {"png": 8, "jpeg": 4}
# Plain numeric dtypes only: object, structured and datetime dtypes cannot be read back safely.
_KINDS = frozenset("biufc")

T = TypeVar("T", bound=pydantic.BaseModel)


@dataclass(frozen=True, slots=True)
class EncodedImage:
    """An image array to travel as an image file instead of raw bytes.

    ``format="png"`` is lossless (uint8 or uint16, 1/3/4 channels): use it for label images.
    ``format="jpeg"`` is lossy (uint8, 1 or 3 channels); ``quality`` is 0..100.
    Channel order is kept as given (OpenCV's BGR convention on both ends).
    """

    array: np.ndarray
    format: Literal["png", "jpeg"] = "png"
    quality: int = 90


class _ArrayEntry(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    name: str
    dtype: str
    shape: tuple[pydantic.NonNegativeInt, ...]
    offset: pydantic.NonNegativeInt
    nbytes: pydantic.NonNegativeInt
    encoding: Literal["raw", "png", "jpeg"]


class _Header(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")

    # `schema` would shadow a BaseModel attribute, hence the alias.
    schema_: str = pydantic.Field(alias="schema")
    model: dict[str, Any]
    arrays: list[_ArrayEntry]


def schema_of(model: type[pydantic.BaseModel]) -> str:
    """The wire schema a message model declares (``SCHEMA`` class variable), checked for shape."""
    schema = getattr(model, "SCHEMA", None)
    if "SCHEMA" in model.model_fields:
        # `SCHEMA: str = ...` without ClassVar makes a pydantic field, which each instance could
        # override and which would travel inside the model as well.
        raise BadInput(f"{model.__name__}.SCHEMA must be declared as ClassVar[str], not as a field")
    if not isinstance(schema, str) or not _SCHEMA_RE.match(schema):
        raise BadInput(
            f"{model.__name__} has no valid SCHEMA class variable "
            f"(want 'leafgrasp.<name>/<version>', got {schema!r})"
        )
    return schema


def _little_endian(arr: np.ndarray, name: str) -> np.ndarray:
    if arr.dtype.kind not in _KINDS:
        raise BadInput(f"array {name!r}: dtype {arr.dtype} cannot go on the wire")
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    # No copy for the usual C-contiguous input (np.ascontiguousarray would turn 0-d into 1-d).
    return arr if arr.flags.c_contiguous else arr.copy(order="C")


def _encode_image(img: EncodedImage, name: str) -> tuple[np.ndarray, np.ndarray]:
    arr = np.asarray(img.array)
    channels = 1 if arr.ndim == 2 else (arr.shape[2] if arr.ndim == 3 else 0)
    if img.format == "png":
        ok_type = arr.dtype in (np.uint8, np.uint16) and channels in (1, 3, 4)
        ext, params = ".png", [cv2.IMWRITE_PNG_COMPRESSION, 1]
    elif img.format == "jpeg":
        ok_type = arr.dtype == np.uint8 and channels in (1, 3)
        if not 0 <= img.quality <= 100:
            raise BadInput(f"image {name!r}: jpeg quality must be 0..100, got {img.quality}")
        ext, params = ".jpg", [cv2.IMWRITE_JPEG_QUALITY, int(img.quality)]
    else:
        raise BadInput(f"image {name!r}: unknown image format {img.format!r}")
    if not ok_type or arr.size == 0:
        raise BadInput(f"image {name!r}: {img.format} cannot carry dtype {arr.dtype} with shape {arr.shape}")
    arr = _little_endian(arr, name)
    ok, buf = cv2.imencode(ext, arr, params)
    if not ok:
        raise BadInput(f"image {name!r}: OpenCV could not encode it as {img.format}")
    return arr, buf


def encode(
    header: pydantic.BaseModel,
    arrays: dict[str, np.ndarray] | None = None,
    images: dict[str, EncodedImage] | None = None,
) -> bytes:
    """Serialise a message model and its arrays; raises BadInput for anything not encodable.

    Raw arrays cost one copy (into the returned bytes); non-contiguous or big-endian arrays one
    more. Array and image names share one namespace.
    """
    schema = schema_of(type(header))
    entries: list[dict[str, Any]] = []
    chunks: list[memoryview] = []
    offset = 0

    def add(name: str, dtype: np.dtype[Any], shape: tuple[int, ...], data: np.ndarray, enc: str) -> None:
        nonlocal offset
        if not isinstance(name, str) or not name:
            raise BadInput(f"array names must be non-empty strings, got {name!r}")
        if any(e["name"] == name for e in entries):
            raise BadInput(f"array name {name!r} is used twice")
        pad = -offset % _ALIGN
        if pad:
            chunks.append(memoryview(bytes(pad)))
            offset += pad
        # A flat uint8 view gives a byte buffer even for 0-d and empty arrays.
        view = data.reshape(-1).view(np.uint8).data
        entries.append(
            {
                "name": name,
                "dtype": dtype.str,
                "shape": list(shape),
                "offset": offset,
                "nbytes": view.nbytes,
                "encoding": enc,
            }
        )
        chunks.append(view)
        offset += view.nbytes

    for name, value in (arrays or {}).items():
        if not isinstance(value, np.ndarray):
            raise BadInput(f"array {name!r} is a {type(value).__name__}, not a numpy array")
        arr = _little_endian(value, name)
        add(name, arr.dtype, arr.shape, arr, "raw")
    for name, img in (images or {}).items():
        if not isinstance(img, EncodedImage):
            raise BadInput(f"image {name!r} is a {type(img).__name__}, not an EncodedImage")
        arr, buf = _encode_image(img, name)
        add(name, arr.dtype, arr.shape, buf, img.format)

    try:
        model = header.model_dump(mode="json")
        # NaN/Infinity stay allowed (Python's json reads them back): a NaN flatness must not
        # make a whole scene unpublishable.
        text = json.dumps(
            {"schema": schema, "model": model, "arrays": entries},
            separators=(",", ":"),
            ensure_ascii=False,
        ).encode("utf-8")
    except (PydanticSerializationError, ValueError, TypeError) as exc:
        raise BadInput(f"{type(header).__name__} cannot be serialised: {exc}") from exc
    # Trailing spaces are valid JSON and put the body on an aligned offset.
    text += b" " * (-(_PREFIX.size + len(text)) % _ALIGN)
    return b"".join([_PREFIX.pack(MAGIC, len(text)), text, *chunks])


def _split(data: bytes | bytearray | memoryview) -> tuple[memoryview, memoryview]:
    """Header bytes and body of a message, both as views on `data`."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise BadInput(f"wire data must be bytes, got {type(data).__name__}")
    try:
        view = memoryview(data).cast("B")
    except TypeError as exc:  # a non-contiguous memoryview
        raise BadInput(f"wire data unusable: {exc}") from exc
    if view.nbytes < _PREFIX.size:
        raise BadInput(f"wire message truncated: {view.nbytes} bytes, no header")
    magic, length = _PREFIX.unpack_from(view)
    if magic != MAGIC:
        raise BadInput(f"not a LeafGrasp wire message (magic {bytes(magic)!r})")
    end = _PREFIX.size + length
    if length > _MAX_HEADER_BYTES or end > view.nbytes:
        raise BadInput(f"wire message truncated: header of {length} bytes, {view.nbytes} in all")
    return view[_PREFIX.size : end], view[end:]


def _parse_header(raw: memoryview) -> _Header:
    try:
        obj = json.loads(bytes(raw).decode("utf-8"))
        return _Header.model_validate(obj)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeError, ValidationError
        raise BadInput(f"wire header unreadable: {exc}") from exc


def read_schema(data: bytes | bytearray | memoryview) -> str:
    """The schema named in a message's header (to dispatch before choosing a model)."""
    raw, _ = _split(data)
    return _parse_header(raw).schema_


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_size_matches(chunk: memoryview, shape: tuple[int, ...]) -> bool:
    """Whether a PNG's IHDR (width, height at bytes 16..24) agrees with the declared shape."""
    if len(shape) < 2 or chunk.nbytes < 24 or bytes(chunk[:8]) != _PNG_SIGNATURE:
        return False
    width, height = struct.unpack(">II", chunk[16:24])
    return (height, width) == (shape[0], shape[1])


_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # not DHT, JPG, DAC


def jpeg_frame(chunk: memoryview) -> tuple[int, int, int] | None:
    """(height, width, components) from a JPEG's frame header (SOFn), or None if there is none."""
    data = bytes(chunk[: min(chunk.nbytes, 1 << 20)])  # the frame header comes before the scan
    if not data.startswith(b"\xff\xd8"):
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length field
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in _SOF_MARKERS:
            if i + 10 > len(data):
                return None
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            return height, width, data[i + 9]
        if marker == 0xDA or length < 2:  # start of scan before any frame header
            return None
        i += 2 + length
    return None


def _jpeg_size_matches(chunk: memoryview, shape: tuple[int, ...]) -> bool:
    """Whether a JPEG's frame header (SOFn: height, width) agrees with the declared shape."""
    frame = jpeg_frame(chunk)
    return len(shape) >= 2 and frame is not None and frame[:2] == (shape[0], shape[1])


def _bytes_per_pixel(entry: _ArrayEntry, chunk: memoryview) -> int:
    """What OpenCV will allocate per pixel for this image, from its own header where it has one
    (PNG IHDR colour type and bit depth; JPEG frame components), else the format's worst case."""
    data = bytes(chunk[:26]) if entry.encoding == "png" else b""
    if entry.encoding == "png" and len(data) >= 26 and data.startswith(_PNG_SIGNATURE):
        depth, colour = data[24], data[25]
        channels = {0: 1, 2: 3, 3: 4, 4: 4, 6: 4}.get(colour, 4)  # palette and grey+alpha may widen
        return channels * (2 if depth == 16 else 1)
    if entry.encoding == "jpeg":
        components = _jpeg_components(chunk)
        if components is not None:
            return max(1, min(components, 4))
    return _WORST_BYTES_PER_PIXEL[entry.encoding]


def _jpeg_components(chunk: memoryview) -> int | None:
    frame = jpeg_frame(chunk)
    return frame[2] if frame is not None else None


def _check_budget(entries: list[_ArrayEntry], body: memoryview, max_image_pixels: int, max_decoded_bytes: int) -> None:
    """Refuse a message whose images could decode beyond the caps, before decoding any."""
    total = 0
    for entry in entries:
        if entry.encoding == "raw":
            continue  # a view on the message's own bytes: it allocates nothing
        if len(entry.shape) not in (2, 3):
            raise BadInput(f"image {entry.name!r}: shape {entry.shape} is not (height, width[, channels])")
        pixels = entry.shape[0] * entry.shape[1]
        if pixels > max_image_pixels:
            raise BadInput(
                f"image {entry.name!r}: {entry.shape[1]}×{entry.shape[0]} is {pixels} pixels, "
                f"more than the {max_image_pixels} a wire image may have"
            )
        chunk = body[entry.offset : entry.offset + entry.nbytes] if entry.offset <= body.nbytes else body[0:0]
        total += pixels * _bytes_per_pixel(entry, chunk)
        if total > max_decoded_bytes:
            raise BadInput(
                f"the message's images could decode to {total} bytes or more, "
                f"more than the {max_decoded_bytes} a wire message may carry"
            )


def _decode_array(entry: _ArrayEntry, body: memoryview) -> np.ndarray:
    name = entry.name
    try:
        dtype = np.dtype(entry.dtype)
    except (TypeError, ValueError, SyntaxError) as exc:  # numpy parses some strings as Python ("01u1")
        raise BadInput(f"array {name!r}: unknown dtype {entry.dtype!r}") from exc
    if dtype.kind not in _KINDS or dtype.byteorder == ">" or dtype.str != entry.dtype:
        raise BadInput(f"array {name!r}: dtype {entry.dtype!r} is not allowed on the wire")
    end = entry.offset + entry.nbytes
    if end > body.nbytes:
        raise BadInput(f"array {name!r} truncated: needs bytes up to {end}, body has {body.nbytes}")
    count = 1
    for dim in entry.shape:
        count *= dim
    chunk = body[entry.offset : end]
    if entry.encoding == "raw":
        if count * dtype.itemsize != entry.nbytes:
            raise BadInput(
                f"array {name!r}: shape {entry.shape} of {entry.dtype} is not {entry.nbytes} bytes"
            )
        return np.frombuffer(chunk, dtype=dtype, count=count).reshape(entry.shape)
    if entry.nbytes == 0:
        raise BadInput(f"image {name!r} is empty")
    if entry.encoding == "png" and not _png_size_matches(chunk, entry.shape):
        # Checked before decoding: a forged IHDR could make OpenCV allocate gigabytes.
        raise BadInput(f"image {name!r}: PNG size does not match the header's shape {entry.shape}")
    if entry.encoding == "jpeg" and not _jpeg_size_matches(chunk, entry.shape):
        raise BadInput(f"image {name!r}: JPEG size does not match the header's shape {entry.shape}")
    try:
        img = cv2.imdecode(np.frombuffer(chunk, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise BadInput(f"image {name!r}: OpenCV could not decode it: {exc}") from exc
    if img is None or img.dtype != dtype or img.size != count:
        got = "nothing" if img is None else f"{img.dtype} {img.shape}"
        raise BadInput(f"image {name!r}: decoded {got}, header says {entry.dtype} {entry.shape}")
    # PNG/JPEG drop a trailing channel axis of 1; the header keeps the sender's shape.
    return img.reshape(entry.shape)


def decode(
    data: bytes | bytearray | memoryview,
    model: type[T],
    *,
    only: Collection[str] | None = None,
    max_image_pixels: int = MAX_IMAGE_PIXELS,
    max_decoded_bytes: int = MAX_DECODED_BYTES,
) -> tuple[T, dict[str, np.ndarray]]:
    """Parse a wire message as `model`; BadInput for a wrong schema, any malformed input, or
    images over the caps (pixels per image, decoded bytes per message; every array counts, decoded
    or not).

    `only`: decode just these arrays (a reader that needs one image of a pair skips the other's
    PNG decode, ~40 ms at 1440×1080); the others are left out of the result."""
    expected = schema_of(model)
    raw, body = _split(data)
    header = _parse_header(raw)
    if header.schema_ != expected:
        raise BadInput(f"wire schema {header.schema_!r} does not match {model.__name__} ({expected!r})")
    try:
        message = model.model_validate(header.model)
    except pydantic.ValidationError as exc:
        raise BadInput(f"{model.__name__} in wire header is invalid: {exc}") from exc
    _check_budget(header.arrays, body, max_image_pixels, max_decoded_bytes)
    arrays: dict[str, np.ndarray] = {}
    for entry in header.arrays:
        if only is not None and entry.name not in only:
            continue
        if entry.name in arrays:
            raise BadInput(f"array name {entry.name!r} appears twice")
        try:
            arrays[entry.name] = _decode_array(entry, body)
        except (ValueError, OverflowError, MemoryError) as exc:
            raise BadInput(f"array {entry.name!r} unreadable: {exc}") from exc
    return message, arrays
