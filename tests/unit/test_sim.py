"""Generated scenes: determinism, ground truth that agrees with the images, difficulty, scene folders."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from services.sim.plant import DIFFICULTIES, KIND_LEAF, PlantWorld, generate_world
from services.sim.render import camera_for_world, render_pair, world_points
from services.sim.scenes import (
    DEFAULT_CALIBRATION,
    GeneratedScene,
    difficulty_for,
    generate_scene,
    load_ground_truth,
    write_scene_folder,
)
from shared.calibration import StereoCalibration
from shared.scene_folders import scene_dirs

DIFFICULTY_SEEDS = range(9001, 9007)


def test_same_seed_renders_byte_identical_scenes(full_scene):
    """Re-render the session's full-size scene: same seed, same bytes. The time is printed, not asserted."""
    t0 = time.perf_counter()
    again = generate_scene(full_scene.world.seed, full_scene.world.difficulty)
    elapsed = time.perf_counter() - t0
    print(f"\nscene {again.name} ({again.world.difficulty}, {len(again.world.leaves)} leaves) rendered at "
          f"{again.calibration.width}x{again.calibration.height} in {elapsed:.2f} s (target <= 2 s, not asserted)")
    assert again.calibration == DEFAULT_CALIBRATION
    for name in ("left_bgr", "right_bgr", "labels", "stem_mask", "depth_m"):
        a, b = getattr(again.pair, name), getattr(full_scene.pair, name)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
    np.testing.assert_array_equal(again.pair.edge_mm, full_scene.pair.edge_mm)  # NaN off leaves on both


def test_different_seeds_differ(small_scenes):
    a, b = small_scenes[0], small_scenes[1]
    assert a.world.seed != b.world.seed
    assert not np.array_equal(a.pair.left_bgr, b.pair.left_bgr)
    assert not np.array_equal(a.pair.labels, b.pair.labels)
    assert generate_world(9001, "easy").leaves != generate_world(9002, "easy").leaves


def test_difficulty_is_mixed_by_seed(small_scenes):
    assert [difficulty_for(i) for i in range(6)] == [*DIFFICULTIES, *DIFFICULTIES]
    assert [s.world.difficulty for s in small_scenes] == [difficulty_for(s.world.seed) for s in small_scenes]
    with pytest.raises(ValueError, match="difficulty"):
        generate_world(1, "extreme")


def _right_colour_at_gt_disparity(scene: GeneratedScene, shift_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Right-image colour at each leaf pixel's true match (u - d, v), and which leaf pixels have one in view."""
    calib, pair = scene.calibration, scene.pair
    disparity = calib.fx * calib.baseline_m / pair.depth_m - calib.doffs_px
    map_x = np.arange(calib.width, dtype=np.float32)[None, :] - disparity.astype(np.float32) - np.float32(shift_px)
    map_y = np.repeat(np.arange(calib.height, dtype=np.float32)[:, None], calib.width, axis=1)
    warped = cv2.remap(pair.right_bgr, map_x, map_y, cv2.INTER_LINEAR)
    in_view = (pair.labels > 0) & (map_x >= 0) & (map_x <= calib.width - 1)
    return warped, in_view


def test_gt_depth_reprojects_onto_matching_colours(small_scenes):
    for scene in small_scenes:
        left = scene.pair.left_bgr.astype(np.float32)
        warped, in_view = _right_colour_at_gt_disparity(scene)
        assert in_view.sum() > 0.8 * (scene.pair.labels > 0).sum()
        diff = np.abs(warped.astype(np.float32) - left).mean(axis=2)[in_view]
        # Leaf pixels hidden from the right camera do not match; most are visible to both.
        wrong, _ = _right_colour_at_gt_disparity(scene, shift_px=3.0)
        wrong_diff = np.abs(wrong.astype(np.float32) - left).mean(axis=2)[in_view]
        # Two independent sensor noises of sigma each: mean |a - b| over 3 channels ~ 1.1 sigma.
        noise = scene.world.noise_sigma
        print(f"\n{scene.name}: median |left - right at GT disparity| {np.median(diff):.1f}, "
              f"3 px off {np.median(wrong_diff):.1f}, sensor noise sigma {noise:.1f}")
        assert np.median(diff) <= 1.6 * noise + 1.5
        assert np.median(diff) < 0.75 * np.median(wrong_diff)


def test_gt_maps_are_consistent(small_scenes):
    for scene in small_scenes:
        pair = scene.pair
        leaf = pair.labels > 0
        assert leaf.any() and pair.labels.dtype == np.uint16
        normals = pair.normals[leaf]
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3)
        view = pair.points_cam_m[leaf]
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        assert (np.einsum("ij,ij->i", normals, view) < 0).all()  # every visible leaf faces the camera
        assert (normals[:, 2] < 0).all()
        edge = pair.edge_mm
        assert np.isfinite(edge[leaf]).all() and (edge[leaf] >= 0).all()
        assert np.isnan(edge[~leaf]).all()
        assert not (pair.stem_mask & leaf).any()
        assert pair.stem_mask.any()
        assert np.isfinite(pair.depth_m).all() and (pair.depth_m > 0).all()
        np.testing.assert_array_equal(pair.points_cam_m[..., 2], pair.depth_m)
        visible = {int(i) for i in np.unique(pair.labels) if i}
        assert visible <= {leaf.instance_id for leaf in scene.world.leaves}


def _overlap_share(world: PlantWorld, calib: StereoCalibration) -> float:
    """Share of the image area covered by leaves that more than one leaf covers (hidden leaf area)."""
    cam = camera_for_world(world)
    pts = world_points(world, cam, calib.fx)
    leaf = pts.kind == KIND_LEAF
    xyz = cam.to_camera(pts.xyz[leaf])
    u = np.rint(calib.fx * xyz[:, 0] / xyz[:, 2] + calib.cx).astype(np.int64)
    v = np.rint(calib.fy * xyz[:, 1] / xyz[:, 2] + calib.cy).astype(np.int64)
    ok = (u >= 0) & (u < calib.width) & (v >= 0) & (v < calib.height)
    pixel_of_leaf = np.unique((v[ok] * calib.width + u[ok]) * 10_000 + pts.instance[leaf][ok])
    cover = np.bincount(pixel_of_leaf // 10_000, minlength=calib.width * calib.height)
    return float((cover > 1).sum() / max((cover > 0).sum(), 1))


def test_hard_scenes_have_more_leaves_and_more_overlap_than_easy():
    calib = DEFAULT_CALIBRATION.scaled(0.25)  # footprints only: a coarse image is enough
    stats = {}
    for difficulty in ("easy", "hard"):
        worlds = [generate_world(seed, difficulty) for seed in DIFFICULTY_SEEDS]
        stats[difficulty] = (np.mean([len(w.leaves) for w in worlds]), np.mean([_overlap_share(w, calib) for w in worlds]))
    print(f"\nmean leaves / overlap share: easy {stats['easy']}, hard {stats['hard']}")
    assert stats["hard"][0] > 2 * stats["easy"][0]
    assert stats["hard"][1] > stats["easy"][1] + 0.02


def test_hard_scenes_have_compound_leaves(small_scenes):
    for seed in DIFFICULTY_SEEDS:
        assert any(leaf.compound_parent is not None for leaf in generate_world(seed, "hard").leaves)
    (hard,) = [s for s in small_scenes if s.world.difficulty == "hard"]
    leaflets = {leaf.instance_id for leaf in hard.world.leaves if leaf.compound_parent is not None}
    visible = {int(i) for i in np.unique(hard.pair.labels) if i}
    assert len(leaflets & visible) >= 3  # leaflets are rendered as instances of their own


def test_render_at_another_calibration_size(small_scenes):
    calib = StereoCalibration(width=640, height=480, fx=620.0, fy=620.0, cx=319.5, cy=239.5, baseline_m=0.06)
    world = small_scenes[0].world
    pair = render_pair(world, calib)
    for name in ("left_bgr", "right_bgr", "depth_m", "labels", "stem_mask", "normals", "edge_mm", "points_cam_m"):
        assert getattr(pair, name).shape[:2] == (480, 640), name
    assert pair.left_bgr.dtype == np.uint8 and pair.left_bgr.shape == (480, 640, 3)
    leaf = pair.labels > 0
    assert leaf.mean() > 0.05
    # Same plant, same camera height: the leaf share of the frame is similar at both sizes.
    assert leaf.mean() == pytest.approx((small_scenes[0].pair.labels > 0).mean(), rel=0.35)
    scene = GeneratedScene("s640", world, pair, calib)
    warped, in_view = _right_colour_at_gt_disparity(scene)
    diff = np.abs(warped.astype(np.float32) - pair.left_bgr.astype(np.float32)).mean(axis=2)[in_view]
    assert np.median(diff) <= 1.6 * world.noise_sigma + 1.5


def test_scene_folder_round_trip(small_scenes, tmp_path):
    scene = small_scenes[2]
    folder = write_scene_folder(scene, tmp_path)
    assert folder == tmp_path / scene.name
    assert scene_dirs(tmp_path) == [folder]  # the --scenes layout
    for name, image in (("left.png", scene.pair.left_bgr), ("right.png", scene.pair.right_bgr)):
        stored = cv2.imread(str(folder / name), cv2.IMREAD_UNCHANGED)
        assert stored is not None and stored.tobytes() == image.tobytes(), name
    gt = load_ground_truth(folder)
    assert gt.calibration == scene.calibration
    np.testing.assert_array_equal(gt.depth_m, scene.pair.depth_m)
    np.testing.assert_array_equal(gt.labels, scene.pair.labels)
    np.testing.assert_array_equal(gt.stem_mask, scene.pair.stem_mask)
    assert gt.labels.dtype == np.uint16 and gt.depth_m.dtype == np.float32
    # Normals and edge distances are stored as float16.
    np.testing.assert_allclose(gt.normals, scene.pair.normals, atol=2e-3)
    np.testing.assert_array_equal(np.isnan(gt.edge_mm), np.isnan(scene.pair.edge_mm))
    np.testing.assert_allclose(gt.edge_mm, scene.pair.edge_mm, rtol=2e-3, atol=1e-3, equal_nan=True)
    assert gt.world["seed"] == scene.world.seed and gt.world["difficulty"] == scene.world.difficulty
    leaves = gt.world["leaves"]
    assert isinstance(leaves, list) and len(leaves) == len(scene.world.leaves)
    assert {leaf["id"] for leaf in leaves} == {leaf.instance_id for leaf in scene.world.leaves}
    np.testing.assert_allclose(np.asarray(gt.world["camera_centre_m"], float), camera_for_world(scene.world).centre_m)
