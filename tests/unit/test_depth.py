"""Depth backends: SGBM on generated scenes, RAFT-Stereo ONNX decoding with a graph built here."""

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from services.perception.depth import DepthConfig, RaftOnnxDepth, SgbmDepth, make_depth_backend
from shared.calibration import StereoCalibration
from shared.errors import BadInput, ModelError


def test_window_covers_the_working_range():
    calib = StereoCalibration(width=1440, height=1080, fx=1300, fy=1300, cx=719.5, cy=539.5, baseline_m=0.08)
    be = SgbmDepth(DepthConfig(min_depth_m=0.25, max_depth_m=0.8, downscale=0.5))
    lo, num = be.window(calib)
    assert num % 16 == 0
    assert lo <= 650 * 0.08 / 0.8 and lo + num >= 650 * 0.08 / 0.25


def test_sgbm_depth_matches_ground_truth(small_scenes):
    be = SgbmDepth(DepthConfig())
    for scene in small_scenes:
        disp = be.disparity(scene.pair.left_bgr, scene.pair.right_bgr, scene.calibration)
        assert disp.shape == scene.pair.depth_m.shape and disp.dtype == np.float32
        z = scene.calibration.depth_from_disparity(disp)
        leaf = (scene.pair.labels > 0) & np.isfinite(z)
        assert leaf.sum() > 0.6 * (scene.pair.labels > 0).sum()
        rel = np.abs(z[leaf] - scene.pair.depth_m[leaf]) / scene.pair.depth_m[leaf]
        assert np.median(rel) < 0.02
        assert np.mean(np.abs(z[leaf] - scene.pair.depth_m[leaf]) < 0.01) > 0.9


def test_sgbm_rejects_mismatched_pairs(small_scenes):
    scene = small_scenes[0]
    be = SgbmDepth(DepthConfig())
    with pytest.raises(BadInput, match="right"):
        be.disparity(scene.pair.left_bgr, scene.pair.right_bgr[:-2], scene.calibration)
    with pytest.raises(BadInput, match="calibration"):
        be.disparity(scene.pair.left_bgr[:-2], scene.pair.right_bgr[:-2], scene.calibration)


def test_sgbm_on_a_black_frame_gives_unknown_depth(small_scenes):
    calib = small_scenes[0].calibration
    black = np.zeros((calib.height, calib.width, 3), np.uint8)
    disp = SgbmDepth(DepthConfig()).disparity(black, black, calib)
    assert np.isnan(disp).mean() > 0.95


def _raft_like_model(path, *, inputs=("left", "right")):
    """A graph with RAFT-Stereo's interface: output = -(R channel of left), only for H, W % 32 == 0.

    SpaceToDepth(32) fails unless both sides are multiples of 32, so the backend's padding is
    exercised; reading channel 0 checks RGB order; the sign checks the negative-disparity convention.
    """
    left = helper.make_tensor_value_info(inputs[0], TensorProto.FLOAT, [1, 3, "H", "W"])
    right = helper.make_tensor_value_info(inputs[1], TensorProto.FLOAT, [1, 3, "H", "W"])
    out = helper.make_tensor_value_info("disparity", TensorProto.FLOAT, [1, 1, "H", "W"])
    nodes = [
        helper.make_node("Constant", [], ["starts"], value=helper.make_tensor("s", TensorProto.INT64, [1], [0])),
        helper.make_node("Constant", [], ["ends"], value=helper.make_tensor("e", TensorProto.INT64, [1], [1])),
        helper.make_node("Constant", [], ["axes"], value=helper.make_tensor("a", TensorProto.INT64, [1], [1])),
        helper.make_node("Slice", [inputs[0], "starts", "ends", "axes"], ["red"]),
        helper.make_node("SpaceToDepth", ["red"], ["blocks"], blocksize=32),
        helper.make_node("DepthToSpace", ["blocks"], ["red2"], blocksize=32),
        helper.make_node("ReduceMean", [inputs[1]], ["rmean"], keepdims=1),
        helper.make_node("Mul", ["rmean", "zero"], ["rzero"]),
        helper.make_node("Add", ["red2", "rzero"], ["sum"]),
        helper.make_node("Neg", ["sum"], ["disparity"]),
    ]
    zero = helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])
    graph = helper.make_graph(nodes, "raft_like", [left, right], [out], initializer=[zero])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, path)


def test_raft_onnx_pads_unpads_and_negates(tmp_path):
    path = tmp_path / "raft.onnx"
    _raft_like_model(path)
    h, w = 70, 100  # neither a multiple of 32
    calib = StereoCalibration(width=w, height=h, fx=100, fy=100, cx=49.5, cy=34.5, baseline_m=0.1)
    left = np.zeros((h, w, 3), np.uint8)
    left[..., 2] = np.arange(w, dtype=np.uint8)[None, :] + 1  # BGR: red = column + 1
    left[..., 0] = 200  # blue must not be what the network sees as channel 0
    be = make_depth_backend(DepthConfig(backend="raft_onnx", raft_model_path=path))
    disp = be.disparity(left, left.copy(), calib)
    assert disp.shape == (h, w)
    np.testing.assert_allclose(disp[5], np.arange(w) + 1)


def test_raft_onnx_start_up_errors_name_the_file(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        RaftOnnxDepth(DepthConfig(backend="raft_onnx", raft_model_path=tmp_path / "nope.onnx"))
    bad = tmp_path / "garbage.onnx"
    bad.write_bytes(b"not an onnx file at all")
    with pytest.raises(ModelError, match="garbage.onnx"):
        RaftOnnxDepth(DepthConfig(backend="raft_onnx", raft_model_path=bad))
    wrong = tmp_path / "wrong_inputs.onnx"
    _raft_like_model(wrong, inputs=("image1", "image2"))
    with pytest.raises(ModelError, match="inputs"):
        RaftOnnxDepth(DepthConfig(backend="raft_onnx", raft_model_path=wrong))
    with pytest.raises(ModelError, match="raft_model_path"):
        RaftOnnxDepth(DepthConfig(backend="raft_onnx"))
