"""Leaf selection (paper §3.3.1): clutter, distance and visibility scores, weighted sum, Pareto front."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from services.grasp.config import GraspConfig
from services.grasp.score_maps import lamina_edge_distance_px
from shared.calibration import StereoCalibration
from shared.scene import LeafProperties

__all__ = ["LeafScore", "score_leaves", "pareto_front", "eligible", "graspable_area_mm2", "leaf_solidity"]


@dataclass(frozen=True)
class LeafScore:
    leaf: LeafProperties
    clutter: float
    distance: float
    visibility: float
    total: float


def eligible(leaf: LeafProperties, config: GraspConfig, approach_cam: np.ndarray) -> bool:
    """Big enough to grip, with enough known depth to plan on, and not too steep to descend onto."""
    cos_tilt = abs(float(np.dot(leaf.normal, approach_cam)))
    return bool(leaf.area_cm2 >= config.min_leaf_area_cm2 and leaf.occlusion_ratio <= config.max_leaf_occlusion
            and cos_tilt >= np.cos(np.radians(config.max_leaf_tilt_deg)))


def score_leaves(leaves: list[LeafProperties], calib: StereoCalibration, config: GraspConfig) -> list[LeafScore]:
    """Scores of every leaf, best first. An ablated term keeps its value but weighs nothing."""
    w = config.leaf_weights
    w_c = w.clutter if config.uses("clutter") else 0.0
    w_d = w.distance if config.uses("distance") else 0.0
    w_v = w.visibility if config.uses("visibility") else 0.0
    centre = np.array([(calib.width - 1) / 2, (calib.height - 1) / 2])
    d_max = float(np.hypot(*centre))
    out = []
    for leaf in leaves:
        # Clutter: the SDF of the other leaves at this leaf's centroid against the leaf's own reach.
        clutter = leaf.clearance_px / max(leaf.clearance_px + leaf.extent_px, 1e-9)
        distance = float(np.exp(-leaf.mean_distance_m / config.distance_scale_m))
        d_center = float(np.hypot(*(np.asarray(leaf.centroid_px) - centre)))
        visibility = 0.0 if leaf.touches_border else 1.0 - d_center / d_max
        total = w_c * clutter + w_d * distance + w_v * visibility
        out.append(LeafScore(leaf, clutter, distance, visibility, total))
    out.sort(key=lambda s: (-s.total, s.leaf.id))
    return out


def pareto_front(scores: list[LeafScore]) -> list[int]:
    """Ids of leaves no other leaf beats on all three objectives (the weighted-sum pick is among them)."""
    if not scores:
        return []
    objs = np.array([[s.clutter, s.distance, s.visibility] for s in scores])
    # Every pair at once: [j, i] says leaf j is at least as good as leaf i on every objective and
    # better on one (the per-leaf loop's test, for all leaves in one broadcast).
    at_least = np.all(objs[:, None, :] >= objs[None, :, :], axis=2)
    better = np.any(objs[:, None, :] > objs[None, :, :], axis=2)
    dominated = np.any(at_least & better, axis=0)
    return sorted(s.leaf.id for s, d in zip(scores, dominated, strict=True) if not d)


def _reduced_crop(labels: np.ndarray, leaf: LeafProperties, max_side_px: int) -> tuple[np.ndarray, int]:
    """`leaf`'s mask over its bounding box, every `step`-th pixel so that no side exceeds
    `max_side_px` (only the pixels measured are compared), and that step."""
    x0, y0, x1, y1 = leaf.bbox_px
    side = max(min(y1, labels.shape[0]) - y0, min(x1, labels.shape[1]) - x0)
    step = max(1, int(np.ceil(side / max_side_px)))
    crop: np.ndarray = labels[y0:y1:step, x0:x1:step] == leaf.id
    return crop, step


def graspable_area_mm2(labels: np.ndarray, leaf: LeafProperties, calib: StereoCalibration, margin_mm: float,
                       *, max_side_px: int = 160) -> float:
    """Lamina of `leaf` (mm², at its mean depth) at least `margin_mm` inside its outline: where the
    needle array, the positioning error and the pads' tissue fit. The deepest point alone says a
    point exists; this says how much room a leaf offers (a leaflet 20 mm wide has almost none).

    Measured on the leaf's crop at most `max_side_px` on a side (the area is a ranking input, a few
    percent of resolution do not matter; the planner measures its chosen point at full resolution).
    """
    small, step = _reduced_crop(labels, leaf, max_side_px)
    if not small.any():
        return 0.0
    dist_px = lamina_edge_distance_px(small)
    mm_per_px = step * leaf.mean_distance_m * 1000.0 / calib.fx
    return float(np.count_nonzero(small & (dist_px * mm_per_px >= margin_mm)) * mm_per_px * mm_per_px)


def leaf_solidity(labels: np.ndarray, leaf: LeafProperties, calib: StereoCalibration, close_mm: float,
                  *, max_side_px: int = 160) -> float:
    """Area over convex-hull area of `leaf`'s outline, its teeth closed over (`close_mm` on the leaf):
    1 for a convex lamina. A leaflet of a compound leaf is convex once its serration is closed;
    two or three leaflets the segmentation merged into one instance are not (the notches where
    their outlines cross). On the compound validation twin the instances the planner picked that
    cover two or more true leaflets measured 0.71–0.93, single leaflets 0.82–0.97 (mostly ≥ 0.88).

    Measured on the same reduced crop as `graspable_area_mm2` (a ranking input).
    """
    crop, step = _reduced_crop(labels, leaf, max_side_px)
    mask: np.ndarray = crop.astype(np.uint8)
    if not mask.any():
        return 0.0
    r_px = int(round(close_mm * calib.fx / (leaf.mean_distance_m * 1000.0) / step))
    if r_px > 0:  # padded first: the closing must not glue the outline to the crop's border
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r_px + 1, 2 * r_px + 1))
        mask = cv2.morphologyEx(cv2.copyMakeBorder(mask, r_px, r_px, r_px, r_px, cv2.BORDER_CONSTANT, value=0),
                                cv2.MORPH_CLOSE, disk)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    outline = max(contours, key=cv2.contourArea)
    hull_area = float(cv2.contourArea(cv2.convexHull(outline)))
    return float(cv2.contourArea(outline)) / hull_area if hull_area > 0 else 0.0
