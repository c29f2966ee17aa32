"""Export a trained GraspPointCNN to ONNX (raw patches in, probability out) with its manifest.

Writes `model.onnx` and then `manifest.json` into one directory (e.g. a registry's
`graspcnn/<N>/`), only after onnxruntime has been checked to reproduce torch on a random batch;
the manifest is written last, so its presence means the pair is complete.
"""

from __future__ import annotations

import copy
import logging
import tempfile
import warnings
from pathlib import Path

import numpy as np
import numpy.typing as npt
import onnxruntime as ort
import torch

from services.trainer.model import GraspPointCNN, ScoreModel, count_parameters, with_memory_format
from services.trainer.train import TrainResult
from shared.errors import Conflict, ModelError
from shared.files import write_bytes_atomic
from shared.model_manifest import (
    MANIFEST_FILENAME,
    MODEL_FILENAME,
    OUTPUT_NAME,
    DataSnapshot,
    ModelManifest,
    OutputSpec,
    TrainReport,
    sha256_bytes,
    utc_now,
)
from shared.patch_spec import INPUT_NAME, PATCH_SIZE_PX, PatchSpec, canary_batch

__all__ = ["OPSET", "export_onnx", "onnx_scores", "verify_onnx", "export_model", "export_result"]

log = logging.getLogger(__name__)

OPSET = 17


def export_onnx(net: GraspPointCNN, path: Path) -> None:
    """Write the sigmoid-terminated graph: `patches` float32 [N, C, H, W] -> `score` [N, 1]."""
    wrapper = ScoreModel(with_memory_format(copy.deepcopy(net), torch.contiguous_format)).eval()
    dummy = torch.zeros(2, net.in_channels, PATCH_SIZE_PX, PATCH_SIZE_PX)
    with warnings.catch_warnings():
        # dynamo=False (TorchScript exporter) is deliberate: it works offline without onnxscript
        # and writes one self-contained file; its deprecation notice is attributed to our frame.
        warnings.filterwarnings(
            "ignore", message=r".*legacy TorchScript-based ONNX export", category=DeprecationWarning
        )
        torch.onnx.export(
            wrapper,
            (dummy,),
            str(path),
            dynamo=False,
            opset_version=OPSET,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "N"}, OUTPUT_NAME: {0: "N"}},
            do_constant_folding=True,
        )


def onnx_scores(model_bytes: bytes, patches: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """Run an ONNX graph once on one thread (for verification, not serving)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    session = ort.InferenceSession(model_bytes, options, providers=["CPUExecutionProvider"])
    (out,) = session.run([OUTPUT_NAME], {INPUT_NAME: patches})
    return np.asarray(out, dtype=np.float32)


def _random_batch(n: int, seed: int) -> npt.NDArray[np.float32]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 1.0, size=(n, *PatchSpec().shape)).astype(np.float32)
    x[:, 0] = x[:, 0] * 2 - 1
    x[:, 1] = (x[:, 1] > 0.5).astype(np.float32)
    return x


def verify_onnx(
    net: GraspPointCNN, model_bytes: bytes, *, atol: float = 1e-4, n: int = 32, seed: int = 0
) -> float:
    """Max |onnxruntime - torch| over a random batch; ModelError if above `atol`."""
    x = _random_batch(n, seed)
    wrapper = ScoreModel(net).eval()
    with torch.inference_mode():
        expected = wrapper(torch.from_numpy(x)).numpy()
    got = onnx_scores(model_bytes, x)
    if got.shape != expected.shape:
        raise ModelError(f"exported graph returns shape {got.shape}, torch {expected.shape}")
    diff = float(np.max(np.abs(got - expected)))
    if not diff <= atol:  # also catches NaN
        raise ModelError(f"exported graph differs from torch by {diff:.2e} (> {atol:.0e})")
    return diff


def export_model(
    net: GraspPointCNN,
    out_dir: Path,
    *,
    report: TrainReport,
    snapshot: DataSnapshot,
    version: str | None = None,
    parent: str | None = None,
    overwrite: bool = False,
    atol: float = 1e-4,
) -> ModelManifest:
    """Export `net` to `out_dir/model.onnx` + `manifest.json` and return the manifest.

    `version` defaults to "graspcnn-<N>" when `out_dir` is named by an integer (the registry's
    `graspcnn/<N>/` layout), else "graspcnn-<first 12 hex of the sha256>". An existing model in
    `out_dir` is refused unless `overwrite`: released versions never change.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    model_path = out_dir / MODEL_FILENAME
    manifest_path = out_dir / MANIFEST_FILENAME
    if not overwrite and (model_path.exists() or manifest_path.exists()):
        raise Conflict(
            f"{out_dir} already holds a model; versions are immutable (pass overwrite=True to replace)"
        )
    net = with_memory_format(copy.deepcopy(net), torch.contiguous_format).eval()
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".export-") as tmp:
        tmp_path = Path(tmp) / MODEL_FILENAME
        export_onnx(net, tmp_path)
        model_bytes = tmp_path.read_bytes()
    diff = verify_onnx(net, model_bytes, atol=atol)
    mean, std = net.normalisation()
    digest = sha256_bytes(model_bytes)
    if version is None:
        version = f"graspcnn-{out_dir.name}" if out_dir.name.isdigit() else f"graspcnn-{digest[:12]}"
    manifest = ModelManifest(
        version=version,
        sha256=digest,
        created_at=utc_now(),
        parent=parent,
        input=PatchSpec(mean=mean, std=std),
        output=OutputSpec(),
        metrics=report,
        data_snapshot=snapshot,
        param_count=count_parameters(net),
        canary_scores=[float(v) for v in onnx_scores(model_bytes, canary_batch()).ravel()],
    )
    write_bytes_atomic(model_path, model_bytes)
    write_bytes_atomic(manifest_path, manifest.to_json().encode())
    log.info(
        "exported %s to %s (%d bytes, sha256 %s, max |ort - torch| %.1e)",
        version,
        out_dir,
        len(model_bytes),
        digest[:12],
        diff,
    )
    return manifest


def export_result(
    result: TrainResult,
    out_dir: Path,
    *,
    version: str | None = None,
    parent: str | None = None,
    overwrite: bool = False,
) -> ModelManifest:
    """`export_model` for the output of `train_graspcnn` / `fit`."""
    return export_model(
        result.model,
        out_dir,
        report=result.report,
        snapshot=result.snapshot,
        version=version,
        parent=parent,
        overwrite=overwrite,
    )
