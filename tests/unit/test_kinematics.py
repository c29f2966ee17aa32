"""Camera-frame grasp point → gantry machine targets."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared.errors import BadInput, UnsafeCommand
from shared.machine import kinematics as kin
from shared.machine.limits import MachinePose

# Camera and tool both look straight down (same orientation); the camera sits 60 mm along the
# closing axis and 100 mm above the fingertips.
CAL = kin.MotionCalibration(camera_to_tool=kin.Transform(translation_m=(0.06, 0.0, -0.10)))
IMAGING = MachinePose(1000.0, 500.0, 400.0)


def test_camera_pose_from_machine_pose() -> None:
    cam = kin.camera_pose_in_gantry(CAL, IMAGING)
    np.testing.assert_allclose(cam[:3, 3], [1.06, 0.5, 0.35], atol=1e-12)
    # OpenCV camera looking down: X along gantry X, Y along −Y, Z (forward) down.
    np.testing.assert_allclose(cam[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)


def test_grasp_targets_for_a_midrib_along_the_image_rows() -> None:
    cam = kin.camera_pose_in_gantry(CAL, IMAGING)
    targets = kin.grasp_targets(CAL, (0.02, 0.01, 0.30), cam, leaf_axis_angle_rad=0.0)
    assert targets.point_gantry_m == pytest.approx((1.08, 0.49, 0.05))
    assert targets.yaw_deg == pytest.approx(90.0)  # midrib along X → fingers close along Y
    assert (targets.grasp.x_mm, targets.grasp.y_mm, targets.grasp.z_mm) == pytest.approx(
        (1080.0, 490.0, 200.0)
    )
    assert (
        targets.grasp.a_deg == pytest.approx(90.0) and targets.grasp.b_deg == 0 and targets.grasp.c_deg == 0
    )
    # Vertical descent: the pre-grasp differs only in Z, by the approach height.
    assert (targets.pre_grasp.x_mm, targets.pre_grasp.y_mm) == (targets.grasp.x_mm, targets.grasp.y_mm)
    assert targets.pre_grasp.z_mm - targets.grasp.z_mm == pytest.approx(80.0)
    tool = kin.tool_pose_in_gantry(CAL, targets.grasp)
    np.testing.assert_allclose(tool[:3, 3], targets.point_gantry_m, atol=1e-12)


@given(st.floats(-10.0, 10.0), st.floats(-60.0, 60.0))
def test_fingers_always_close_across_the_midrib(angle_rad: float, tool_yaw_offset_deg: float) -> None:
    cal = kin.MotionCalibration(
        camera_to_tool=kin.Transform(translation_m=(0.06, 0.01, -0.10), rpy_deg=(0.0, 0.0, 5.0)),
        tool_to_gantry=kin.Transform(
            translation_m=(0.02, -0.01, -0.15), rpy_deg=(180.0, 0.0, tool_yaw_offset_deg)
        ),
    )
    cam = kin.camera_pose_in_gantry(cal, IMAGING)
    targets = kin.grasp_targets(cal, (0.0, 0.0, 0.3), cam, angle_rad)
    assert -90.0 < targets.yaw_deg <= 90.0
    midrib = cam[:3, :3] @ np.array([math.cos(angle_rad), math.sin(angle_rad), 0.0])
    closing = kin.tool_pose_in_gantry(cal, targets.grasp)[:3, 0]
    assert abs(float(np.dot(closing[:2], midrib[:2]))) < 1e-9
    # The fingertips land on the point even with a lateral tool offset turned by the yaw.
    np.testing.assert_allclose(
        kin.tool_pose_in_gantry(cal, targets.grasp)[:3, 3], targets.point_gantry_m, atol=1e-9
    )


def test_midrib_along_image_columns_needs_no_yaw() -> None:
    cam = kin.camera_pose_in_gantry(CAL, IMAGING)
    targets = kin.grasp_targets(CAL, (0.0, 0.0, 0.3), cam, leaf_axis_angle_rad=math.pi / 2)
    assert targets.yaw_deg == pytest.approx(0.0, abs=1e-9)


@dataclass
class Pose:
    x_m: float
    y_m: float
    z_m: float
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 180.0


def test_accepts_a_pose_object() -> None:
    targets = kin.grasp_targets(CAL, (0.0, 0.0, 0.3), Pose(1.0, 0.5, 0.35), 0.0)
    assert targets.point_gantry_m == pytest.approx((1.0, 0.5, 0.05))


def test_targets_outside_the_workspace_are_refused() -> None:
    cam = kin.camera_pose_in_gantry(CAL, MachinePose(10.0, 500.0, 400.0))
    with pytest.raises(UnsafeCommand, match="X="):
        kin.grasp_targets(CAL, (-0.2, 0.0, 0.3), cam, 0.0)  # beyond the bed's X = 0 end
    with pytest.raises(UnsafeCommand, match="grasp target"):
        kin.grasp_targets(CAL, (0.1, 0.0, 0.60), cam, 0.0)  # below the Z range


def test_bad_inputs() -> None:
    cam = kin.camera_pose_in_gantry(CAL, IMAGING)
    with pytest.raises(BadInput):
        kin.grasp_targets(CAL, (0.0, math.nan, 0.3), cam, 0.0)
    with pytest.raises(BadInput):
        kin.grasp_targets(CAL, (0.0, 0.0, 0.3), np.eye(3), 0.0)
    side_camera = kin.pose_matrix((1.0, 0.5, 0.3), roll_deg=90.0)  # looking along gantry Y
    with pytest.raises(BadInput, match="vertical"):
        kin.grasp_targets(CAL, (0.0, 0.0, 0.3), side_camera, math.pi / 2)


def test_transform_forms_and_validation() -> None:
    rpy = kin.Transform(translation_m=(0.1, 0.2, 0.3), rpy_deg=(10.0, 20.0, 30.0))
    as_matrix = kin.Transform(matrix=tuple(tuple(row) for row in rpy.as_matrix().tolist()))
    np.testing.assert_allclose(as_matrix.as_matrix(), rpy.as_matrix())
    with pytest.raises(ValueError, match="either"):
        kin.Transform()
    with pytest.raises(ValueError, match="orthonormal"):
        kin.Transform(matrix=((2, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1)))


def test_calibration_json_file(tmp_path: Path) -> None:
    path = tmp_path / "motion_calibration.json"
    matrix = [[1, 0, 0, 0.06], [0, 1, 0, 0], [0, 0, 1, -0.1], [0, 0, 0, 1]]
    path.write_text(json.dumps({"camera_to_tool": {"matrix": matrix}, "machine_origin_m": [0, 0, 0.1]}))
    cal = kin.MotionCalibration.load(path)
    cam = kin.camera_pose_in_gantry(cal, IMAGING)
    np.testing.assert_allclose(cam[:3, 3], [1.06, 0.5, 0.45], atol=1e-12)
    path.write_text('{"camera_to_tool": {"matrix": [[1, 0], [0, 1]]}}')
    with pytest.raises(BadInput, match="motion calibration"):
        kin.MotionCalibration.load(path)
