"""The whole planner on generated scenes and on bad input: it answers ok, no_target or error, never crashes."""

import json

import cv2
import numpy as np
import pytest

from services.cli import main
from services.grasp.cnn import GraspCNN
from services.grasp.commands import load_planner
from services.grasp.config import GraspConfig
from services.grasp.planner import GraspPlanner
from services.grasp.settings import DEFAULT_MODEL_DIR
from services.perception.pipeline import Perception
from shared.errors import BadInput, ModelError
from shared.images import write_png
from shared.scene import LeafScene, SceneInfo
from tests.unit.test_grasp_geometry import CALIB, leaf


@pytest.fixture(scope="module")
def perceived(small_scenes):
    perception = Perception()
    return [perception.perceive(s.pair.left_bgr, s.pair.right_bgr, s.calibration, scene_id=s.name)
            for s in small_scenes]


@pytest.fixture(scope="module")
def hybrid_planner():
    return GraspPlanner(GraspConfig(), GraspCNN(DEFAULT_MODEL_DIR))


def test_default_model_loads_and_reports_its_version(hybrid_planner):
    assert hybrid_planner.cnn is not None and hybrid_planner.cnn.version.startswith("graspcnn-")
    hybrid_planner.cnn.canary()


def test_plans_on_generated_scenes_land_on_leaves(perceived, small_scenes, hybrid_planner):
    ok = 0
    for scene, truth in zip(perceived, small_scenes, strict=True):
        plan = hybrid_planner.plan(scene).plan
        assert plan.status in ("ok", "no_target")
        if plan.status == "ok":
            ok += 1
            u, v = (int(c) for c in plan.grasp.pixel)
            assert truth.pair.labels[v, u] > 0
            assert plan.decided_by in ("hybrid", "geometric_fallback")
            assert plan.timing_ms["grasp"] > 0 and plan.timing_ms["total"] >= plan.timing_ms["grasp"]
            assert len(plan.candidates) <= 20 and plan.model_version == hybrid_planner.cnn.version
            assert plan.leaf_id in plan.pareto_front or plan.leaf_id in [leaf.id for leaf in plan.leaves]
    assert ok >= 2


def _scene(leaves, depth, labels):
    info = SceneInfo(scene_id="t", calibration=CALIB, leaves=leaves, depth_backend="x", segmentation_backend="x")
    return LeafScene(info, depth, labels, np.zeros(labels.shape, bool), None)


def test_empty_scene_tiny_leaf_and_nan_depth_give_no_target(hybrid_planner):
    shape = (CALIB.height, CALIB.width)
    empty = hybrid_planner.plan(_scene([], np.full(shape, np.nan, np.float32), np.zeros(shape, np.uint16))).plan
    assert empty.status == "no_target" and "no leaves" in empty.reason
    labels = np.zeros(shape, np.uint16)
    labels[235:245, 315:325] = 1
    tiny = hybrid_planner.plan(_scene([leaf(area=0.5)], np.full(shape, 0.4, np.float32), labels)).plan
    assert tiny.status == "no_target" and "cm²" in tiny.reason
    labels[190:290, 270:370] = 1
    nan = hybrid_planner.plan(_scene([leaf()], np.full(shape, np.nan, np.float32), labels)).plan
    assert nan.status == "no_target"


def test_a_leaf_too_narrow_for_the_needle_array_is_skipped_with_the_reason():
    shape = (CALIB.height, CALIB.width)
    labels = np.zeros(shape, np.uint16)
    labels[234:246, 220:420] = 1  # a 12 px strip: its deepest point is 6 px from the margin
    plan = GraspPlanner(GraspConfig(mode="geometric"), None).plan(
        _scene([leaf()], np.full(shape, 0.4, np.float32), labels)).plan
    mm = 6 * 0.4 / CALIB.fx * 1000
    assert mm < GraspConfig().min_inscribed_radius_mm
    assert plan.status == "no_target" and "too narrow" in plan.reason


def test_neural_mode_without_model_is_an_error_not_a_crash():
    shape = (CALIB.height, CALIB.width)
    labels = np.zeros(shape, np.uint16)
    labels[190:290, 270:370] = 1
    plan = GraspPlanner(GraspConfig(mode="neural"), None).plan(_scene([leaf()], np.full(shape, 0.4, np.float32), labels))
    assert plan.plan.status == "error" and "model" in plan.plan.error


def test_load_planner_errors(tmp_path):
    with pytest.raises(ModelError):
        load_planner("hybrid", [], tmp_path)  # no model there
    with pytest.raises(BadInput, match="ablation"):
        load_planner("hybrid", ["nonsense"], None)
    assert load_planner("geometric", [], tmp_path).cnn is None  # geometric needs no model


def test_plan_cli_single_and_batch(tmp_path, small_scenes, capsys):
    from services.sim.scenes import write_scene_folder

    root = tmp_path / "scenes"
    for scene in small_scenes[:2]:
        write_scene_folder(scene, root)
    bad = root / "scene_bad"
    bad.mkdir()
    write_png(bad / "left.png", small_scenes[0].pair.left_bgr)
    (bad / "right.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    (bad / "calib.json").write_text(small_scenes[0].calibration.model_dump_json())
    first = root / small_scenes[0].name
    code = main(["plan", str(first / "left.png"), str(first / "right.png"), "--calib", str(first / "calib.json"),
                 "--json"])
    assert code == 0
    plan = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert plan["status"] in ("ok", "no_target") and plan["mode"] == "hybrid"
    assert set(plan["timing_ms"]) >= {"depth", "segmentation", "fusion", "grasp", "total"}
    if plan["status"] == "ok":
        assert set(plan["grasp"]) >= {"pixel", "point_m", "approach", "score", "scores"}
        assert set(plan["grasp"]["scores"]) >= {"geometric", "cnn", "cnn_confidence", "cnn_weight"}
    out = tmp_path / "results.jsonl"
    assert main(["plan", "--scenes", str(root), "--mode", "geometric", "--out", str(out),
                 "--picture", str(tmp_path / "pics")]) == 0
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert [x["scene"] for x in lines] == sorted(x["scene"] for x in lines)
    assert lines[-1]["status"] == "error" and "truncated" in lines[-1]["error"]
    assert all(x["mode"] == "geometric" for x in lines)
    assert (tmp_path / "pics" / f"{small_scenes[0].name}.png").exists()
    assert main(["plan", "--scenes", str(root), "--mode", "geometric"]) == 2  # --out missing
    assert main(["plan", str(first / "left.png"), str(first / "right.png"), "--calib", str(tmp_path / "x.json")]) == 2


class _PerLeafCNN:
    """S_ML alike for every candidate of a leaf, one value per leaf in the order the planner scores
    leaves (it calls predict once per leaf it tries, best-ranked first)."""

    version = "fake-per-leaf"

    def __init__(self, per_leaf: tuple[float, ...]) -> None:
        self.per_leaf, self.calls = per_leaf, 0

    def predict(self, patches):
        value = self.per_leaf[min(self.calls, len(self.per_leaf) - 1)]
        self.calls += 1
        return np.full(len(patches), value, np.float32)


def _two_flat_leaves():
    """Two flat 40 mm-radius discs 0.4 m away, side by side; leaf 1 the freer one (ranked first)."""
    shape = (CALIB.height, CALIB.width)
    depth, labels = np.full(shape, np.nan, np.float32), np.zeros(shape, np.uint16)
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    leaves = []
    for leaf_id, cx, clearance in ((1, 200, 120.0), (2, 440, 60.0)):
        disc = (xx - cx) ** 2 + (yy - 240) ** 2 <= 60**2
        depth[disc], labels[disc] = 0.4, leaf_id
        leaves.append(leaf(leaf_id, centroid=(float(cx), 240.0), clearance=clearance, extent=60.0, area=50.0)
                      .model_copy(update={"pixels": int(disc.sum()), "valid_depth_pixels": int(disc.sum()),
                                          "centroid_m": ((cx - CALIB.cx) * 0.4 / CALIB.fx, 0.0, 0.4),
                                          "bbox_px": (cx - 61, 178, cx + 61, 302)}))
    return _scene(leaves, depth, labels)


@pytest.mark.parametrize(("veto", "per_leaf", "leaf_id", "vetoed"), [
    (0.5, (0.3, 0.8), 2, True),    # best leaf below the threshold, the next above: the next leaf
    (0.5, (0.8, 0.3), 1, False),   # best leaf above: left alone, whatever the next one scores
    (0.25, (0.3, 0.8), 1, False),  # the same scores under a lower threshold: left alone
    (0.0, (0.3, 0.8), 1, False),   # the veto off
    (0.5, (0.3, 0.3), 1, True),    # every leaf below: the best leaf is kept as the fallback
])
def test_the_leaf_veto_moves_to_the_next_leaf_only_when_the_best_leafs_s_ml_is_below_it(veto, per_leaf, leaf_id,
                                                                                         vetoed):
    scene = _two_flat_leaves()
    assert GraspPlanner(GraspConfig(mode="geometric")).plan(scene).leaf_id == 1
    result = GraspPlanner(GraspConfig(mode="hybrid", cnn_leaf_veto=veto), _PerLeafCNN(per_leaf)).plan(scene)
    assert result.plan.status == "ok" and result.leaf_id == leaf_id
    assert result.plan.candidates[result.chosen_index].validated is True
    assert ("leaf 1: CNN predicts failure" in (result.plan.reason or "")) is vetoed
    # The veto belongs to the hybrid: neural-only ranks by S_ML within the leaf and keeps the leaf order.
    neural = GraspPlanner(GraspConfig(mode="neural", cnn_leaf_veto=veto), _PerLeafCNN(per_leaf)).plan(scene)
    assert neural.leaf_id == 1


def _merged_pair_and_disc():
    """Leaf 1: two 47 × 20 mm leaflets meeting in a V, merged into one instance (notches where their
    outlines cross), the freer one, ranked first; leaf 2: one 40 mm disc."""
    shape = (CALIB.height, CALIB.width)
    depth, labels = np.full(shape, np.nan, np.float32), np.zeros(shape, np.uint16)
    pair = np.zeros(shape, np.uint8)
    cv2.ellipse(pair, (150, 240), (70, 30), 35, 0, 360, 1, -1)
    cv2.ellipse(pair, (230, 240), (70, 30), -35, 0, 360, 1, -1)
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    disc = (xx - 470) ** 2 + (yy - 240) ** 2 <= 60**2
    leaves = []
    for leaf_id, mask, cx, clearance in ((1, pair > 0, 190, 120.0), (2, disc, 470, 60.0)):
        depth[mask], labels[mask] = 0.4, leaf_id
        ys, xs = np.nonzero(mask)
        leaves.append(leaf(leaf_id, centroid=(float(cx), 240.0), clearance=clearance, extent=60.0, area=50.0)
                      .model_copy(update={"pixels": int(mask.sum()), "valid_depth_pixels": int(mask.sum()),
                                          "centroid_m": ((cx - CALIB.cx) * 0.4 / CALIB.fx, 0.0, 0.4),
                                          "bbox_px": (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)}))
    return _scene(leaves, depth, labels)


def test_a_leaf_that_looks_like_merged_leaflets_is_tried_after_the_convex_ones():
    from services.grasp.leaf_selection import leaf_solidity

    scene = _merged_pair_and_disc()
    pair, disc = scene.leaves
    assert leaf_solidity(scene.labels, disc, CALIB, 2.0) > 0.97
    assert leaf_solidity(scene.labels, pair, CALIB, 2.0) < 0.9
    assert GraspPlanner(GraspConfig(mode="geometric", min_leaf_solidity=0.0)).plan(scene).leaf_id == 1  # off: the ranking alone
    assert GraspPlanner(GraspConfig(mode="geometric")).plan(scene).leaf_id == 2
    # Only the order changes: with no convex leaf left, the merged one is still planned on.
    only_pair = _scene([pair], np.where(scene.labels == 1, scene.depth_m, np.nan), np.where(scene.labels == 1, 1, 0)
                       .astype(np.uint16))
    assert GraspPlanner(GraspConfig(mode="geometric")).plan(only_pair).leaf_id == 1


def test_serration_is_closed_over_before_the_solidity_is_measured():
    from services.grasp.leaf_selection import leaf_solidity

    shape = (CALIB.height, CALIB.width)
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    r = np.hypot(xx - 320, yy - 240)
    teeth = 60 - 4 * (np.cos(24 * np.arctan2(yy - 240, xx - 320)) > 0)  # 24 teeth 4 px (2.7 mm) deep
    labels = (r <= teeth).astype(np.uint16)
    serrated = leaf(1).model_copy(update={"bbox_px": (259, 179, 381, 301)})
    open_teeth, closed = leaf_solidity(labels, serrated, CALIB, 0.0), leaf_solidity(labels, serrated, CALIB, 5.0)
    assert open_teeth < 0.93 and closed > 0.97
