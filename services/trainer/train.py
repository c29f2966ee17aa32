"""Training GraspPointCNN (paper §3.5): pos-weighted BCE, AdamW, early stopping on validation loss.

`train_graspcnn` is the whole recipe (filter -> split by scene -> augment train positives ->
normalisation from train -> fit); `fit` trains on an explicit split. Both are seeded and
deterministic for a given thread count, and restore the best-validation weights.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from services.trainer.augment import AugmentConfig
from services.trainer.dataset import (
    AUGMENTED_MARK,
    PatchDataset,
    augment_positives,
    channel_stats,
    data_snapshot,
    filter_samples,
    split_by_scene,
)
from services.trainer.model import GraspPointCNN, count_parameters, with_memory_format
from shared.errors import BadInput, ModelError
from shared.model_manifest import DataSnapshot, TrainReport
from shared.patch_spec import PatchSpec

__all__ = ["TrainConfig", "TrainReport", "TrainResult", "EvalStats", "evaluate", "fit", "train_graspcnn"]

log = logging.getLogger(__name__)

_EVAL_BATCH = 256


class TrainConfig(BaseModel):
    """Defaults are the paper's (lr 5e-4, weight decay 0.01, batch 16, patience 15, w_p = 2)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    lr: float = Field(default=5e-4, gt=0)
    weight_decay: float = Field(default=0.01, ge=0)
    batch_size: int = Field(default=16, ge=2)  # BatchNorm needs > 1 sample per batch
    pos_weight: float = Field(default=2.0, gt=0)
    max_epochs: int = Field(default=200, ge=1)
    patience: int = Field(default=15, ge=1)
    # A smaller val-loss improvement does not reset patience (the best weights are still kept): on
    # (nearly) separable data the loss creeps towards 0 for dozens of epochs changing no prediction.
    min_delta: float = Field(default=1e-4, ge=0)
    max_wall_time_s: float | None = Field(default=None, gt=0)  # stop (keeping the best) after this
    num_threads: int = Field(default=1, ge=1)  # the machine has 2 shared cores: budget explicitly
    seed: int = 0
    val_fraction: float = Field(default=0.2, gt=0, lt=1)
    augment_copies: int = Field(default=3, ge=0)
    augment: AugmentConfig = AugmentConfig()
    # Issue 11: outcomes are the target, teacher labels a prior. A teacher sample's loss counts this
    # much of an outcome sample's (1.0: the two alike, as before outcomes existed).
    teacher_weight: float = Field(default=1.0, ge=0)
    # "balanced": pos_weight = (weighted negatives) / (weighted positives) of the training side, so
    # each class carries half the loss whatever the success rate; "fixed": `pos_weight` as given.
    pos_weight_mode: Literal["fixed", "balanced"] = "fixed"


@dataclass(frozen=True)
class EvalStats:
    loss: float
    accuracy: float
    accuracy_positive: float | None
    accuracy_negative: float | None


@dataclass(frozen=True)
class TrainResult:
    model: GraspPointCNN  # best weights, eval mode, normalisation buffers set
    report: TrainReport
    spec: PatchSpec  # input spec incl. the normalisation the model carries
    snapshot: DataSnapshot  # of the data before augmentation (train + val)
    train_set: PatchDataset  # after augmentation
    val_set: PatchDataset


def _tensors(ds: PatchDataset) -> tuple[torch.Tensor, torch.Tensor]:
    if not np.isfinite(ds.patches).all():
        raise BadInput("training data contains NaN/inf; run filter_samples first")
    # channels_last: CPU max-pool and conv kernels are ~1.7x faster on it for this net (measured).
    x = torch.from_numpy(ds.patches).contiguous(memory_format=torch.channels_last)
    return x, torch.from_numpy(ds.labels.astype(np.float32)).view(-1, 1)


def sample_weights(ds: PatchDataset, config: TrainConfig) -> tuple[torch.Tensor, float]:
    """Per-sample loss weights (teacher samples count `teacher_weight`) and the positive class weight."""
    w = np.where(ds.sources == "teacher", config.teacher_weight, 1.0).astype(np.float32)
    pos_weight = config.pos_weight
    if config.pos_weight_mode == "balanced":
        pos = float(w[ds.labels == 1].sum())
        neg = float(w[ds.labels == 0].sum())
        pos_weight = neg / pos if pos > 0 and neg > 0 else 1.0
    return torch.from_numpy(w).view(-1, 1), pos_weight


def evaluate(model: nn.Module, ds: PatchDataset, pos_weight: float = 2.0) -> EvalStats:
    """Loss (same weighted BCE as training) and accuracies at threshold 0.5, in eval mode."""
    if not len(ds):
        raise BadInput("cannot evaluate on an empty dataset")
    x, y = _tensors(ds)
    return _evaluate(model, x, y, pos_weight)


def _evaluate(model: nn.Module, x: torch.Tensor, y: torch.Tensor, pos_weight: float,
              weights: torch.Tensor | None = None) -> EvalStats:
    criterion = nn.BCEWithLogitsLoss(pos_weight=torch.tensor([pos_weight]), reduction="none")
    was_training = model.training
    model.eval()
    total = 0.0
    preds = []
    with torch.inference_mode():
        for i in range(0, len(x), _EVAL_BATCH):
            logits = model(x[i : i + _EVAL_BATCH])
            per = criterion(logits, y[i : i + _EVAL_BATCH])
            if weights is not None:
                per = per * weights[i : i + _EVAL_BATCH]
            total += float(per.sum())
            preds.append((logits > 0).flatten())  # logit > 0 <=> probability > 0.5
    model.train(was_training)
    pred = torch.cat(preds).numpy()
    truth = y.flatten().numpy() == 1
    correct = pred == truth
    return EvalStats(
        loss=total / len(x),
        accuracy=float(correct.mean()),
        accuracy_positive=float(correct[truth].mean()) if truth.any() else None,
        accuracy_negative=float(correct[~truth].mean()) if (~truth).any() else None,
    )


def fit(
    train_set: PatchDataset,
    val_set: PatchDataset,
    config: TrainConfig | None = None,
    *,
    snapshot: DataSnapshot | None = None,
) -> TrainResult:
    """Train on `train_set` (already augmented), early-stop on `val_set`; normalisation from train."""
    config = config or TrainConfig()
    if len(train_set) < config.batch_size or not len(val_set):
        raise BadInput(
            f"need at least {config.batch_size} training and 1 validation sample, "
            f"got {len(train_set)} and {len(val_set)}"
        )
    started = time.perf_counter()
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(config.num_threads)
    try:
        mean, std = channel_stats(train_set)
        # fork_rng: seed init and nothing else in the process sees its global RNG moved.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            model = GraspPointCNN(mean=mean, std=std)
        model = with_memory_format(model, torch.channels_last)
        result = _fit_loop(model, train_set, val_set, config, started)
        model, epochs_run, best_epoch, train_hist, val_hist, stopped_early, samples_seen = result
        val_w, val_pw = sample_weights(val_set, config)
        x_val, y_val = _tensors(val_set)
        stats = _evaluate(model, x_val, y_val, val_pw, val_w)
    finally:
        torch.set_num_threads(previous_threads)
    # Hand back a plain (contiguous) model: exporters and callers need no layout knowledge.
    model = with_memory_format(model, torch.contiguous_format)
    model.eval()
    wall = time.perf_counter() - started
    report = TrainReport(
        epochs_run=epochs_run,
        best_epoch=best_epoch,
        train_loss=train_hist[best_epoch - 1],
        val_loss=stats.loss,
        val_accuracy=stats.accuracy,
        val_accuracy_positive=stats.accuracy_positive,
        val_accuracy_negative=stats.accuracy_negative,
        train_samples=len(train_set),
        train_positives=train_set.positive_count,
        val_samples=len(val_set),
        val_positives=val_set.positive_count,
        wall_time_s=wall,
        train_samples_per_s=samples_seen / wall if wall > 0 else 0.0,
        param_count=count_parameters(model),
        seed=config.seed,
        num_threads=config.num_threads,
        stopped_early=stopped_early,
        train_loss_history=train_hist,
        val_loss_history=val_hist,
    )
    log.info(
        "trained GraspPointCNN: %d epochs (best %d), val loss %.4f, val acc %.3f (pos %s, neg %s), %.1f s",
        epochs_run,
        best_epoch,
        stats.loss,
        stats.accuracy,
        stats.accuracy_positive,
        stats.accuracy_negative,
        wall,
    )
    # The float32 values the graph actually uses, not the float64 statistics.
    spec = PatchSpec(mean=model.normalisation()[0], std=model.normalisation()[1])
    if snapshot is None:  # the data, not its augmented copies
        originals = np.array([AUGMENTED_MARK not in sid for sid in train_set.sample_ids.tolist()], dtype=bool)
        snapshot = data_snapshot(PatchDataset.concat([train_set.subset(originals), val_set]))
    snap = snapshot
    return TrainResult(model, report, spec, snap, train_set, val_set)


def _fit_loop(
    model: GraspPointCNN, train_set: PatchDataset, val_set: PatchDataset, config: TrainConfig, started: float
) -> tuple[GraspPointCNN, int, int, list[float], list[float], bool, int]:
    x, y = _tensors(train_set)
    x_val, y_val = _tensors(val_set)
    w, pos_weight = sample_weights(train_set, config)
    w_val, val_pos_weight = sample_weights(val_set, config)
    criterion = nn.BCEWithLogitsLoss(pos_weight=torch.tensor([pos_weight]), reduction="none")
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    rng = np.random.default_rng(config.seed)
    n = len(train_set)
    best_loss = patience_ref = math.inf
    best_epoch = improved_epoch = 0
    best_state = copy.deepcopy(model.state_dict())
    train_hist: list[float] = []
    val_hist: list[float] = []
    stopped_early = False
    samples_seen = 0
    for epoch in range(1, config.max_epochs + 1):
        model.train()
        order = torch.from_numpy(rng.permutation(n))
        # Drop a trailing batch of one: its BatchNorm statistics are noise, and the step would
        # weigh as much as a full batch's.
        batches = [order[i : i + config.batch_size] for i in range(0, n, config.batch_size)]
        if len(batches) > 1 and len(batches[-1]) < 2:
            batches.pop()
        total = 0.0
        count = 0
        for idx in batches:
            optimiser.zero_grad(set_to_none=True)
            loss = (criterion(model(x[idx]), y[idx]) * w[idx]).mean()
            loss.backward()
            optimiser.step()
            total += loss.item() * len(idx)
            count += len(idx)
        samples_seen += count
        train_hist.append(total / count)
        val_loss = _evaluate(model, x_val, y_val, val_pos_weight, w_val).loss
        val_hist.append(val_loss)
        log.debug("epoch %d: train loss %.4f, val loss %.4f", epoch, train_hist[-1], val_loss)
        if val_loss < best_loss:  # restore the lowest loss seen, however small the gain
            best_loss, best_epoch = val_loss, epoch
            best_state = copy.deepcopy(model.state_dict())
        if val_loss < patience_ref - config.min_delta:
            patience_ref, improved_epoch = val_loss, epoch
        elif epoch - improved_epoch >= config.patience:
            stopped_early = True
            break
        if config.max_wall_time_s is not None and time.perf_counter() - started > config.max_wall_time_s:
            log.warning(
                "training stopped at epoch %d: wall-time budget %.0f s spent", epoch, config.max_wall_time_s
            )
            stopped_early = True
            break
    if best_epoch == 0:
        raise ModelError(f"training diverged: validation loss never finite ({val_hist[:3]}…)")
    model.load_state_dict(best_state)
    model.eval()
    return model, len(train_hist), best_epoch, train_hist, val_hist, stopped_early, samples_seen


def train_graspcnn(dataset: PatchDataset, config: TrainConfig | None = None) -> TrainResult:
    """The full recipe on a raw dataset: filter, split by scene, augment train positives, fit.

    Augmentation happens after the split and only on the training side, so no copy of a
    training sample can ever be validated on.
    """
    config = config or TrainConfig()
    clean, filter_report = filter_samples(dataset)
    train_raw, val_set = split_by_scene(clean, config.val_fraction)
    train_set = augment_positives(
        train_raw, np.random.default_rng(config.seed), config.augment, copies=config.augment_copies
    )
    log.info(
        "dataset: %d samples (%d dropped by filtering), %d train scenes -> %d samples after augmentation, "
        "%d val scenes / %d samples",
        len(dataset),
        len(dataset) - filter_report.kept,
        train_raw.scene_count,
        len(train_set),
        val_set.scene_count,
        len(val_set),
    )
    return fit(train_set, val_set, config, snapshot=data_snapshot(clean))
