"""The one definition of GraspPointCNN's input: a 9-channel 32x32 float32 patch per grasp candidate.

Grasp (patch extraction and onnxruntime inference, no torch) and the trainer (dataset, model,
export) both read the channel order, size, value ranges and normalisation from here.
"""

from __future__ import annotations

import math
from typing import Literal, Self

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.errors import BadInput

__all__ = [
    "PATCH_CHANNELS",
    "PATCH_SIZE_PX",
    "DEPTH_SCALE_M",
    "SCORE_MAPS_VERSION",
    "BINARY_CHANNELS",
    "SCORE_CHANNELS",
    "INPUT_NAME",
    "PatchSpec",
    "encode_relative_depth",
    "check_patches",
    "canary_batch",
]

# Order matters: it is the channel axis of every patch, in the sample log, the dataset and the model.
PATCH_CHANNELS: tuple[str, ...] = (
    "depth",  # (depth - centre depth) / DEPTH_SCALE_M, clipped to [-1, 1], NaN -> 0
    "mask",  # 1 on the selected leaf, else 0
    "flatness",
    "approach_ray",
    "approach_normal",
    "edge",
    "accessibility",
    "stem",  # 1 - stem penalty
    "geometric",  # the combined geometric score
)
PATCH_SIZE_PX = 32
# +-2 cm of relief around the grasp point spans the whole [-1, 1] range: a leaf patch of 32 px at
# working distance covers a few cm, and deeper structure (stems, soil) saturates, which is fine.
DEPTH_SCALE_M = 0.02
# What the score channels mean (services/grasp/score_maps.py). Bump it whenever a map's definition
# changes: a model trained on the old maps reads the new ones wrongly without any error, so grasp
# refuses it. 1: the first maps (pixel-wise slopes, E flat beyond d_safe, stem α 0.1/mm);
# 2: slopes from a local plane fit, E saturating at the leaf's inscribed radius over its filled
# outline, F on depth in metres per pixel, stem α 0.3/mm.
SCORE_MAPS_VERSION = 2
BINARY_CHANNELS: tuple[str, ...] = ("mask",)
SCORE_CHANNELS: tuple[str, ...] = PATCH_CHANNELS[2:]  # all in [0, 1]
INPUT_NAME = "patches"


class PatchSpec(BaseModel):
    """What a model expects as input: names, layout, dtype and the per-channel standardisation.

    `mean`/`std` are what the model subtracts/divides by *inside* its graph (computed from the
    training set); callers always pass raw patches. They are recorded so a manifest says exactly
    what the model was trained on.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = INPUT_NAME
    channels: tuple[str, ...] = PATCH_CHANNELS
    height_px: int = Field(default=PATCH_SIZE_PX, gt=0)
    width_px: int = Field(default=PATCH_SIZE_PX, gt=0)
    dtype: Literal["float32"] = "float32"
    layout: Literal["NCHW"] = "NCHW"
    depth_scale_m: float = Field(default=DEPTH_SCALE_M, gt=0)
    maps_version: int = Field(default=SCORE_MAPS_VERSION, ge=1)
    mean: tuple[float, ...] = (0.0,) * len(PATCH_CHANNELS)
    std: tuple[float, ...] = (1.0,) * len(PATCH_CHANNELS)

    @model_validator(mode="after")
    def _check_normalisation(self) -> Self:
        n = len(self.channels)
        if len(set(self.channels)) != n:
            raise ValueError(f"channel names must be unique, got {self.channels}")
        if len(self.mean) != n or len(self.std) != n:
            raise ValueError(
                f"mean/std need {n} values (one per channel), got {len(self.mean)}/{len(self.std)}"
            )
        if not all(math.isfinite(m) for m in self.mean):
            raise ValueError("mean must be finite")
        if not all(math.isfinite(s) and s > 0 for s in self.std):
            raise ValueError("std must be finite and > 0")
        return self

    @property
    def shape(self) -> tuple[int, int, int]:
        """Per-sample shape (channels, height, width)."""
        return (len(self.channels), self.height_px, self.width_px)

    def channel_index(self, name: str) -> int:
        try:
            return self.channels.index(name)
        except ValueError:
            raise KeyError(f"no channel {name!r}; channels are {self.channels}") from None


def encode_relative_depth(depth_m: npt.ArrayLike, centre_depth_m: float) -> npt.NDArray[np.float32]:
    """Depth channel from metric depth: (depth_m - centre_depth_m) / DEPTH_SCALE_M in [-1, 1], NaN -> 0."""
    rel = (np.asarray(depth_m, dtype=np.float64) - float(centre_depth_m)) / DEPTH_SCALE_M
    return np.nan_to_num(np.clip(rel, -1.0, 1.0), nan=0.0).astype(np.float32)


def check_patches(patches: object, spec: PatchSpec | None = None) -> npt.NDArray[np.float32]:
    """Return `patches` as a C-contiguous float32 [N, C, H, W] array or raise BadInput saying why.

    Any floating dtype is accepted and cast; non-finite values are refused because a NaN would
    propagate to a NaN score and silently poison the fusion.
    """
    spec = spec or PatchSpec()
    if not isinstance(patches, np.ndarray):
        raise BadInput(f"patches must be a numpy array, got {type(patches).__name__}")
    if patches.ndim != 4 or patches.shape[1:] != spec.shape:
        raise BadInput(
            f"patches must have shape [N, {', '.join(map(str, spec.shape))}], got {list(patches.shape)}"
        )
    if not np.issubdtype(patches.dtype, np.floating):
        raise BadInput(f"patches must be floating point (float32), got {patches.dtype}")
    out = np.ascontiguousarray(patches, dtype=np.float32)
    if not np.isfinite(out).all():
        raise BadInput(
            "patches contain NaN or infinite values (the depth channel encodes missing depth as 0)"
        )
    return out


def canary_batch(spec: PatchSpec | None = None, n: int = 8) -> npt.NDArray[np.float32]:
    """A fixed, deterministic batch of plausible patches (same bytes on every machine).

    The exporter records the model's scores on it and a runner re-checks them before a hot swap.
    Sample 0 is all zeros, sample 1 a full-leaf patch with all scores 1; the rest are seeded noise
    within each channel's range.
    """
    spec = spec or PatchSpec()
    c, h, w = spec.shape
    rng = np.random.default_rng(20240917)
    batch = rng.uniform(0.0, 1.0, size=(n, c, h, w)).astype(np.float32)
    if "depth" in spec.channels:
        batch[:, spec.channel_index("depth")] = batch[:, spec.channel_index("depth")] * 2.0 - 1.0
    for name in BINARY_CHANNELS:
        if name in spec.channels:
            i = spec.channel_index(name)
            batch[:, i] = (batch[:, i] > 0.5).astype(np.float32)
    batch[0] = 0.0
    if n > 1:
        batch[1] = 1.0
        if "depth" in spec.channels:
            batch[1, spec.channel_index("depth")] = 0.0
    return batch
