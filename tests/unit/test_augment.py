"""Positive-sample augmentation: geometry of rotations/flips/crops, value ranges, noise statistics."""

from __future__ import annotations

import numpy as np
import pytest

from services.trainer.augment import (
    AugmentConfig,
    add_noise,
    adjust_brightness_contrast,
    augment_batch,
    augment_patch,
    crop_resize,
    hflip,
    rotate90,
)
from shared.patch_spec import PATCH_CHANNELS

DEPTH = PATCH_CHANNELS.index("depth")
MASK = PATCH_CHANNELS.index("mask")
EDGE = PATCH_CHANNELS.index("edge")
SCORES = slice(2, 9)
OFF = AugmentConfig(
    rotate=False, crop_scale_min=1.0, crop_scale_max=1.0, brightness=0, contrast=0, noise_sigma=0, flip_p=0
)


def leaf_patch(seed: int = 0) -> np.ndarray:
    """A leaf covering the left half (mask 1), scores in [0, 1] on it, 0 off it, depth in [-1, 1]."""
    rng = np.random.default_rng(seed)
    p = np.zeros((9, 32, 32), np.float32)
    p[MASK, :, :16] = 1.0
    p[SCORES, :, :16] = rng.uniform(0.2, 0.9, (7, 32, 16))
    p[DEPTH] = rng.uniform(-0.8, 0.8, (32, 32))
    return p


def test_rotate90_moves_a_marked_pixel_counter_clockwise() -> None:
    p = np.zeros((9, 32, 32), np.float32)
    p[:, 0, 31] = 1.0  # top-right corner
    r = rotate90(p, 1)
    assert r[:, 0, 0].tolist() == [1.0] * 9  # -> top-left
    assert np.array_equal(rotate90(r, 3), p)
    assert np.array_equal(rotate90(rotate90(p, 2), 2), p)


def test_hflip_mirrors_columns_and_is_an_involution() -> None:
    p = leaf_patch()
    f = hflip(p)
    assert np.array_equal(f[:, :, 0], p[:, :, 31])
    assert np.array_equal(hflip(f), p)
    assert f[MASK, :, 16:].min() == 1.0 and f[MASK, :, :16].max() == 0.0


def test_full_size_crop_is_identity_and_small_crop_keeps_mask_binary() -> None:
    p = leaf_patch()
    assert np.array_equal(crop_resize(p, 0, 0, 32), p)
    c = crop_resize(p, 2, 1, 29)
    assert c.shape == p.shape and c.dtype == np.float32
    assert set(np.unique(c[MASK]).tolist()) <= {0.0, 1.0}
    # Bilinear resampling stays inside the input's range.
    assert c[DEPTH].min() >= p[DEPTH].min() - 1e-6 and c[DEPTH].max() <= p[DEPTH].max() + 1e-6
    with pytest.raises(ValueError):
        crop_resize(p, 5, 5, 30)


def test_crop_of_a_constant_patch_stays_constant() -> None:
    p = np.full((9, 32, 32), 0.25, np.float32)
    p[MASK] = 1.0
    assert np.allclose(crop_resize(p, 3, 0, 29), p)


def test_brightness_contrast_keeps_ranges_and_off_leaf_zeros_and_mask() -> None:
    p = leaf_patch()
    for gain, contrast in [(1.1, 1.1), (0.9, 0.9), (1.1, 0.9)]:
        out = adjust_brightness_contrast(p, gain, contrast)
        assert np.array_equal(out[MASK], p[MASK])
        assert out[SCORES].min() >= 0.0 and out[SCORES].max() <= 1.0
        assert np.all(out[SCORES, :, 16:] == 0.0)
        assert np.allclose(out[DEPTH], np.clip(p[DEPTH] * contrast, -1, 1))
        # A mild change: at most ~20 % of the value range.
        assert np.abs(out[SCORES] - p[SCORES]).max() <= 0.2


def test_noise_has_the_configured_sigma_and_spares_the_mask() -> None:
    p = np.full((9, 32, 32), 0.5, np.float32)
    p[DEPTH] = 0.0
    p[MASK] = 1.0
    out = add_noise(p, np.random.default_rng(3), 0.01)
    diff = (out - p)[[i for i in range(9) if i != MASK]]
    assert abs(float(diff.mean())) < 1e-3
    assert abs(float(diff.std()) - 0.01) < 5e-4
    assert np.array_equal(out[MASK], p[MASK])


def test_augment_patch_with_everything_off_except_rotation() -> None:
    p = leaf_patch()
    cfg = OFF.model_copy(update={"rotate": True})
    for k in range(3):
        assert np.array_equal(
            augment_patch(p, np.random.default_rng(0), cfg, copy_index=k), rotate90(p, k + 1)
        )


def test_default_augmentation_invariants_and_determinism() -> None:
    p = leaf_patch()
    batch = np.stack([p, leaf_patch(1)])
    a = augment_batch(batch, np.random.default_rng(7), AugmentConfig(), copies=3)
    b = augment_batch(batch, np.random.default_rng(7), AugmentConfig(), copies=3)
    assert a.shape == (6, 9, 32, 32) and a.dtype == np.float32
    assert np.array_equal(a, b)  # seeded
    assert set(np.unique(a[:, MASK]).tolist()) <= {0.0, 1.0}
    assert a[:, SCORES].min() >= 0.0 and a[:, SCORES].max() <= 1.0
    assert a[:, DEPTH].min() >= -1.0 and a[:, DEPTH].max() <= 1.0
    # Leaf area survives a 0.9-1.0 crop roughly (half the patch).
    assert np.all(np.abs(a[:, MASK].mean(axis=(1, 2)) - 0.5) < 0.1)
    assert not np.array_equal(a[0], a[1])
