"""The twin's camera and tool poses against numbers worked out by hand, not by the kinematics code.

Motion plans with `shared.machine.kinematics` and the sim places its camera with the same
module, so a frame-convention error there (a flipped sign, a wrong composition order) cancels
out in every sim-backed test. These poses are computed on paper from the calibration's physical
description, so such an error fails here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.greenhouse import Greenhouse, GreenhouseConfig, camera_pose_from_matrix
from shared.machine.bed import grid_bed
from shared.machine.limits import MachinePose

COS30, SIN30 = math.sqrt(3.0) / 2.0, 0.5


@pytest.fixture(scope="module")
def twin() -> Greenhouse:
    return Greenhouse(GreenhouseConfig(bed=grid_bed(rows=1, cols=1)))


def test_the_hand_computation_assumes_the_twins_default_calibration(twin: Greenhouse) -> None:
    """Machine zero puts the carriage point 100 mm above the soil; the fingertips hang 150 mm
    below it, pointing down (roll 180°), closing along gantry X; the camera looks the same way as
    the tool, 60 mm along the closing axis and 100 mm above the fingertips."""
    cal = twin.motion_calibration
    assert cal.machine_origin_m == (0.0, 0.0, 0.1)
    assert cal.tool_to_gantry.translation_m == (0.0, 0.0, -0.15)
    assert cal.tool_to_gantry.rpy_deg == (180.0, 0.0, 0.0)
    assert cal.camera_to_tool.translation_m == (0.06, 0.0, -0.10)
    assert cal.camera_to_tool.rpy_deg == (0.0, 0.0, 0.0)


def test_camera_and_tool_pose_with_the_wrist_turned_a_quarter(twin: Greenhouse) -> None:
    """X 1000, Y 500, Z 400 mm, A (yaw) +90°: the carriage point is at (1.0, 0.5, 0.5) m; +90° yaw
    turns the wrist counter-clockwise seen from above, so the closing axis (tool +X) goes from
    gantry +X to gantry +Y; tool +Y, pointing along gantry −Y at zero yaw, now points along +X;
    tool +Z (approach) stays straight down."""
    machine = MachinePose(1000.0, 500.0, 400.0, a_deg=90.0)
    tool_rotation = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

    tool = twin.tool_pose_g(machine)
    np.testing.assert_allclose(tool[:3, :3], tool_rotation, atol=1e-12)
    np.testing.assert_allclose(tool[:3, 3], [1.0, 0.5, 0.35], atol=1e-12)  # 150 mm below the carriage

    camera = twin.camera_pose_g(machine)
    # The camera is mounted without a rotation in the tool frame: image right (camera X) along the
    # closing axis, gantry +Y; image down (camera Y) along gantry +X; optical axis straight down.
    np.testing.assert_allclose(camera[:3, :3], tool_rotation, atol=1e-12)
    # 60 mm along the closing axis (+Y) and 100 mm above the fingertips.
    np.testing.assert_allclose(camera[:3, 3], [1.0, 0.56, 0.45], atol=1e-12)
    np.testing.assert_allclose(camera[3], [0.0, 0.0, 0.0, 1.0], atol=0)

    # A point 20 mm right of, 10 mm below the image centre and 0.30 m in front of the camera lies
    # 20 mm further along +Y, 10 mm further along +X and 0.30 m lower, in the gantry frame.
    point = camera[:3, :3] @ np.array([0.02, 0.01, 0.30]) + camera[:3, 3]
    np.testing.assert_allclose(point, [1.01, 0.58, 0.15], atol=1e-12)

    # The pose message perception and grasp receive: roll 180° (looking down), then yaw 90°.
    pose = camera_pose_from_matrix(camera)
    assert (pose.x_m, pose.y_m, pose.z_m) == pytest.approx((1.0, 0.56, 0.45), abs=1e-12)
    assert (pose.roll_deg, pose.pitch_deg, pose.yaw_deg) == pytest.approx((180.0, 0.0, 90.0), abs=1e-9)


def test_tool_pose_with_yaw_and_pitch_composes_yaw_after_pitch(twin: Greenhouse) -> None:
    """A +90°, B +30°: R = Rz(90°)·Ry(30°). Pitch first tips the carriage's +Z towards +X (by
    30°), then yaw swings that +X to +Y; the fingertips, 150 mm along the carriage's −Z, hang
    towards −Y: offset −0.15·(0, sin 30°, cos 30°) from the carriage point (1.0, 0.5, 0.5) m.
    The other order, Ry·Rz, would tip them towards −X instead."""
    machine = MachinePose(1000.0, 500.0, 400.0, a_deg=90.0, b_deg=30.0)
    wrist = np.array([[0.0, -1.0, 0.0], [COS30, 0.0, SIN30], [-SIN30, 0.0, COS30]])
    tool_rotation = wrist @ np.diag([1.0, -1.0, -1.0])  # fingers pointing down: roll 180°

    tool = twin.tool_pose_g(machine)
    np.testing.assert_allclose(tool[:3, :3], tool_rotation, atol=1e-12)
    np.testing.assert_allclose(tool[:3, 3], [1.0, 0.5 - 0.15 * SIN30, 0.5 - 0.15 * COS30], atol=1e-12)
    # The approach direction (tool +Z) points down and towards −Y.
    np.testing.assert_allclose(tool[:3, 2], [0.0, -SIN30, -COS30], atol=1e-12)
