"""The leaf depth fill: what it fills (a fitted leaf's own holes, inside its measured support), what
it refuses (too few or too narrow measurements, a surface the fit does not explain, pixels nearer
another surface), the mask it leaves, and that the mask reaches the planner over the wire."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from services.perception.leaf_depth_fill import LeafDepthFillConfig, fill_leaf_depth
from shared.calibration import StereoCalibration
from shared.scene import DEPTH_FILLED, LeafScene, SceneInfo

ON = LeafDepthFillConfig(enabled=True)  # the fill is off by default (perception's `fill`)
CALIB = StereoCalibration(width=320, height=240, fx=300.0, fy=300.0, cx=159.5, cy=119.5, baseline_m=0.08)


def _plane_depth(a: float, b: float, c: float) -> np.ndarray:
    """Depth of the plane 1/z = a·x' + b·y' + c over the whole image (a plane in camera coordinates)."""
    v, u = np.mgrid[0 : CALIB.height, 0 : CALIB.width].astype(np.float64)
    inv = a * (u - CALIB.cx) / CALIB.fx + b * (v - CALIB.cy) / CALIB.fy + c
    return (1.0 / inv).astype(np.float32)


def _disc(cx: float, cy: float, r: float) -> np.ndarray:
    v, u = np.mgrid[0 : CALIB.height, 0 : CALIB.width]
    return (u - cx) ** 2 + (v - cy) ** 2 <= r * r


def test_a_tilted_leaf_has_its_hole_and_its_unmatched_side_filled_on_its_plane() -> None:
    truth = _plane_depth(0.4, -0.3, 1.0 / 0.4)  # ≈ 0.4 m, tilted both ways
    leaf = _disc(160, 120, 60)
    labels = leaf.astype(np.uint16)
    depth = np.where(leaf, truth, np.nan).astype(np.float32)
    hole = _disc(170, 110, 12)
    depth[hole] = np.nan  # a textureless spot
    depth[:, :115] = np.nan  # the band the right camera cannot see (leaf pixels 100–114)
    measured = np.isfinite(depth)
    out = fill_leaf_depth(depth, labels, CALIB, ON)
    assert 1 in out.fits and out.fits[1].rms_mm < 0.5
    assert out.filled[hole & leaf].all()
    # The band: 15 px at 0.4 m / 300 px is 20 mm < the 25 mm reach: filled.
    assert out.filled[leaf & ~measured].all()
    assert not (out.filled & measured).any()  # measured depth is never overwritten
    assert not (out.filled & ~leaf).any()  # nor anything off the leaf
    np.testing.assert_array_equal(out.depth_m[measured], depth[measured])
    err_mm = np.abs(out.depth_m[out.filled] - truth[out.filled]) * 1000
    assert err_mm.max() < 1.0


def test_the_fill_stops_at_its_reach_outside_the_measured_hull() -> None:
    truth = _plane_depth(0.0, 0.0, 1.0 / 0.4)
    leaf = _disc(160, 120, 100)
    labels = leaf.astype(np.uint16)
    depth = np.where(leaf & (np.arange(CALIB.width)[None, :] >= 160), truth, np.nan).astype(np.float32)
    cfg = LeafDepthFillConfig(enabled=True, max_extrapolation_mm=10.0)  # 7.5 px at 0.4 m
    out = fill_leaf_depth(depth, labels, CALIB, cfg)
    cols = np.flatnonzero(out.filled.any(axis=0))
    assert cols.min() >= 160 - 8 and cols.max() < 160
    assert not out.filled[leaf & (np.arange(CALIB.width)[None, :] < 150)].any()


@pytest.mark.parametrize(("why", "make"), [
    ("measured pixels", lambda d: d.__setitem__(np.s_[:, :], np.nan) or d.__setitem__(np.s_[118:121, 150:155], 0.4)),
    ("spread", lambda d: d.__setitem__(np.s_[:, :], np.nan) or d.__setitem__(np.s_[119:121, 110:210], 0.4)),
    ("fit", lambda d: d.__iadd__(np.random.default_rng(1).normal(0, 0.01, d.shape).astype(np.float32))),
])
def test_a_leaf_its_measurements_cannot_pin_down_is_left_unknown(why: str, make: Any) -> None:
    leaf = _disc(160, 120, 60)
    labels = leaf.astype(np.uint16)
    depth = np.where(leaf, _plane_depth(0.0, 0.0, 1.0 / 0.4), np.nan).astype(np.float32)
    make(depth)
    depth[~leaf] = np.nan
    depth[_disc(160, 120, 20)] = np.nan
    out = fill_leaf_depth(depth, labels, CALIB, ON)
    assert not out.filled.any()
    assert why in out.refused[1]


def test_pixels_nearer_a_second_surface_merged_into_the_mask_are_not_filled() -> None:
    near, far = _plane_depth(0.0, 0.0, 1.0 / 0.35), _plane_depth(0.0, 0.0, 1.0 / 0.45)
    u = np.arange(CALIB.width)[None, :]
    leaf = _disc(160, 120, 80)
    labels = leaf.astype(np.uint16)  # two leaves segmented as one: 80 % near, 20 % (right side) far
    depth = np.where(u < 208, near, far).astype(np.float32)
    depth[~leaf] = np.nan
    gap = np.broadcast_to((u >= 200) & (u < 216), depth.shape)  # unmatched across the step
    depth[gap] = np.nan
    out = fill_leaf_depth(depth, labels, CALIB, LeafDepthFillConfig(enabled=True, min_inlier_share=0.7))
    assert out.fits[1].inlier_share < 0.9
    # Where the far surface is measured across the gap, only the gap's half beside the near surface
    # (the one the fit explains) gets its depth.
    rows = np.flatnonzero(np.isfinite(depth[:, 216]) & np.isfinite(depth[:, 199]))
    filled_cols = np.flatnonzero(out.filled[rows].any(axis=0))
    assert rows.size > 50 and filled_cols.size and filled_cols.max() < 208
    assert np.allclose(out.depth_m[out.filled], 0.35, atol=1e-3)


def test_disabled_fill_changes_nothing() -> None:
    labels = _disc(160, 120, 60).astype(np.uint16)
    depth = np.where(labels > 0, 0.4, np.nan).astype(np.float32)
    depth[:, :130] = np.nan
    out = fill_leaf_depth(depth, labels, CALIB, LeafDepthFillConfig(enabled=False))
    assert out.depth_m is depth and not out.filled.any()


def test_the_filled_mask_travels_with_the_scene() -> None:
    from shared.scene_wire import decode_scene, encode_scene

    labels = _disc(160, 120, 60).astype(np.uint16)
    depth = np.where(labels > 0, 0.4, np.nan).astype(np.float32)
    filled = np.zeros(labels.shape, bool)
    filled[100:110, 100:110] = True
    info = SceneInfo(scene_id="s", calibration=CALIB, leaves=[], depth_backend="sgbm", segmentation_backend="x")
    scene = LeafScene(info, depth, labels, np.zeros(labels.shape, bool), None, {DEPTH_FILLED: filled})
    back = decode_scene(encode_scene(scene))
    assert back.depth_filled is not None
    np.testing.assert_array_equal(back.depth_filled, filled)
    bare = decode_scene(encode_scene(LeafScene(info, depth, labels, np.zeros(labels.shape, bool))))
    assert bare.depth_filled is None


def test_perception_marks_what_it_filled_and_keeps_the_leaf_models_measured(small_scenes: Any) -> None:
    from services.perception.pipeline import Perception, PerceptionConfig

    g = small_scenes[0]
    on = Perception(PerceptionConfig(fill=ON)).perceive(
        g.pair.left_bgr, g.pair.right_bgr, g.calibration)
    off = Perception(PerceptionConfig(fill=LeafDepthFillConfig(enabled=False))).perceive(
        g.pair.left_bgr, g.pair.right_bgr, g.calibration)
    filled = on.depth_filled
    assert filled is not None and off.depth_filled is None
    assert not np.isfinite(off.depth_m[filled]).any()  # only unknown pixels were filled
    assert (on.labels[filled] > 0).all()
    measured = ~filled
    np.testing.assert_array_equal(on.depth_m[measured], off.depth_m[measured])
    assert on.leaves == off.leaves  # occlusion ratio, normals, areas: from measured depth
    assert "depth_fill" in on.info.timing_ms


def test_the_planner_puts_no_candidate_on_filled_depth_unless_allowed(small_scenes: Any) -> None:
    from services.grasp.config import GraspConfig
    from services.grasp.planner import GraspPlanner
    from services.perception.pipeline import Perception, PerceptionConfig

    perception = Perception(PerceptionConfig(fill=ON))
    for g in small_scenes:
        scene = perception.perceive(g.pair.left_bgr, g.pair.right_bgr, g.calibration)
        filled = scene.depth_filled
        assert filled is not None
        # Mark every leaf pixel as filled: with grasping on filled depth off, no candidate remains.
        every = scene.labels > 0
        scene.extras[DEPTH_FILLED] = every
        plan = GraspPlanner(GraspConfig(mode="geometric")).plan(scene).plan
        assert plan.grasp is None and all(not c.validated for c in plan.candidates)
        allowed = GraspPlanner(GraspConfig(mode="geometric", grasp_on_filled_depth=True)).plan(scene).plan
        scene.extras[DEPTH_FILLED] = filled
        normal = GraspPlanner(GraspConfig(mode="geometric")).plan(scene).plan
        for c in normal.candidates:
            assert not filled[c.pixel[1], c.pixel[0]]
        if normal.grasp is not None:
            assert allowed.grasp is not None
