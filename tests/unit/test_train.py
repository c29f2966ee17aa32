"""Training: a tiny separable problem is learned; runs are seeded and deterministic."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.trainer.dataset import PatchDataset
from services.trainer.train import TrainConfig, evaluate, fit, train_graspcnn
from shared.errors import BadInput
from shared.patch_spec import PATCH_CHANNELS

MASK = PATCH_CHANNELS.index("mask")


def separable(n: int, scenes: int, seed: int = 0) -> PatchDataset:
    """Positives have high `edge` and `geometric` maps on the leaf; everything else is noise."""
    rng = np.random.default_rng(seed)
    labels = (rng.random(n) < 0.5).astype(np.uint8)
    p = rng.uniform(0.0, 0.6, (n, 9, 32, 32)).astype(np.float32)
    p[:, 0] = rng.uniform(-1, 1, (n, 32, 32))
    p[:, MASK] = 0.0
    for i in range(n):
        top, left = rng.integers(0, 12, 2)
        p[i, MASK, top : top + 20, left : left + 20] = 1.0
    on_leaf = p[:, MASK] > 0
    for name in ("edge", "geometric"):
        c = PATCH_CHANNELS.index(name)
        p[:, c] *= on_leaf
        p[labels == 1, c] += 0.35 * on_leaf[labels == 1]
    p[:, 2:] = np.clip(p[:, 2:], 0, 1)
    return PatchDataset(
        p,
        labels,
        np.array([f"scene{i % scenes:03d}" for i in range(n)]),
        np.full(n, "teacher"),
        np.array([f"sample{i:05d}" for i in range(n)]),
    )


@pytest.mark.slow  # a 12-epoch training run
def test_tiny_run_learns_a_separable_problem() -> None:
    ds = separable(240, 24)
    config = TrainConfig(max_epochs=12, patience=4, augment_copies=1, seed=1)
    result = train_graspcnn(ds, config)
    r = result.report
    assert r.val_accuracy > 0.9, r
    assert r.val_accuracy_positive is not None and r.val_accuracy_positive > 0.85
    assert r.val_accuracy_negative is not None and r.val_accuracy_negative > 0.85
    assert 1 <= r.best_epoch <= r.epochs_run <= 12
    assert r.val_loss == pytest.approx(min(r.val_loss_history), rel=1e-5)  # best weights restored
    assert r.train_samples == len(result.train_set) > r.val_samples == len(result.val_set)
    assert r.param_count == 120_132 and r.num_threads == 1
    assert result.snapshot.sample_count == len(ds)  # snapshot: the data before augmentation
    # Normalisation was computed from the training set and lives in the model.
    mean, _ = result.model.normalisation()
    assert mean == result.spec.mean
    assert abs(mean[MASK] - float(result.train_set.patches[:, MASK].mean())) < 1e-4
    assert not result.model.training
    assert evaluate(result.model, result.val_set).accuracy == pytest.approx(r.val_accuracy)


def test_training_is_deterministic_and_leaves_global_state_alone() -> None:
    ds = separable(64, 8, seed=2)
    train, val = ds.subset(np.arange(48)), ds.subset(np.arange(48, 64))
    config = TrainConfig(max_epochs=2, patience=2, seed=5)
    threads = torch.get_num_threads()
    rng_state = torch.get_rng_state()
    a = fit(train, val, config)
    b = fit(train, val, config)
    assert a.report.train_loss_history == b.report.train_loss_history
    assert a.report.val_loss_history == b.report.val_loss_history
    for (name, ta), (_, tb) in zip(a.model.state_dict().items(), b.model.state_dict().items(), strict=True):
        assert torch.equal(ta, tb), name
    assert a.report.train_samples == 48 and a.snapshot.sample_count == 64
    assert torch.get_num_threads() == threads
    assert torch.equal(torch.get_rng_state(), rng_state)


def test_early_stopping_counts_only_significant_improvements() -> None:
    ds = separable(48, 6, seed=3)
    train, val = ds.subset(np.arange(32)), ds.subset(np.arange(32, 48))
    # With min_delta this large no epoch after the first counts as an improvement.
    r = fit(train, val, TrainConfig(max_epochs=10, patience=2, min_delta=100.0)).report
    assert r.stopped_early and r.epochs_run == 3
    assert r.val_loss == pytest.approx(min(r.val_loss_history), rel=1e-5)  # still the best weights
    assert r.best_epoch == 1 + int(np.argmin(r.val_loss_history))


def test_rejects_too_little_or_non_finite_data() -> None:
    ds = separable(20, 4)
    with pytest.raises(BadInput):
        fit(ds.subset(np.arange(8)), ds.subset(np.arange(8, 20)))
    bad = ds.patches.copy()
    bad[0, 3, 0, 0] = np.nan
    nan_ds = PatchDataset(bad, ds.labels, ds.scene_ids, ds.sources, ds.sample_ids)
    with pytest.raises(BadInput, match="NaN"):
        fit(nan_ds, ds.subset(np.arange(4)), TrainConfig(max_epochs=1))
