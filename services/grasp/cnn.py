"""GraspPointCNN inference for the grasp service: onnxruntime only (this module never imports torch).

`GraspCNN` loads `model.onnx` + `manifest.json` from a directory, checks the file's sha256 and the
graph's input/output against the manifest, and scores raw [N, 9, 32, 32] patches (how far a
score is trusted is the fusion's business: `services.grasp.decision.confidence`).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from shared.errors import ModelError
from shared.model_manifest import (
    MANIFEST_FILENAME,
    MODEL_FILENAME,
    ModelManifest,
    load_manifest,
    sha256_bytes,
)
from shared.patch_spec import (
    DEPTH_SCALE_M,
    PATCH_CHANNELS,
    PATCH_SIZE_PX,
    SCORE_MAPS_VERSION,
    PatchSpec,
    canary_batch,
    check_patches,
)

__all__ = ["GraspCNN", "CANARY_ATOL"]

log = logging.getLogger(__name__)

# Scores on the canary batch may drift between CPUs/kernels by float rounding, never by more.
CANARY_ATOL = 1e-3
_ORT_FLOAT = "tensor(float)"


class GraspCNN:
    """A loaded, verified GraspPointCNN. Thread-safe: onnxruntime sessions allow concurrent `run`."""

    def __init__(self, model_dir: Path, *, num_threads: int = 1) -> None:
        if num_threads < 1:
            raise ValueError(f"num_threads must be >= 1, got {num_threads}")
        self._dir = Path(model_dir)
        manifest_path = self._dir / MANIFEST_FILENAME
        model_path = self._dir / MODEL_FILENAME
        self._manifest = load_manifest(manifest_path)
        self._check_input_spec(manifest_path)
        try:
            model_bytes = model_path.read_bytes()
        except FileNotFoundError:
            raise ModelError(f"{model_path}: model file is missing") from None
        except OSError as exc:
            raise ModelError(f"{model_path}: cannot read model: {exc}") from exc
        digest = sha256_bytes(model_bytes)
        if digest != self._manifest.sha256:
            raise ModelError(
                f"{model_path}: sha256 {digest[:16]}… does not match the manifest's {self._manifest.sha256[:16]}…"
            )
        # Load the bytes that were hashed, not the path again: no window for the file to change.
        self._session = self._open_session(model_path, model_bytes, num_threads)
        self._check_graph(model_path)
        log.info("loaded GraspPointCNN %s from %s (%d threads)", self.version, self._dir, num_threads)

    @staticmethod
    def _open_session(model_path: Path, model_bytes: bytes, num_threads: int) -> ort.InferenceSession:
        options = ort.SessionOptions()
        # An explicit thread budget: on the 2 shared cores oversubscription costs 5x (PLATFORM.md).
        options.intra_op_num_threads = num_threads
        options.inter_op_num_threads = num_threads
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # Idle pool threads would otherwise spin and steal the other services' core.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options.add_session_config_entry("session.inter_op.allow_spinning", "0")
        options.log_severity_level = 3
        try:
            return ort.InferenceSession(model_bytes, options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own pybind exception types
            raise ModelError(f"{model_path}: onnxruntime cannot load the model: {exc}") from exc

    def _check_input_spec(self, manifest_path: Path) -> None:
        # Patches come from this code base's extractor: a model trained on another channel order,
        # size or depth scale would read them wrongly without any error.
        spec = self._manifest.input
        declared = (spec.channels, spec.height_px, spec.width_px, spec.depth_scale_m, spec.maps_version)
        extracted = (PATCH_CHANNELS, PATCH_SIZE_PX, PATCH_SIZE_PX, DEPTH_SCALE_M, SCORE_MAPS_VERSION)
        if declared != extracted:
            raise ModelError(
                f"{manifest_path}: model input (channels, height, width, depth scale m, score maps version) "
                f"{declared} is not what grasp extracts: {extracted}"
                + ("; retrain it on the current maps (`leafgrasp train`)" if declared[:4] == extracted[:4] else "")
            )

    def _check_graph(self, model_path: Path) -> None:
        spec = self._manifest.input
        out_spec = self._manifest.output
        inputs = self._session.get_inputs()
        outputs = self._session.get_outputs()
        if len(inputs) != 1 or len(outputs) != 1:
            raise ModelError(
                f"{model_path}: expected 1 input and 1 output, graph has {len(inputs)} and {len(outputs)}"
            )
        inp, out = inputs[0], outputs[0]
        problems = []
        if inp.name != spec.name:
            problems.append(f"input name {inp.name!r} != manifest {spec.name!r}")
        if inp.type != _ORT_FLOAT:
            problems.append(f"input type {inp.type} is not float32")
        if len(inp.shape) != 4:
            problems.append(f"input rank {len(inp.shape)} != 4")
        elif list(inp.shape[1:]) != list(spec.shape) or isinstance(inp.shape[0], int):
            # The batch axis must be dynamic (a symbolic name): candidates per plan vary.
            problems.append(f"input shape {inp.shape} != manifest [N, {', '.join(map(str, spec.shape))}]")
        if out.name != out_spec.name:
            problems.append(f"output name {out.name!r} != manifest {out_spec.name!r}")
        if out.type != _ORT_FLOAT:
            problems.append(f"output type {out.type} is not float32")
        if len(out.shape) != 2 or out.shape[1] != 1 or isinstance(out.shape[0], int):
            problems.append(f"output shape {out.shape} != [N, 1]")
        if problems:
            raise ModelError(f"{model_path}: graph does not match the manifest: {'; '.join(problems)}")

    @property
    def version(self) -> str:
        return self._manifest.version

    @property
    def manifest(self) -> ModelManifest:
        return self._manifest

    @property
    def spec(self) -> PatchSpec:
        return self._manifest.input

    @property
    def model_dir(self) -> Path:
        return self._dir

    def predict(self, patches: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.float32]:
        """Raw patches [N, 9, 32, 32] -> probabilities [N] in [0, 1]. BadInput on a wrong shape."""
        x = check_patches(patches, self.spec)
        if x.shape[0] == 0:
            return np.empty(0, dtype=np.float32)
        (scores,) = self._session.run([self._manifest.output.name], {self.spec.name: x})
        return np.asarray(scores, dtype=np.float32).reshape(x.shape[0])

    def canary(self) -> None:
        """Run the fixed canary batch; ModelError unless every score is finite, in [0, 1] and (when
        the manifest recorded them) equal to the export-time scores. Call before hot-swapping."""
        try:
            scores = self.predict(canary_batch(self.spec))
        except Exception as exc:
            raise ModelError(f"{self.version}: canary run failed: {exc}") from exc
        if not np.isfinite(scores).all() or scores.min() < 0.0 or scores.max() > 1.0:
            raise ModelError(f"{self.version}: canary scores not finite probabilities: {scores.tolist()}")
        expected = self._manifest.canary_scores
        if expected is not None:
            if len(expected) != len(scores):
                raise ModelError(
                    f"{self.version}: manifest has {len(expected)} canary scores, batch gave {len(scores)}"
                )
            drift = float(np.max(np.abs(scores - np.asarray(expected, dtype=np.float32))))
            if drift > CANARY_ATOL:
                raise ModelError(f"{self.version}: canary scores differ from export time by {drift:.2e}")
        log.info("canary passed for %s", self.version)
