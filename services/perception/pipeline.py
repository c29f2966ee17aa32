"""Perception pipeline: rectified (or rectifiable) stereo pair → LeafScene with timings."""

from __future__ import annotations

import time
import uuid

import cv2
import numpy as np
from pydantic import BaseModel, Field

from services.perception.depth import DepthConfig, make_depth_backend
from services.perception.fusion import leaf_properties
from services.perception.leaf_depth_fill import FILLED_MASK_KEY, LeafDepthFillConfig, fill_leaf_depth
from services.perception.segmentation import SegmentationConfig
from services.perception.segmenters import make_segmenter
from shared.calibration import Rectifier, StereoCalibration
from shared.errors import BadInput
from shared.scene import CameraPose, LeafScene, SceneInfo

__all__ = ["PerceptionConfig", "Perception"]


class PerceptionConfig(BaseModel):
    depth: DepthConfig = Field(default_factory=DepthConfig)  # type: ignore[arg-type]
    segmentation: SegmentationConfig = Field(default_factory=SegmentationConfig)  # type: ignore[arg-type]
    fill: LeafDepthFillConfig = Field(default_factory=LeafDepthFillConfig)  # type: ignore[arg-type]


def _check_image(name: str, img: np.ndarray) -> None:
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim not in (2, 3) or img.size == 0:
        raise BadInput(f"{name} image must be a non-empty 8-bit image", code="bad_image")


class Perception:
    """Owns the configured depth and segmentation backends (model files load here, at start-up)."""

    def __init__(self, config: PerceptionConfig | None = None) -> None:
        self.config = config or PerceptionConfig()
        self.depth = make_depth_backend(self.config.depth)
        self.segmenter = make_segmenter(self.config.segmentation)

    def perceive(
        self,
        left_bgr: np.ndarray,
        right_bgr: np.ndarray,
        calibration: StereoCalibration | Rectifier,
        *,
        scene_id: str | None = None,
        cycle_id: str | None = None,
        plant_id: str | None = None,
        camera_pose: CameraPose | None = None,
    ) -> LeafScene:
        _check_image("left", left_bgr)
        _check_image("right", right_bgr)
        timing: dict[str, float] = {}
        t0 = time.perf_counter()
        if isinstance(calibration, Rectifier):
            calib = calibration.calibration
            if left_bgr.shape[:2] != (calib.height, calib.width) or right_bgr.shape[:2] != (calib.height, calib.width):
                raise BadInput(f"images must be {calib.width}x{calib.height} as the calibration says",
                               code="size_mismatch")
            left_bgr, right_bgr = calibration.rectify(left_bgr, right_bgr)
            timing["rectify"] = (time.perf_counter() - t0) * 1000
        else:
            calib = calibration
        if left_bgr.ndim == 2:
            left_bgr = cv2.cvtColor(left_bgr, cv2.COLOR_GRAY2BGR)
            right_bgr = cv2.cvtColor(right_bgr, cv2.COLOR_GRAY2BGR)
        t1 = time.perf_counter()
        disparity = self.depth.disparity(left_bgr, right_bgr, calib)
        depth_m = calib.depth_from_disparity(disparity)
        t2 = time.perf_counter()
        seg = self.segmenter.segment(left_bgr, depth_m, calib.fx)
        t3 = time.perf_counter()
        small = depth_small = None
        if seg.labels_small is not None and seg.scale != 1.0:
            small = seg.labels_small
            depth_small = cv2.resize(depth_m, (small.shape[1], small.shape[0]), interpolation=cv2.INTER_NEAREST)
            n = int(seg.labels.max())
            counts = np.bincount(seg.labels.ravel(), minlength=n + 1)
            leaves = leaf_properties(small, depth_small, calib.scaled(seg.scale), to_full=1.0 / seg.scale,
                                     full_counts=counts)
        else:
            leaves = leaf_properties(seg.labels, depth_m, calib)
        t4 = time.perf_counter()
        labels = seg.labels
        present = int(labels.max()) if labels.size else 0
        if len(leaves) != present:
            # Instances without usable depth have no 3D model: they are not leaves to plan on.
            lut = np.zeros(present + 1, np.uint16)
            for leaf in leaves:
                lut[leaf.id] = leaf.id
            labels = lut[labels]
            small = lut[small] if small is not None else None
        t5 = time.perf_counter()
        # The leaves' 3D models above are from measured depth only (occlusion_ratio says how much of
        # each was measured); the fill completes the depth map the planner reads, and marks it.
        extras: dict[str, np.ndarray] = {}
        if self.config.fill.enabled:
            filled = fill_leaf_depth(depth_m, labels, calib, self.config.fill, work_labels=small,
                                     work_depth_m=depth_small, work_scale=seg.scale if small is not None else 1.0,
                                     boxes_px={leaf.id: leaf.bbox_px for leaf in leaves}, in_place=True)  # depth_m is this call's own array
            depth_m = filled.depth_m
            extras[FILLED_MASK_KEY] = filled.filled
        t6 = time.perf_counter()
        timing.update(depth=(t2 - t1) * 1000, segmentation=(t3 - t2) * 1000, fusion=(t4 - t3) * 1000,
                      depth_fill=(t6 - t5) * 1000)
        timing["total"] = (t6 - t0) * 1000
        info = SceneInfo(
            scene_id=scene_id or uuid.uuid4().hex[:12],
            cycle_id=cycle_id,
            plant_id=plant_id,
            calibration=calib,
            camera_pose=camera_pose,
            leaves=leaves,
            depth_backend=self.depth.name,
            segmentation_backend=self.segmenter.name,
            timing_ms=timing,
        )
        return LeafScene(info, depth_m, labels, seg.stem_mask, left_bgr, extras)
