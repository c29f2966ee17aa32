"""PatchDataset: validation, .npz round trip, outcome labels, merge de-dup, scene split, filtering."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.trainer.dataset import (
    AUGMENTED_MARK,
    PatchDataset,
    augment_positives,
    channel_stats,
    data_snapshot,
    filter_samples,
    from_outcomes,
    merge,
    outcome_label,
    split_by_scene,
)
from shared.errors import BadInput
from shared.patch_spec import PATCH_CHANNELS

MASK = PATCH_CHANNELS.index("mask")


def make(n: int, scenes: int, *, prefix: str = "s", source: str = "teacher", seed: int = 0) -> PatchDataset:
    rng = np.random.default_rng(seed)
    patches = rng.uniform(0, 1, (n, 9, 32, 32)).astype(np.float32)
    patches[:, MASK] = 0.0
    patches[:, MASK, 8:24, 8:24] = 1.0
    return PatchDataset(
        patches,
        (np.arange(n) % 2).astype(np.uint8),
        np.array([f"scene{i % scenes}" for i in range(n)]),
        np.full(n, source),
        np.array([f"{prefix}{i}" for i in range(n)]),
    )


def test_rejects_bad_arrays() -> None:
    ds = make(4, 2)
    with pytest.raises(BadInput, match="shape|patches"):
        PatchDataset(ds.patches[:, :8], ds.labels, ds.scene_ids, ds.sources, ds.sample_ids)
    with pytest.raises(BadInput, match="labels"):
        PatchDataset(ds.patches, np.array([0, 1, 2, 0]), ds.scene_ids, ds.sources, ds.sample_ids)
    with pytest.raises(BadInput, match="source"):
        PatchDataset(ds.patches, ds.labels, ds.scene_ids, np.full(4, "guess"), ds.sample_ids)
    with pytest.raises(BadInput, match="unique"):
        PatchDataset(ds.patches, ds.labels, ds.scene_ids, ds.sources, np.array(["a", "a", "b", "c"]))


def test_npz_round_trip(tmp_path: Path) -> None:
    ds = make(6, 3)
    path = tmp_path / "sub" / "data.npz"
    ds.save(path)
    back = PatchDataset.load(path)
    assert np.array_equal(back.patches, ds.patches)
    assert back.labels.tolist() == ds.labels.tolist()
    assert back.sample_ids.tolist() == ds.sample_ids.tolist()
    assert back.scene_ids.tolist() == ds.scene_ids.tolist()
    assert back.sources.tolist() == ds.sources.tolist()
    assert not list(path.parent.glob("*.tmp"))


def test_load_errors_are_bad_input(tmp_path: Path) -> None:
    with pytest.raises(BadInput, match="missing"):
        PatchDataset.load(tmp_path / "nope.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(BadInput, match="junk.npz"):
        PatchDataset.load(junk)


def test_outcome_labels() -> None:
    assert outcome_label("held") == 1
    assert outcome_label("empty") == 0
    assert outcome_label("failed") == 0
    assert outcome_label("fault") is None
    with pytest.raises(BadInput):
        outcome_label("maybe")
    base = make(3, 1)
    ds = from_outcomes(base.patches, ["held", "fault", "failed"], ["a", "b", "c"], ["x", "y", "z"])
    assert ds.sample_ids.tolist() == ["x", "z"]
    assert ds.labels.tolist() == [1, 0]
    assert set(ds.sources.tolist()) == {"outcome"}


def test_merge_deduplicates_and_outcomes_beat_teacher_labels() -> None:
    teacher = make(4, 2, prefix="id")  # labels 0 1 0 1
    outcome = from_outcomes(teacher.patches[:2], ["held", "failed"], ["scene0", "scene1"], ["id0", "id1"])
    merged = merge(teacher, outcome)
    assert len(merged) == 4
    by_id = dict(zip(merged.sample_ids.tolist(), merged.labels.tolist(), strict=True))
    assert by_id == {"id0": 1, "id1": 0, "id2": 0, "id3": 1}
    # A later teacher re-label of an outcome-labelled sample does not override what happened.
    again = merge(merged, make(2, 1, prefix="id"))
    assert dict(zip(again.sample_ids.tolist(), again.labels.tolist(), strict=True))["id0"] == 1
    assert len(again) == 4
    assert len(merge(merged, merged)) == 4
    assert len(merge(merged, make(3, 1, prefix="new"))) == 7


def test_split_by_scene_has_no_leakage_even_after_augmentation() -> None:
    ds = make(200, 40)
    train, val = split_by_scene(ds, 0.25)
    assert len(train) + len(val) == len(ds)
    assert not set(train.scene_ids.tolist()) & set(val.scene_ids.tolist())
    assert 0.1 < len(val) / len(ds) < 0.45
    aug = augment_positives(train, np.random.default_rng(0), copies=3)
    assert len(aug) == len(train) + 3 * train.positive_count
    originals = {sid.split(AUGMENTED_MARK)[0] for sid in aug.sample_ids.tolist()}
    assert not originals & set(val.sample_ids.tolist())
    assert not set(aug.scene_ids.tolist()) & set(val.scene_ids.tolist())
    with pytest.raises(BadInput, match="already"):
        augment_positives(aug, np.random.default_rng(0))


def test_split_is_stable_as_the_dataset_grows() -> None:
    small = make(40, 10)
    big = PatchDataset.concat([small, make(60, 30, prefix="more", seed=1)])
    _, val_small = split_by_scene(small, 0.3)
    train_big, val_big = split_by_scene(big, 0.3)
    assert set(val_small.scene_ids.tolist()) <= set(val_big.scene_ids.tolist())
    assert not set(val_small.scene_ids.tolist()) & set(train_big.scene_ids.tolist())


def test_split_needs_two_scenes_and_fills_both_sides() -> None:
    with pytest.raises(BadInput):
        split_by_scene(make(4, 1))
    train, val = split_by_scene(make(4, 2), 0.01)
    assert len(train) and len(val)


def test_filter_drops_missing_depth_empty_mask_and_hooked_samples() -> None:
    ds = make(5, 2)
    patches = ds.patches.copy()
    patches[0, 0, :, :20] = np.nan  # 62 % of the depth missing
    patches[1, 0, :4] = np.nan  # 12 % missing: kept, NaN -> 0
    patches[2, MASK] = 0.0  # no leaf
    ds = PatchDataset(patches, ds.labels, ds.scene_ids, ds.sources, ds.sample_ids)

    def drop_teacher_negatives(patch: np.ndarray, label: int, source: str) -> str | None:
        return "hook" if label == 0 and source == "teacher" else None

    out, report = filter_samples(ds, checks=[drop_teacher_negatives])
    assert report.dropped == {"missing_depth": 1, "empty_mask": 1, "hook": 1}
    assert out.sample_ids.tolist() == ["s1", "s3"]
    assert np.isfinite(out.patches).all()
    assert np.all(out.patches[0, 0, :4] == 0.0)


def test_channel_stats_and_snapshot() -> None:
    ds = make(10, 5)
    mean, std = channel_stats(ds)
    assert len(mean) == len(std) == 9
    assert abs(mean[2] - 0.5) < 0.01 and abs(std[2] - 0.2887) < 0.01
    snap = data_snapshot(ds)
    assert snap.sample_count == 10 and snap.scene_count == 5 and snap.positive_count == 5
    shuffled = ds.subset(np.arange(10)[::-1])
    assert data_snapshot(shuffled).sample_ids_sha256 == snap.sample_ids_sha256
