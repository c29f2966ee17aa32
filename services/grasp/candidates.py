"""Grasp candidates: the top-scoring, mutually separated points of a leaf, and their CNN patches.

A patch covers a fixed metric square (`patch_footprint_m`) around the candidate, resampled to
32×32, so the same leaf looks the same to the network at any camera distance or resolution; the
channel order and the depth encoding come from `shared.patch_spec` (the model's manifest).
"""

from __future__ import annotations

import cv2
import numpy as np

from services.grasp.score_maps import MAP_NAMES, ScoreMaps
from shared.calibration import StereoCalibration
from shared.patch_spec import PATCH_CHANNELS, PATCH_SIZE_PX, encode_relative_depth

__all__ = ["top_candidates", "extract_patches"]

_POOL = 4000  # best pixels considered before spacing them out


def top_candidates(maps: ScoreMaps, count: int, separation_px: float) -> np.ndarray:
    """(K, 2) full-image (u, v) of the best pixels, at least `separation_px` apart, best first."""
    score = maps.geometric
    flat = score.ravel()
    on_leaf = np.flatnonzero(flat > 0)
    if on_leaf.size == 0:
        return np.zeros((0, 2), np.int32)
    pool = on_leaf[np.argsort(-flat[on_leaf], kind="stable")[:_POOL]]
    ys, xs = np.divmod(pool, score.shape[1])
    pts = np.stack([xs, ys], axis=1).astype(np.float32)
    chosen: list[int] = []
    alive = np.ones(len(pool), bool)
    sep2 = separation_px * separation_px
    for i in range(len(pool)):
        if not alive[i]:
            continue
        chosen.append(i)
        if len(chosen) == count:
            break
        d2 = np.sum((pts - pts[i]) ** 2, axis=1)
        alive &= d2 >= sep2
    out = pts[chosen].astype(np.int32)
    out[:, 0] += maps.x0
    out[:, 1] += maps.y0
    return out


def extract_patches(maps: ScoreMaps, pixels: np.ndarray, calib: StereoCalibration, footprint_m: float) -> np.ndarray:
    """[K, 9, 32, 32] float32 patches (channel order PATCH_CHANNELS) centred on `pixels`."""
    n = len(pixels)
    out = np.zeros((n, len(PATCH_CHANNELS), PATCH_SIZE_PX, PATCH_SIZE_PX), np.float32)
    if n == 0:
        return out
    known = maps.mask & np.isfinite(maps.depth_m)
    z_fill = float(np.median(maps.depth_m[known])) if known.any() else 0.4
    depth = np.where(np.isfinite(maps.depth_m), maps.depth_m, np.nan).astype(np.float32)
    stack = np.dstack([maps.mask.astype(np.float32)] + [maps.maps[name] for name in MAP_NAMES])
    h, w = maps.mask.shape
    grid = (np.arange(PATCH_SIZE_PX, dtype=np.float32) + 0.5) / PATCH_SIZE_PX - 0.5
    for k, (u, v) in enumerate(pixels):
        cu, cv_ = float(u - maps.x0), float(v - maps.y0)
        z_c = depth[int(cv_), int(cu)] if 0 <= int(cv_) < h and 0 <= int(cu) < w else np.nan
        z_c = z_c if np.isfinite(z_c) else z_fill
        side_px = footprint_m * calib.fx / z_c
        map_x = np.broadcast_to(cu + grid[None, :] * side_px, (PATCH_SIZE_PX, PATCH_SIZE_PX)).astype(np.float32)
        map_y = np.broadcast_to(cv_ + grid[:, None] * side_px, (PATCH_SIZE_PX, PATCH_SIZE_PX)).astype(np.float32)
        # Nearest sampling: masks stay binary and no NaN leaks into neighbours.
        sampled = [cv2.remap(stack[..., c], map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=0) for c in range(stack.shape[2])]
        d = cv2.remap(depth, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
        out[k, 0] = encode_relative_depth(d, z_c)
        out[k, 1:] = np.stack(sampled)
    return out

# The patch layout is the model's contract: fail at import, not with silently shuffled channels.
assert ("depth", "mask", *MAP_NAMES) == PATCH_CHANNELS, "patch channels and score maps disagree"
