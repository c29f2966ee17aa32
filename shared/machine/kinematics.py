"""Frames and transforms from a camera-frame grasp point to gantry machine targets.

Frames (CONTRACTS.md): camera = left rectified camera, OpenCV (X right, Y down, Z forward), metres;
gantry G = X along the bed, Y across, Z up, metres. The controller positions a carriage point C
whose axes are parallel to G; the wrist turns the tool about C by R = Rz(A) Ry(B) Rx(C) (A yaw,
B pitch, C roll, degrees). Calibration (a JSON file, `MotionCalibration`) gives:

- ``camera_to_tool``: pose of the camera in the tool frame (hand-eye), p_tool = T · p_camera;
- ``tool_to_gantry``: pose of the tool frame (origin at the fingertip centre, +Z the approach
  direction, +X the direction the fingers close along) in the carriage frame at zero wrist angles;
- ``machine_origin_m``: where machine zero puts the carriage point in G.

API in metres; machine targets (`MachinePose`) in mm and degrees, as the controller takes them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.errors import BadInput, UnsafeCommand
from shared.machine.limits import MachinePose, WorkspaceLimits
from shared.scene import rotation_rpy_deg

__all__ = [
    "Transform",
    "MotionCalibration",
    "default_motion_calibration",
    "PoseLike",
    "GraspTargets",
    "rotation_rpy_deg",
    "pose_matrix",
    "as_pose_matrix",
    "wrist_rotation",
    "tool_pose_in_gantry",
    "camera_pose_in_gantry",
    "DEFAULT_IMAGING_HEIGHT_M",
    "imaging_pose",
    "machine_pose_for_tool",
    "transform_point",
    "grasp_targets",
]


def pose_matrix(
    translation_m: Sequence[float], roll_deg: float = 0.0, pitch_deg: float = 0.0, yaw_deg: float = 0.0
) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation_rpy_deg(roll_deg, pitch_deg, yaw_deg)
    m[:3, 3] = np.asarray(translation_m, dtype=float)
    return m


class Transform(BaseModel):
    """A rigid transform: either ``matrix`` (4×4, row-major) or ``translation_m`` + ``rpy_deg``
    (roll, pitch, yaw in degrees, composed as Rz·Ry·Rx)."""

    model_config = ConfigDict(frozen=True)

    matrix: tuple[tuple[float, float, float, float], ...] | None = None
    translation_m: tuple[float, float, float] | None = None
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @model_validator(mode="after")
    def _check(self) -> Transform:
        if (self.matrix is None) == (self.translation_m is None):
            raise ValueError("give either 'matrix' or 'translation_m' (+ 'rpy_deg'), not both or neither")
        if self.matrix is not None:
            m = np.asarray(self.matrix, dtype=float)
            if m.shape != (4, 4):
                raise ValueError(f"'matrix' must be 4x4, got shape {m.shape}")
            if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
                raise ValueError("'matrix' last row must be 0 0 0 1")
            rot = m[:3, :3]
            if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
                raise ValueError("'matrix' rotation part must be orthonormal with determinant +1")
        return self

    def as_matrix(self) -> np.ndarray:
        if self.matrix is not None:
            return np.asarray(self.matrix, dtype=float)
        assert self.translation_m is not None
        return pose_matrix(self.translation_m, *self.rpy_deg)


class MotionCalibration(BaseModel):
    model_config = ConfigDict(frozen=True)

    camera_to_tool: Transform
    tool_to_gantry: Transform = Field(
        default=Transform(translation_m=(0.0, 0.0, -0.15), rpy_deg=(180.0, 0.0, 0.0)),
        description="tool pose in the carriage frame at zero wrist angles (default: fingertips 150 mm "
        "below the carriage point, pointing down, closing along gantry X)",
    )
    machine_origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def load(cls, path: str | Path) -> MotionCalibration:
        try:
            return cls.model_validate_json(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise BadInput(f"motion calibration {path}: {exc}") from exc


def default_motion_calibration() -> MotionCalibration:
    """The simulated gantry's calibration (motion's default and the twin's): the camera looks
    straight down, 60 mm along the closing axis and 100 mm above the fingertips; the fingertips
    hang 150 mm below the carriage point; machine zero puts the carriage 100 mm above the soil
    surface of the bed's pots, so the 500 mm Z travel spans fingertips at −50 mm … camera at
    550 mm above the soil."""
    return MotionCalibration(
        camera_to_tool=Transform(translation_m=(0.06, 0.0, -0.10)),
        tool_to_gantry=Transform(translation_m=(0.0, 0.0, -0.15), rpy_deg=(180.0, 0.0, 0.0)),
        machine_origin_m=(0.0, 0.0, 0.1),
    )


class PoseLike(Protocol):
    """Anything with a gantry-frame position and yaw/pitch/roll (e.g. `shared.scene.CameraPose`)."""

    x_m: float
    y_m: float
    z_m: float
    yaw_deg: float
    pitch_deg: float
    roll_deg: float


def as_pose_matrix(pose: np.ndarray | PoseLike) -> np.ndarray:
    if isinstance(pose, np.ndarray):
        m = np.asarray(pose, dtype=float)
        if m.shape != (4, 4):
            raise BadInput(f"a pose matrix must be 4x4, got {m.shape}")
        return m
    return pose_matrix((pose.x_m, pose.y_m, pose.z_m), pose.roll_deg, pose.pitch_deg, pose.yaw_deg)


def wrist_rotation(machine: MachinePose) -> np.ndarray:
    return rotation_rpy_deg(machine.c_deg, machine.b_deg, machine.a_deg)


def _carriage_m(cal: MotionCalibration, machine: MachinePose) -> np.ndarray:
    return np.asarray(cal.machine_origin_m) + np.array([machine.x_mm, machine.y_mm, machine.z_mm]) / 1000.0


def tool_pose_in_gantry(cal: MotionCalibration, machine: MachinePose) -> np.ndarray:
    """4×4 pose of the tool frame in G when the machine is at `machine`."""
    carriage = np.eye(4)
    carriage[:3, :3] = wrist_rotation(machine)
    carriage[:3, 3] = _carriage_m(cal, machine)
    pose: np.ndarray = carriage @ cal.tool_to_gantry.as_matrix()
    return pose


def camera_pose_in_gantry(cal: MotionCalibration, machine: MachinePose) -> np.ndarray:
    """4×4 pose of the camera in G when the machine is at `machine` (the imaging pose)."""
    pose: np.ndarray = tool_pose_in_gantry(cal, machine) @ cal.camera_to_tool.as_matrix()
    return pose


DEFAULT_IMAGING_HEIGHT_M = 0.5  # camera above the soil where a job images a plant (motion's default; the sim expects it)


def imaging_pose(cal: MotionCalibration, x_m: float, y_m: float, soil_z_m: float, height_m: float) -> MachinePose:
    """The machine pose that puts the camera `height_m` above the soil point (x, y, soil_z), yaw 0:
    where a job images a plant from (motion's job runner; the sim reads ahead the same pose)."""
    c0 = camera_pose_in_gantry(cal, MachinePose(0.0, 0.0, 0.0))[:3, 3]
    mm = (np.array([x_m, y_m, soil_z_m + height_m]) - c0) * 1000.0
    return MachinePose(float(mm[0]), float(mm[1]), float(mm[2]))


def transform_point(pose: np.ndarray, point: Sequence[float] | np.ndarray) -> np.ndarray:
    result: np.ndarray = pose[:3, :3] @ np.asarray(point, dtype=float) + pose[:3, 3]
    return result


def machine_pose_for_tool(
    cal: MotionCalibration, tool_point_m: Sequence[float] | np.ndarray, yaw_deg: float
) -> MachinePose:
    """The machine target that puts the fingertip centre at `tool_point_m` (G) with wrist yaw
    `yaw_deg` and zero pitch / roll."""
    offset = rotation_rpy_deg(0.0, 0.0, yaw_deg) @ cal.tool_to_gantry.as_matrix()[:3, 3]
    carriage = np.asarray(tool_point_m, dtype=float) - offset
    mm = (carriage - np.asarray(cal.machine_origin_m)) * 1000.0
    return MachinePose(float(mm[0]), float(mm[1]), float(mm[2]), float(yaw_deg), 0.0, 0.0)


@dataclass(frozen=True)
class GraspTargets:
    point_gantry_m: tuple[float, float, float]
    yaw_deg: float
    pre_grasp: MachinePose  # above the point, fingers already turned
    grasp: MachinePose  # the point itself, reached by a vertical descent from pre_grasp
    approach_height_m: float


def _normalise_half_turn(angle_deg: float) -> float:
    """Fingers are symmetric: an angle and the angle + 180° close the same way. → (-90, 90]."""
    a = math.fmod(angle_deg, 180.0)
    if a <= -90.0:
        a += 180.0
    elif a > 90.0:
        a -= 180.0
    return a


def grasp_targets(
    cal: MotionCalibration,
    point_camera_m: Sequence[float],
    camera_pose: np.ndarray | PoseLike,
    leaf_axis_angle_rad: float,
    *,
    approach_height_m: float = 0.08,
    limits: WorkspaceLimits | None = None,
) -> GraspTargets:
    """Pre-grasp and grasp machine targets for a camera-frame point on a leaf.

    `leaf_axis_angle_rad` is the midrib's direction in the image, atan2(dv, du) with u right and
    v down; it is taken as the direction (cos, sin, 0) in the camera frame, which is exact for a
    camera looking at the leaf head-on and close for the near-vertical views of this gantry. The
    wrist yaw turns the fingers' closing axis perpendicular to the midrib (seen from above), so
    they close across it. Raises `UnsafeCommand` when either target is outside `limits`.
    """
    point = np.asarray(point_camera_m, dtype=float)
    if point.shape != (3,) or not np.all(np.isfinite(point)):
        raise BadInput(f"grasp point must be 3 finite numbers (metres), got {point_camera_m!r}")
    if not math.isfinite(leaf_axis_angle_rad):
        raise BadInput("leaf axis angle must be finite")
    if not (math.isfinite(approach_height_m) and approach_height_m > 0):
        raise BadInput("approach height must be positive")
    cam = as_pose_matrix(camera_pose)
    p_g = transform_point(cam, point)
    midrib_cam = np.array([math.cos(leaf_axis_angle_rad), math.sin(leaf_axis_angle_rad), 0.0])
    midrib_g = cam[:3, :3] @ midrib_cam
    if math.hypot(midrib_g[0], midrib_g[1]) < 1e-6:
        raise BadInput("leaf axis is vertical in the gantry frame; no yaw closes across it")
    midrib_deg = math.degrees(math.atan2(midrib_g[1], midrib_g[0]))
    # The tool's closing axis (+X) as mounted, seen from above at zero yaw.
    closing0 = cal.tool_to_gantry.as_matrix()[:3, 0]
    if math.hypot(closing0[0], closing0[1]) < 1e-6:
        raise BadInput("tool closing axis is vertical at zero wrist angles; check tool_to_gantry")
    closing0_deg = math.degrees(math.atan2(closing0[1], closing0[0]))
    yaw = _normalise_half_turn(midrib_deg + 90.0 - closing0_deg)
    grasp = machine_pose_for_tool(cal, p_g, yaw)
    pre = machine_pose_for_tool(cal, p_g + np.array([0.0, 0.0, approach_height_m]), yaw)
    limits = limits or WorkspaceLimits()
    for label, pose in (("pre-grasp", pre), ("grasp", grasp)):
        problems = limits.violations(pose.axes())
        if problems:
            raise UnsafeCommand(f"{label} target outside workspace limits: " + "; ".join(problems))
    point_m = (float(p_g[0]), float(p_g[1]), float(p_g[2]))
    return GraspTargets(point_m, yaw, pre, grasp, approach_height_m)
