"""LeafScene: what perception hands to grasp — per-pixel maps plus per-leaf 3D properties.

Perception and grasp never import each other; they meet here. The per-leaf properties are a
pydantic model (they travel as the wire header); the maps are numpy arrays (raw wire arrays).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.calibration import StereoCalibration

__all__ = ["LeafProperties", "CameraPose", "SceneInfo", "LeafScene", "rotation_rpy_deg", "rpy_deg_from_rotation",
           "DEPTH_FILLED"]

# `LeafScene.extras` key of the depth-fill mask: bool (H, W), True where `depth_m` is predicted from
# the leaf's fitted surface (services/perception/leaf_depth_fill.py), not measured by stereo.
DEPTH_FILLED = "depth_filled"


def rotation_rpy_deg(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """R = Rz(yaw) · Ry(pitch) · Rx(roll): roll, pitch, yaw about the fixed X, Y, Z axes.

    The one convention for poses in the gantry frame (motion's kinematics, grasp's approach).
    """
    r, p, y = (math.radians(v) for v in (roll_deg, pitch_deg, yaw_deg))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    result: np.ndarray = rz @ ry @ rx
    return result


def rpy_deg_from_rotation(rot: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in degrees with R = Rz(yaw)·Ry(pitch)·Rx(roll): the inverse of rotation_rpy_deg."""
    r = np.asarray(rot, dtype=float)
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    if abs(r[2, 0]) < 1.0 - 1e-9:
        roll = math.atan2(r[2, 1], r[2, 2])
        yaw = math.atan2(r[1, 0], r[0, 0])
    else:  # gimbal lock: only yaw ± roll is defined; put it all in yaw
        roll = 0.0
        yaw = math.atan2(-r[0, 1], r[1, 1])
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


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

    @classmethod
    def from_rotation(cls, rotation: np.ndarray, position_m: np.ndarray) -> CameraPose:
        """The pose whose rotation (camera → gantry) and position are these."""
        roll, pitch, yaw = rpy_deg_from_rotation(rotation)
        t = np.asarray(position_m, dtype=float)
        return cls(x_m=float(t[0]), y_m=float(t[1]), z_m=float(t[2]), roll_deg=roll, pitch_deg=pitch, yaw_deg=yaw)

    def rotation(self) -> np.ndarray:
        """Camera frame → gantry frame (a downward camera has roll 180°)."""
        return rotation_rpy_deg(self.roll_deg, self.pitch_deg, self.yaw_deg)

    def down_in_camera(self) -> np.ndarray:
        """The gantry's vertical descent direction (−Z) expressed in the camera frame."""
        down: np.ndarray = self.rotation().T @ np.array([0.0, 0.0, -1.0])
        return down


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

    def approach_in_camera(self) -> np.ndarray:
        """Unit vertical descent direction in the camera frame (the optical axis when no pose is known)."""
        if self.camera_pose is None:
            return np.array([0.0, 0.0, 1.0])
        down = self.camera_pose.down_in_camera()
        unit: np.ndarray = down / np.linalg.norm(down)
        return unit


@dataclass
class LeafScene:
    """Perception output: the header plus full-resolution maps of the left rectified image."""

    info: SceneInfo
    depth_m: np.ndarray  # float32 (H, W), NaN where unknown
    labels: np.ndarray  # uint16 (H, W), 0 background, 1..N leaf ids
    stem_mask: np.ndarray  # bool (H, W), detected stems and petioles
    left_bgr: np.ndarray | None = None  # uint8 (H, W, 3), for pictures only
    # Further maps, by name: DEPTH_FILLED (travels on the wire with the scene when present).
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def depth_filled(self) -> np.ndarray | None:
        """Where `depth_m` is filled, not measured (None: nothing was filled, every depth is stereo's)."""
        return self.extras.get(DEPTH_FILLED)

    @property
    def leaves(self) -> list[LeafProperties]:
        return self.info.leaves

    def leaf(self, leaf_id: int) -> LeafProperties:
        for leaf in self.info.leaves:
            if leaf.id == leaf_id:
                return leaf
        raise KeyError(leaf_id)

    def arrays(self, *, include_image: bool = False) -> dict[str, np.ndarray]:
        """The maps as wire arrays; the image (4.7 MB at 1440×1080) only when asked and present:
        planning never needs it, and it is a third of a published scene's bytes."""
        out = {"depth_m": self.depth_m, "labels": self.labels, "stem_mask": self.stem_mask}
        if DEPTH_FILLED in self.extras:
            out[DEPTH_FILLED] = self.extras[DEPTH_FILLED]
        if include_image and self.left_bgr is not None:
            out["left_bgr"] = self.left_bgr
        return out
