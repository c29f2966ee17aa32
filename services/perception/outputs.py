"""Perceive outputs per CONTRACTS.md (depth.npy, labels.png, scene.json) and the overlay picture.

depth.npy is the depth planning reads; where perception filled a leaf's stereo holes from its
fitted surface, ``depth_filled.png`` (uint8, 255 = filled, not measured) says which pixels.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from shared.images import write_png
from shared.scene import LeafScene

__all__ = ["write_perceive_outputs", "scene_overlay", "leaf_table"]


def _colour_for(leaf_id: int) -> tuple[int, int, int]:
    hue = (leaf_id * 47) % 180
    bgr = cv2.cvtColor(np.array([[[hue, 200, 255]]], np.uint8), cv2.COLOR_HSV2BGR)[0, 0]
    return int(bgr[0]), int(bgr[1]), int(bgr[2])


def scene_overlay(scene: LeafScene) -> np.ndarray:
    """Left image with leaf instances and stems, beside the colour-mapped depth (BGR uint8)."""
    base = scene.left_bgr if scene.left_bgr is not None else np.zeros((*scene.labels.shape, 3), np.uint8)
    overlay = base.copy()
    for leaf in scene.leaves:
        mask = scene.labels == leaf.id
        overlay[mask] = (0.45 * overlay[mask] + 0.55 * np.array(_colour_for(leaf.id))).astype(np.uint8)
        cx, cy = (int(round(v)) for v in leaf.centroid_px)
        cv2.putText(overlay, str(leaf.id), (cx - 10, cy + 10), cv2.FONT_HERSHEY_SIMPLEX, 1.1, (255, 255, 255), 3)
    overlay[scene.stem_mask] = (255, 0, 255)
    depth = scene.depth_m
    finite = np.isfinite(depth)
    vis = np.zeros(depth.shape, np.uint8)
    if finite.any():
        lo, hi = np.percentile(depth[finite], [1, 99])
        vis[finite] = np.clip(255 * (hi - depth[finite]) / max(hi - lo, 1e-6), 0, 255).astype(np.uint8)
    depth_bgr = cv2.applyColorMap(vis, cv2.COLORMAP_TURBO)
    depth_bgr[~finite] = 0
    return np.hstack([overlay, depth_bgr])


def leaf_table(scene: LeafScene) -> str:
    rows = [f"{'id':>3} {'pixels':>7} {'area_cm2':>8} {'depth_m':>7} {'tilt_deg':>8} {'resid_mm':>8} "
            f"{'occl':>5} {'border':>6}"]
    for leaf in scene.leaves:
        tilt = float(np.degrees(np.arccos(min(1.0, abs(leaf.normal[2])))))
        rows.append(f"{leaf.id:>3} {leaf.pixels:>7} {leaf.area_cm2:>8.1f} {leaf.centroid_m[2]:>7.3f} {tilt:>8.1f} "
                    f"{leaf.plane_residual_mm:>8.2f} {leaf.occlusion_ratio:>5.2f} {str(leaf.touches_border):>6}")
    timing = ", ".join(f"{k} {v:.1f} ms" for k, v in scene.info.timing_ms.items())
    rows.append(f"{len(scene.leaves)} leaves; {timing}")
    return "\n".join(rows)


def write_perceive_outputs(scene: LeafScene, out_dir: Path, *, picture: bool = False) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "depth.npy", scene.depth_m.astype(np.float32))
    ok, buf = cv2.imencode(".png", scene.labels.astype(np.uint16))
    if not ok:
        raise OSError("cannot encode labels.png")
    (out / "labels.png").write_bytes(buf.tobytes())
    if scene.depth_filled is not None:
        ok, buf = cv2.imencode(".png", scene.depth_filled.astype(np.uint8) * 255)
        if not ok:
            raise OSError("cannot encode depth_filled.png")
        (out / "depth_filled.png").write_bytes(buf.tobytes())
    payload = {
        "scene": scene.info.scene_id,
        "leaves": [leaf.model_dump() for leaf in scene.leaves],
        "depth_backend": scene.info.depth_backend,
        "segmentation_backend": scene.info.segmentation_backend,
        "timing_ms": scene.info.timing_ms,
        "calibration": scene.info.calibration.model_dump(),
    }
    (out / "scene.json").write_text(json.dumps(payload, indent=1))
    if picture:
        write_png(out / "perception.png", scene_overlay(scene))
    return out
