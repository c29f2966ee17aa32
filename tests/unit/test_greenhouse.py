"""The simulated greenhouse: bed layout, seeds, poses, and what the camera sees at a plant."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.motion.job_runner import camera_pose_message, imaging_pose
from services.sim.greenhouse import (
    Greenhouse,
    GreenhouseConfig,
    camera_pose_from_matrix,
    machine_pose_from_axes,
    rpy_deg_from_rotation,
)
from services.sim.scenes import DEFAULT_CALIBRATION
from shared.errors import BadInput, NotFound
from shared.machine import kinematics as kin
from shared.machine.bed import grid_bed
from shared.machine.kinematics import default_motion_calibration
from shared.machine.limits import MachinePose

HALF = DEFAULT_CALIBRATION.scaled(0.5)


@pytest.fixture(scope="module")
def greenhouse() -> Greenhouse:
    return Greenhouse(GreenhouseConfig(calibration=HALF, difficulty="mixed"))


def test_default_bed_is_eight_plants_on_a_grid_inside_the_bed(greenhouse: Greenhouse) -> None:
    plants = greenhouse.plants()
    assert [p.plant_id for p in plants] == ["A01", "A02", "A03", "A04", "B01", "B02", "B03", "B04"]
    xs = sorted({p.x_m for p in plants})
    ys = sorted({p.y_m for p in plants})
    assert xs == pytest.approx([0.375, 1.125, 1.875, 2.625]) and ys == pytest.approx([0.375, 1.125])
    assert all(0 < p.x_m < 3.0 and 0 < p.y_m < 1.5 for p in plants)
    # Row A is one Y, numbers go along X.
    assert {p.y_m for p in plants if p.plant_id.startswith("A")} == {0.375}
    # The motion service's default bed is the same layout.
    assert [(b.plant_id, b.x_m, b.y_m) for b in grid_bed().plants] == [(p.plant_id, p.x_m, p.y_m) for p in plants]
    assert {p.world.difficulty for p in plants} == {"easy", "medium", "hard"}


def test_seeds_are_deterministic_from_the_bed_seed() -> None:
    a = Greenhouse(GreenhouseConfig(bed_seed=7))
    b = Greenhouse(GreenhouseConfig(bed_seed=7))
    c = Greenhouse(GreenhouseConfig(bed_seed=8))
    seeds_a = [p.seed for p in a.plants()]
    assert seeds_a == [p.seed for p in b.plants()]
    assert seeds_a != [p.seed for p in c.plants()]
    assert len(set(seeds_a)) == len(seeds_a)
    assert a.reset() == 7 and [p.seed for p in a.plants()] == seeds_a  # same seed: same plants
    a.reset(8)
    assert [p.seed for p in a.plants()] == [p.seed for p in c.plants()]


def test_nearest_plant_and_unknown_plant(greenhouse: Greenhouse) -> None:
    assert greenhouse.nearest_plant(1.0, 0.2).plant_id == "A02"
    assert greenhouse.nearest_plant(2.9, 1.4).plant_id == "B04"
    with pytest.raises(NotFound):
        greenhouse.plant("Z99")
    with pytest.raises(BadInput):
        Greenhouse(GreenhouseConfig(difficulty="impossible"))


@settings(max_examples=60, deadline=None)
@given(st.floats(-179, 179), st.floats(-80, 80), st.floats(-179, 179))
def test_rpy_extraction_inverts_the_kinematics_convention(roll: float, pitch: float, yaw: float) -> None:
    rot = kin.rotation_rpy_deg(roll, pitch, yaw)
    np.testing.assert_allclose(kin.rotation_rpy_deg(*rpy_deg_from_rotation(rot)), rot, atol=1e-9)


def test_camera_pose_at_the_imaging_pose_looks_straight_down_at_the_plant(greenhouse: Greenhouse) -> None:
    cal = default_motion_calibration()
    plant = greenhouse.plant("A03")
    bed = {b.plant_id: b for b in grid_bed().plants}
    machine = imaging_pose(cal, bed["A03"], 0.5)
    cam = greenhouse.camera_pose_g(machine)
    np.testing.assert_allclose(cam[:3, 3], [plant.x_m, plant.y_m, plant.z_m + 0.5], atol=1e-9)
    np.testing.assert_allclose(cam[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    pose = camera_pose_from_matrix(cam)
    assert pose == camera_pose_message(cal, machine)
    assert (pose.roll_deg, pose.pitch_deg, pose.yaw_deg) == pytest.approx((180.0, 0.0, 0.0), abs=1e-9)
    np.testing.assert_allclose(kin.as_pose_matrix(pose), cam, atol=1e-9)
    assert greenhouse.plant_in_view(cam).plant_id == "A03"
    ext = greenhouse.extrinsics(cam, plant)
    np.testing.assert_allclose(ext.centre_m, [0.0, 0.0, 0.5], atol=1e-6)


def test_camera_view_at_a_plant_shows_its_leaves(greenhouse: Greenhouse) -> None:
    cal = default_motion_calibration()
    spot = next(b for b in grid_bed().plants if b.plant_id == "A02")
    machine = imaging_pose(cal, spot, 0.5)
    view = greenhouse.render(machine.axes())
    assert view.plant.plant_id == "A02"
    assert view.pair.left_bgr.shape == (HALF.height, HALF.width, 3)
    visible = set(np.unique(view.pair.labels).tolist()) - {0}
    assert len(visible) >= 2
    assert visible <= {leaf.instance_id for leaf in view.plant.world.leaves}
    # Leaves cover a real share of the view, and the depth there is that of a plant under a
    # camera 0.5 m above the soil.
    on_leaves = view.pair.labels > 0
    assert on_leaves.mean() > 0.03
    depth = view.pair.depth_m[on_leaves]
    assert 0.15 < float(np.median(depth)) < 0.5
    # A rendered camera point maps back onto the plant through the reported pose.
    v, u = np.argwhere(on_leaves)[len(depth) // 2]
    p_cam = view.pair.points_cam_m[v, u]
    p_g = kin.transform_point(kin.as_pose_matrix(view.camera_pose), p_cam)
    assert math.hypot(p_g[0] - view.plant.x_m, p_g[1] - view.plant.y_m) < 0.35


def test_a_shifted_camera_sees_the_plant_shifted(greenhouse: Greenhouse) -> None:
    """Moving the gantry +X by 50 mm moves the plant −X in the image by fx·0.05/Z pixels."""
    cal = default_motion_calibration()
    spot = next(b for b in grid_bed().plants if b.plant_id == "B01")
    m0 = imaging_pose(cal, spot, 0.5)
    m1 = MachinePose(m0.x_mm + 50.0, m0.y_mm, m0.z_mm)
    v0 = greenhouse.render(m0)
    v1 = greenhouse.render(machine_pose_from_axes({k.lower(): v for k, v in m1.axes().items()}))
    assert v0.plant.plant_id == v1.plant.plant_id == "B01"
    cols0 = np.nonzero(v0.pair.labels.any(axis=0))[0]
    cols1 = np.nonzero(v1.pair.labels.any(axis=0))[0]
    shift = float(np.median(np.nonzero(v1.pair.labels)[1]) - np.median(np.nonzero(v0.pair.labels)[1]))
    z = float(np.median(v0.pair.depth_m[v0.pair.labels > 0]))
    assert shift == pytest.approx(-HALF.fx * 0.05 / z, rel=0.35)
    assert cols1.min() < cols0.min()
