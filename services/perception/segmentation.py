"""Leaf instance segmentation backends: classical (default) and YOLOv8-seg over onnxruntime (the
learned backend lives in learned_segmentation.py).

Both return a uint16 label image at full resolution (0 background, 1..N leaves) and a boolean
stem/petiole mask; the classical backend also uses the depth map (NaN unknown) it is given.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, Field

from services.perception.leaflet_split import NotchSplitParams, split_at_notches
from shared.errors import ModelError
from shared.onnx_session import open_onnx_session

__all__ = [
    "SegmentationConfig",
    "Segmentation",
    "Segmenter",
    "ClassicalSegmenter",
    "YoloOnnxSegmenter",
    "excess_green_mask",
    "letterbox",
]

logger = logging.getLogger(__name__)


class SegmentationConfig(BaseModel):
    # The learned backend finds more leaves on generated scenes (held-out 64000–64012, bench/seeds.py
    # LEAF_SEG_HELDOUT_SEEDS: recall@IoU0.5 0.86 against 0.69) but not yet on the real tomato pair,
    # where it calls wood, the tray rim and the QR label leaves (BENCHMARKS.md). The cascade asks it
    # only where classical finds no usable leaf (purple-tinged and pale plants): on the validation
    # twins (`python -m bench.validation --n 40|30 --perception '{"segmentation": {"backend": "cascade"}}'`)
    # compound 67.5 -> 75.0 % (no target 7 -> 2 of 40), tilted-without-pose 93.3 -> 96.7 %, crowded
    # 97.5 and mixed 93.3 unchanged; on the real pair it is the classical segmenter (a test says so).
    backend: str = Field("cascade", pattern="^(classical|learned|cascade|yolo_onnx)$", description=(
        "cascade: classical, and the learned segmenter only where classical finds less than "
        "cascade_min_leaf_cm2 of leaf (a purple-tinged or pale plant its colour test does not see)"))
    cascade_min_leaf_cm2: float = Field(4.0, ge=0, description=(
        "cascade backend: the learned segmenter runs when classical finds no instance this large "
        "(the grasp planner's smallest leaf)"))
    scale: float = Field(0.4, gt=0, le=1.0, description="classical backend works at this image scale")
    exg_threshold: float = Field(0.1, description="excess-green chromaticity (2g−r−b) above which a pixel is vegetation")
    # Dark-green and shaded leaves reach R+G+B of 50–70; after the blur below their excess green is
    # still clear there (chosen on perception-tuning scenes 25000–25005 of the wide levels).
    min_brightness: float = Field(25.0, description="R+G+B below this is too dark to judge colour")
    colour_blur_sigma_px: float = Field(1.0, ge=0, description="Gaussian blur at working scale before the colour test: "
                                        "sensor noise on dark leaves flips single pixels")
    stem_width_m: float = Field(0.007, gt=0, description="structures thinner than this are stems/petioles")
    # A rachis between leaflets is vegetation no leaf takes but the thinness opening keeps (the disk
    # fits across rachis and leaflet). Claiming it (radius 2, colour 8; perception-tuning scenes
    # 25000-25005 and 21 twins 20000-22039; GT tube pixels within 2 px), recall/precision:
    # compound 0.78/0.98 -> 0.87/0.96, hard 0.53/0.99 -> 0.70/0.94, easy 0.85 -> 0.91, medium 0.72 ->
    # 0.76, crowded 0.32/0.95 -> 0.34/0.92; compound twins 0.81/0.98 -> 0.84/0.96. Grasping on the
    # compound twin (bench.validation --n 40) is unchanged, 75.0 %: the rachis beside the fingers on
    # 22039 is inside a leaflet's label, not unlabelled. Off until it helps somewhere (issue 10).
    stem_claim_radius: float = Field(0.0, ge=0, description=(
        "unlabelled vegetation touching a stem, no thicker than this many stem half-widths (inscribed "
        "radius), is stem too (0: off)"))
    stem_claim_colour_diff: float = Field(8.0, gt=0, description="...and whose mean Lab colour is within this "
                                          "of that stem's")
    depth_jump_rel: float = Field(0.012, gt=0, description="relative depth step between neighbours that separates leaves")
    seed_fraction: float = Field(0.15, ge=0, lt=1, description="a seed's inscribed radius is at least this share of its blob's largest")
    neck_ratio: float = Field(0.75, gt=0, le=1, description="a path narrower than this share of the smaller "
                              "inscribed radius separates two leaves")
    merge_max_colour_diff: float = Field(25.0, gt=0, description="Lab distance above which two blobs are two leaves")
    merge_max_normal_deg: float = Field(25.0, gt=0, description="normal angle above which two blobs are two leaves")
    min_seed_radius_m: float = Field(0.004, gt=0, description="smallest inscribed radius of a leaf seed")
    min_leaf_area_cm2: float = Field(0.6, ge=0)
    # Texture, veins and highlights split one leaf into touching pieces that the seed merge keeps
    # apart (their colours differ); a long, step-free shared boundary joins them (chosen with the
    # colour values above; 0.15 and 0.35 each lost recall there).
    merge_boundary_share: float = Field(0.25, ge=0, description="two touching instances whose shared boundary is "
                                        "at least this share of the smaller one's perimeter and has no depth step "
                                        "are one leaf (0: off)")
    merge_max_step_share: float = Field(0.15, ge=0, le=1, description="...at most this share of that boundary "
                                        "may be a depth step")
    # Overlapping leaflets of a compound leaf, level and alike, make one instance (the compound twin's
    # blocked grasps, issue 10). Values chosen on perception-tuning scenes 25000-25011 (compound) and
    # 25000-25005 (crowded, tilted_nopose): compound recall 0.716 -> 0.741 at the same precision,
    # crowded 0.743 -> 0.754, tilted_nopose unchanged. Off: on the validation twins it loses a scene on
    # compound and one on crowded (BENCHMARKS.md, "Leaflets of one compound leaf").
    notch_split: bool = Field(False, description=(
        "split an instance where its outline pinches in from two sides (overlapping leaflets of a "
        "compound leaf: services/perception/leaflet_split.py)"))
    notch_close_m: float = Field(0.003, ge=0, description="notch split: closing radius over the serration teeth")
    notch_min_depth_m: float = Field(0.0015, gt=0, description="notch split: a notch at least this deep counts")
    notch_max_cut_ratio: float = Field(4.0, gt=0, description="notch split: the cut at most this many times the "
                                       "two notches' summed depth")
    notch_max_cut_m: float = Field(0.025, gt=0, description="notch split: no cut longer than this (about the widest "
                                   "leaflet: a longer cut runs across a simple leaf or a texture fragment)")
    notch_min_piece_solidity: float = Field(0.9, ge=0, le=1, description="notch split: both pieces at least this "
                                            "convex (area over hull area, teeth closed over): leaflet-shaped, "
                                            "not a fragment of a textured leaf")
    notch_min_piece_cm2: float = Field(1.5, gt=0, description="notch split: both pieces at least this large")
    learned_model_dir: Path | None = Field(None, description="learned backend: folder with model.onnx and "
                                           "manifest.json (None: the shipped leaf_seg_model)")
    learned_leaf_logit: float = Field(0.0, description="learned backend: leaf where the leaf logit is above this")
    # −1 (a wider band than p = 0.5) and a 3 mm core radius, chosen on LEAF_SEG_HELDOUT_SEEDS 64000–64012:
    # recall 0.837 → 0.863 and precision 0.58 → 0.65 against 0 / 2 mm; −2 lost crowded leaves to splits.
    learned_boundary_logit: float = Field(-1.0, description="learned backend: outline band where its logit is above this")
    learned_instances: str = Field("outline", pattern="^(outline|classical)$",
                                   description="learned backend: instances from the predicted outline band "
                                   "(outline) or from the classical seeds on the predicted leaf and stem mask")
    # Without them the held-out recall falls 0.84 → 0.62: same-coloured overlapping leaves have no outline
    # the image shows, only a step in depth.
    learned_depth_steps: bool = Field(True, description="learned backend: depth steps also separate leaf cores")
    learned_min_core_radius_m: float = Field(0.003, ge=0, description="learned backend: a leaf core smaller than "
                                             "a disk of this radius is a crumb of the outline band, not a leaf")
    yolo_model_path: Path | None = None
    yolo_confidence: float = Field(0.35, ge=0, le=1)
    yolo_iou: float = Field(0.5, ge=0, le=1)
    yolo_leaf_classes: list[int] | None = None
    threads: int = Field(1, ge=1)


@dataclass
class Segmentation:
    labels: np.ndarray  # uint16 (H, W)
    stem_mask: np.ndarray  # bool (H, W)
    scores: dict[int, float]  # per instance confidence (1.0 for the classical backend)
    labels_small: np.ndarray | None = None  # the labels at the working scale, when there is one
    scale: float = 1.0


class Segmenter(ABC):
    name: str

    @abstractmethod
    def segment(self, left_bgr: np.ndarray, depth_m: np.ndarray, fx_px: float) -> Segmentation:
        """Leaf instances of the left image; `depth_m` is the full-resolution depth (NaN unknown)."""


def excess_green_mask(bgr: np.ndarray, threshold: float, min_brightness: float) -> np.ndarray:
    """Vegetation by excess-green chromaticity, which gain and shadows leave unchanged."""
    img = bgr.astype(np.float32)
    b, g, r = img[..., 0], img[..., 1], img[..., 2]
    total = b + g + r
    exg = (2.0 * g - r - b) / np.maximum(total, 1.0)
    # Dark brown soil with its blue clipped to zero also has positive excess green; green above
    # red is what it lacks.
    return (exg > threshold) & (total > min_brightness) & (g > r)


def _disk(radius_px: int) -> np.ndarray:
    r = max(1, radius_px)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _fill_nearest(depth: np.ndarray) -> np.ndarray:
    """Depth with every unknown pixel set to its nearest known pixel's value (0 if none known)."""
    known = np.isfinite(depth)
    if known.all():
        return depth.astype(np.float32)
    if not known.any():
        return np.zeros(depth.shape, np.float32)
    _, nearest = cv2.distanceTransformWithLabels(
        (~known).astype(np.uint8), cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL
    )
    ys, xs = np.nonzero(known)  # label k (1-based) is the k-th known pixel in row-major order
    values = depth[ys, xs].astype(np.float32)
    return values[nearest - 1]


def _merge_fragments(labels: np.ndarray, jump: np.ndarray, min_boundary_share: float,
                     max_step_share: float) -> np.ndarray:
    """Join instances that touch along a long, step-free boundary: pieces of one leaf that texture,
    veins or highlights split, not two leaves (those meet at a depth step or at a short neck).

    A shared boundary is counted over horizontal and vertical neighbours, adjacent or across the
    watershed's one-pixel line (half the sum: a boundary without a line is seen by both); an
    instance's perimeter is its pixels next to any other label or background.
    """
    lab = labels.astype(np.int64)
    n = int(lab.max()) + 1
    if n <= 2:
        return labels
    pairs = []
    steps = []
    for a, b, st in ((lab[:, :-2], lab[:, 2:], jump[:, 1:-1]), (lab[:-2, :], lab[2:, :], jump[1:-1, :]),
                     (lab[:, :-1], lab[:, 1:], jump[:, 1:]), (lab[:-1, :], lab[1:, :], jump[1:, :])):
        m = (a > 0) & (b > 0) & (a != b)
        lo, hi = np.minimum(a[m], b[m]), np.maximum(a[m], b[m])
        pairs.append(lo * n + hi)
        steps.append(st[m])
    key = np.concatenate(pairs)
    if key.size == 0:
        return labels
    step = np.concatenate(steps).astype(np.float64)
    uniq, inv = np.unique(key, return_inverse=True)
    length = np.bincount(inv).astype(np.float64)
    step_share = np.bincount(inv, weights=step) / length
    edge = (lab > 0) & (cv2.morphologyEx(lab.astype(np.float32), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0)
    perimeter = np.bincount(lab[edge], minlength=n).astype(np.float64)
    parent = np.arange(n)

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    lo, hi = uniq // n, uniq % n
    share = 0.5 * length / np.maximum(np.minimum(perimeter[lo], perimeter[hi]), 1.0)
    for k in np.argsort(-share):
        if share[k] < min_boundary_share:
            break
        if step_share[k] <= max_step_share:
            ra, rb = find(int(lo[k])), find(int(hi[k]))
            if ra != rb:
                parent[rb] = ra
    roots = np.array([find(i) for i in range(n)])
    return roots[labels]


def _upscale_labels(labels: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if (labels.shape[1], labels.shape[0]) == size:
        return labels
    return cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)


class ClassicalSegmenter(Segmenter):
    """Vegetation colour → stems by thinness → seeds split at depth steps and necks → watershed.

    Everything is scale-aware through the depth (a stem is thin in millimetres, not in pixels),
    and nothing depends on where in the image a leaf lies.
    """

    name = "classical"

    def __init__(self, config: SegmentationConfig) -> None:
        self.config = config

    def segment(self, left_bgr: np.ndarray, depth_m: np.ndarray, fx_px: float) -> Segmentation:
        return self.segment_vegetation(left_bgr, depth_m, fx_px, None)

    def segment_vegetation(self, left_bgr: np.ndarray, depth_m: np.ndarray, fx_px: float,
                           vegetation: np.ndarray | None) -> Segmentation:
        """`segment` with the vegetation mask given (bool, any size; None: excess green decides)."""
        cfg = self.config
        h, w = left_bgr.shape[:2]
        size = (max(1, round(w * cfg.scale)), max(1, round(h * cfg.scale)))
        small = cv2.resize(left_bgr, size, interpolation=cv2.INTER_AREA) if cfg.scale != 1 else left_bgr
        depth = cv2.resize(depth_m, size, interpolation=cv2.INTER_NEAREST) if cfg.scale != 1 else depth_m
        fx = fx_px * cfg.scale
        veg: np.ndarray
        if vegetation is None:
            colour = (cv2.GaussianBlur(small, (0, 0), cfg.colour_blur_sigma_px) if cfg.colour_blur_sigma_px > 0
                      else small)
            veg = excess_green_mask(colour, cfg.exg_threshold, cfg.min_brightness).astype(np.uint8)
        else:
            veg = _upscale_labels(vegetation.astype(np.uint8), size)
        veg = cv2.morphologyEx(veg, cv2.MORPH_OPEN, _disk(1))
        empty = Segmentation(np.zeros((h, w), np.uint16), np.zeros((h, w), bool), {})
        if int(veg.sum()) < 20:
            return empty
        veg_depth = depth[(veg > 0) & np.isfinite(depth)]
        typical_z = float(np.median(veg_depth)) if veg_depth.size else 0.45
        px_per_m = fx / max(typical_z, 1e-3)

        # Stems: vegetation that an opening as wide as a stem removes, kept only where it is elongated.
        stem_r = max(1, int(round(cfg.stem_width_m * px_per_m / 2)))
        opened = cv2.morphologyEx(veg, cv2.MORPH_OPEN, _disk(stem_r))
        thin = (veg > 0) & (opened == 0)
        stem = self._elongated(thin.astype(np.uint8), stem_r)
        leafy = (veg > 0) & ~stem
        stem = self._attached(stem, leafy)

        # Depth steps separate leaves. Unknown depth (occlusion bands, the unmatched left strip) is
        # filled from the nearest known pixel, so a band between two surfaces becomes one step and
        # a large unknown area becomes no step at all.
        z = _fill_nearest(depth)
        jump = np.zeros(z.shape, bool)
        dzx = np.abs(np.diff(z, axis=1)) > cfg.depth_jump_rel * np.maximum(z[:, 1:], z[:, :-1])
        dzy = np.abs(np.diff(z, axis=0)) > cfg.depth_jump_rel * np.maximum(z[1:, :], z[:-1, :])
        jump[:, 1:] |= dzx
        jump[:, :-1] |= dzx
        jump[1:, :] |= dzy
        jump[:-1, :] |= dzy
        core = leafy & ~cv2.dilate(jump.astype(np.uint8), _disk(1)).astype(bool)
        min_seed_px = cfg.min_seed_radius_m * px_per_m
        seeds = self._seeds(core.astype(np.uint8), min_seed_px, lambda xs, ys, r: self._appearance(small, z, fx, xs, ys, r))
        n_seeds = int(seeds.max())
        if n_seeds == 0:
            # No leaf the colour test sees (a purple-tinged plant on green stems): the stems found
            # are still stems, and the planner's finger check needs them whoever finds the leaves.
            return Segmentation(empty.labels, _upscale_labels(stem.astype(np.uint8), (w, h)).astype(bool), {})

        # Watershed floods by the largest neighbour difference of this image: depth dominates.
        lab = cv2.cvtColor(small, cv2.COLOR_BGR2LAB)
        flood = np.zeros((size[1], size[0], 3), np.uint8)
        flood[..., 0] = cv2.GaussianBlur(lab[..., 0], (0, 0), 1.0)
        # Depth steps become a ridge the flood only crosses when nothing else is left.
        flood[..., 1] = cv2.GaussianBlur(jump.astype(np.uint8) * 255, (0, 0), 1.0)
        flood[..., 2] = cv2.GaussianBlur(lab[..., 1], (0, 0), 1.0)
        markers = seeds.astype(np.int32)
        markers[~leafy] = n_seeds + 1  # background and stems: a marker of their own
        cv2.watershed(flood, markers)
        markers[(markers == n_seeds + 1) | (markers < 0)] = 0
        markers[~leafy] = 0
        if cfg.merge_boundary_share > 0:
            markers = _merge_fragments(markers, jump, cfg.merge_boundary_share, cfg.merge_max_step_share)
        if cfg.notch_split:
            markers = self._split_notches(markers, depth, fx, typical_z)
        labels, count = self._finalise(markers, depth, fx, cfg.min_leaf_area_cm2)
        labels = labels.astype(np.uint16)
        if cfg.stem_claim_radius > 0:
            # The watershed's one-pixel lines between leaves are unlabelled too: leave a leaf's rim alone.
            rim = cv2.dilate((labels > 0).astype(np.uint8), _disk(1)).astype(bool)
            stem = self._claim_unlabelled(stem, (veg > 0) & ~rim, cfg.stem_claim_radius * stem_r, lab,
                                          cfg.stem_claim_colour_diff)
        full = _upscale_labels(labels, (w, h))
        stem_full = _upscale_labels(stem.astype(np.uint8), (w, h)).astype(bool)
        return Segmentation(full, stem_full, {i: 1.0 for i in range(1, count + 1)}, labels, cfg.scale)

    def _split_notches(self, markers: np.ndarray, depth: np.ndarray, fx: float, typical_z: float) -> np.ndarray:
        """Each instance split at its notches, lengths scaled by its own mean depth."""
        cfg = self.config
        ids = markers.ravel()
        n = int(ids.max()) + 1
        if n <= 1:
            return markers
        z = depth.ravel()
        known = np.isfinite(z)
        counts = np.bincount(ids, minlength=n)
        # Each instance's mean depth scales its lengths (as _finalise measures its area).
        zsum = np.bincount(ids[known], weights=z[known], minlength=n)
        zcnt = np.bincount(ids[known], minlength=n)
        z_by_id = np.where(zcnt > 0, zsum / np.maximum(zcnt, 1), typical_z)
        params: dict[int, NotchSplitParams] = {}
        for leaf_id in range(1, n):
            px_per_m = fx / max(float(z_by_id[leaf_id]), 1e-3)
            min_piece = int(cfg.notch_min_piece_cm2 * 1e-4 * px_per_m**2)
            if counts[leaf_id] < 2 * min_piece:
                continue
            params[leaf_id] = NotchSplitParams(cfg.notch_close_m * px_per_m, cfg.notch_min_depth_m * px_per_m,
                                               cfg.notch_max_cut_ratio, min_piece,
                                               max_cut_px=cfg.notch_max_cut_m * px_per_m,
                                               min_piece_solidity=cfg.notch_min_piece_solidity)
        return split_at_notches(markers, params)

    @staticmethod
    def _claim_unlabelled(stem: np.ndarray, unlabelled: np.ndarray, max_radius_px: float, lab: np.ndarray,
                          max_colour_diff: float) -> np.ndarray:
        """Vegetation no leaf took that touches a stem, is no thicker than `max_radius_px` (an
        inscribed radius) and has that stem's colour (Lab distance of the means) is that stem: a
        rachis running between leaflets survives the thinness opening beside them, and the
        watershed leaves it to no leaf. The colour keeps out the unlabelled rims of leaves."""
        rest = unlabelled & ~stem
        # One- and two-pixel lines are the light gaps between overlapping leaves, not a tube.
        rest_u8 = cv2.morphologyEx(rest.astype(np.uint8), cv2.MORPH_OPEN, _disk(1))
        if not rest_u8.any() or not stem.any():
            return stem
        n, comp = cv2.connectedComponents(rest_u8, connectivity=8)
        ns, stem_comp = cv2.connectedComponents(stem.astype(np.uint8), connectivity=8)
        # Each candidate's stem: the stem component its neighbouring pixels meet most.
        near = cv2.dilate(stem_comp.astype(np.float32), _disk(1)).astype(np.int32)
        touch = (comp > 0) & (near > 0)
        if not touch.any():
            return stem
        pairs, votes = np.unique(comp[touch].astype(np.int64) * ns + near[touch], return_counts=True)
        order = np.argsort(votes, kind="stable")  # the most votes written last wins
        owner = np.zeros(n, np.int64)
        owner[pairs[order] // ns] = pairs[order] % ns
        too_thick = cv2.distanceTransform(rest_u8, cv2.DIST_L2, 3) > max_radius_px
        owner[np.unique(comp[too_thick])] = 0
        owner[0] = 0
        cand = owner[comp] > 0
        if not cand.any():
            return stem
        c_ids, s_ids = comp[cand], stem_comp[stem]
        c_lab, s_lab = lab[cand].astype(np.float64), lab[stem].astype(np.float64)
        mean_c = (np.stack([np.bincount(c_ids, c_lab[:, k], n) for k in range(3)], 1)
                  / np.maximum(np.bincount(c_ids, minlength=n), 1)[:, None])
        mean_s = (np.stack([np.bincount(s_ids, s_lab[:, k], ns) for k in range(3)], 1)
                  / np.maximum(np.bincount(s_ids, minlength=ns), 1)[:, None])
        keep = (owner > 0) & (np.linalg.norm(mean_c - mean_s[owner], axis=1) <= max_colour_diff)
        keep[0] = False
        return stem | keep[comp]

    @staticmethod
    def _attached(stem: np.ndarray, leafy: np.ndarray) -> np.ndarray:
        """Stems and petioles carry leaves: drop thin vegetation-coloured specks that touch none."""
        n, comp = cv2.connectedComponents(stem.astype(np.uint8), connectivity=8)
        if n <= 1:
            return stem
        near_leaf = cv2.dilate(leafy.astype(np.uint8), _disk(2)).astype(bool)
        touching = np.zeros(n, bool)
        touching[np.unique(comp[near_leaf & stem])] = True
        touching[0] = False
        return touching[comp]

    @staticmethod
    def _elongated(thin: np.ndarray, stem_r: int) -> np.ndarray:
        """Keep thin components that are long for their area (petioles), not leaf-tip crumbs."""
        n, comp, stats, _ = cv2.connectedComponentsWithStats(thin, connectivity=8)
        if n <= 1:
            return np.zeros(thin.shape, bool)
        w = stats[1:, cv2.CC_STAT_WIDTH].astype(np.float32)
        h = stats[1:, cv2.CC_STAT_HEIGHT].astype(np.float32)
        area = stats[1:, cv2.CC_STAT_AREA].astype(np.float32)
        length = np.hypot(w, h)
        mean_width = area / np.maximum(length, 1.0)
        keep = (length > 6 * stem_r) & (mean_width < 2.5 * stem_r)
        lut = np.concatenate([[False], keep])
        return lut[comp]

    @staticmethod
    def _appearance(small: np.ndarray, z: np.ndarray, fx: float, xs: np.ndarray, ys: np.ndarray,
                    radius: np.ndarray) -> np.ndarray:
        """Per seed point: mean Lab colour and metric surface slopes (dZ/dX, dZ/dY) around it, (N, 5)."""
        h, w = z.shape
        out = np.zeros((len(xs), 5), np.float32)
        for k, (x, y, r) in enumerate(zip(xs, ys, radius, strict=True)):
            half = max(2, int(r * 0.6))
            x0, x1, y0, y1 = max(0, x - half), min(w, x + half + 1), max(0, y - half), min(h, y + half + 1)
            patch = small[y0:y1, x0:x1]
            lab = cv2.cvtColor(patch, cv2.COLOR_BGR2LAB).reshape(-1, 3).astype(np.float32)
            out[k, :3] = lab.mean(axis=0)
            zz = z[y0:y1, x0:x1]
            gy, gx = np.mgrid[y0:y1, x0:x1]
            ok = zz > 0
            if ok.sum() >= 6:
                design = np.stack([gx[ok], gy[ok], np.ones(int(ok.sum()))], axis=1).astype(np.float64)
                coef, *_ = np.linalg.lstsq(design, zz[ok].astype(np.float64), rcond=None)
                scale = fx / max(float(np.median(zz[ok])), 1e-3)  # pixels per metre there
                out[k, 3], out[k, 4] = coef[0] * scale, coef[1] * scale
        return out

    def _seeds(self, core: np.ndarray, min_radius_px: float,
               appearance: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
        """One seed per leaf: distance-transform maxima, merged when inside each other's inscribed circle.

        Two overlapping leaves without a depth step still have two inscribed-circle centres
        farther apart than either radius; one leaf's ridge of maxima chains into one seed.
        """
        dist = cv2.distanceTransform(core, cv2.DIST_L2, 3)
        n, comp = cv2.connectedComponents(core, connectivity=8)
        if n <= 1:
            return np.zeros(core.shape, np.int32)
        peak = np.zeros(n, np.float32)
        np.maximum.at(peak, np.asarray(comp, np.int64).ravel(), dist.ravel())
        local_max = (dist >= cv2.dilate(dist, _disk(2))) & (dist >= max(2.0, min_radius_px))
        local_max &= dist >= self.config.seed_fraction * peak[comp]
        ys, xs = np.nonzero(local_max)
        if ys.size == 0:
            return np.zeros(core.shape, np.int32)
        radius = dist[ys, xs]
        order = np.argsort(-radius)
        ys, xs, radius = ys[order], xs[order], radius[order]
        comp_of = comp[ys, xs]
        parent = np.arange(ys.size)

        def find(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = int(parent[i])
            return i

        # A maximum inside a larger one's inscribed circle is the same blob: absorb it outright.
        pts = np.stack([xs, ys], axis=1).astype(np.float32)
        reps: list[int] = []
        for i in range(ys.size):
            if reps:
                r_idx = np.asarray(reps)
                d = np.hypot(*(pts[r_idx] - pts[i]).T)
                inside = np.nonzero((d < 0.9 * radius[r_idx]) & (comp_of[r_idx] == comp_of[i]))[0]
                if inside.size:
                    parent[i] = r_idx[inside[0]]
                    continue
            reps.append(i)
        # Merge two blobs when the straight path between them never narrows below a share of the
        # smaller inscribed radius (one leaf's ridge stays wide, the junction of two leaves is a
        # neck) and they look alike: touching leaves differ in colour or surface orientation.
        steps = np.linspace(0.0, 1.0, 24, dtype=np.float32)
        neck = self.config.neck_ratio
        max_colour = self.config.merge_max_colour_diff
        min_cos = float(np.cos(np.radians(self.config.merge_max_normal_deg)))
        r_arr = np.asarray(reps)
        look = appearance(xs[r_arr], ys[r_arr], radius[r_arr]) if reps else np.zeros((0, 5), np.float32)
        normals = np.stack([-look[:, 3], -look[:, 4], np.ones(len(reps), np.float32)], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        for a, i in enumerate(reps):
            for b in range(a + 1, len(reps)):
                j = reps[b]
                if comp_of[i] != comp_of[j] or find(i) == find(j):
                    continue
                px = np.rint(xs[i] + (xs[j] - xs[i]) * steps).astype(np.int32)
                py = np.rint(ys[i] + (ys[j] - ys[i]) * steps).astype(np.int32)
                if float(dist[py, px].min()) < neck * min(radius[i], radius[j]):
                    continue
                colour_diff = float(np.linalg.norm(look[a, :3] - look[b, :3]))
                if colour_diff <= max_colour and float(normals[a] @ normals[b]) >= min_cos:
                    parent[find(j)] = find(i)
        roots = np.array([find(i) for i in range(ys.size)])
        _, seed_ids = np.unique(roots, return_inverse=True)
        seeds = np.zeros(core.shape, np.int32)
        for k in range(ys.size):
            r = max(1, int(radius[k] * 0.5))
            cv2.circle(seeds, (int(xs[k]), int(ys[k])), r, int(seed_ids[k]) + 1, -1)
        seeds[core == 0] = 0
        return seeds

    @staticmethod
    def _finalise(markers: np.ndarray, depth: np.ndarray, fx: float, min_area_cm2: float) -> tuple[np.ndarray, int]:
        """Drop instances smaller than `min_area_cm2` (metric, via depth) and renumber 1..N."""
        ids = markers.ravel()
        n = int(ids.max()) + 1
        counts = np.bincount(ids, minlength=n).astype(np.float64)
        z = np.where(np.isfinite(depth), depth, np.nan).ravel()
        zsum = np.bincount(ids, weights=np.nan_to_num(z * z, nan=0.0), minlength=n)
        zcnt = np.bincount(ids, weights=np.isfinite(z).astype(np.float64), minlength=n)
        mean_z2 = np.where(zcnt > 0, zsum / np.maximum(zcnt, 1), 0.45**2)
        area_cm2 = counts * mean_z2 / (fx * fx) * 1e4
        keep = area_cm2 >= min_area_cm2
        keep[0] = False
        lut = np.zeros(n, np.int32)
        count = int(keep.sum())
        lut[keep] = np.arange(1, count + 1)
        return lut[markers], count


def letterbox(img: np.ndarray, size: int = 640) -> tuple[np.ndarray, float, tuple[int, int]]:
    """Ultralytics letterbox: keep aspect, pad with grey 114 to size×size; returns (img, gain, (pad_x, pad_y))."""
    h, w = img.shape[:2]
    gain = min(size / h, size / w)
    nw, nh = round(w * gain), round(h * gain)
    resized = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_LINEAR) if (nw, nh) != (w, h) else img
    pad_x, pad_y = (size - nw) // 2, (size - nh) // 2
    out = np.full((size, size, 3), 114, np.uint8)
    out[pad_y : pad_y + nh, pad_x : pad_x + nw] = resized
    return out, gain, (pad_x, pad_y)


def _nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> list[int]:
    order = np.argsort(-scores)
    keep: list[int] = []
    while order.size:
        i = int(order[0])
        keep.append(i)
        if order.size == 1:
            break
        rest = order[1:]
        x0 = np.maximum(boxes[i, 0], boxes[rest, 0])
        y0 = np.maximum(boxes[i, 1], boxes[rest, 1])
        x1 = np.minimum(boxes[i, 2], boxes[rest, 2])
        y1 = np.minimum(boxes[i, 3], boxes[rest, 3])
        inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
        area_i = (boxes[i, 2] - boxes[i, 0]) * (boxes[i, 3] - boxes[i, 1])
        area_r = (boxes[rest, 2] - boxes[rest, 0]) * (boxes[rest, 3] - boxes[rest, 1])
        iou = inter / np.maximum(area_i + area_r - inter, 1e-9)
        order = rest[iou <= iou_threshold]
    return keep


class YoloOnnxSegmenter(Segmenter):
    """YOLOv8-seg exported by Ultralytics: `output0` [1, 4+nc+32, 8400], `output1` [1, 32, 160, 160]."""

    name = "yolo_onnx"
    input_size = 640

    def __init__(self, config: SegmentationConfig) -> None:
        self.config = config
        self.session = open_onnx_session(config.yolo_model_path, config.threads, "YOLOv8-seg",
                                         "yolo_model_path (segmentation backend yolo_onnx)")
        path = Path(config.yolo_model_path or "")
        inputs = self.session.get_inputs()
        outputs = self.session.get_outputs()
        if len(inputs) != 1 or len(outputs) < 2:
            raise ModelError(f"YOLOv8-seg model {path} must have 1 input and 2 outputs "
                             f"(has {len(inputs)} and {len(outputs)})", code="model_malformed")
        self.input_name = inputs[0].name
        proto_shape = outputs[1].shape
        if len(proto_shape) != 4 or proto_shape[1] not in (32, "32"):
            raise ModelError(f"YOLOv8-seg model {path} output1 has shape {proto_shape}, expected [1,32,160,160]",
                             code="model_malformed")
        self.path = path

    def segment(self, left_bgr: np.ndarray, depth_m: np.ndarray, fx_px: float) -> Segmentation:
        cfg = self.config
        h, w = left_bgr.shape[:2]
        boxed, gain, (pad_x, pad_y) = letterbox(left_bgr, self.input_size)
        blob = cv2.cvtColor(boxed, cv2.COLOR_BGR2RGB).transpose(2, 0, 1)[None].astype(np.float32) / 255.0
        out0, out1 = self.session.run(None, {self.input_name: np.ascontiguousarray(blob)})[:2]
        pred = np.asarray(out0)[0].T  # (8400, 4+nc+32)
        protos = np.asarray(out1)[0]  # (32, 160, 160)
        n_mask = protos.shape[0]
        n_cls = pred.shape[1] - 4 - n_mask
        if n_cls < 1:
            raise ModelError(f"YOLOv8-seg output0 has {pred.shape[1]} rows; needs 4 + classes + {n_mask}",
                             code="model_malformed")
        cls_scores = pred[:, 4 : 4 + n_cls]
        if cfg.yolo_leaf_classes:
            cls_scores = cls_scores[:, cfg.yolo_leaf_classes]
        conf = cls_scores.max(axis=1)
        keep = conf >= cfg.yolo_confidence
        labels = np.zeros((h, w), np.uint16)
        if not keep.any():
            return Segmentation(labels, np.zeros((h, w), bool), {})
        pred, conf = pred[keep], conf[keep]
        cx, cy, bw, bh = pred[:, 0], pred[:, 1], pred[:, 2], pred[:, 3]
        boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
        order = _nms(boxes, conf, cfg.yolo_iou)
        boxes, conf, coeffs = boxes[order], conf[order], pred[order, 4 + n_cls :]
        ph, pw = protos.shape[1:]
        masks = 1.0 / (1.0 + np.exp(-(coeffs @ protos.reshape(n_mask, -1)))).reshape(-1, ph, pw)
        sx, sy = pw / self.input_size, ph / self.input_size
        scores: dict[int, float] = {}
        # Paint low-confidence first so the most confident instance wins overlaps.
        for rank, k in enumerate(np.argsort(conf)):
            x0, y0, x1, y1 = boxes[k]
            crop = np.zeros((ph, pw), bool)
            crop[max(0, int(y0 * sy)) : int(np.ceil(y1 * sy)), max(0, int(x0 * sx)) : int(np.ceil(x1 * sx))] = True
            m = cv2.resize((masks[k] * crop).astype(np.float32), (self.input_size, self.input_size),
                           interpolation=cv2.INTER_LINEAR)
            m = m[pad_y : pad_y + round(h * gain), pad_x : pad_x + round(w * gain)]
            m = cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR) > 0.5
            inst = rank + 1
            labels[m] = inst
            scores[inst] = float(conf[k])
        present = {int(i) for i in np.unique(labels) if i}
        remap = np.zeros(int(labels.max()) + 1, np.uint16)
        new_scores: dict[int, float] = {}
        for new_id, old in enumerate(sorted(present), start=1):
            remap[old] = new_id
            new_scores[new_id] = scores[old]
        return Segmentation(remap[labels], np.zeros((h, w), bool), new_scores)
