"""Positive-sample augmentation (paper §3.5): rotations, crop-and-resize, brightness/contrast, noise, flip.

Pure numpy on [9, 32, 32] patches with a caller-seeded `np.random.Generator`. Channel semantics
come from `shared.patch_spec`: the binary mask is only ever moved (rotated, flipped, cropped with
nearest-neighbour sampling), never re-valued; depth and score maps keep their value ranges.
"""

from __future__ import annotations

import logging

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from shared.patch_spec import BINARY_CHANNELS, PATCH_CHANNELS, SCORE_CHANNELS

__all__ = [
    "AugmentConfig",
    "rotate90",
    "hflip",
    "crop_resize",
    "random_crop_resize",
    "adjust_brightness_contrast",
    "add_noise",
    "augment_patch",
    "augment_batch",
]

log = logging.getLogger(__name__)

Patch = npt.NDArray[np.float32]

_DEPTH = PATCH_CHANNELS.index("depth")
_BINARY = np.array([c in BINARY_CHANNELS for c in PATCH_CHANNELS])
_SCORE = np.array([c in SCORE_CHANNELS for c in PATCH_CHANNELS])
_CONTINUOUS = ~_BINARY


class AugmentConfig(BaseModel):
    """Ranges of the random transforms; set one to its identity to switch it off."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rotate: bool = True  # copy k of a sample is rotated by k*90 degrees (k = 1, 2, 3, 1, ...)
    crop_scale_min: float = Field(default=0.9, gt=0.0, le=1.0)
    crop_scale_max: float = Field(default=1.0, gt=0.0, le=1.0)
    brightness: float = Field(default=0.10, ge=0.0, lt=1.0)  # score gain in 1 +- brightness
    contrast: float = Field(default=0.10, ge=0.0, lt=1.0)  # factor 1 +- contrast
    noise_sigma: float = Field(default=0.01, ge=0.0)
    flip_p: float = Field(default=0.5, ge=0.0, le=1.0)


def _check(patch: npt.NDArray[np.floating]) -> None:
    if patch.ndim != 3 or patch.shape[0] != len(PATCH_CHANNELS):
        raise ValueError(f"patch must be [{len(PATCH_CHANNELS)}, H, W], got {patch.shape}")


def rotate90(patch: Patch, k: int) -> Patch:
    """Rotate by k*90 degrees counter-clockwise in the image plane (all channels alike)."""
    return np.ascontiguousarray(np.rot90(patch, k, axes=(1, 2)))


def hflip(patch: Patch) -> Patch:
    """Mirror left-right."""
    return np.ascontiguousarray(patch[:, :, ::-1])


def crop_resize(patch: Patch, top: int, left: int, size: int) -> Patch:
    """Crop a size x size window and resample it back to the patch size.

    Continuous channels: bilinear (pixel-centre aligned); binary channels: nearest, so the mask
    stays exactly 0/1.
    """
    _check(patch)
    _, h, w = patch.shape
    if not (0 < size <= min(h, w) and 0 <= top <= h - size and 0 <= left <= w - size):
        raise ValueError(f"crop {size}px at ({top}, {left}) does not fit a {h}x{w} patch")
    if size == h == w:
        return patch.copy()
    crop = patch[:, top : top + size, left : left + size]
    # Output pixel centre i maps to input coordinate (i + 0.5) * size / out - 0.5.
    ys = np.clip((np.arange(h) + 0.5) * size / h - 0.5, 0.0, size - 1)
    xs = np.clip((np.arange(w) + 0.5) * size / w - 0.5, 0.0, size - 1)
    y0 = np.floor(ys).astype(np.intp)
    x0 = np.floor(xs).astype(np.intp)
    y1 = np.minimum(y0 + 1, size - 1)
    x1 = np.minimum(x0 + 1, size - 1)
    wy = (ys - y0).astype(np.float32)[:, None]
    wx = (xs - x0).astype(np.float32)[None, :]
    top_row = crop[:, y0][:, :, x0] * (1 - wx) + crop[:, y0][:, :, x1] * wx
    bottom_row = crop[:, y1][:, :, x0] * (1 - wx) + crop[:, y1][:, :, x1] * wx
    out: Patch = (top_row * (1 - wy) + bottom_row * wy).astype(np.float32)
    yn = np.rint(ys).astype(np.intp)
    xn = np.rint(xs).astype(np.intp)
    out[_BINARY] = crop[_BINARY][:, yn][:, :, xn]
    return out


def random_crop_resize(patch: Patch, rng: np.random.Generator, scale_min: float, scale_max: float) -> Patch:
    _, h, w = patch.shape
    scale = rng.uniform(scale_min, scale_max)
    size = int(np.clip(round(scale * min(h, w)), 1, min(h, w)))
    top = int(rng.integers(0, h - size + 1))
    left = int(rng.integers(0, w - size + 1))
    return crop_resize(patch, top, left, size)


def adjust_brightness_contrast(patch: Patch, gain: float, contrast: float) -> Patch:
    """A mild change of the score maps' level and spread, and of the depth relief.

    Score maps (all seven, one shared factor each so the combined `geometric` map stays consistent
    with its components): contrast around their on-leaf mean, then a multiplicative gain, so
    off-leaf zeros stay zero; clipped to [0, 1]. Depth is relative to the patch centre, so only a
    contrast-like scale makes sense (an offset would move the centre off 0); clipped to [-1, 1].
    The mask is left alone.
    """
    _check(patch)
    out = patch.copy()
    on_leaf = patch[PATCH_CHANNELS.index("mask")] > 0.5
    scores = out[_SCORE]
    if on_leaf.any():
        mean = scores[:, on_leaf].mean(axis=1)[:, None]
        scores[:, on_leaf] = (scores[:, on_leaf] - mean) * contrast + mean
    out[_SCORE] = np.clip(scores * gain, 0.0, 1.0)
    out[_DEPTH] = np.clip(out[_DEPTH] * contrast, -1.0, 1.0)
    return out


def add_noise(patch: Patch, rng: np.random.Generator, sigma: float) -> Patch:
    """Gaussian noise on depth and score maps (not the mask), clipped back to each range."""
    _check(patch)
    out = patch.copy()
    noise = rng.normal(0.0, sigma, size=(int(_CONTINUOUS.sum()), *patch.shape[1:])).astype(np.float32)
    out[_CONTINUOUS] += noise
    out[_SCORE] = np.clip(out[_SCORE], 0.0, 1.0)
    out[_DEPTH] = np.clip(out[_DEPTH], -1.0, 1.0)
    return out


def augment_patch(
    patch: Patch, rng: np.random.Generator, config: AugmentConfig, *, copy_index: int = 0
) -> Patch:
    """One augmented copy. `copy_index` k picks the rotation (k mod 3 + 1) * 90 degrees, so three
    copies of a sample cover 90/180/270 as in the paper's 125 -> 375 positives."""
    _check(patch)
    out = np.asarray(patch, dtype=np.float32)
    if config.rotate:
        out = rotate90(out, copy_index % 3 + 1)
    if config.crop_scale_min < 1.0 or config.crop_scale_max < 1.0:
        out = random_crop_resize(out, rng, config.crop_scale_min, config.crop_scale_max)
    if config.brightness > 0 or config.contrast > 0:
        gain = rng.uniform(1.0 - config.brightness, 1.0 + config.brightness)
        contrast = rng.uniform(1.0 - config.contrast, 1.0 + config.contrast)
        out = adjust_brightness_contrast(out, gain, contrast)
    if config.noise_sigma > 0:
        out = add_noise(out, rng, config.noise_sigma)
    if config.flip_p > 0 and rng.random() < config.flip_p:
        out = hflip(out)
    return out.astype(np.float32, copy=False)


def augment_batch(
    patches: npt.NDArray[np.float32], rng: np.random.Generator, config: AugmentConfig, copies: int = 3
) -> npt.NDArray[np.float32]:
    """[N, 9, H, W] -> [N * copies, 9, H, W], ordered sample-major (copy k of sample i at i*copies+k)."""
    if patches.ndim != 4:
        raise ValueError(f"patches must be [N, C, H, W], got {patches.shape}")
    out = np.empty((patches.shape[0] * copies, *patches.shape[1:]), dtype=np.float32)
    for i, patch in enumerate(patches):
        for k in range(copies):
            out[i * copies + k] = augment_patch(patch, rng, config, copy_index=k)
    return out
