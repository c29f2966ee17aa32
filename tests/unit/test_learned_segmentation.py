"""The learned leaf segmenter: the shipped weights load, are the ones their manifest names, were
trained on their own seed range, and find leaves on generated scenes nobody trained or tuned on."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.middlebury import DATA_DIR
from bench.perception_bench import IOU_MATCH, MIN_VISIBLE_PX, match_instances
from bench.seeds import BENCH_SETS, LEAF_SEG_HELDOUT_SEEDS, LEAF_SEG_TRAINING_SEEDS, RESERVED_SEEDS
from services.perception.depth import DepthConfig, make_depth_backend
from services.perception.learned_segmentation import (
    DEFAULT_LEAF_SEG_DIR,
    LearnedSegmenter,
    load_leaf_seg_manifest,
)
from services.perception.pipeline import Perception, PerceptionConfig
from services.perception.segmentation import SegmentationConfig
from services.perception.segmenters import CascadeSegmenter, largest_leaf_cm2, make_segmenter
from services.sim.plant import generate_world
from services.sim.render import render_pair
from services.sim.scenes import DEFAULT_CALIBRATION
from shared.errors import ModelError
from shared.scene_folders import load_stereo_input

# The shipped weights on these held-out scenes (one per hard level; never trained or tuned on) find
# 88 of 100 GT leaves (classical: 64 on the same scenes); the floor is below that by a margin for
# thread-count rounding and above the classical backend, so a model that lost what it learned fails.
HELDOUT = ((LEAF_SEG_HELDOUT_SEEDS.start + 90, "compound"), (LEAF_SEG_HELDOUT_SEEDS.start + 91, "crowded"),
           (LEAF_SEG_HELDOUT_SEEDS.start + 92, "tilted_nopose"), (LEAF_SEG_HELDOUT_SEEDS.start + 93, "wild"))
RECALL_FLOOR = 0.80


def test_shipped_weights_load_and_match_their_manifest() -> None:
    seg = make_segmenter(SegmentationConfig(backend="learned"))
    assert isinstance(seg, LearnedSegmenter)
    manifest = seg.manifest
    assert manifest["architecture"]["parameters"] <= 1_000_000
    used = manifest["data"]["seeds_used"]
    assert used and all(s in LEAF_SEG_TRAINING_SEEDS for s in used)
    others = {**{k: v for k, v in RESERVED_SEEDS.items() if k != "leaf_seg_training"},
              **{f"bench {n}": b.seeds for n, b in BENCH_SETS.items()}}
    for name, seeds in others.items():
        assert not any(s in seeds for s in used), f"training seeds overlap {name}"


def test_a_tampered_or_missing_model_is_refused(tmp_path: Path) -> None:
    folder = tmp_path / "model"
    shutil.copytree(DEFAULT_LEAF_SEG_DIR, folder)
    with (folder / "model.onnx").open("ab") as f:
        f.write(b"\0")
    with pytest.raises(ModelError) as err:
        load_leaf_seg_manifest(folder)
    assert err.value.code == "model_malformed"
    (folder / "model.onnx").unlink()
    with pytest.raises(ModelError) as err:
        LearnedSegmenter(SegmentationConfig(backend="learned", learned_model_dir=folder))
    assert err.value.code == "model_missing"


@pytest.mark.slow
def test_shipped_weights_reach_the_recall_floor_on_held_out_hard_scenes() -> None:
    seg = LearnedSegmenter(SegmentationConfig(backend="learned"))
    depth = make_depth_backend(DepthConfig())
    hits = total = 0
    for seed, level in HELDOUT:
        pair = render_pair(generate_world(seed, level), DEFAULT_CALIBRATION)
        z = DEFAULT_CALIBRATION.depth_from_disparity(depth.disparity(pair.left_bgr, pair.right_bgr, DEFAULT_CALIBRATION))
        out = seg.segment(pair.left_bgr, z, DEFAULT_CALIBRATION.fx)
        assert out.labels.shape == pair.labels.shape and out.labels.dtype == np.uint16
        iou, gt_px, _ = match_instances(pair.labels, out.labels)
        gt = [i for i in range(1, len(gt_px)) if gt_px[i] >= MIN_VISIBLE_PX]
        hits += sum(bool(iou[i, 1:].max(initial=0.0) >= IOU_MATCH) for i in gt)
        total += len(gt)
    assert total >= 20
    assert hits / total >= RECALL_FLOOR, f"recall {hits}/{total}"


def test_no_leaves_in_empty_frames() -> None:
    seg = LearnedSegmenter(SegmentationConfig(backend="learned"))
    h, w = DEFAULT_CALIBRATION.height, DEFAULT_CALIBRATION.width
    nan = np.full((h, w), np.nan, np.float32)
    black = np.zeros((h, w, 3), np.uint8)
    assert seg.segment(black, nan, DEFAULT_CALIBRATION.fx).labels.max() == 0
    soil = np.empty_like(black)
    soil[:] = (50, 70, 100)
    soil = (soil + np.random.default_rng(0).normal(0, 6, soil.shape)).clip(0, 255).astype(np.uint8)
    assert seg.segment(soil, nan, DEFAULT_CALIBRATION.fx).labels.max() == 0


@pytest.mark.slow
def test_the_cascade_asks_the_learned_segmenter_only_where_colour_finds_no_leaf() -> None:
    # Validation twin 22012 (compound, bench.seeds VALIDATION_SEEDS): a plant the colour test does not
    # see at all (classical: no instance), which the learned segmenter finds.
    cascade = make_segmenter(SegmentationConfig(backend="cascade"))
    assert isinstance(cascade, CascadeSegmenter)
    depth = make_depth_backend(DepthConfig())
    pair = render_pair(generate_world(22012, "compound"), DEFAULT_CALIBRATION)
    z = DEFAULT_CALIBRATION.depth_from_disparity(depth.disparity(pair.left_bgr, pair.right_bgr, DEFAULT_CALIBRATION))
    classical = cascade.classical.segment(pair.left_bgr, z, DEFAULT_CALIBRATION.fx)
    assert largest_leaf_cm2(classical, z, DEFAULT_CALIBRATION.fx) < 4.0
    out = cascade.segment(pair.left_bgr, z, DEFAULT_CALIBRATION.fx)
    assert cascade.fallbacks == 1
    iou, gt_px, _ = match_instances(pair.labels, out.labels)
    assert sum(bool(iou[i, 1:].max(initial=0.0) >= IOU_MATCH) for i in range(1, len(gt_px))) >= 1
    # Its green rachises are classical's stems (the learned stem map marks almost none), and the
    # planner's finger check needs them: most of the true stem lies within 2 px of the stem mask,
    # and no stem pixel is on a learned leaf.
    assert classical.labels.max() == 0 and classical.stem_mask.any()
    near = cv2.dilate(out.stem_mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert (near & pair.stem_mask).sum() / pair.stem_mask.sum() > 0.5
    assert not (out.stem_mask & (out.labels > 0)).any()
    # Where colour finds leaves (the real tomato pair, where the learned segmenter calls wood and the
    # QR label leaves), the cascade is the classical segmenter.
    rex = DATA_DIR / "rex_tomato_pair1"
    if rex.is_dir():
        stereo = load_stereo_input(rex / "left.png", rex / "right.png", rex / "calib.json")
        perceived = {}
        for backend in ("classical", "cascade"):
            perception = Perception(PerceptionConfig(segmentation=SegmentationConfig(backend=backend)))
            perceived[backend] = perception.perceive(stereo.left_bgr, stereo.right_bgr, stereo.calibration)
        assert isinstance(perception.segmenter, CascadeSegmenter) and perception.segmenter.fallbacks == 0
        np.testing.assert_array_equal(perceived["cascade"].labels, perceived["classical"].labels)
