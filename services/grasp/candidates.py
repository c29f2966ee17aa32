"""Grasp candidates: the top-scoring, mutually separated points of a leaf, and their CNN patches.

A patch covers a fixed metric square (`patch_footprint_m`) around the candidate, resampled to
32×32, so the same leaf looks the same to the network at any camera distance or resolution; the
channel order and the depth encoding come from `shared.patch_spec` (the model's manifest).
"""

from __future__ import annotations

import numpy as np

from services.grasp.score_maps import MAP_NAMES, ScoreMaps
from shared.calibration import StereoCalibration
from shared.patch_spec import DEPTH_SCALE_M, PATCH_CHANNELS, PATCH_SIZE_PX
from shared.scene import LeafScene

__all__ = ["top_candidates", "extract_patches", "valid_depth_fractions"]

_POOL = 4000  # best pixels considered before spacing them out


def top_candidates(maps: ScoreMaps, count: int, separation_px: float,
                   exclude: np.ndarray | None = None) -> np.ndarray:
    """(K, 2) full-image (u, v) of the best pixels, at least `separation_px` apart, best first;
    `exclude` (bool, the full image's size) marks pixels that may not be candidates."""
    score = maps.geometric
    if exclude is not None:
        h, w = score.shape
        score = np.where(exclude[maps.y0 : maps.y0 + h, maps.x0 : maps.x0 + w], np.float32(0.0), score)
    flat = score.ravel()
    on_leaf = np.flatnonzero(flat > 0)
    if on_leaf.size == 0:
        return np.zeros((0, 2), np.int32)
    if on_leaf.size > _POOL:
        on_leaf = on_leaf[np.argpartition(-flat[on_leaf], _POOL)[:_POOL]]
    pool = on_leaf[np.argsort(-flat[on_leaf], kind="stable")]
    ys, xs = np.divmod(pool, score.shape[1])
    # Greedy spacing: take the best pixel left, drop every one closer than the separation, repeat.
    # Only the survivors are measured again (integer pixel offsets: the squares are exact).
    sep2 = np.float32(separation_px * separation_px)  # float32, the planner's spacing rule since the start
    left = np.arange(len(pool))
    chosen: list[int] = []
    while left.size and len(chosen) < count:
        i = int(left[0])
        chosen.append(i)
        rest = left[1:]
        dx, dy = xs[rest] - xs[i], ys[rest] - ys[i]
        left = rest[dx * dx + dy * dy >= sep2]
    out = np.stack([xs[chosen], ys[chosen]], axis=1).astype(np.int32)
    out[:, 0] += maps.x0
    out[:, 1] += maps.y0
    return out


def extract_patches(maps: ScoreMaps, pixels: np.ndarray, calib: StereoCalibration, footprint_m: float) -> np.ndarray:
    """[K, 9, 32, 32] float32 patches (channel order PATCH_CHANNELS) centred on `pixels`."""
    n = len(pixels)
    if n == 0:
        return np.zeros((0, len(PATCH_CHANNELS), PATCH_SIZE_PX, PATCH_SIZE_PX), np.float32)
    z_fill = maps.median_depth_m  # the score maps measured it
    if z_fill is None:
        known = maps.mask & np.isfinite(maps.depth_m)
        z_fill = float(np.median(maps.depth_m[known])) if known.any() else float("nan")
    if not np.isfinite(z_fill):
        z_fill = 0.4
    h, w = maps.mask.shape
    cu = pixels[:, 0].astype(np.float32) - maps.x0
    cv_ = pixels[:, 1].astype(np.float32) - maps.y0
    iu, iv = np.clip(cu.astype(np.int64), 0, w - 1), np.clip(cv_.astype(np.int64), 0, h - 1)
    z_c = maps.depth_m[iv, iu]
    z_c = np.where(np.isfinite(z_c) & (z_c > 0), z_c, z_fill)
    side_px = footprint_m * calib.fx / z_c  # (K,)
    grid = (np.arange(PATCH_SIZE_PX, dtype=np.float32) + 0.5) / PATCH_SIZE_PX - 0.5
    # Nearest sampling (masks stay binary, no NaN smears), each channel gathered straight from its
    # map for all candidates at once; samples off the crop read NaN depth and 0 elsewhere.
    xs = np.rint(cu[:, None] + grid[None, :] * side_px[:, None]).astype(np.int64)  # (K, 32)
    ys = np.rint(cv_[:, None] + grid[None, :] * side_px[:, None]).astype(np.int64)
    inside = ((ys >= 0) & (ys < h))[:, :, None] & ((xs >= 0) & (xs < w))[:, None, :]  # (K, 32, 32)
    rows, cols = np.clip(ys, 0, h - 1)[:, :, None], np.clip(xs, 0, w - 1)[:, None, :]
    flat = rows * w + cols  # into each contiguous crop-sized map
    off_crop = not inside.all()
    out = np.empty((n, len(PATCH_CHANNELS), PATCH_SIZE_PX, PATCH_SIZE_PX), np.float32)
    # The depth is a view into the scene's: one contiguous copy of the crop and a flat take cost
    # less than indexing the view in 2D (the same values).
    # The float32 channels are taken straight into their slot (mode "clip" is unbuffered; every
    # index is in range already, clipped above, so it clips nothing); the bool mask is converted.
    np.take(np.ascontiguousarray(maps.depth_m, np.float32).ravel(), flat, out=out[:, 0], mode="clip")
    out[:, 1] = np.ascontiguousarray(maps.mask).ravel().take(flat)
    for c, name in enumerate(MAP_NAMES, start=2):
        np.take(np.ascontiguousarray(maps.maps[name], np.float32).ravel(), flat, out=out[:, c], mode="clip")
    if off_crop:
        out[:, 0][~inside] = np.nan
        out[:, 1:][np.broadcast_to(~inside[:, None], out[:, 1:].shape)] = 0.0
    # Every patch's depth relative to its own centre, in one call (the offset taken in float64,
    # as encode_relative_depth takes it).
    rel = out[:, 0].astype(np.float64) - z_c.astype(np.float64)[:, None, None]
    out[:, 0] = _encode_offsets(rel)
    return out


def _encode_offsets(rel_m: np.ndarray) -> np.ndarray:
    """encode_relative_depth(rel_m, 0.0) in place on a float64 array of its own: (x - 0.0) is x,
    bit for bit (-0.0 and NaN included), and the clip and NaN -> 0 write into the same buffer
    (tests/unit/test_grasp_fast_paths.py holds it to encode_relative_depth)."""
    rel_m /= DEPTH_SCALE_M
    np.clip(rel_m, -1.0, 1.0, out=rel_m)
    np.copyto(rel_m, 0.0, where=np.isnan(rel_m))
    return rel_m.astype(np.float32)


# The patch layout is the model's contract: fail at import, not with silently shuffled channels.
assert ("depth", "mask", *MAP_NAMES) == PATCH_CHANNELS, "patch channels and score maps disagree"


def valid_depth_fractions(scene: LeafScene, pixels: np.ndarray, footprint_m: float) -> np.ndarray:
    """Share of pixels with known depth in each candidate's patch footprint (its square window)."""
    out = np.zeros(len(pixels), np.float32)
    calib = scene.info.calibration
    depth = scene.depth_m
    h, w = depth.shape
    for k, (u, v) in enumerate(np.asarray(pixels, dtype=np.int64).reshape(-1, 2)):
        z = float(depth[min(max(v, 0), h - 1), min(max(u, 0), w - 1)])
        if not np.isfinite(z) or z <= 0:
            win = depth[max(0, v - 3) : v + 4, max(0, u - 3) : u + 4]
            finite = win[np.isfinite(win)]
            z = float(np.median(finite)) if finite.size else 0.5
        half = max(1, int(round(0.5 * footprint_m * calib.fx / max(z, 1e-3))))
        win = depth[max(0, v - half) : v + half + 1, max(0, u - half) : u + half + 1]
        out[k] = float(np.isfinite(win).mean()) if win.size else 0.0
    return out
