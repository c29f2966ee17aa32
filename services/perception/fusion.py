"""Fuse depth and leaf instances into per-leaf 3D models (paper §3.2.4) and the scene's SDF.

Per leaf: 3D points (camera frame), centroid, metric area, plane-fit normal and residual,
occlusion ratio (mask pixels without depth), border contact, clearance to the other leaves and
the leaf's own extent (the two distances the clutter score uses), principal axis.
"""

from __future__ import annotations

import cv2
import numpy as np

from shared.calibration import StereoCalibration
from shared.scene import LeafProperties

__all__ = ["leaf_points", "fit_plane", "leaf_properties", "signed_distance_field", "BORDER_MARGIN_PX"]

BORDER_MARGIN_PX = 2
_MAX_FIT_POINTS = 4000


def leaf_points(depth_m: np.ndarray, mask: np.ndarray, calib: StereoCalibration) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N, 3) of the mask's pixels with known depth, and their pixel coords (N, 2)."""
    ys, xs = np.nonzero(mask & np.isfinite(depth_m))
    z = depth_m[ys, xs].astype(np.float64)
    x = (xs - calib.cx) * z / calib.fx
    y = (ys - calib.cy) * z / calib.fy
    return np.stack([x, y, z], axis=1), np.stack([xs, ys], axis=1)


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares plane through points: (centroid, unit normal facing the camera, RMS residual m)."""
    centroid = points.mean(axis=0)
    centred = points - centroid
    # The smallest singular vector of the centred cloud is the plane normal.
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    normal = vt[-1]
    if normal[2] > 0:  # camera looks along +Z; a visible surface faces -Z
        normal = -normal
    residual = float(np.sqrt(np.mean((centred @ normal) ** 2)))
    return centroid, normal, residual


def signed_distance_field(vegetation: np.ndarray) -> np.ndarray:
    """Pixels to the vegetation boundary: positive in free space, negative inside leaves (float32)."""
    veg = vegetation.astype(np.uint8)
    outside = cv2.distanceTransform(1 - veg, cv2.DIST_L2, 5)
    inside = cv2.distanceTransform(veg, cv2.DIST_L2, 5)
    return (outside - inside).astype(np.float32)


def _contours(mask: np.ndarray) -> np.ndarray:
    found, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not found:
        return np.zeros((0, 2), np.float32)
    return np.concatenate([c.reshape(-1, 2) for c in found]).astype(np.float32)


def _bounding_boxes(labels: np.ndarray, n: int) -> np.ndarray:
    """(n+1, 4) x0, y0, x1, y1 (exclusive) of every label in one pass; rows of absent labels are empty."""
    ys, xs = np.nonzero(labels)
    lab = labels[ys, xs].astype(np.int64)
    box = np.zeros((n + 1, 4), np.int64)
    box[:, 0], box[:, 1] = labels.shape[1], labels.shape[0]
    np.minimum.at(box[:, 0], lab, xs)
    np.minimum.at(box[:, 1], lab, ys)
    np.maximum.at(box[:, 2], lab, xs + 1)
    np.maximum.at(box[:, 3], lab, ys + 1)
    return box


def leaf_properties(
    labels: np.ndarray, depth_m: np.ndarray, calib: StereoCalibration, *, to_full: float = 1.0, rng_seed: int = 0,
    full_counts: np.ndarray | None = None,
) -> list[LeafProperties]:
    """The 3D model of every instance in `labels` (leaves with no usable depth are dropped).

    `labels`, `depth_m` and `calib` may be at a working scale; pixel quantities are reported in
    the full-resolution image, `to_full` times the working scale's; `full_counts` (pixels per
    label at full resolution) makes the pixel counts exact.
    """
    h, w = labels.shape
    n = int(labels.max()) if labels.size else 0
    if n == 0:
        return []
    counts = np.bincount(labels.ravel(), minlength=n + 1)
    ids = [i for i in range(1, n + 1) if counts[i]]
    rng = np.random.default_rng(rng_seed)
    all_boxes = _bounding_boxes(labels, n)
    boundaries: dict[int, np.ndarray] = {}
    for leaf_id in ids:
        x0, y0, x1, y1 = (int(v) for v in all_boxes[leaf_id])
        boundaries[leaf_id] = _contours(labels[y0:y1, x0:x1] == leaf_id) + np.array([x0, y0], np.float32)
    out: list[LeafProperties] = []
    margin = BORDER_MARGIN_PX / to_full
    px2 = to_full * to_full
    for leaf_id in ids:
        x0, y0, x1, y1 = (int(v) for v in all_boxes[leaf_id])
        sub_mask = labels[y0:y1, x0:x1] == leaf_id
        sub_depth = depth_m[y0:y1, x0:x1]
        n_pixels = int(counts[leaf_id])
        pts, _ = leaf_points(sub_depth, sub_mask, calib.model_copy(update={"cx": calib.cx - x0, "cy": calib.cy - y0}))
        if len(pts) < 10:
            continue
        fit_pts = pts if len(pts) <= _MAX_FIT_POINTS else pts[rng.choice(len(pts), _MAX_FIT_POINTS, replace=False)]
        _, normal, residual = fit_plane(fit_pts)
        # A pixel's solid angle is (1/fx)(1/fy)·(z/r)³; on a surface at range r whose normal makes
        # cosine c with the ray that is r²/c of area, i.e. z²/(fx·fy)·(z/r)/c.
        z = pts[:, 2]
        r = np.linalg.norm(pts, axis=1)
        cos_tilt = np.clip(np.abs((pts / r[:, None]) @ normal), 0.2, 1.0)
        pixel_area = z * z / (calib.fx * calib.fy) * (z / r) / cos_tilt
        area_m2 = float(np.sum(pixel_area)) * n_pixels / len(pts)
        # The centroid is the area-weighted mean: on a tilted leaf the near side has fewer pixels.
        centroid = (pts * pixel_area[:, None]).sum(axis=0) / float(pixel_area.sum())
        ys, xs = np.nonzero(sub_mask)
        cx_px, cy_px = float(xs.mean() + x0), float(ys.mean() + y0)
        centre = np.array([cx_px, cy_px], np.float32)
        own = boundaries[leaf_id]
        extent = float(np.max(np.hypot(*(own - centre).T))) if len(own) else 0.0
        others = [boundaries[o] for o in ids if o != leaf_id and len(boundaries[o])]
        clearance = float(np.min(np.hypot(*(np.concatenate(others) - centre).T))) if others else float(np.hypot(w, h))
        cov = np.cov(np.stack([xs, ys]).astype(np.float64))
        evals, evecs = np.linalg.eigh(cov)
        major = evecs[:, int(np.argmax(evals))]
        touches = bool(x0 < margin or y0 < margin or x1 > w - margin or y1 > h - margin)
        out.append(
            LeafProperties(
                id=leaf_id,
                pixels=int(full_counts[leaf_id]) if full_counts is not None else int(round(n_pixels * px2)),
                valid_depth_pixels=int(round(len(pts) * px2)),
                centroid_px=((cx_px + 0.5) * to_full - 0.5, (cy_px + 0.5) * to_full - 0.5),
                centroid_m=(float(centroid[0]), float(centroid[1]), float(centroid[2])),
                mean_distance_m=float(np.mean(np.linalg.norm(pts, axis=1))),
                area_cm2=area_m2 * 1e4,
                normal=(float(normal[0]), float(normal[1]), float(normal[2])),
                plane_residual_mm=residual * 1000.0,
                occlusion_ratio=float(1.0 - len(pts) / n_pixels),
                touches_border=touches,
                clearance_px=clearance * to_full,
                extent_px=extent * to_full,
                axis_angle_rad=float(np.arctan2(major[1], major[0])),
                bbox_px=(int(x0 * to_full), int(y0 * to_full), int(np.ceil(x1 * to_full)), int(np.ceil(y1 * to_full))),
            )
        )
    return out
