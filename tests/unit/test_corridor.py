"""The descent corridor in 3D along the gantry's vertical, and the vertical from the ground plane."""

from __future__ import annotations

import numpy as np
import pytest

from services.grasp.corridor import CorridorRule, check_corridor, estimate_vertical
from shared.calibration import StereoCalibration

CAL = StereoCalibration(width=720, height=540, fx=650.0, fy=650.0, cx=359.5, cy=269.5, baseline_m=0.08)
RULE = CorridorRule(radius_m=0.015, height_m=0.15, other_margin_m=0.005, own_margin_m=0.012, max_blocked_mm2=14.0)


def _tilt(deg: float) -> np.ndarray:
    """The gantry's downward vertical seen by a camera pitched `deg` about its x axis."""
    a = np.radians(deg)
    return np.array([0.0, np.sin(a), np.cos(a)])


def _depth_of_plane(point: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Depth map of the plane through `point` with `normal` (camera frame), every pixel."""
    vv, uu = np.mgrid[0 : CAL.height, 0 : CAL.width].astype(np.float64)
    rays = np.stack([(uu - CAL.cx) / CAL.fx, (vv - CAL.cy) / CAL.fy, np.ones_like(uu)], axis=-1)
    t = (point @ normal) / (rays @ normal)
    return t.astype(np.float32)


def _pixel(p: np.ndarray) -> tuple[int, int]:
    return int(round(CAL.fx * p[0] / p[2] + CAL.cx)), int(round(CAL.fy * p[1] / p[2] + CAL.cy))


def _scene_with_overhang(down: np.ndarray, above_m: float, side_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A level leaf (label 1) under the point, and a 10 × 10 mm patch (label 2) `above_m` above
    the point along `down` and `side_m` to the side of the vertical."""
    point = np.array([0.0, 0.0, 0.40])
    depth = _depth_of_plane(point, down)
    labels = np.ones(depth.shape, np.uint16)
    side = np.cross(down, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    centre = point - down * above_m + side * side_m
    for dx in np.linspace(-0.005, 0.005, 21):
        for dy in np.linspace(-0.005, 0.005, 21):
            q = centre + np.array([1.0, 0.0, 0.0]) * dx + side * dy
            u, v = _pixel(q)
            depth[v, u], labels[v, u] = q[2], 2
    return point, depth, labels


def test_an_overhanging_leaf_above_the_point_blocks_along_the_true_vertical() -> None:
    down = _tilt(7.0)
    point, depth, labels = _scene_with_overhang(down, above_m=0.08, side_m=0.012)
    check = check_corridor(point, down, depth, labels, 1, CAL, RULE)
    assert check.blocked(RULE)
    assert check.highest_m == pytest.approx(0.08, abs=0.004)
    # The same patch 25 mm to the side is outside the fingers' 15 mm footprint.
    point, depth, labels = _scene_with_overhang(down, above_m=0.08, side_m=0.025)
    assert not check_corridor(point, down, depth, labels, 1, CAL, RULE).blocked(RULE)


def test_the_optical_axis_misses_the_overhang_a_tilted_vertical_meets() -> None:
    """Why the vertical matters: 10 cm up an 8° tilt moves the line 14 mm, so along the optical axis
    the patch 10 mm beside the true vertical lies ~24 mm off the line and is missed."""
    down = _tilt(8.0)
    point, depth, labels = _scene_with_overhang(down, above_m=0.10, side_m=-0.010)
    assert check_corridor(point, down, depth, labels, 1, CAL, RULE).blocked(RULE)
    assert not check_corridor(point, np.array([0.0, 0.0, 1.0]), depth, labels, 1, CAL, RULE).blocked(RULE)


def test_the_target_leafs_own_tilt_inside_the_slot_does_not_block() -> None:
    down = np.array([0.0, 0.0, 1.0])
    point = np.array([0.0, 0.0, 0.40])
    # The leaf rises 20° across the footprint: 15·tan 20° = 5.5 mm at the rim, inside the 12 mm slot.
    normal = np.array([0.0, np.sin(np.radians(20)), np.cos(np.radians(20))])
    depth = _depth_of_plane(point, normal)
    labels = np.ones(depth.shape, np.uint16)
    assert not check_corridor(point, down, depth, labels, 1, CAL, RULE).blocked(RULE)
    # A second leaf (another label) through the point at 35° stands up to 10.5 mm above it inside
    # the footprint, well past the 5 mm margin for other surfaces: blocked.
    steep = _depth_of_plane(point, np.array([0.0, np.sin(np.radians(35)), np.cos(np.radians(35))]))
    assert check_corridor(point, down, steep, np.full_like(labels, 3), 1, CAL, RULE).blocked(RULE)


@pytest.mark.parametrize("tilt_deg", [0.0, 4.0, 9.0])
def test_the_vertical_comes_back_from_the_ground_plane(tilt_deg: float) -> None:
    down = _tilt(tilt_deg)
    depth = _depth_of_plane(down * 0.55, down)
    rng = np.random.default_rng(1)
    depth += rng.normal(0, 0.0015, depth.shape).astype(np.float32)
    labels = np.zeros(depth.shape, np.uint16)
    labels[150:390, 200:520] = 1  # the plant, nearer the camera, is not ground
    depth[labels == 1] = 0.35
    est = estimate_vertical(depth, labels, np.zeros(depth.shape, bool), CAL)
    assert est.source == "ground_plane"
    assert np.degrees(np.arccos(np.clip(est.down_cam @ down, -1, 1))) < 1.0
    assert est.tilt_deg == pytest.approx(tilt_deg, abs=1.0)


def test_without_a_ground_plane_the_camera_axis_stands_in() -> None:
    depth = np.full((CAL.height, CAL.width), np.nan, np.float32)
    est = estimate_vertical(depth, np.zeros(depth.shape, np.uint16), np.zeros(depth.shape, bool), CAL)
    assert est.source == "camera_axis" and np.allclose(est.down_cam, [0, 0, 1])


def _lamina_tilt_across_the_slot(depth: np.ndarray, down: np.ndarray, closing: np.ndarray) -> float | None:
    from services.grasp.corridor import slot_tilt_deg

    point = np.array([0.0, 0.0, 0.40])
    labels = np.ones(depth.shape, np.uint16)
    return slot_tilt_deg(point, down, closing, depth, labels, 1, CAL, 0.015, 0.005, 0.012)


@pytest.mark.parametrize(("tilt_deg", "camera_deg"), [(0.0, 0.0), (12.0, 0.0), (25.0, 0.0), (25.0, 7.0)])
def test_the_lamina_tilt_across_the_slot_is_the_planes_against_the_vertical(tilt_deg: float, camera_deg: float) -> None:
    down = _tilt(camera_deg)
    closing = np.cross(down, [1.0, 0.0, 0.0])
    closing /= np.linalg.norm(closing)
    # A plane through the point rising `tilt_deg` along the closing axis, against the true vertical.
    a = np.radians(tilt_deg)
    normal = -down * np.cos(a) + closing * np.sin(a)
    got = _lamina_tilt_across_the_slot(_depth_of_plane(np.array([0.0, 0.0, 0.40]), normal), down, closing)
    assert got == pytest.approx(tilt_deg, abs=0.5)


def test_a_bend_across_the_slot_is_not_a_tilt() -> None:
    """A lamina cupped symmetrically about the point (level there, 4 mm up at the jaws) has no tilt:
    the fit's bend term takes it, as the physics' curl rule does."""
    vv, uu = np.mgrid[0 : CAL.height, 0 : CAL.width].astype(np.float64)
    x_m = (uu - CAL.cx) / CAL.fx * 0.40  # the closing axis along the image's x, the camera looking down
    depth = (0.40 - 0.004 * (x_m / 0.015) ** 2).astype(np.float32)
    got = _lamina_tilt_across_the_slot(depth, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    assert got is not None and got < 1.0
    assert _lamina_tilt_across_the_slot(np.full(depth.shape, np.nan, np.float32), np.array([0.0, 0.0, 1.0]),
                                        np.array([1.0, 0.0, 0.0])) is None
