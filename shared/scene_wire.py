"""A `LeafScene` to and from the wire (`shared.wire`): the one codec perception, grasp, the tools
and the benchmarks share.

A scene on the wire is its header (`SceneInfo`) plus the maps planning needs: ``depth_m``
(float32), ``labels`` (uint16) and ``stem_mask`` (bool), each at the calibration's size, and,
when perception filled depth, ``depth_filled`` (bool: which depths are predicted, not measured).
The left image travels only when asked for (pictures); it is a third of a scene's bytes.
"""

from __future__ import annotations

import numpy as np

from shared.errors import BadInput
from shared.scene import DEPTH_FILLED, LeafScene, SceneInfo
from shared.wire import decode, encode

__all__ = ["MAX_SCENE_PIXELS", "encode_scene", "decode_scene", "encode_scene_header"]

_MAPS: dict[str, type[np.generic]] = {"depth_m": np.float32, "labels": np.uint16, "stem_mask": np.bool_}


def encode_scene(scene: LeafScene, *, include_image: bool = False) -> bytes:
    """The published form of a scene: header and maps (and the image with `include_image`)."""
    return encode(scene.info, arrays=scene.arrays(include_image=include_image))


def encode_scene_header(scene: LeafScene) -> bytes:
    """The header alone (what a capture reply carries): leaves, timing, pose, no maps."""
    return encode(scene.info)


# A scene's maps are at the camera's resolution: 16 Mpx is a 4K×4K sensor. Raw maps are views
# on the message (no allocation); the cap bounds what planning then allocates per pixel.
MAX_SCENE_PIXELS = 16 * 1024 * 1024


def decode_scene(payload: bytes | bytearray | memoryview, *, max_pixels: int = MAX_SCENE_PIXELS) -> LeafScene:
    """A LeafScene from its wire bytes; BadInput unless its maps match the calibration, or when
    the calibration's size is over `max_pixels` (the left image, when sent, is capped with it)."""
    info, arrays = decode(payload, SceneInfo, max_image_pixels=max_pixels)
    h, w = info.calibration.height, info.calibration.width
    if h * w > max_pixels:
        raise BadInput(f"scene {info.scene_id}: {w}×{h} maps are more than the {max_pixels} pixels a scene may have")
    for name, dtype in _MAPS.items():
        arr = arrays.get(name)
        if arr is None:
            raise BadInput(f"scene {info.scene_id} has no array {name!r}")
        if arr.shape != (h, w) or arr.dtype != dtype:
            raise BadInput(
                f"scene {info.scene_id}: {name} is {arr.dtype} {arr.shape}, expected {np.dtype(dtype)} {(h, w)}"
            )
    extras: dict[str, np.ndarray] = {}
    filled = arrays.get(DEPTH_FILLED)
    if filled is not None:
        if filled.shape != (h, w) or filled.dtype != np.bool_:
            raise BadInput(f"scene {info.scene_id}: {DEPTH_FILLED} is {filled.dtype} {filled.shape}, "
                           f"expected bool {(h, w)}")
        extras[DEPTH_FILLED] = filled
    left = arrays.get("left_bgr")
    if left is not None and left.shape != (h, w, 3):
        left = None  # only used for pictures
    return LeafScene(info, arrays["depth_m"], arrays["labels"], arrays["stem_mask"], left, extras)
