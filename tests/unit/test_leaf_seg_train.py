"""The leaf segmenter's training command writes a model and manifest that perception loads."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.perception.learned_segmentation import LearnedSegmenter
from services.perception.segmentation import SegmentationConfig
from services.trainer.leaf_seg_data import cache_path, targets_from_labels
from services.trainer.leaf_seg_train import WORK_SCALE, main


def _fake_scene(seed: int, folder: Path) -> None:
    rng = np.random.default_rng(seed)
    labels = np.zeros((208, 240), np.uint16)
    labels[40:120, 30:110] = 1
    labels[60:150, 110:200] = 2  # touching the first: the outline band must part them
    image = rng.integers(60, 90, (208, 240, 3)).astype(np.uint8)
    image[labels > 0] = (40, 150, 60)
    leaf, boundary = targets_from_labels(labels)
    np.savez_compressed(cache_path(folder, seed, WORK_SCALE), difficulty="easy", image=image, leaf=leaf,
                        boundary=boundary, stem=np.zeros_like(leaf))


def test_outline_targets_part_touching_leaves() -> None:
    labels = np.zeros((20, 20), np.uint16)
    labels[2:10, 2:18] = 1
    labels[10:18, 2:18] = 2
    leaf, boundary = targets_from_labels(labels)
    assert leaf.sum() == 16 * 16
    assert boundary[9, 5] == 1 and boundary[10, 5] == 1  # both sides of the shared edge
    assert boundary[5, 9] == 0  # inside a leaf


def test_training_command_writes_a_loadable_model(tmp_path: Path) -> None:
    cache, out = tmp_path / "cache", tmp_path / "model"
    cache.mkdir()
    for seed in (63000, 63001):
        _fake_scene(seed, cache)
    assert main(["--seeds", "63000-63001", "--cached-only", "--cache", str(cache), "--steps", "3",
                 "--threads", "1", "--out", str(out)]) == 0
    seg = LearnedSegmenter(SegmentationConfig(backend="learned", learned_model_dir=out))
    assert seg.manifest["data"]["seeds_used"] == [63000, 63001]
    logits = seg.maps(np.zeros((1080, 1440, 3), np.uint8))
    assert logits.shape == (3, 432, 576)
