"""`manifest.json`, the record written beside every exported GraspPointCNN `model.onnx`.

The trainer writes it (with the training report and data snapshot); grasp reads it without torch
to check the file's sha256 and the ONNX graph's input/output against what was declared.
"""

from __future__ import annotations

import hashlib
import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, ValidationError, model_validator

from shared.errors import ModelError
from shared.patch_spec import PatchSpec

__all__ = [
    "MODEL_FILENAME",
    "MANIFEST_FILENAME",
    "OUTPUT_NAME",
    "TrainReport",
    "DataSnapshot",
    "OutputSpec",
    "ModelManifest",
    "sha256_bytes",
    "sha256_file",
    "load_manifest",
    "utc_now",
]

MODEL_FILENAME = "model.onnx"
MANIFEST_FILENAME = "manifest.json"
OUTPUT_NAME = "score"

_SHA256_PATTERN = r"^[0-9a-f]{64}$"


class TrainReport(BaseModel):
    """What one training run did and how well the restored (best) weights do on validation.

    Losses are the pos-weighted BCE the model was trained with; accuracies use threshold 0.5 and
    are None when the validation set holds no sample of that class.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    epochs_run: int = Field(ge=0)
    best_epoch: int = Field(ge=0)  # 1-based; 0 only if no epoch ran
    train_loss: float  # at best_epoch, mean over the epoch's batches
    val_loss: float  # at best_epoch
    val_accuracy: float = Field(ge=0.0, le=1.0)
    val_accuracy_positive: float | None = Field(default=None, ge=0.0, le=1.0)
    val_accuracy_negative: float | None = Field(default=None, ge=0.0, le=1.0)
    train_samples: int = Field(ge=0)  # after augmentation
    train_positives: int = Field(ge=0)
    val_samples: int = Field(ge=0)
    val_positives: int = Field(ge=0)
    wall_time_s: float = Field(ge=0.0)
    train_samples_per_s: float = Field(ge=0.0)  # per second of wall time, validation passes included
    param_count: int = Field(ge=0)
    seed: int
    num_threads: int = Field(ge=1)
    stopped_early: bool
    train_loss_history: list[float] = Field(default_factory=list)
    val_loss_history: list[float] = Field(default_factory=list)


class DataSnapshot(BaseModel):
    """Identifies the data a model was trained on without shipping it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sample_count: int = Field(ge=0)
    sample_ids_sha256: str = Field(pattern=_SHA256_PATTERN)  # over sorted ids, one per line
    scene_count: int = Field(ge=0)
    positive_count: int = Field(ge=0)
    outcome_count: int = Field(default=0, ge=0)  # samples labelled by a real grasp outcome


class OutputSpec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = OUTPUT_NAME
    shape: tuple[Literal["N"], Literal[1]] = ("N", 1)
    dtype: Literal["float32"] = "float32"
    meaning: Literal["probability"] = "probability"  # sigmoid is inside the graph


class ModelManifest(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    schema_version: Literal[1, 2] = 2
    version: str = Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9._-]+$")
    sha256: str = Field(pattern=_SHA256_PATTERN)  # of model.onnx
    created_at: AwareDatetime
    parent: str | None = None
    input: PatchSpec
    output: OutputSpec = OutputSpec()
    metrics: TrainReport
    data_snapshot: DataSnapshot
    param_count: int = Field(ge=0)
    # Scores on shared.patch_spec.canary_batch() at export time; a runner compares against them.
    canary_scores: list[float] | None = None

    @model_validator(mode="before")
    @classmethod
    def _legacy_maps_version(cls, data: object) -> object:
        # Schema 1 manifests predate `input.maps_version`: their models saw score maps version 1.
        if isinstance(data, dict) and data.get("schema_version") == 1 and isinstance(data.get("input"), dict):
            data = {**data, "input": {"maps_version": 1, **data["input"]}}
        return data

    def to_json(self) -> str:
        return self.model_dump_json(indent=2) + "\n"


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_manifest(path: Path) -> ModelManifest:
    """Read and validate a manifest; every failure is a ModelError naming the file."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ModelError(f"{path}: manifest file is missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelError(f"{path}: cannot read manifest: {exc}") from exc
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelError(f"{path}: manifest is not valid JSON: {exc}") from exc
    try:
        return ModelManifest.model_validate(raw)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or '<root>'}: {err['msg']}" for err in exc.errors()[:5]
        )
        raise ModelError(f"{path}: manifest does not match the schema: {problems}") from exc


def utc_now() -> datetime:
    return datetime.now(UTC)
