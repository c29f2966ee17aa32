"""The plain classical baseline a user would write instead of LeafGrasp (Table 2's extra row).

Independent of our perception and planner on purpose: OpenCV SGBM with its documented
settings scaled to the pair, an excess-green (2G − R − B) mask thresholded by Otsu, leaves split
where the depth steps, and the most inward point (distance-transform maximum) of the most
isolated large leaf. Only the calibration numbers are shared.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.calibration import StereoCalibration

__all__ = ["BaselineConfig", "BaselineResult", "plan_baseline", "excess_green_mask", "split_at_depth_steps"]


class BaselineConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    scale: float = Field(0.5, gt=0, le=1, description="SGBM at half resolution: what keeps 1440×1080 usable")
    block_size: int = Field(5, ge=1, description="SGBM block; P1 = 8·3·b², P2 = 32·3·b² as OpenCV's docs say")
    near_m: float = Field(0.2, gt=0, description="nearest working distance: sets numDisparities")
    depth_step_m: float = Field(0.008, gt=0, description="a neighbour depth jump above this splits leaves")
    min_leaf_area_cm2: float = Field(4.0, ge=0, description="smaller green blobs are not leaves to grasp")
    ring_px: int = Field(6, ge=1, description="isolation = free share of this ring around the leaf (scaled px)")


@dataclass
class BaselineResult:
    status: str  # "ok" | "no_target"
    pixel: tuple[float, float] | None = None  # full-resolution (u, v)
    point_m: tuple[float, float, float] | None = None  # camera frame
    leaves: int = 0
    timing_ms: dict[str, float] = field(default_factory=dict)


def _sgbm_depth(left: np.ndarray, right: np.ndarray, calib: StereoCalibration, cfg: BaselineConfig) -> np.ndarray:
    fx, doffs = calib.fx * cfg.scale, calib.doffs_px * cfg.scale
    max_disp = fx * calib.baseline_m / cfg.near_m - doffs
    num = int(16 * math.ceil(max(max_disp, 16) / 16))
    b = cfg.block_size
    sgbm = cv2.StereoSGBM.create(minDisparity=0, numDisparities=num, blockSize=b, P1=8 * 3 * b * b,
                                 P2=32 * 3 * b * b)
    disp = sgbm.compute(left, right).astype(np.float32) / 16.0
    with np.errstate(divide="ignore"):
        depth = (fx * calib.baseline_m / (disp + doffs)).astype(np.float32)
    depth[disp <= 0] = np.nan
    return depth


def excess_green_mask(bgr: np.ndarray) -> np.ndarray:
    """ExG = 2G − R − B, thresholded by Otsu (and never below 0): the classic vegetation mask."""
    b, g, r = (bgr[..., i].astype(np.int16) for i in range(3))
    exg = np.clip(2 * g - r - b, 0, 255).astype(np.uint8)
    _, mask = cv2.threshold(exg, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0


def split_at_depth_steps(mask: np.ndarray, depth_m: np.ndarray, step_m: float) -> tuple[int, np.ndarray]:
    """Connected components of `mask` after removing pixels without depth or at a depth step."""
    # Unknown depth is a step to everything (a far sentinel keeps the differences finite).
    z = np.where(np.isfinite(depth_m), depth_m, 1e3)
    step = np.zeros(mask.shape, bool)
    dx = np.abs(np.diff(z, axis=1)) > step_m
    dy = np.abs(np.diff(z, axis=0)) > step_m
    step[:, 1:] |= dx
    step[:, :-1] |= dx
    step[1:, :] |= dy
    step[:-1, :] |= dy
    keep = mask & np.isfinite(depth_m) & ~step
    n, labels = cv2.connectedComponents(keep.astype(np.uint8), connectivity=4)
    return n - 1, labels


def plan_baseline(left_bgr: np.ndarray, right_bgr: np.ndarray, calib: StereoCalibration,
                  config: BaselineConfig | None = None) -> BaselineResult:
    """Pair → grasp pixel and camera-frame point, timed end to end (ms)."""
    cfg = config or BaselineConfig()
    t0 = time.perf_counter()
    size = (round(calib.width * cfg.scale), round(calib.height * cfg.scale))
    left = cv2.resize(left_bgr, size, interpolation=cv2.INTER_AREA) if cfg.scale != 1 else left_bgr
    right = cv2.resize(right_bgr, size, interpolation=cv2.INTER_AREA) if cfg.scale != 1 else right_bgr
    depth = _sgbm_depth(left, right, calib, cfg)
    t1 = time.perf_counter()
    green = excess_green_mask(left)
    n, labels = split_at_depth_steps(green, depth, cfg.depth_step_m)
    fx = calib.fx * cfg.scale
    best: tuple[float, int, int] | None = None  # (isolation, area px, id)
    if n:
        counts = np.bincount(labels.ravel(), minlength=n + 1)
        z_sum = np.bincount(labels.ravel(), weights=np.nan_to_num(depth, nan=0.0).ravel(), minlength=n + 1)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.ring_px + 1, 2 * cfg.ring_px + 1))
        for i in np.flatnonzero(counts[1:]) + 1:
            z_mean = z_sum[i] / counts[i]
            area_cm2 = counts[i] * (z_mean / fx) ** 2 * 1e4
            if area_cm2 < cfg.min_leaf_area_cm2:
                continue
            ys, xs = np.nonzero(labels == i)
            y0, y1 = max(0, ys.min() - cfg.ring_px), min(labels.shape[0], ys.max() + cfg.ring_px + 1)
            x0, x1 = max(0, xs.min() - cfg.ring_px), min(labels.shape[1], xs.max() + cfg.ring_px + 1)
            own = (labels[y0:y1, x0:x1] == i).astype(np.uint8)
            ring = (cv2.dilate(own, kernel) > 0) & (own == 0)
            isolation = 1.0 - float(green[y0:y1, x0:x1][ring].mean()) if ring.any() else 1.0
            key = (isolation, int(counts[i]), int(i))
            if best is None or key[:2] > best[:2]:
                best = key
    result = BaselineResult("no_target", leaves=n)
    if best is not None:
        own = (labels == best[2]).astype(np.uint8)
        inward = cv2.distanceTransform(own, cv2.DIST_L2, 5)
        v, u = np.unravel_index(int(np.argmax(inward)), inward.shape)
        win = depth[max(0, v - 3): v + 4, max(0, u - 3): u + 4][own[max(0, v - 3): v + 4, max(0, u - 3): u + 4] > 0]
        win = win[np.isfinite(win)]
        z = float(np.median(win)) if win.size else float("nan")
        uf, vf = (u + 0.5) / cfg.scale - 0.5, (v + 0.5) / cfg.scale - 0.5
        result = BaselineResult("ok", (float(uf), float(vf)),
                                ((uf - calib.cx) * z / calib.fx, (vf - calib.cy) * z / calib.fy, z), n)
    t2 = time.perf_counter()
    result.timing_ms = {"depth": (t1 - t0) * 1000, "grasp": (t2 - t1) * 1000, "total": (t2 - t0) * 1000}
    return result
