"""LeafScene: what perception hands to grasp — per-pixel maps plus per-leaf 3D properties.

Perception and grasp never import each other; they meet here. The per-leaf properties are a
pydantic model (they travel as the wire header); the maps are numpy arrays (raw wire arrays).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.calibration import StereoCalibration

__all__ = ["LeafProperties", "CameraPose", "SceneInfo", "LeafScene"]


class LeafProperties(BaseModel):
    """One leaf instance's 3D model (camera frame, metres unless the name says otherwise)."""

    model_config = ConfigDict(frozen=True)

    id: int = Field(ge=1, description="instance id, the value of this leaf in the label image")
    pixels: int
    valid_depth_pixels: int
    centroid_px: tuple[float, float]
    centroid_m: tuple[float, float, float]
    mean_distance_m: float
    area_cm2: float
    normal: tuple[float, float, float] = Field(description="plane-fit unit normal, pointing at the camera")
    plane_residual_mm: float = Field(description="RMS distance of the leaf's points to its plane")
    occlusion_ratio: float = Field(ge=0.0, le=1.0, description="share of mask pixels without depth")
    touches_border: bool
    clearance_px: float = Field(description="centroid to the nearest pixel of another leaf (SDF of the others)")
    extent_px: float = Field(description="centroid to the farthest pixel of this leaf's own outline")
    axis_angle_rad: float = Field(description="image angle of the leaf's principal (midrib) axis")
    bbox_px: tuple[int, int, int, int] = Field(description="x0, y0, x1, y1 (exclusive)")


class CameraPose(BaseModel):
    """Where the left camera was in the gantry frame when the pair was taken."""

    model_config = ConfigDict(frozen=True)

    x_m: float
    y_m: float
    z_m: float
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0


class SceneInfo(BaseModel):
    """The header of a LeafScene message."""

    SCHEMA: ClassVar[str] = "leafgrasp.scene/1"

    scene_id: str
    cycle_id: str | None = None
    plant_id: str | None = None
    calibration: StereoCalibration
    camera_pose: CameraPose | None = None
    leaves: list[LeafProperties]
    depth_backend: str
    segmentation_backend: str
    timing_ms: dict[str, float] = Field(default_factory=dict)


@dataclass
class LeafScene:
    """Perception output: the header plus full-resolution maps of the left rectified image."""

    info: SceneInfo
    depth_m: np.ndarray  # float32 (H, W), NaN where unknown
    labels: np.ndarray  # uint16 (H, W), 0 background, 1..N leaf ids
    stem_mask: np.ndarray  # bool (H, W), detected stems and petioles
    left_bgr: np.ndarray | None = None  # uint8 (H, W, 3), for pictures only
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def leaves(self) -> list[LeafProperties]:
        return self.info.leaves

    def leaf(self, leaf_id: int) -> LeafProperties:
        for leaf in self.info.leaves:
            if leaf.id == leaf_id:
                return leaf
        raise KeyError(leaf_id)

    def arrays(self) -> dict[str, np.ndarray]:
        """The maps as wire arrays (the image only when present)."""
        out = {"depth_m": self.depth_m, "labels": self.labels, "stem_mask": self.stem_mask}
        if self.left_bgr is not None:
            out["left_bgr"] = self.left_bgr
        return out
