"""Self-supervised training data (paper §3.5): the geometric pipeline is the teacher.

Per generated scene and per top-ranked leaf: the teacher's validated best candidate is a
positive; negatives are sampled where the teacher's own features say a grasp fails — the leaf
tip (the mask point farthest from the centroid along the midrib), the point nearest a detected
stem, and a high-curvature edge point (strong depth gradient near the leaf's boundary).
Validation filtering drops patches with little depth or leaf, and samples whose teacher score
contradicts their label (a "negative" scoring like the positive, or a weak positive).
No ground truth of the simulator is used: labels come from the teacher only.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from services.grasp.candidates import extract_patches
from services.grasp.config import GraspConfig
from services.grasp.planner import GraspPlanner
from services.grasp.score_maps import ScoreMaps
from services.perception.pipeline import Perception
from services.sim.scenes import DEFAULT_CALIBRATION, generate_scene
from services.trainer.dataset import PatchDataset
from shared.calibration import StereoCalibration
from shared.progress import progress_bar
from shared.scene import LeafScene

__all__ = ["TeacherConfig", "teacher_samples", "build_teacher_dataset", "TRAINING_SCALE"]

logger = logging.getLogger(__name__)

# Training scenes render at half resolution: the patches are metric (fixed footprint in metres),
# so the network sees the same leaf geometry, and the data set builds four times faster.
TRAINING_SCALE = 0.5


@dataclass(frozen=True)
class TeacherConfig:
    leaves_per_scene: int = 3
    min_positive_score: float = 0.55  # teacher scores below this are not confident positives
    negative_margin: float = 0.9  # a negative must score below this share of its leaf's positive


def _tip(maps: ScoreMaps) -> tuple[int, int] | None:
    ys, xs = np.nonzero(maps.mask)
    if xs.size < 20:
        return None
    cx, cy = xs.mean(), ys.mean()
    d = np.hypot(xs - cx, ys - cy)
    k = int(np.argmax(d))
    # Step a little inwards so the patch is centred on leaf tissue at the tip, not on the margin.
    x = int(round(xs[k] + (cx - xs[k]) * 0.06))
    y = int(round(ys[k] + (cy - ys[k]) * 0.06))
    if not maps.mask[y, x]:
        x, y = int(xs[k]), int(ys[k])
    return x + maps.x0, y + maps.y0


def _near_stem(maps: ScoreMaps) -> tuple[int, int] | None:
    stem_score = np.where(maps.mask, maps.maps["stem"], np.inf)
    k = int(np.argmin(stem_score))
    y, x = divmod(k, stem_score.shape[1])
    if not np.isfinite(stem_score[y, x]) or stem_score[y, x] > 0.6:
        return None  # no stem close to this leaf
    return x + maps.x0, y + maps.y0


def _curved_edge(maps: ScoreMaps, rng: np.random.Generator) -> tuple[int, int] | None:
    band = maps.mask & (maps.edge_mm < 4.0)
    low_flat = band & (maps.maps["flatness"] < np.percentile(maps.maps["flatness"][maps.mask], 25))
    ys, xs = np.nonzero(low_flat if low_flat.any() else band)
    if xs.size == 0:
        return None
    k = int(rng.integers(xs.size))
    return int(xs[k]) + maps.x0, int(ys[k]) + maps.y0


def teacher_samples(scene: LeafScene, planner: GraspPlanner, rng: np.random.Generator,
                    config: TeacherConfig = TeacherConfig()) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(patches, labels, kinds) for one scene; empty arrays when the teacher finds nothing."""
    calib = scene.info.calibration
    patches: list[np.ndarray] = []
    labels: list[int] = []
    kinds: list[str] = []
    cfg = planner.config
    for leaf_id in _top_leaves(scene, planner, config.leaves_per_scene):
        single = planner.with_config(cfg.model_copy(update={"leaves_to_try": 1}))
        result = single.plan(_only_leaf(scene, leaf_id))
        if result.plan.status != "ok" or result.maps is None or result.chosen_index is None:
            continue
        maps = result.maps
        best = result.plan.candidates[result.chosen_index]
        if best.geometric < config.min_positive_score:
            continue
        points = [("positive", tuple(best.pixel))]
        for kind, point in (("tip", _tip(maps)), ("stem", _near_stem(maps)), ("edge", _curved_edge(maps, rng))):
            if point is None:
                continue
            score = float(maps.geometric[point[1] - maps.y0, point[0] - maps.x0])
            if score < config.negative_margin * best.geometric:  # score consistency
                points.append((kind, point))
        pix = np.array([p for _, p in points], np.int32)
        batch = extract_patches(maps, pix, calib, cfg.patch_footprint_m)
        for (kind, _), patch in zip(points, batch, strict=True):
            patches.append(patch)
            labels.append(1 if kind == "positive" else 0)
            kinds.append(kind)
    if not patches:
        return np.zeros((0, 9, 32, 32), np.float32), np.zeros(0, np.uint8), []
    return np.stack(patches), np.array(labels, np.uint8), kinds


def _top_leaves(scene: LeafScene, planner: GraspPlanner, n: int) -> list[int]:
    from services.grasp.leaf_selection import eligible, score_leaves

    approach = scene.info.approach_in_camera()
    leaves = [leaf for leaf in scene.leaves if eligible(leaf, planner.config, approach)]
    return [s.leaf.id for s in score_leaves(leaves, scene.info.calibration, planner.config)[:n]]


def _only_leaf(scene: LeafScene, leaf_id: int) -> LeafScene:
    """The scene with only one leaf offered for selection (the maps keep every leaf for validation)."""
    info = scene.info.model_copy(update={"leaves": [scene.leaf(leaf_id)]})
    return LeafScene(info, scene.depth_m, scene.labels, scene.stem_mask, scene.left_bgr, scene.extras)


def build_teacher_dataset(seeds: Iterable[int], *, calibration: StereoCalibration | None = None,
                          grasp_config: GraspConfig | None = None, progress: bool = False) -> PatchDataset:
    """Generate, perceive and teach on every seed's scene; one PatchDataset (source "teacher")."""
    calib = calibration or DEFAULT_CALIBRATION.scaled(TRAINING_SCALE)
    perception = Perception()
    planner = GraspPlanner((grasp_config or GraspConfig()).model_copy(update={"mode": "geometric"}))
    parts: list[PatchDataset] = []
    t0 = time.perf_counter()
    seeds = list(seeds)
    bar = progress_bar(len(seeds), "teacher") if progress else None
    for n, seed in enumerate(seeds, start=1):
        generated = generate_scene(seed, None, calib)
        scene = perception.perceive(generated.pair.left_bgr, generated.pair.right_bgr, calib,
                                    scene_id=generated.name, camera_pose=generated.camera_pose)
        patches, labels, kinds = teacher_samples(scene, planner, np.random.default_rng(seed))
        if len(labels):
            ids = [f"{generated.name}/{k}{i}" for i, k in enumerate(kinds)]
            n_samples = len(labels)
            parts.append(PatchDataset(patches, labels, np.array([generated.name] * n_samples),
                                      np.array(["teacher"] * n_samples), np.array(ids)))
        if bar is not None:
            bar.update(1)
        if progress and (n % 20 == 0 or n == len(seeds)):
            total = sum(len(p) for p in parts)
            logger.warning("teacher: %d/%d scenes, %d samples, %.0f s", n, len(seeds), total, time.perf_counter() - t0)
    if bar is not None:
        bar.close()
    return PatchDataset.concat(parts) if parts else PatchDataset.empty()
