"""A small, valid training report for tests that export a model (the numbers mean nothing)."""

from __future__ import annotations

from shared.model_manifest import TrainReport


def tiny_train_report() -> TrainReport:
    return TrainReport(
        epochs_run=1,
        best_epoch=1,
        train_loss=0.5,
        val_loss=0.6,
        val_accuracy=0.5,
        train_samples=16,
        train_positives=8,
        val_samples=4,
        val_positives=2,
        wall_time_s=0.1,
        train_samples_per_s=160.0,
        param_count=120_132,
        seed=0,
        num_threads=1,
        stopped_early=False,
    )
