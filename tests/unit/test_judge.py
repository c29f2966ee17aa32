"""The GT grasp judge, the expert point and the metric aggregation on hand-made ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from bench.judge import (
    GraspRecord,
    GroundTruth,
    JudgeThresholds,
    LeafTruth,
    MetricRules,
    aggregate,
    bootstrap_ci,
    criteria_markdown,
    edge_case_kinds,
    expert_point,
    judge_grasp,
    judge_record,
    paired_comparison,
    scene_oracle,
)

FX = 500.0  # px; at Z = 0.4 m one mm is 1.25 px
SIZE = 240
CENTRE = (100, 120)  # (u, v) of the disc leaf; its midrib runs along v = 120
RADIUS_PX = 60  # 48 mm
Z_LEAF, Z_BG = 0.4, 0.6


def make_truth(*, occluder: bool = False, stem: bool = False, tilt_deg: float = 0.0) -> GroundTruth:
    """A flat disc leaf (id 1) at 0.4 m over a background at 0.6 m; optional higher leaf, stem, tilt."""
    h = w = SIZE
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r = np.hypot(xx - CENTRE[0], yy - CENTRE[1])
    disc = r <= RADIUS_PX
    labels = np.where(disc, 1, 0).astype(np.uint16)
    depth = np.where(disc, Z_LEAF, Z_BG).astype(np.float32)
    px_per_mm = FX / (Z_LEAF * 1000)
    edge = np.where(disc, (RADIUS_PX - r) / px_per_mm, np.nan).astype(np.float32)
    midrib = np.where(disc, np.abs(yy - CENTRE[1]) / px_per_mm, np.nan).astype(np.float32)
    t = np.radians(tilt_deg)
    normals = np.zeros((h, w, 3), np.float32)
    normals[..., 2] = -1.0
    normals[disc] = (np.sin(t), 0.0, -np.cos(t))
    stem_mask = np.zeros((h, w), bool)
    if occluder:  # a second leaf 20 mm higher, over the disc's right part (x ≥ 112)
        over = (xx >= 112) & (xx < 200) & (np.abs(yy - CENTRE[1]) < 50)
        labels[over] = 2
        depth[over] = Z_LEAF - 0.02
        edge[over] = 20.0
        midrib[over] = 5.0
    if stem:  # a petiole lying on the leaf, 4 px wide at x = 60..63
        stem_mask[:, 60:64] = True
        labels[stem_mask] = 0
        edge[stem_mask] = np.nan
        midrib[stem_mask] = np.nan
    points = np.dstack([(xx - w / 2) * depth / FX, (yy - h / 2) * depth / FX, depth]).astype(np.float32)
    return GroundTruth(labels, depth, stem_mask, normals, edge, midrib, points, FX)


def point_at(truth: GroundTruth, u: int, v: int, dz_m: float = 0.0) -> tuple[float, float, float]:
    p = truth.points_m[v, u]
    return float(p[0]), float(p[1]), float(p[2]) + dz_m


def test_flat_leaf_centre_succeeds() -> None:
    truth = make_truth()
    verdict = judge_grasp(truth, CENTRE, point_at(truth, *CENTRE))
    assert verdict.success and verdict.reason is None
    assert verdict.leaf_id == 1
    assert verdict.edge_mm == pytest.approx(48.0)
    assert verdict.blocked_area_mm2 == 0.0


def test_near_the_true_edge_fails_edge() -> None:
    truth = make_truth()
    u = CENTRE[0] + RADIUS_PX - 4  # 3.2 mm from the outline
    assert judge_grasp(truth, (u, CENTRE[1]), point_at(truth, u, CENTRE[1])).reason == "edge"


def test_on_or_next_to_a_stem_fails_stem() -> None:
    truth = make_truth(stem=True)
    assert judge_grasp(truth, (61, 120), point_at(truth, 61, 120)).reason == "stem"
    # 8 px = 6.4 mm from the stem, on leaf: still within one finger width.
    verdict = judge_grasp(truth, (71, 120), point_at(truth, 71, 120))
    assert verdict.reason == "stem" and verdict.stem_mm is not None and verdict.stem_mm < 10


def test_under_an_overlapping_higher_leaf_fails_blocked() -> None:
    truth = make_truth(occluder=True)
    u = 105  # on the disc, 7 px = 5.6 mm from the higher leaf: inside the 15 mm footprint
    verdict = judge_grasp(truth, (u, 120), point_at(truth, u, 120))
    assert verdict.reason == "blocked" and verdict.blocked_area_mm2 is not None and verdict.blocked_area_mm2 > 10
    # Far enough left, the same leaf is fine.
    assert judge_grasp(truth, (85, 120), point_at(truth, 85, 120)).success


def test_off_leaf_fails_miss() -> None:
    truth = make_truth()
    assert judge_grasp(truth, (200, 20), point_at(truth, 200, 20)).reason == "miss"
    assert judge_grasp(truth, (-5, 20), (0.0, 0.0, 0.4)).reason == "miss"


def test_tilted_surface_fails_tilt() -> None:
    truth = make_truth(tilt_deg=40.0)
    verdict = judge_grasp(truth, CENTRE, point_at(truth, *CENTRE))
    assert verdict.reason == "tilt" and verdict.tilt_deg == pytest.approx(40.0, abs=0.1)
    assert judge_grasp(make_truth(tilt_deg=15.0), CENTRE, point_at(truth, *CENTRE)).success


def test_depth_mismatch_fails_depth() -> None:
    truth = make_truth()
    assert judge_grasp(truth, CENTRE, point_at(truth, *CENTRE, dz_m=0.010)).reason == "depth"
    assert judge_grasp(truth, CENTRE, point_at(truth, *CENTRE, dz_m=-0.004)).success
    assert judge_grasp(truth, CENTRE, (0.0, 0.0, float("nan"))).reason == "depth"


def test_expert_point_is_on_the_midrib_where_the_leaf_is_widest() -> None:
    truth = make_truth()
    expert = expert_point(truth, 1)
    assert expert is not None and expert.passes
    assert expert.midrib_mm <= MetricRules().expert_midrib_band_mm
    assert abs(expert.pixel[0] - CENTRE[0]) <= 2 and abs(expert.pixel[1] - CENTRE[1]) <= 2


def test_expert_point_avoids_the_blocked_part_but_stays_on_the_midrib() -> None:
    truth = make_truth(occluder=True)
    expert = expert_point(truth, 1)
    assert expert is not None and expert.passes
    assert expert.midrib_mm <= MetricRules().expert_midrib_band_mm
    assert judge_grasp(truth, expert.pixel, expert.point_m).success
    assert expert.pixel[0] < CENTRE[0]  # pushed left, away from the higher leaf


def test_judge_record_measures_gpa_and_fas() -> None:
    truth = make_truth()
    oracle = scene_oracle(truth)
    assert oracle.graspable and oracle.best_leaf == 1
    u, v = CENTRE[0] - 10, CENTRE[1] + 5  # 8 mm left, 4 mm off the midrib
    rec = judge_record(truth, oracle, scene="s", difficulty="easy", status="ok", pixel=(u, v),
                       point_m=point_at(truth, u, v), total_ms=150.0, grasp_ms=20.0)
    assert rec.success and rec.feature_aligned
    assert rec.expert_distance_mm == pytest.approx(np.hypot(10, 5) / 1.25, abs=1.5)
    refusal = judge_record(truth, oracle, scene="s", difficulty="easy", status="no_target", pixel=None, point_m=None)
    assert not refusal.success and refusal.reason == "no_target" and not refusal.correct_refusal


def test_edge_case_kinds() -> None:
    assert edge_case_kinds(LeafTruth(1, visible_px=50, full_px=100)) == ["occluded"]
    assert edge_case_kinds(LeafTruth(1, compound=True, visible_px=90, full_px=100)) == ["irregular"]
    assert edge_case_kinds(LeafTruth(1, shape="lanceolate", median_tilt_deg=35.0)) == ["irregular", "tilted"]
    assert edge_case_kinds(LeafTruth(1, visible_px=100, full_px=100)) == []


def rec(scene: str, success: bool, *, status: str = "ok", graspable: bool = True, reason: str | None = None,
        dist: float | None = None, aligned: bool | None = None, edge_case: tuple[str, ...] = (),
        ms: float = 100.0) -> GraspRecord:
    return GraspRecord(scene=scene, difficulty="easy", status=status, success=success, reason=reason,
                       graspable_scene=graspable, expert_distance_mm=dist, feature_aligned=aligned,
                       edge_case=list(edge_case), total_ms=ms, grasp_ms=ms / 10)


def test_aggregate_counts_refusals_and_edge_cases() -> None:
    records = [
        rec("a", True, dist=2.0, aligned=True, edge_case=("occluded",), ms=100),
        rec("b", False, reason="edge", dist=6.0, aligned=False, edge_case=("tilted",), ms=200),
        rec("c", False, status="no_target", reason="no_target", ms=300),  # graspable: a failure
        rec("d", False, status="no_target", reason="no_target", graspable=False, ms=400),  # correct refusal
    ]
    m = aggregate(records, resamples=200)
    assert m.scenes == 4 and m.osr_n == 3 and m.correct_refusals == 1 and m.ungraspable_scenes == 1
    assert m.osr == pytest.approx(100 / 3)
    assert m.gpa_mm == pytest.approx(4.0) and m.gpa_n == 2
    assert m.fas == pytest.approx(50.0) and m.fas_n == 2
    assert m.ech == pytest.approx(50.0) and m.ech_n == 2
    assert m.pt_ms == pytest.approx(250.0) and m.grasp_ms == pytest.approx(25.0)
    assert m.failures == {"edge": 1, "no_target": 1}
    assert m.osr_ci is not None and m.osr is not None
    assert 0.0 <= m.osr_ci[0] <= m.osr <= m.osr_ci[1] <= 100.0


def test_bootstrap_and_paired_comparison() -> None:
    assert bootstrap_ci([True] * 10) == (100.0, 100.0)
    assert bootstrap_ci([]) is None
    a = [rec("1", True), rec("2", True), rec("3", False), rec("4", True)]
    b = [rec("1", True), rec("2", False), rec("3", False), rec("4", False)]
    pc = paired_comparison(a, b)
    assert (pc["wins"], pc["losses"], pc["both_succeed"], pc["both_fail"]) == (2, 0, 1, 1)
    assert pc["mcnemar_p"] == pytest.approx(0.5)


def test_criteria_markdown_lists_every_threshold() -> None:
    text = criteria_markdown()
    for name in (*JudgeThresholds.model_fields, *MetricRules.model_fields):
        assert f"`{name}`" in text
    assert "slot depth 12 mm" in text
