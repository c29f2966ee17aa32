"""A `LeafScene` to and from the wire (`shared.wire`): the one codec perception, grasp, the tools
and the benchmarks share.

A scene on the wire is its header (`SceneInfo`) plus the maps planning needs: ``depth_m``
(float32), ``labels`` (uint16) and ``stem_mask`` (bool), each at the calibration's size. The
left image travels only when asked for (pictures); it is a third of a scene's bytes.
"""

from __future__ import annotations

import numpy as np

from shared.errors import BadInput
from shared.scene import LeafScene, SceneInfo
from shared.wire import decode, encode

__all__ = ["encode_scene", "decode_scene", "encode_scene_header"]

_MAPS: dict[str, type[np.generic]] = {"depth_m": np.float32, "labels": np.uint16, "stem_mask": np.bool_}


def encode_scene(scene: LeafScene, *, include_image: bool = False) -> bytes:
    """The published form of a scene: header and maps (and the image with `include_image`)."""
    return encode(scene.info, arrays=scene.arrays(include_image=include_image))


def encode_scene_header(scene: LeafScene) -> bytes:
    """The header alone (what a capture reply carries): leaves, timing, pose, no maps."""
    return encode(scene.info)


def decode_scene(payload: bytes | bytearray | memoryview) -> LeafScene:
    """A LeafScene from its wire bytes; BadInput unless its maps match the calibration."""
    info, arrays = decode(payload, SceneInfo)
    h, w = info.calibration.height, info.calibration.width
    for name, dtype in _MAPS.items():
        arr = arrays.get(name)
        if arr is None:
            raise BadInput(f"scene {info.scene_id} has no array {name!r}")
        if arr.shape != (h, w) or arr.dtype != dtype:
            raise BadInput(
                f"scene {info.scene_id}: {name} is {arr.dtype} {arr.shape}, expected {np.dtype(dtype)} {(h, w)}"
            )
    left = arrays.get("left_bgr")
    if left is not None and left.shape != (h, w, 3):
        left = None  # only used for pictures
    return LeafScene(info, arrays["depth_m"], arrays["labels"], arrays["stem_mask"], left)
