"""Training data for the learned leaf segmenter: generated scenes and their ground-truth leaf labels.

Each sample is the left image at the segmenter's working scale and three per-pixel targets made
from the renderer's exact labels: leaf (any leaf lamina), boundary (leaf pixels next to another
label, so touching leaves come apart) and stem. No torch here: the arrays are plain numpy, cached
as one compressed file per scene so a second training run renders nothing.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.sim.levels import ALL_DIFFICULTIES
from services.sim.plant import generate_world
from services.sim.render import render_pair
from services.sim.scenes import DEFAULT_CALIBRATION

__all__ = ["LEVEL_CYCLE", "SegSample", "level_for", "make_sample", "load_samples", "cache_path",
           "targets_from_labels"]

logger = logging.getLogger(__name__)

# Every generator level, the wide ones (the hard scenes: colours, backgrounds, tilt, crowding) twice
# as often as the original easy/medium/hard cycle.
LEVEL_CYCLE: tuple[str, ...] = (*ALL_DIFFICULTIES, "compound", "crowded", "tilted_nopose", "wild")


@dataclass
class SegSample:
    seed: int
    difficulty: str
    image_bgr: np.ndarray  # uint8 (h, w, 3) at the working scale
    leaf: np.ndarray  # uint8 (h, w) 0/1
    boundary: np.ndarray  # uint8 (h, w) 0/1, leaf pixels at an instance's outline
    stem: np.ndarray  # uint8 (h, w) 0/1


def level_for(seed: int) -> str:
    return LEVEL_CYCLE[seed % len(LEVEL_CYCLE)]


def targets_from_labels(labels_small: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(leaf, boundary) from instance labels at the working scale.

    A boundary pixel is a leaf pixel whose 3×3 neighbourhood holds another label (leaf or not):
    a 2 px band where two leaves touch, so the interior (leaf minus boundary) splits them.
    """
    lab = labels_small.astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    grad = cv2.dilate(lab, kernel) - cv2.erode(lab, kernel)
    leaf = labels_small > 0
    return leaf.astype(np.uint8), (leaf & (grad > 0)).astype(np.uint8)


def make_sample(seed: int, scale: float, difficulty: str | None = None) -> SegSample:
    difficulty = difficulty or level_for(seed)
    pair = render_pair(generate_world(seed, difficulty), DEFAULT_CALIBRATION)
    h, w = pair.left_bgr.shape[:2]
    size = (round(w * scale), round(h * scale))
    image = cv2.resize(pair.left_bgr, size, interpolation=cv2.INTER_AREA)
    labels = cv2.resize(pair.labels, size, interpolation=cv2.INTER_NEAREST)
    stem = cv2.resize(pair.stem_mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST)
    leaf, boundary = targets_from_labels(labels)
    return SegSample(seed, difficulty, image, leaf, boundary, (stem > 0).astype(np.uint8) & (1 - leaf))


def cache_path(cache_dir: Path, seed: int, scale: float) -> Path:
    return cache_dir / f"seg_{seed:06d}_{scale:g}.npz"


def load_samples(seeds: range, scale: float, cache_dir: Path | None) -> list[SegSample]:
    """Samples for `seeds`, rendered once and then read from `cache_dir` (None: render, keep nothing)."""
    out: list[SegSample] = []
    for k, seed in enumerate(seeds):
        path = cache_path(cache_dir, seed, scale) if cache_dir else None
        if path is not None and path.is_file():
            z = np.load(path)
            out.append(SegSample(seed, str(z["difficulty"]), z["image"], z["leaf"], z["boundary"], z["stem"]))
            continue
        s = make_sample(seed, scale)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            # Written under another name and renamed: a trainer reading the cache beside this
            # renderer never sees half a file.
            tmp = path.with_suffix(".part.npz")
            np.savez_compressed(tmp, difficulty=s.difficulty, image=s.image_bgr, leaf=s.leaf,
                                boundary=s.boundary, stem=s.stem)
            tmp.replace(path)
        out.append(s)
        if k % 20 == 0:
            logger.info("leaf-seg data: %d / %d scenes", k + 1, len(seeds))
    return out
