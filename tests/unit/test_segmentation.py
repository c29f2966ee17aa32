"""Segmentation backends: classical on generated scenes; YOLOv8-seg decoding with a graph built here."""

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from services.perception.depth import DepthConfig, SgbmDepth
from services.perception.segmentation import (
    ClassicalSegmenter,
    SegmentationConfig,
    YoloOnnxSegmenter,
    excess_green_mask,
    letterbox,
)
from shared.errors import ModelError


def instance_recall(gt: np.ndarray, pred: np.ndarray, min_pixels: int) -> tuple[int, int]:
    gt, pred = gt.astype(np.int64), pred.astype(np.int64)
    ids = [i for i in np.unique(gt) if i and (gt == i).sum() >= min_pixels]
    hits = 0
    for i in ids:
        m = gt == i
        p = pred[m]
        p = p[p > 0]
        if p.size:
            pm = pred == np.bincount(p).argmax()
            hits += (m & pm).sum() / (m | pm).sum() >= 0.5
    return hits, len(ids)


def test_excess_green_separates_leaves_from_soil(small_scenes):
    for scene in small_scenes:
        veg = excess_green_mask(scene.pair.left_bgr, 0.1, 45.0)
        leaf = scene.pair.labels > 0
        assert veg[leaf].mean() > 0.97
        # Lens blur mixes colours across a leaf's edge: judge the background away from plants.
        plant = ((scene.pair.labels > 0) | scene.pair.stem_mask).astype(np.uint8)
        background = cv2.dilate(plant, np.ones((7, 7), np.uint8)) == 0
        assert veg[background].mean() < 0.01


def test_classical_segmentation_finds_most_leaves(small_scenes):
    depth_be = SgbmDepth(DepthConfig())
    seg = ClassicalSegmenter(SegmentationConfig())
    hits = total = 0
    for scene in small_scenes:
        z = scene.calibration.depth_from_disparity(depth_be.disparity(scene.pair.left_bgr, scene.pair.right_bgr,
                                                                      scene.calibration))
        out = seg.segment(scene.pair.left_bgr, z, scene.calibration.fx)
        assert out.labels.shape == scene.pair.labels.shape and out.labels.dtype == np.uint16
        h, n = instance_recall(scene.pair.labels, out.labels, 750)  # 3000 px at full size
        hits, total = hits + h, total + n
        stem_hit = (out.stem_mask & scene.pair.stem_mask).sum() / max(out.stem_mask.sum(), 1)
        assert stem_hit > 0.5  # most of what is called stem is stem
    assert hits / total >= 0.75


def test_classical_segmentation_of_empty_frames(small_scenes):
    calib = small_scenes[0].calibration
    seg = ClassicalSegmenter(SegmentationConfig())
    black = np.zeros((calib.height, calib.width, 3), np.uint8)
    nan = np.full((calib.height, calib.width), np.nan, np.float32)
    assert seg.segment(black, nan, calib.fx).labels.max() == 0
    soil = np.empty_like(black)
    soil[:] = (50, 70, 100)
    soil = (soil + np.random.default_rng(0).normal(0, 6, soil.shape)).clip(0, 255).astype(np.uint8)
    assert seg.segment(soil, nan, calib.fx).labels.max() == 0


def test_letterbox_geometry():
    img = np.zeros((540, 720, 3), np.uint8)
    boxed, gain, (px, py) = letterbox(img)
    assert boxed.shape == (640, 640, 3)
    assert gain == pytest.approx(640 / 720) and (px, py) == (0, 80)
    assert (boxed[:80] == 114).all() and (boxed[-80:] == 114).all()


def _yolo_like_model(path, proto_channels=32):
    """Constant YOLOv8-seg outputs: a kept box, its NMS duplicate, a low-score box, a second box."""
    n_cls, n_anchor = 1, 8400
    out0 = np.zeros((1, 4 + n_cls + 32, n_anchor), np.float32)

    def anchor(k, cx, cy, w, h, score, proto):
        out0[0, :4, k] = (cx, cy, w, h)
        out0[0, 4, k] = score
        out0[0, 5 + proto, k] = 10.0

    anchor(0, 320, 320, 100, 60, 0.9, 0)
    anchor(1, 322, 321, 100, 60, 0.8, 0)  # overlaps anchor 0: suppressed
    anchor(2, 500, 500, 50, 50, 0.1, 0)  # below the confidence threshold
    anchor(3, 200, 250, 40, 40, 0.7, 1)
    protos = np.zeros((1, proto_channels, 160, 160), np.float32)
    protos[0, :2] = 1.0
    img = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 640, 640])
    o0 = helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(out0.shape))
    o1 = helper.make_tensor_value_info("output1", TensorProto.FLOAT, list(protos.shape))
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0),
        helper.make_node("Mul", ["m", "zero"], ["z"]),
        helper.make_node("Add", ["c0", "z"], ["output0"]),
        helper.make_node("Add", ["c1", "z"], ["output1"]),
    ]
    inits = [numpy_helper.from_array(out0, "c0"), numpy_helper.from_array(protos, "c1"),
             helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])]
    graph = helper.make_graph(nodes, "yolo_like", [img], [o0, o1], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, path)


def test_yolo_onnx_decoding_and_unletterboxing(tmp_path):
    path = tmp_path / "yolo.onnx"
    _yolo_like_model(path)
    seg = YoloOnnxSegmenter(SegmentationConfig(backend="yolo_onnx", yolo_model_path=path))
    img = np.zeros((540, 720, 3), np.uint8)
    out = seg.segment(img, np.full((540, 720), np.nan, np.float32), 650.0)
    assert out.labels.max() == 2  # duplicate suppressed, low score dropped
    gain = 640 / 720
    ys, xs = np.nonzero(out.labels > 0)
    big = max((1, 2), key=lambda i: (out.labels == i).sum())
    bys, bxs = np.nonzero(out.labels == big)
    # Box 0: letterbox x 270..370, y 290..350 → original x 303.75..416.25, y 236.25..303.75.
    assert bxs.min() == pytest.approx(270 / gain, abs=4) and bxs.max() == pytest.approx(370 / gain, abs=4)
    assert bys.min() == pytest.approx(210 / gain, abs=4) and bys.max() == pytest.approx(270 / gain, abs=4)
    assert max(out.scores.values()) == pytest.approx(0.9)


def test_yolo_onnx_start_up_errors(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        YoloOnnxSegmenter(SegmentationConfig(backend="yolo_onnx", yolo_model_path=tmp_path / "none.onnx"))
    garbage = tmp_path / "bad.onnx"
    garbage.write_bytes(b"\x08\x01garbage")
    with pytest.raises(ModelError, match="bad.onnx"):
        YoloOnnxSegmenter(SegmentationConfig(backend="yolo_onnx", yolo_model_path=garbage))
    wrong = tmp_path / "wrong.onnx"
    _yolo_like_model(wrong, proto_channels=16)
    with pytest.raises(ModelError, match="output1"):
        YoloOnnxSegmenter(SegmentationConfig(backend="yolo_onnx", yolo_model_path=wrong))


def test_unlabelled_vegetation_of_a_stems_colour_is_that_stem():
    # A stem strip, and three unlabelled strips touching its end: one of its colour and width (a
    # rachis beside leaflets), one of its colour but as thick as a leaf, one of another colour.
    lab = np.zeros((60, 120, 3), np.uint8)
    lab[:] = (150, 110, 160)
    stem = np.zeros((60, 120), bool)
    stem[10:14, 0:30] = True
    rest = np.zeros_like(stem)
    rest[10:14, 30:60] = True  # the rachis, same colour
    rest[30:60, 0:40] = True  # thick, same colour
    stem[25:30, 10:14] = True  # a stem stub touching the thick block
    rest[40:44, 60:120] = True
    lab[40:44, 60:120] = (80, 140, 120)  # another colour...
    stem[40:44, 50:60] = True  # ...touching a stem
    out = ClassicalSegmenter._claim_unlabelled(stem, rest, 4.0, lab, 8.0)
    assert out[10:14, 30:60].mean() > 0.9  # the opening against one-pixel lines rounds its corners
    assert not out[35:60, 0:40].any()
    assert not out[40:44, 61:120].any()
    assert (out & ~rest == stem).all()
