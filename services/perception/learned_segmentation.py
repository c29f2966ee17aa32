"""The learned leaf segmenter: a tiny U-Net over onnxruntime predicts leaf, outline and stem maps.

Instances come from the maps without a learned instance head: the leaf map minus the outline band
(and minus depth steps, where depth is known) falls apart into one core per leaf; every leaf pixel
then joins its nearest core. The weights and their manifest (data seeds, recipe) ship in
`leaf_seg_model/`; `python -m services.trainer.leaf_seg_train` regenerates them.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.perception.segmentation import (
    ClassicalSegmenter,
    Segmentation,
    SegmentationConfig,
    Segmenter,
    _disk,
    _fill_nearest,
    _upscale_labels,
)
from shared.errors import ModelError
from shared.onnx_session import open_onnx_session

__all__ = ["DEFAULT_LEAF_SEG_DIR", "LearnedSegmenter", "load_leaf_seg_manifest", "depth_steps"]

DEFAULT_LEAF_SEG_DIR = Path(__file__).resolve().parent / "leaf_seg_model"
_OUTPUTS = ["leaf", "boundary", "stem"]


def load_leaf_seg_manifest(model_dir: Path) -> dict[str, Any]:
    """The manifest beside `model.onnx`, after checking the file is the one it names (sha256)."""
    manifest_path, model_path = model_dir / "manifest.json", model_dir / "model.onnx"
    if not manifest_path.is_file() or not model_path.is_file():
        raise ModelError(f"leaf segmenter folder {model_dir} needs model.onnx and manifest.json", code="model_missing")
    try:
        manifest: dict[str, Any] = json.loads(manifest_path.read_text())
        declared = str(manifest["sha256"])
        channels = list(manifest["output"]["channels"])
        float(manifest["input"]["scale"])
        int(manifest["input"]["multiple_px"])
    except (ValueError, KeyError, TypeError) as exc:
        raise ModelError(f"leaf segmenter manifest {manifest_path} is malformed: {exc}", code="model_malformed") from exc
    actual = hashlib.sha256(model_path.read_bytes()).hexdigest()
    if actual != declared:
        raise ModelError(f"leaf segmenter {model_path} has sha256 {actual[:12]}…, its manifest says {declared[:12]}…",
                         code="model_malformed")
    if channels != _OUTPUTS:
        raise ModelError(f"leaf segmenter outputs {channels}, expected {_OUTPUTS}", code="model_malformed")
    return manifest


def depth_steps(depth_small: np.ndarray, rel: float) -> np.ndarray:
    """Pixels beside a relative depth step larger than `rel` (unknown depth filled from its nearest)."""
    z = _fill_nearest(depth_small)
    jump = np.zeros(z.shape, bool)
    dzx = np.abs(np.diff(z, axis=1)) > rel * np.maximum(z[:, 1:], z[:, :-1])
    dzy = np.abs(np.diff(z, axis=0)) > rel * np.maximum(z[1:, :], z[:-1, :])
    jump[:, 1:] |= dzx
    jump[:, :-1] |= dzx
    jump[1:, :] |= dzy
    jump[:-1, :] |= dzy
    return jump


class LearnedSegmenter(Segmenter):
    name = "learned"

    def __init__(self, config: SegmentationConfig) -> None:
        self.config = config
        model_dir = Path(config.learned_model_dir or DEFAULT_LEAF_SEG_DIR)
        self.manifest = load_leaf_seg_manifest(model_dir)
        self.session = open_onnx_session(model_dir / "model.onnx", config.threads, "leaf segmenter",
                                         "learned_model_dir (segmentation backend learned)")
        self.input_name = self.session.get_inputs()[0].name
        self.scale = float(self.manifest["input"]["scale"])
        self.multiple = int(self.manifest["input"]["multiple_px"])
        self.classical = ClassicalSegmenter(config)

    def maps(self, left_bgr: np.ndarray) -> np.ndarray:
        """Logits (3, h, w) at the working scale: leaf, boundary, stem."""
        h, w = left_bgr.shape[:2]
        size = (max(1, round(w * self.scale)), max(1, round(h * self.scale)))
        small = cv2.resize(left_bgr, size, interpolation=cv2.INTER_AREA)
        m = self.multiple
        pad_y, pad_x = (-size[1]) % m, (-size[0]) % m
        if pad_x or pad_y:
            small = cv2.copyMakeBorder(small, 0, pad_y, 0, pad_x, cv2.BORDER_REFLECT)
        blob = (small.transpose(2, 0, 1)[None].astype(np.float32) * np.float32(1 / 255.0))
        out = np.asarray(self.session.run(None, {self.input_name: np.ascontiguousarray(blob)})[0])[0]
        return out[:, : size[1], : size[0]]

    def segment(self, left_bgr: np.ndarray, depth_m: np.ndarray, fx_px: float) -> Segmentation:
        cfg = self.config
        h, w = left_bgr.shape[:2]
        logits = self.maps(left_bgr)
        sh, sw = logits.shape[1:]
        leaf = logits[0] > cfg.learned_leaf_logit
        if cfg.learned_instances == "classical":
            return self.classical.segment_vegetation(left_bgr, depth_m, fx_px, leaf | (logits[2] > 0))
        core = leaf & (logits[1] <= cfg.learned_boundary_logit)
        depth = cv2.resize(depth_m, (sw, sh), interpolation=cv2.INTER_NEAREST)
        if cfg.learned_depth_steps:
            core &= ~cv2.dilate(depth_steps(depth, cfg.depth_jump_rel).astype(np.uint8), _disk(1)).astype(bool)
        stem = (logits[2] > 0) & ~leaf
        fx = fx_px * self.scale
        n, comp, stats, _ = cv2.connectedComponentsWithStats(core.astype(np.uint8), connectivity=4)
        empty = Segmentation(np.zeros((h, w), np.uint16), _upscale_labels(stem.astype(np.uint8), (w, h)).astype(bool), {})
        if n <= 1:
            return empty
        leaf_depth = depth[leaf & np.isfinite(depth)]
        typical_z = float(np.median(leaf_depth)) if leaf_depth.size else 0.45
        min_core_px = np.pi * (cfg.learned_min_core_radius_m * fx / max(typical_z, 1e-3)) ** 2
        keep = stats[:, cv2.CC_STAT_AREA] >= min_core_px
        keep[0] = False
        lut = np.where(keep, np.arange(n), 0).astype(np.int32)
        comp = lut[comp]
        if not keep.any():
            return empty
        # Every leaf pixel joins its nearest core: the outline band goes to the leaf on its side.
        seeded = comp > 0
        _, nearest = cv2.distanceTransformWithLabels((~seeded).astype(np.uint8), cv2.DIST_L2, 3,
                                                     labelType=cv2.DIST_LABEL_PIXEL)
        ys, xs = np.nonzero(seeded)
        markers = np.where(leaf, comp[ys, xs][nearest - 1], 0).astype(np.int32)
        labels, count = ClassicalSegmenter._finalise(markers, depth, fx, cfg.min_leaf_area_cm2)
        labels = labels.astype(np.uint16)
        full = _upscale_labels(labels, (w, h))
        stem_full = _upscale_labels(stem.astype(np.uint8), (w, h)).astype(bool)
        return Segmentation(full, stem_full, {i: 1.0 for i in range(1, count + 1)}, labels, self.scale)
