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
    # Fine-tuning from the export, backgrounds recoloured: the lineage is kept in the manifest.
    tuned = tmp_path / "tuned"
    assert main(["--seeds", "63000-63001", "--cached-only", "--cache", str(cache), "--steps", "2", "--threads", "1",
                 "--init", str(out / "model.onnx"), "--background-p", "1", "--out", str(tuned)]) == 0
    child = LearnedSegmenter(SegmentationConfig(backend="learned", learned_model_dir=tuned)).manifest
    assert child["parent"]["sha256"] == seg.manifest["sha256"]
    assert child["sha256"] != seg.manifest["sha256"]


def test_fine_tuning_starts_from_what_the_file_computes(tmp_path: Path) -> None:
    import onnxruntime as ort
    import torch

    from services.trainer.leaf_seg_train import LeafSegNet, export, init_from_onnx

    torch.manual_seed(0)
    net = LeafSegNet()
    net.train()
    with torch.no_grad():
        net(torch.rand(4, 3, 64, 64))  # running statistics away from their defaults
    net.eval()
    export(net, tmp_path / "m.onnx")
    x = torch.rand(2, 3, 64, 64)
    restored = LeafSegNet()
    init_from_onnx(restored, tmp_path / "m.onnx", x)
    restored.train()  # batch statistics: the calibration makes them reproduce the file here
    with torch.no_grad():
        got = restored(x).numpy()
    sess = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    want = np.concatenate([sess.run(None, {"image": x[i : i + 1].numpy()})[0] for i in range(2)])
    assert np.abs(got - want).max() < 1e-3 * max(1.0, float(np.abs(want).max()))
