"""Reading and writing the images the CLI and the services accept, with errors a user can act on."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from shared.errors import BadInput

__all__ = ["read_image", "decode_image", "write_png"]

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


def decode_image(data: bytes, name: str = "image") -> np.ndarray:
    """Decode PNG/JPEG bytes to BGR uint8; BadInput for anything unreadable or truncated.

    OpenCV decodes a truncated JPEG into a half-grey picture without failing, and a PNG cut after
    its last image chunk too; both end markers are checked first so no partial frame is used.
    """
    if not data:
        raise BadInput(f"{name} is empty", code="bad_image")
    if data.startswith(_PNG_MAGIC):
        if not data.rstrip(b"\0").endswith(_PNG_END):
            raise BadInput(f"{name} is a truncated PNG (no IEND chunk)", code="bad_image")
    elif data.startswith(b"\xff\xd8") and not data.rstrip(b"\0").endswith(b"\xff\xd9"):
        raise BadInput(f"{name} is a truncated JPEG (no end-of-image marker)", code="bad_image")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise BadInput(f"{name} is not a readable PNG or JPEG image", code="bad_image")
    return img


def read_image(path: Path) -> np.ndarray:
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise BadInput(f"image {path} does not exist", code="bad_image") from exc
    except OSError as exc:
        raise BadInput(f"image {path} cannot be read: {exc}", code="bad_image") from exc
    return decode_image(data, str(path))


def write_png(path: Path, image: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"cannot encode {path}")
    Path(path).write_bytes(buf.tobytes())
