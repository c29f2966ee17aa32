"""GraspCNN (grasp side, onnxruntime): loading checks, prediction, canary, confidence, no torch."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from services.grasp.cnn import GraspCNN
from services.grasp.decision import confidence
from services.trainer.export import export_model, export_onnx
from services.trainer.model import GraspPointCNN, ScoreModel
from shared.errors import BadInput, ModelError
from shared.model_manifest import (
    MANIFEST_FILENAME,
    MODEL_FILENAME,
    DataSnapshot,
    load_manifest,
    sha256_file,
)
from shared.patch_spec import PatchSpec, canary_batch, check_patches, encode_relative_depth
from tests.unit.train_reports import tiny_train_report

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> tuple[GraspPointCNN, Path]:
    torch.manual_seed(3)
    net = GraspPointCNN(mean=[0.2] * 9, std=[0.4] * 9).eval()
    out = tmp_path_factory.mktemp("models") / "good"
    snap = DataSnapshot(sample_count=20, sample_ids_sha256="a" * 64, scene_count=4, positive_count=10)
    export_model(net, out, report=tiny_train_report(), snapshot=snap, version="graspcnn-test")
    return net, out


def copy_model(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def rewrite_manifest(model_dir: Path, **changes: object) -> None:
    path = model_dir / MANIFEST_FILENAME
    raw = json.loads(path.read_text())
    raw.update(changes)
    path.write_text(json.dumps(raw))


def test_predict_matches_torch_and_is_a_probability(good: tuple[GraspPointCNN, Path]) -> None:
    net, model_dir = good
    cnn = GraspCNN(model_dir, num_threads=1)
    assert cnn.version == "graspcnn-test"
    x = np.random.default_rng(0).uniform(0, 1, (20, 9, 32, 32)).astype(np.float32)
    scores = cnn.predict(x)
    assert scores.shape == (20,) and scores.dtype == np.float32
    assert np.all((scores >= 0) & (scores <= 1))
    with torch.inference_mode():
        expected = ScoreModel(net)(torch.from_numpy(x)).numpy().ravel()
    np.testing.assert_allclose(scores, expected, atol=1e-4)
    np.testing.assert_allclose(cnn.predict(x.astype(np.float64)), scores, atol=1e-6)
    assert cnn.predict(np.empty((0, 9, 32, 32), np.float32)).shape == (0,)
    cnn.canary()


@pytest.mark.parametrize(
    "shape",
    [(9, 32, 32), (2, 8, 32, 32), (2, 9, 31, 32), (2, 9, 32, 32, 1)],
)
def test_predict_rejects_wrong_shapes(good: tuple[GraspPointCNN, Path], shape: tuple[int, ...]) -> None:
    cnn = GraspCNN(good[1])
    with pytest.raises(BadInput, match="shape"):
        cnn.predict(np.zeros(shape, np.float32))


def test_predict_rejects_nan_ints_and_non_arrays(good: tuple[GraspPointCNN, Path]) -> None:
    cnn = GraspCNN(good[1])
    x = np.zeros((1, 9, 32, 32), np.float32)
    x[0, 0, 0, 0] = np.nan
    with pytest.raises(BadInput, match="NaN"):
        cnn.predict(x)
    with pytest.raises(BadInput, match="float"):
        cnn.predict(np.zeros((1, 9, 32, 32), np.int32))
    with pytest.raises(BadInput, match="numpy"):
        cnn.predict([[0.0]])  # type: ignore[arg-type]


def test_missing_files(good: tuple[GraspPointCNN, Path], tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"manifest\.json: manifest file is missing"):
        GraspCNN(tmp_path)
    d = copy_model(good[1], tmp_path / "m")
    (d / MODEL_FILENAME).unlink()
    with pytest.raises(ModelError, match=r"model\.onnx: model file is missing"):
        GraspCNN(d)


def test_malformed_manifest(good: tuple[GraspPointCNN, Path], tmp_path: Path) -> None:
    d = copy_model(good[1], tmp_path / "m")
    (d / MANIFEST_FILENAME).write_text("{ not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        GraspCNN(d)
    (d / MANIFEST_FILENAME).write_text(json.dumps({"version": "x"}))
    with pytest.raises(ModelError, match="schema"):
        GraspCNN(d)


def test_model_trained_on_other_score_maps_is_refused(good: tuple[GraspPointCNN, Path], tmp_path: Path) -> None:
    d = copy_model(good[1], tmp_path / "m")
    manifest = json.loads((d / MANIFEST_FILENAME).read_text())
    manifest["schema_version"] = 1  # written before the maps were versioned: they were version 1
    del manifest["input"]["maps_version"]
    (d / MANIFEST_FILENAME).write_text(json.dumps(manifest))
    with pytest.raises(ModelError, match="score maps version.*retrain"):
        GraspCNN(d)


def test_sha256_mismatch(good: tuple[GraspPointCNN, Path], tmp_path: Path) -> None:
    d = copy_model(good[1], tmp_path / "m")
    data = bytearray((d / MODEL_FILENAME).read_bytes())
    data[-1] ^= 0xFF
    (d / MODEL_FILENAME).write_bytes(bytes(data))
    with pytest.raises(ModelError, match=r"model\.onnx: sha256 .* does not match"):
        GraspCNN(d)


@pytest.mark.parametrize("kind", ["truncated", "garbage"])
def test_unloadable_model_with_matching_sha(
    good: tuple[GraspPointCNN, Path], tmp_path: Path, kind: str
) -> None:
    d = copy_model(good[1], tmp_path / "m")
    data = (d / MODEL_FILENAME).read_bytes()
    (d / MODEL_FILENAME).write_bytes(data[: len(data) // 2] if kind == "truncated" else b"\x00garbage" * 100)
    rewrite_manifest(d, sha256=sha256_file(d / MODEL_FILENAME))
    with pytest.raises(ModelError, match="onnxruntime cannot load"):
        GraspCNN(d)


def test_graph_with_wrong_input_channels(good: tuple[GraspPointCNN, Path], tmp_path: Path) -> None:
    d = copy_model(good[1], tmp_path / "m")
    export_onnx(GraspPointCNN(in_channels=8).eval(), d / MODEL_FILENAME)
    rewrite_manifest(d, sha256=sha256_file(d / MODEL_FILENAME))
    with pytest.raises(ModelError, match=r"input shape \['N', 8, 32, 32\]"):
        GraspCNN(d)


def test_graph_output_name_differs_from_manifest(good: tuple[GraspPointCNN, Path], tmp_path: Path) -> None:
    d = copy_model(good[1], tmp_path / "m")
    rewrite_manifest(d, output={"name": "probability"})
    with pytest.raises(ModelError, match="output name 'score'"):
        GraspCNN(d)


def test_canary_detects_drift_from_export_time(good: tuple[GraspPointCNN, Path], tmp_path: Path) -> None:
    d = copy_model(good[1], tmp_path / "m")
    scores = load_manifest(d / MANIFEST_FILENAME).canary_scores
    assert scores is not None and len(scores) == len(canary_batch())
    rewrite_manifest(d, canary_scores=[min(1.0, s + 0.05) for s in scores])
    cnn = GraspCNN(d)
    with pytest.raises(ModelError, match="canary"):
        cnn.canary()


def test_confidence_is_the_errata_formula() -> None:
    assert confidence(0.0) == 1.0
    assert confidence(1.0) == 1.0
    assert confidence(0.5) == 0.0
    assert confidence(0.75) == pytest.approx(0.5)
    arr = confidence(np.array([0.0, 0.25, 0.5, 0.9], np.float32))
    np.testing.assert_allclose(arr, [1.0, 0.5, 0.0, 0.8], atol=1e-6)
    assert arr.dtype == np.float32


def test_patch_spec_and_helpers() -> None:
    spec = PatchSpec()
    assert spec.shape == (9, 32, 32) and spec.channel_index("geometric") == 8
    with pytest.raises(ValueError):
        PatchSpec(mean=(0.0,) * 8)
    with pytest.raises(ValueError):
        PatchSpec(std=(0.0,) * 9)
    depth = encode_relative_depth(np.array([0.40, 0.41, 0.50, np.nan]), 0.40)
    np.testing.assert_allclose(depth, [0.0, 0.5, 1.0, 0.0], atol=1e-6)
    assert check_patches(canary_batch()).shape == (8, 9, 32, 32)
    assert np.array_equal(canary_batch(), canary_batch())


def test_grasp_cnn_does_not_import_torch() -> None:
    code = (
        "import sys\n"
        "import services.grasp.cnn, shared.model_manifest, shared.patch_spec\n"
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))\n"
        "assert not bad, bad\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
