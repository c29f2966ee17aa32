"""Geometric grasp pipeline pieces against shapes whose answers are known."""

import numpy as np
import pytest

from services.grasp.candidates import extract_patches, top_candidates
from services.grasp.config import GraspConfig
from services.grasp.decision import decide
from services.grasp.kalman import PointFilter
from services.grasp.leaf_selection import pareto_front, score_leaves
from services.grasp.score_maps import compute_score_maps
from services.grasp.validation import validate_point
from shared.calibration import StereoCalibration
from shared.patch_spec import PATCH_CHANNELS
from shared.scene import LeafProperties

CALIB = StereoCalibration(width=640, height=480, fx=600, fy=600, cx=319.5, cy=239.5, baseline_m=0.08)


def leaf(leaf_id=1, *, centroid=(320.0, 240.0), clearance=50.0, extent=50.0, dist=0.4, border=False, area=20.0,
         normal=(0, 0, -1)):
    return LeafProperties(id=leaf_id, pixels=5000, valid_depth_pixels=5000, centroid_px=centroid,
                          centroid_m=(0.0, 0.0, dist), mean_distance_m=dist, area_cm2=area, normal=normal,
                          plane_residual_mm=0.1, occlusion_ratio=0.0, touches_border=border, clearance_px=clearance,
                          extent_px=extent, axis_angle_rad=0.0, bbox_px=(270, 190, 370, 290))


def test_leaf_scores_follow_the_paper_formulas():
    cfg = GraspConfig()
    (s,) = score_leaves([leaf(clearance=30, extent=90, dist=0.45, centroid=(400.0, 300.0))], CALIB, cfg)
    assert s.clutter == pytest.approx(30 / 120)
    assert s.distance == pytest.approx(np.exp(-0.45 / 0.3))
    d_max = np.hypot(319.5, 239.5)
    assert s.visibility == pytest.approx(1 - np.hypot(400 - 319.5, 300 - 239.5) / d_max)
    assert s.total == pytest.approx(0.35 * s.clutter + 0.35 * s.distance + 0.30 * s.visibility)
    (b,) = score_leaves([leaf(border=True)], CALIB, cfg)
    assert b.visibility == 0.0


def test_too_small_or_too_steep_leaves_are_not_eligible():
    from services.grasp.leaf_selection import eligible

    down = np.array([0.0, 0.0, 1.0])
    cfg = GraspConfig()
    assert eligible(leaf(), cfg, down)
    assert not eligible(leaf(area=cfg.min_leaf_area_cm2 / 2), cfg, down)
    for tilt, ok in ((20.0, True), (40.0, False)):
        n = (0.0, np.sin(np.radians(tilt)), -np.cos(np.radians(tilt)))
        assert eligible(leaf(normal=n), cfg, down) is ok
    # Steepness is against the gantry vertical, not the optical axis: a 40° camera tilt sees it flat.
    tilted_down = np.array([0.0, np.sin(np.radians(40)), np.cos(np.radians(40))])
    horizontal = tuple(-tilted_down)  # a horizontal leaf's normal faces up, against the descent
    assert eligible(leaf(normal=horizontal), cfg, tilted_down) and not eligible(leaf(normal=horizontal), cfg, down)


def test_isolated_leaf_beats_cluttered_one_and_ablation_changes_the_pick():
    isolated = leaf(1, clearance=120, extent=40, dist=0.5)
    cluttered_close = leaf(2, clearance=2, extent=60, dist=0.3)
    ranked = score_leaves([isolated, cluttered_close], CALIB, GraspConfig())
    assert ranked[0].leaf.id == 1
    ranked = score_leaves([isolated, cluttered_close], CALIB, GraspConfig(without=frozenset({"clutter"})))
    assert ranked[0].leaf.id == 2
    front = pareto_front(ranked)
    assert ranked[0].leaf.id in front and set(front) <= {1, 2}


def _plane_scene(tilt_deg: float, z0: float = 0.4, radius_px: int = 80):
    """A disc leaf on a plane tilted about the camera x axis, seen by CALIB."""
    v, u = np.mgrid[0:CALIB.height, 0:CALIB.width].astype(np.float64)
    ry = (v - CALIB.cy) / CALIB.fy
    t = np.tan(np.radians(tilt_deg))
    # Plane Z = z0 + t·Y with Y = ry·Z  →  Z = z0 / (1 − t·ry)
    z = (z0 / (1 - t * ry)).astype(np.float32)
    labels = ((u - 320) ** 2 + (v - 240) ** 2 <= radius_px**2).astype(np.uint16)
    return z, labels


def test_flatness_and_approach_on_tilted_planes():
    cfg = GraspConfig()
    stem = np.zeros((CALIB.height, CALIB.width), bool)
    for tilt in (0.0, 20.0):
        z, labels = _plane_scene(tilt)
        maps = compute_score_maps(z, labels, stem, 1, (240, 160, 400, 320), CALIB, np.array([0, 0, 1.0]), cfg)
        centre = (240 - maps.y0, 320 - maps.x0)
        # The paper's units: metric depth (m) per pixel, 0.4 m / 600 px = 0.667 mm per pixel here.
        m_per_px = 0.4 / CALIB.fx
        assert maps.maps["flatness"][centre] == pytest.approx(np.exp(-5 * np.tan(np.radians(tilt)) * m_per_px),
                                                              abs=1e-4)
        assert maps.maps["approach_normal"][centre] == pytest.approx(np.cos(np.radians(tilt)), abs=0.02)
        assert maps.maps["approach_ray"][centre] == pytest.approx(1.0, abs=1e-3)
        # Edge distance grows inwards and peaks at the deepest point (radius 80 px = 53 mm > d_safe).
        assert maps.maps["edge"][centre] == pytest.approx(1.0)
        half = (240 - maps.y0, 320 + 40 - maps.x0)
        assert maps.maps["edge"][half] == pytest.approx(0.5, abs=0.02)
        rim = (240 - maps.y0, 320 + 79 - maps.x0)
        assert maps.maps["edge"][rim] < 0.3
        assert (maps.geometric[~maps.mask] == 0).all()


def test_normals_come_from_a_plane_fit_not_from_stereo_terraces():
    z, labels = _plane_scene(20.0)
    terraced = (np.round(z / 0.001) * 0.001).astype(np.float32)  # 1 mm steps (pixel-wise: 11–29° spread)
    stem = np.zeros(labels.shape, bool)
    maps = compute_score_maps(terraced, labels, stem, 1, (240, 160, 400, 320), CALIB, np.array([0, 0, 1.0]),
                              GraspConfig())
    inner = maps.mask & (maps.edge_mm > 10)
    tilt = np.degrees(np.arccos(np.clip(maps.maps["approach_normal"][inner], 0, 1)))
    assert np.percentile(tilt, 5) > 17 and np.percentile(tilt, 95) < 23  # no flat-looking terrace tops


def test_edge_saturates_at_d_safe_in_the_papers_form_and_ignores_holes():
    z, labels = _plane_scene(0.0)
    stem = np.zeros((CALIB.height, CALIB.width), bool)
    bbox = (240, 160, 400, 320)
    paper = compute_score_maps(z, labels, stem, 1, bbox, CALIB, np.array([0, 0, 1.0]),
                               GraspConfig(edge_saturation="d_safe"))
    half = (240 - paper.y0, 320 + 40 - paper.x0)  # 40 px = 26.7 mm from the rim, beyond d_safe = 15 mm
    assert paper.maps["edge"][half] == pytest.approx(1.0)
    # A stereo hole inside the leaf is not its margin: the deepest point stays the disc's centre.
    holed = labels.copy()
    holed[236:244, 296:304] = 0
    maps = compute_score_maps(z, holed, stem, 1, bbox, CALIB, np.array([0, 0, 1.0]), GraspConfig())
    assert maps.edge_mm[240 - maps.y0, 290 - maps.x0] == pytest.approx(50 * 0.4 / CALIB.fx * 1000, rel=0.03)
    assert maps.maps["edge"][240 - maps.y0, 300 - maps.x0] == 0.0  # off the mask: no score in the hole


def test_stem_penalty_and_ablation():
    cfg = GraspConfig()
    z, labels = _plane_scene(0.0)
    stem = np.zeros(labels.shape, bool)
    stem[235:245, 250:330] = True  # a petiole lying across the leaf's left half
    labels[stem] = 0
    maps = compute_score_maps(z, labels, stem, 1, (240, 160, 400, 320), CALIB, np.array([0, 0, 1.0]), cfg)
    near = maps.maps["stem"][250 - maps.y0, 300 - maps.x0]  # 5 px = 3.3 mm below the petiole
    far = maps.maps["stem"][240 - maps.y0, 390 - maps.x0]
    assert near == pytest.approx(1 - np.exp(-cfg.stem_alpha_per_mm * 5 * 0.4 / CALIB.fx * 1000), abs=0.08)
    assert near < 0.75 and far > 0.99
    no_stem = compute_score_maps(z, labels, stem, 1, (240, 160, 400, 320), CALIB, np.array([0, 0, 1.0]),
                                 GraspConfig(without=frozenset({"stem"})))
    assert no_stem.geometric[250 - maps.y0, 300 - maps.x0] > maps.geometric[250 - maps.y0, 300 - maps.x0]


def test_candidates_are_separated_sorted_and_patches_follow_the_spec():
    cfg = GraspConfig()
    z, labels = _plane_scene(10.0)
    stem = np.zeros(labels.shape, bool)
    maps = compute_score_maps(z, labels, stem, 1, (240, 160, 400, 320), CALIB, np.array([0, 0, 1.0]), cfg)
    pix = top_candidates(maps, 20, 10.0)
    assert 1 <= len(pix) <= 20
    d = np.hypot(*(pix[:, None, :] - pix[None, :, :]).transpose(2, 0, 1))
    assert (d[~np.eye(len(pix), dtype=bool)] >= 10).all()
    scores = maps.geometric[pix[:, 1] - maps.y0, pix[:, 0] - maps.x0]
    assert (np.diff(scores) <= 1e-6).all()
    patches = extract_patches(maps, pix, CALIB, cfg.patch_footprint_m)
    assert patches.shape == (len(pix), len(PATCH_CHANNELS), 32, 32) and patches.dtype == np.float32
    mask = patches[:, PATCH_CHANNELS.index("mask")]
    assert set(np.unique(mask)) <= {0.0, 1.0}
    assert np.abs(patches[:, 0, 16, 16]).max() < 0.05  # depth is relative to the centre
    assert np.isfinite(patches).all()


def test_decision_formulas():
    geo = np.array([0.8, 0.6, 0.4])
    cnn = np.array([0.95, 0.5, 0.1])
    d = decide(geo, cnn, GraspConfig())
    conf = np.abs(cnn - 0.5) * 2
    w = np.minimum(0.3, 0.6 * conf)
    np.testing.assert_allclose(d.weights, w, atol=1e-6)
    np.testing.assert_allclose(d.scores, (1 - w) * geo / 0.8 + w * cnn, atol=1e-6)
    assert d.decided_by == "hybrid"
    unsure = decide(geo, np.array([0.55, 0.45, 0.6]), GraspConfig())
    assert unsure.decided_by == "geometric_fallback" and (unsure.weights == 0).all()
    static = decide(geo, cnn, GraspConfig(mode="static"))
    np.testing.assert_allclose(static.scores, 0.7 * geo / 0.8 + 0.3 * cnn)
    neural = decide(geo, cnn, GraspConfig(mode="neural"))
    assert int(np.argmax(neural.scores)) == 0 and neural.decided_by == "neural"
    capped = decide(geo, cnn, GraspConfig(cnn_cap=1.0))
    assert capped.weights[0] == pytest.approx(0.6 * 0.9)
    fixed = decide(geo, cnn, GraspConfig(without=frozenset({"confidence_weighting"})))
    assert (fixed.weights == 0.3).all()
    assert decide(geo, None, GraspConfig()).decided_by == "geometric_fallback"


def test_kalman_smooths_and_resets_per_plant():
    f = PointFilter(0.001, 0.004)
    rng = np.random.default_rng(0)
    truth = np.array([0.01, -0.02, 0.4])
    est = [f.update("A01", truth + rng.normal(0, 0.004, 3)) for _ in range(30)]
    assert np.linalg.norm(est[-1] - truth) < 0.004
    jump = f.update("A02", np.array([0.1, 0.1, 0.5]))
    np.testing.assert_allclose(jump, [0.1, 0.1, 0.5])


def test_validation_refuses_blocked_corridor_and_out_of_workspace():
    cfg = GraspConfig()
    z, labels = _plane_scene(0.0)
    stem = np.zeros(labels.shape, bool)
    point = np.array([0.0, 0.0, 0.4])
    assert validate_point((320, 240), point, 1, z, labels, stem, CALIB, cfg) is None
    z2, labels2 = z.copy(), labels.copy()
    labels2[230:250, 325:345] = 2  # another leaf 3 cm higher, beside the point
    z2[230:250, 325:345] = 0.37
    assert "corridor" in validate_point((320, 240), point, 1, z2, labels2, stem, CALIB, cfg)
    # An unsegmented surface (label 0) above the lamina blocks the fingers just the same; a sliver does not.
    z3, labels3 = z.copy(), labels.copy()
    labels3[236:244, 325:333] = 0  # 8 × 8 px = 28 mm² at 0.37 m
    z3[236:244, 325:333] = 0.37
    assert "corridor" in validate_point((320, 240), point, 1, z3, labels3, stem, CALIB, cfg)
    labels3[236:244, 325:333], z3[236:244, 325:333] = 1, z[236:244, 325:333]
    labels3[239:241, 325:331], z3[239:241, 325:331] = 0, 0.37  # 2 × 6 px ≈ 5 mm²
    assert validate_point((320, 240), point, 1, z3, labels3, stem, CALIB, cfg) is None
    assert "workspace" in validate_point((320, 240), np.array([0, 0, 0.95]), 1, z, labels, stem, CALIB, cfg)
    assert "depth" in validate_point((320, 240), np.array([0, 0, np.nan]), 1, z, labels, stem, CALIB, cfg)


def test_unknown_ablation_is_refused():
    with pytest.raises(ValueError, match="unknown ablation"):
        GraspConfig(without=frozenset({"vibes"}))


def test_approach_is_the_gantry_vertical_in_the_camera_frame():
    from shared.scene import CameraPose, SceneInfo

    def approach(pose):
        return SceneInfo(scene_id="a", calibration=CALIB, leaves=[], camera_pose=pose, depth_backend="x",
                         segmentation_backend="x").approach_in_camera()

    np.testing.assert_allclose(approach(None), [0, 0, 1])
    # A camera looking straight down (roll 180° in the gantry frame) descends along its optical axis.
    np.testing.assert_allclose(approach(CameraPose(x_m=1, y_m=0.5, z_m=0.6, roll_deg=180.0)), [0, 0, 1], atol=1e-9)
    tilted = approach(CameraPose(x_m=1, y_m=0.5, z_m=0.6, roll_deg=170.0))
    assert tilted[2] == pytest.approx(np.cos(np.radians(10)), abs=1e-6) and abs(tilted[1]) > 0.1


def test_a_leaflet_where_a_finger_lands_blocks_and_the_same_leaflet_along_the_midrib_does_not():
    # The fingers close across the midrib: with the midrib along image x they land 15–19 mm above and
    # below the point in the image (0.67 mm a pixel at 0.4 m), where a compound leaf's next leaflet lies.
    cfg = GraspConfig()
    z, labels = _plane_scene(0.0)
    stem = np.zeros(labels.shape, bool)
    point = np.array([0.0, 0.0, 0.4])
    labels[264:271, 317:324] = 2  # 16–20 mm from the point along image y, 8 mm higher: under a finger
    z[264:271, 317:324] = 0.392
    along_x = validate_point((320, 240), point, 1, z, labels, stem, CALIB, cfg, midrib_angle_rad=0.0)
    assert along_x is not None and "finger" in along_x
    # Turned 90°, the fingers land left and right of the point: that leaflet is beside the pads' width.
    assert validate_point((320, 240), point, 1, z, labels, stem, CALIB, cfg, midrib_angle_rad=np.pi / 2) is None
    assert validate_point((320, 240), point, 1, z, labels, stem, CALIB, cfg.model_copy(update={"finger_check": False}),
                          midrib_angle_rad=0.0) is None
    own = labels.copy()
    own[264:271, 317:324] = 1  # the target's own lamina rising there: the curl rule's business
    assert validate_point((320, 240), point, 1, z, own, stem, CALIB, cfg, midrib_angle_rad=0.0) is None
    below = z.copy()
    below[264:271, 317:324] = 0.41  # a leaflet under the target is pushed down, not met
    assert validate_point((320, 240), point, 1, below, labels, stem, CALIB, cfg, midrib_angle_rad=0.0) is None
    # A rachis where a finger lands, level with the lamina: the finger meets it before the lamina is in the slot.
    flat, _ = _plane_scene(0.0)
    rachis = np.zeros(labels.shape, bool)
    rachis[264:268, 300:340] = True
    refused = validate_point((320, 240), point, 1, flat, own, rachis, CALIB, cfg, midrib_angle_rad=0.0)
    assert refused is not None and "stem under a finger" in refused
    assert validate_point((320, 240), point, 1, flat, own, rachis, CALIB, cfg, midrib_angle_rad=np.pi / 2) is None
