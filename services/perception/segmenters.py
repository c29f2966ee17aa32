"""Choosing the segmentation backend that `SegmentationConfig.backend` names."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from services.perception.learned_segmentation import LearnedSegmenter
from services.perception.segmentation import (
    ClassicalSegmenter,
    Segmentation,
    SegmentationConfig,
    Segmenter,
    YoloOnnxSegmenter,
)

__all__ = ["CascadeSegmenter", "make_segmenter", "largest_leaf_cm2"]


def largest_leaf_cm2(seg: Segmentation, depth_m: np.ndarray, fx_px: float, enough_cm2: float = np.inf) -> float:
    """The largest instance's area in cm², each pixel at its instance's median depth (0 when none);
    instances are measured largest first and the search stops at one of `enough_cm2`."""
    labels = seg.labels_small if seg.labels_small is not None else seg.labels
    n = int(labels.max()) if labels.size else 0
    if n == 0:
        return 0.0
    fx = fx_px * labels.shape[1] / depth_m.shape[1]  # at the labels' scale
    if labels.shape != depth_m.shape:
        depth_m = cv2.resize(depth_m, (labels.shape[1], labels.shape[0]), interpolation=cv2.INTER_NEAREST)
    known = np.isfinite(depth_m) & (labels > 0)
    counts = np.bincount(labels.ravel(), minlength=n + 1)
    best = 0.0
    for leaf_id in np.argsort(-counts[1:], kind="stable") + 1:
        if counts[leaf_id] == 0:
            break
        z = depth_m[known & (labels == leaf_id)]
        if z.size:
            best = max(best, float(counts[leaf_id]) * (float(np.median(z)) * 100.0 / fx) ** 2)
            if best >= enough_cm2:  # the common case: the largest leaf decides it on its own
                break
    return best


class CascadeSegmenter(Segmenter):
    """The classical segmenter, and the learned one only where classical finds no leaf the planner
    could use: the colour test misses purple-tinged and pale plants entirely, the learned segmenter
    sees them but also calls wood, tray rims and labels leaves on real imagery (BENCHMARKS.md), so
    it is trusted only when the alternative is no leaf at all."""

    name = "cascade"

    def __init__(self, config: SegmentationConfig) -> None:
        self.config = config
        self.classical = ClassicalSegmenter(config)
        self.learned = LearnedSegmenter(config)
        self.fallbacks = 0  # scenes the learned segmenter answered

    def segment(self, left_bgr: np.ndarray, depth_m: np.ndarray, fx_px: float) -> Segmentation:
        seg = self.classical.segment(left_bgr, depth_m, fx_px)
        need_cm2 = self.config.cascade_min_leaf_cm2
        if largest_leaf_cm2(seg, depth_m, fx_px, enough_cm2=need_cm2) >= need_cm2:
            return seg
        self.fallbacks += 1
        learned = self.learned.segment(left_bgr, depth_m, fx_px)
        # The learned model's stem map is weak (it marks almost none on compound scenes 22012 and
        # 22020, whose rachises classical finds): keep classical's stems wherever the learned
        # segmenter sees no leaf.
        stems = (learned.stem_mask | seg.stem_mask) & (learned.labels == 0)
        return replace(learned, stem_mask=stems)


def make_segmenter(config: SegmentationConfig) -> Segmenter:
    if config.backend == "yolo_onnx":
        return YoloOnnxSegmenter(config)
    if config.backend == "learned":
        return LearnedSegmenter(config)
    if config.backend == "cascade":
        return CascadeSegmenter(config)
    return ClassicalSegmenter(config)
