"""The trainer's in-memory patch dataset: labelled 9x32x32 patches with scene, source and stable ids.

Covers what happens to samples before training: outcome labelling, merging with de-duplication,
quality filtering, a scene-level train/val split (stable as the data grows) and augmentation of
the training side only, plus .npz persistence and the snapshot recorded in a model manifest.
"""

from __future__ import annotations

import hashlib
import logging
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from services.trainer.augment import AugmentConfig, augment_batch
from shared.errors import BadInput
from shared.files import save_npz_atomic
from shared.model_manifest import DataSnapshot
from shared.patch_spec import PATCH_CHANNELS, PatchSpec

__all__ = [
    "SampleSource",
    "SOURCES",
    "AUGMENTED_MARK",
    "PatchDataset",
    "outcome_label",
    "from_outcomes",
    "merge",
    "split_by_scene",
    "SampleCheck",
    "FilterReport",
    "filter_samples",
    "augment_positives",
    "channel_stats",
    "data_snapshot",
]

log = logging.getLogger(__name__)

SampleSource = Literal["teacher", "outcome"]
SOURCES: tuple[str, ...] = ("teacher", "outcome")
AUGMENTED_MARK = "~aug"  # sample_id of an augmented copy: "<original id>~aug<k>"
_FORMAT_VERSION = 1
_SPEC = PatchSpec()
_DEPTH = PATCH_CHANNELS.index("depth")
_MASK = PATCH_CHANNELS.index("mask")
# Channels live in [-1, 1] / [0, 1]; a std below this means the channel was ~constant in
# training, and dividing by it would turn any later variation into huge activations.
STD_FLOOR = 0.05


def _str_array(values: Iterable[str] | npt.NDArray[np.str_], name: str, n: int) -> npt.NDArray[np.str_]:
    arr = np.asarray(list(values) if not isinstance(values, np.ndarray) else values)
    if arr.size == 0:
        arr = np.empty(0, dtype="<U1")
    elif arr.dtype == object and all(isinstance(v, str) for v in arr.ravel()):
        arr = arr.astype(str)  # e.g. ids read back from SQLite via pandas/object arrays
    if arr.shape != (n,) or arr.dtype.kind != "U":
        raise BadInput(f"{name} must be {n} strings, got shape {arr.shape} dtype {arr.dtype}")
    return arr


@dataclass(frozen=True)
class PatchDataset:
    """Parallel arrays, one row per sample. `sample_id` is unique; `label` is 1 = good grasp."""

    patches: npt.NDArray[np.float32]  # [N, 9, 32, 32]
    labels: npt.NDArray[np.uint8]  # [N] in {0, 1}
    scene_ids: npt.NDArray[np.str_]
    sources: npt.NDArray[np.str_]  # "teacher" | "outcome"
    sample_ids: npt.NDArray[np.str_]

    def __post_init__(self) -> None:
        patches = np.ascontiguousarray(self.patches, dtype=np.float32)
        if patches.ndim != 4 or patches.shape[1:] != _SPEC.shape:
            raise BadInput(
                f"patches must be [N, {', '.join(map(str, _SPEC.shape))}], got {list(patches.shape)}"
            )
        n = patches.shape[0]
        labels = np.asarray(self.labels)
        if labels.shape != (n,) or not np.isin(labels, (0, 1)).all():
            raise BadInput(f"labels must be {n} values in {{0, 1}}, got shape {labels.shape}")
        sources = _str_array(self.sources, "sources", n)
        bad = set(np.unique(sources)) - set(SOURCES)
        if bad:
            raise BadInput(f"unknown sample source(s) {sorted(bad)}; expected one of {SOURCES}")
        sample_ids = _str_array(self.sample_ids, "sample_ids", n)
        if len(np.unique(sample_ids)) != n:
            dupes = [k for k, c in Counter(sample_ids.tolist()).items() if c > 1][:3]
            raise BadInput(f"sample_ids must be unique; duplicated: {dupes}")
        object.__setattr__(self, "patches", patches)
        object.__setattr__(self, "labels", labels.astype(np.uint8))
        object.__setattr__(self, "scene_ids", _str_array(self.scene_ids, "scene_ids", n))
        object.__setattr__(self, "sources", sources)
        object.__setattr__(self, "sample_ids", sample_ids)

    @classmethod
    def empty(cls) -> PatchDataset:
        return cls(
            patches=np.empty((0, *_SPEC.shape), np.float32),
            labels=np.empty(0, np.uint8),
            scene_ids=np.empty(0, "<U1"),
            sources=np.empty(0, "<U1"),
            sample_ids=np.empty(0, "<U1"),
        )

    def __len__(self) -> int:
        return int(self.patches.shape[0])

    @property
    def positive_count(self) -> int:
        return int(self.labels.sum())

    @property
    def scene_count(self) -> int:
        return len(np.unique(self.scene_ids))

    def subset(self, index: npt.NDArray[np.intp] | npt.NDArray[np.bool_] | Sequence[int]) -> PatchDataset:
        idx = np.asarray(index)
        return PatchDataset(
            self.patches[idx], self.labels[idx], self.scene_ids[idx], self.sources[idx], self.sample_ids[idx]
        )

    @staticmethod
    def concat(parts: Sequence[PatchDataset]) -> PatchDataset:
        """Stack datasets; ids must stay unique (use `merge` to de-duplicate)."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return PatchDataset.empty()
        return PatchDataset(
            np.concatenate([p.patches for p in parts]),
            np.concatenate([p.labels for p in parts]),
            np.concatenate([p.scene_ids for p in parts]),
            np.concatenate([p.sources for p in parts]),
            np.concatenate([p.sample_ids for p in parts]),
        )

    def save(self, path: Path) -> None:
        """Write an uncompressed .npz atomically."""
        save_npz_atomic(
            path,
            format_version=np.array(_FORMAT_VERSION),
            channels=np.array(PATCH_CHANNELS),
            patches=self.patches,
            labels=self.labels,
            scene_ids=self.scene_ids,
            sources=self.sources,
            sample_ids=self.sample_ids,
        )

    @classmethod
    def load(cls, path: Path) -> PatchDataset:
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except FileNotFoundError:
            raise BadInput(f"{path}: dataset file is missing") from None
        except (OSError, ValueError, EOFError) as exc:
            raise BadInput(f"{path}: not a readable .npz dataset: {exc}") from exc
        missing = {
            "format_version",
            "channels",
            "patches",
            "labels",
            "scene_ids",
            "sources",
            "sample_ids",
        } - set(arrays)
        if missing:
            raise BadInput(f"{path}: dataset lacks {sorted(missing)}")
        if int(arrays["format_version"]) != _FORMAT_VERSION:
            raise BadInput(
                f"{path}: dataset format {int(arrays['format_version'])}, expected {_FORMAT_VERSION}"
            )
        if tuple(arrays["channels"].tolist()) != PATCH_CHANNELS:
            raise BadInput(
                f"{path}: channels {arrays['channels'].tolist()} differ from {list(PATCH_CHANNELS)}"
            )
        try:
            return cls(
                arrays["patches"],
                arrays["labels"],
                arrays["scene_ids"],
                arrays["sources"],
                arrays["sample_ids"],
            )
        except BadInput as exc:
            raise BadInput(f"{path}: {exc.message}") from exc


def outcome_label(outcome: str) -> int | None:
    """Label from a grasp outcome: held -> 1, empty/failed -> 0; a fault says nothing about the
    grasp point (the hardware failed, not the leaf), so it gives no label (None)."""
    match outcome:
        case "held":
            return 1
        case "empty" | "failed":
            return 0
        case "fault":
            return None
    raise BadInput(f"unknown grasp outcome {outcome!r}; expected held, empty, failed or fault")


def from_outcomes(
    patches: npt.NDArray[np.float32],
    outcomes: Sequence[str],
    scene_ids: Sequence[str],
    sample_ids: Sequence[str],
) -> PatchDataset:
    """Outcome-labelled samples (source "outcome"); samples whose outcome gives no label are dropped."""
    labels = [outcome_label(o) for o in outcomes]
    if not (len(labels) == len(scene_ids) == len(sample_ids) == len(patches)):
        raise BadInput("patches, outcomes, scene_ids and sample_ids must have the same length")
    keep = np.array([lab is not None for lab in labels], dtype=bool)
    if not keep.all():
        log.info("from_outcomes: %d sample(s) without a label (fault) dropped", int((~keep).sum()))
    n = int(keep.sum())
    return PatchDataset(
        np.asarray(patches, np.float32)[keep] if n else np.empty((0, *_SPEC.shape), np.float32),
        np.array([lab for lab in labels if lab is not None], dtype=np.uint8),
        np.asarray(scene_ids)[keep] if n else np.empty(0, "<U1"),
        np.full(n, "outcome"),
        np.asarray(sample_ids)[keep] if n else np.empty(0, "<U1"),
    )


def merge(base: PatchDataset, new: PatchDataset) -> PatchDataset:
    """Union by sample_id. On a clash a real outcome label beats a teacher label (it is what
    actually happened to that grasp); between equal sources the newer (`new`) sample wins."""
    if not len(new):
        return base
    new_ids = {sid: i for i, sid in enumerate(new.sample_ids.tolist())}
    keep_base = np.ones(len(base), dtype=bool)
    keep_new = np.ones(len(new), dtype=bool)
    for i, sid in enumerate(base.sample_ids.tolist()):
        j = new_ids.get(sid)
        if j is None:
            continue
        if base.sources[i] == "outcome" and new.sources[j] == "teacher":
            keep_new[j] = False
        else:
            keep_base[i] = False
    replaced = int((~keep_base).sum()) + int((~keep_new).sum())
    if replaced:
        log.info("merge: %d duplicate sample id(s) resolved", replaced)
    return PatchDataset.concat([base.subset(keep_base), new.subset(keep_new)])


def _scene_unit(scene_id: str, salt: str) -> float:
    digest = hashlib.sha256(f"{salt}\x00{scene_id}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


def split_by_scene(
    ds: PatchDataset, val_fraction: float = 0.2, *, salt: str = "graspcnn-val"
) -> tuple[PatchDataset, PatchDataset]:
    """(train, val) with every scene wholly on one side.

    A scene goes to validation iff hash(salt, scene_id) < val_fraction: the assignment of a scene
    never changes as the dataset grows, so a later retrain never trains on yesterday's validation
    scenes. With very few scenes each side gets at least one.
    """
    if not 0.0 < val_fraction < 1.0:
        raise BadInput(f"val_fraction must be in (0, 1), got {val_fraction}")
    scenes = sorted(set(ds.scene_ids.tolist()))
    if len(scenes) < 2:
        raise BadInput(f"a scene-level split needs at least 2 scenes, got {len(scenes)}")
    units = {s: _scene_unit(s, salt) for s in scenes}
    val_scenes = {s for s in scenes if units[s] < val_fraction}
    if not val_scenes:
        val_scenes = {min(scenes, key=units.__getitem__)}
    if len(val_scenes) == len(scenes):
        val_scenes.discard(max(scenes, key=units.__getitem__))
    is_val = np.isin(ds.scene_ids, sorted(val_scenes))
    return ds.subset(~is_val), ds.subset(is_val)


# A check returns a reason to drop the sample, or None to keep it.
SampleCheck = Callable[[npt.NDArray[np.float32], int, str], str | None]


@dataclass(frozen=True)
class FilterReport:
    kept: int
    dropped: dict[str, int] = field(default_factory=dict)  # reason -> count


def filter_samples(
    ds: PatchDataset,
    *,
    max_missing_depth_fraction: float = 0.5,
    min_mask_fraction: float = 0.05,
    checks: Sequence[SampleCheck] = (),
) -> tuple[PatchDataset, FilterReport]:
    """Validation filtering (paper §3.5): drop samples the model should not learn from.

    Built in: too much missing depth (NaN in the depth channel — patches logged before the
    NaN -> 0 encoding keep their NaNs; an already-encoded patch cannot tell a missing pixel from
    one at the centre depth, so this check needs raw patches), too little leaf in the mask, and
    non-finite score maps. `checks` are extra per-sample hooks (patch, label, source) -> reason.
    Remaining NaN depth is set to 0, as the inference-time encoding does.
    """
    n = len(ds)
    if not n:
        return ds, FilterReport(kept=0)
    reasons: list[str | None] = [None] * n
    missing = np.isnan(ds.patches[:, _DEPTH]).reshape(n, -1).mean(axis=1)
    mask_frac = (ds.patches[:, _MASK] > 0.5).reshape(n, -1).mean(axis=1)
    nonfinite = np.asarray(~np.isfinite(np.delete(ds.patches, _DEPTH, axis=1)).reshape(n, -1).all(axis=1))
    for i in range(n):
        if nonfinite[i]:
            reasons[i] = "non_finite"
        elif missing[i] > max_missing_depth_fraction:
            reasons[i] = "missing_depth"
        elif mask_frac[i] < min_mask_fraction:
            reasons[i] = "empty_mask"
        else:
            for check in checks:
                reason = check(ds.patches[i], int(ds.labels[i]), str(ds.sources[i]))
                if reason is not None:
                    reasons[i] = reason
                    break
    keep = np.array([r is None for r in reasons], dtype=bool)
    dropped = dict(Counter(r for r in reasons if r is not None))
    if dropped:
        log.info("filter_samples: kept %d of %d, dropped %s", int(keep.sum()), n, dropped)
    out = ds.subset(keep)
    if np.isnan(out.patches).any():
        patches = out.patches.copy()
        patches[:, _DEPTH] = np.nan_to_num(patches[:, _DEPTH], nan=0.0)
        out = PatchDataset(patches, out.labels, out.scene_ids, out.sources, out.sample_ids)
    return out, FilterReport(kept=int(keep.sum()), dropped=dropped)


def augment_positives(
    ds: PatchDataset, rng: np.random.Generator, config: AugmentConfig | None = None, copies: int = 3
) -> PatchDataset:
    """`ds` plus `copies` augmented versions of each positive (same scene and source, id
    "<id>~aug<k>"). Apply to the training side only, after `split_by_scene`."""
    config = config or AugmentConfig()
    if copies <= 0:
        return ds
    if any(AUGMENTED_MARK in sid for sid in ds.sample_ids.tolist()):
        raise BadInput("dataset already holds augmented samples; augment the un-augmented training split")
    pos = np.flatnonzero(ds.labels == 1)
    if not len(pos):
        return ds
    aug = augment_batch(ds.patches[pos], rng, config, copies)
    rep = np.repeat(pos, copies)
    ids = [f"{sid}{AUGMENTED_MARK}{k}" for sid in ds.sample_ids[pos].tolist() for k in range(copies)]
    extra = PatchDataset(aug, ds.labels[rep], ds.scene_ids[rep], ds.sources[rep], np.array(ids))
    return PatchDataset.concat([ds, extra])


def channel_stats(ds: PatchDataset) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Per-channel mean and std over all pixels of all samples (std floored at STD_FLOOR)."""
    if not len(ds):
        raise BadInput("cannot compute normalisation from an empty dataset")
    x = ds.patches.astype(np.float64)
    mean = x.mean(axis=(0, 2, 3))
    std = np.maximum(x.std(axis=(0, 2, 3)), STD_FLOOR)
    return tuple(float(v) for v in mean), tuple(float(v) for v in std)


def data_snapshot(ds: PatchDataset) -> DataSnapshot:
    """What a manifest records about the training data: counts and a hash over the sorted ids."""
    ids = sorted(ds.sample_ids.tolist())
    digest = hashlib.sha256("\n".join(ids).encode()).hexdigest()
    return DataSnapshot(
        sample_count=len(ds),
        sample_ids_sha256=digest,
        scene_count=ds.scene_count,
        positive_count=ds.positive_count,
        outcome_count=int((ds.sources == "outcome").sum()),
    )
