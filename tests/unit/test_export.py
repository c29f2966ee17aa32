"""ONNX export: torch and onnxruntime agree, the manifest describes the file, versions are immutable."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from services.trainer.export import export_model, onnx_scores, verify_onnx
from services.trainer.model import GraspPointCNN, ScoreModel
from shared.errors import Conflict
from shared.model_manifest import (
    MANIFEST_FILENAME,
    MODEL_FILENAME,
    DataSnapshot,
    load_manifest,
    sha256_file,
)
from shared.patch_spec import canary_batch
from tests.unit.train_reports import tiny_train_report


def snapshot() -> DataSnapshot:
    return DataSnapshot(sample_count=20, sample_ids_sha256="0" * 64, scene_count=4, positive_count=10)


def trained_like_net() -> GraspPointCNN:
    """An untrained net with non-trivial BatchNorm statistics and normalisation (as after training)."""
    torch.manual_seed(0)
    net = GraspPointCNN(mean=[0.1] * 9, std=[0.5] * 9)
    net.train()
    with torch.no_grad():
        for _ in range(3):
            net(torch.rand(16, 9, 32, 32))
    return net.eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[GraspPointCNN, Path]:
    net = trained_like_net()
    out = tmp_path_factory.mktemp("registry") / "graspcnn" / "7"
    export_model(net, out, report=tiny_train_report(), snapshot=snapshot(), parent="graspcnn-6")
    return net, out


def test_round_trip_torch_vs_onnxruntime(exported: tuple[GraspPointCNN, Path]) -> None:
    net, out = exported
    model_bytes = (out / MODEL_FILENAME).read_bytes()
    rng = np.random.default_rng(11)
    for n in (1, 20):  # the batch axis is dynamic
        x = rng.uniform(0, 1, (n, 9, 32, 32)).astype(np.float32)
        with torch.inference_mode():
            expected = ScoreModel(net).eval()(torch.from_numpy(x)).numpy()
        got = onnx_scores(model_bytes, x)
        assert got.shape == (n, 1)
        np.testing.assert_allclose(got, expected, atol=1e-4)
    assert verify_onnx(net, model_bytes) <= 1e-4


def test_manifest_describes_the_file(exported: tuple[GraspPointCNN, Path]) -> None:
    net, out = exported
    manifest = load_manifest(out / MANIFEST_FILENAME)
    raw = json.loads((out / MANIFEST_FILENAME).read_text())
    assert set(raw) >= {
        "version",
        "sha256",
        "created_at",
        "parent",
        "input",
        "output",
        "metrics",
        "data_snapshot",
        "param_count",
    }
    assert manifest.version == "graspcnn-7"  # from the registry directory name
    assert manifest.parent == "graspcnn-6"
    assert manifest.sha256 == sha256_file(out / MODEL_FILENAME)
    assert manifest.created_at.utcoffset() is not None
    assert manifest.input.name == "patches" and manifest.input.shape == (9, 32, 32)
    assert manifest.input.mean == net.normalisation()[0]
    assert manifest.output.name == "score"
    assert manifest.param_count == 120_132
    assert manifest.metrics == tiny_train_report()
    assert manifest.data_snapshot == snapshot()
    assert manifest.canary_scores is not None
    canary = onnx_scores((out / MODEL_FILENAME).read_bytes(), canary_batch()).ravel()
    np.testing.assert_allclose(manifest.canary_scores, canary, atol=1e-6)


def test_versions_are_immutable_and_names_can_be_given(
    exported: tuple[GraspPointCNN, Path], tmp_path: Path
) -> None:
    net, out = exported
    with pytest.raises(Conflict):
        export_model(net, out, report=tiny_train_report(), snapshot=snapshot())
    manifest = export_model(
        net, tmp_path / "x", report=tiny_train_report(), snapshot=snapshot(), version="graspcnn-custom"
    )
    assert manifest.version == "graspcnn-custom" and manifest.parent is None
    assert sorted(p.name for p in (tmp_path / "x").iterdir()) == [MANIFEST_FILENAME, MODEL_FILENAME]
