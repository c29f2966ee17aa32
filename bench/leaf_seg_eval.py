"""Segmentation-stage recall of one or more segmenter configurations on cached generated scenes.

    python -m bench.leaf_seg_eval --first-seed 64000 --n 12 --cache /tmp/segeval \\
        --variant classical='{"backend": "classical"}' --variant learned='{"backend": "learned"}'

For choosing the learned backend's post-processing values on LEAF_SEG_HELDOUT_SEEDS (never on a
benchmark set): the pair is rendered and its depth computed once per scene (cached), then every
variant segments the same left image with the same depth.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bench.perception_bench import IOU_MATCH, MIN_VISIBLE_PX, match_instances
from services.perception.depth import DepthConfig, make_depth_backend
from services.perception.segmentation import SegmentationConfig
from services.perception.segmenters import make_segmenter
from services.sim.plant import generate_world
from services.sim.render import render_pair
from services.sim.scenes import DEFAULT_CALIBRATION
from services.trainer.leaf_seg_data import level_for

__all__ = ["main", "cached_scene"]


def cached_scene(seed: int, difficulty: str, cache: Path | None) -> dict[str, np.ndarray]:
    path = cache / f"eval_{seed:06d}_{difficulty}.npz" if cache else None
    if path is not None and path.is_file():
        return dict(np.load(path))
    pair = render_pair(generate_world(seed, difficulty), DEFAULT_CALIBRATION)
    depth = make_depth_backend(DepthConfig())
    disparity = depth.disparity(pair.left_bgr, pair.right_bgr, DEFAULT_CALIBRATION)
    scene = {"left": pair.left_bgr, "labels": pair.labels, "depth": DEFAULT_CALIBRATION.depth_from_disparity(disparity)}
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **scene)
    return scene


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.leaf_seg_eval", description=__doc__.splitlines()[0])
    parser.add_argument("--first-seed", type=int, default=64000)
    parser.add_argument("--n", type=int, default=12)
    parser.add_argument("--difficulty", default=None, help="one generator level (default: the training cycle's)")
    parser.add_argument("--cache", type=Path, default=None)
    parser.add_argument("--variant", action="append", default=[], help="name=JSON SegmentationConfig overrides")
    args = parser.parse_args(argv)
    variants = {}
    for spec in args.variant or ['learned={"backend": "learned"}']:
        name, _, js = spec.partition("=")
        variants[name] = make_segmenter(SegmentationConfig(**json.loads(js)))
    totals = {name: {"gt": 0, "hit": 0, "pred": 0, "prec": 0, "ms": []} for name in variants}
    by_level: dict[str, dict[str, list[int]]] = {}
    for seed in range(args.first_seed, args.first_seed + args.n):
        difficulty = args.difficulty or level_for(seed)
        scene = cached_scene(seed, difficulty, args.cache)
        line = f"{seed} {difficulty:14s}"
        for name, seg in variants.items():
            t0 = time.perf_counter()
            out = seg.segment(scene["left"], scene["depth"], DEFAULT_CALIBRATION.fx)
            ms = (time.perf_counter() - t0) * 1000
            iou, gt_px, pred_px = match_instances(scene["labels"], out.labels)
            gt_ids = [i for i in range(1, len(gt_px)) if gt_px[i] >= MIN_VISIBLE_PX]
            pred_ids = [j for j in range(1, len(pred_px)) if pred_px[j] > 0]
            hit = sum(bool(iou[i, 1:].max(initial=0.0) >= IOU_MATCH) for i in gt_ids)
            prec = sum(bool(iou[1:, j].max(initial=0.0) >= IOU_MATCH) for j in pred_ids)
            t = totals[name]
            t["gt"] += len(gt_ids)
            t["hit"] += hit
            t["pred"] += len(pred_ids)
            t["prec"] += prec
            t["ms"].append(ms)
            lv = by_level.setdefault(difficulty, {}).setdefault(name, [0, 0])
            lv[0] += hit
            lv[1] += len(gt_ids)
            line += f" | {name} {hit}/{len(gt_ids)} p {prec}/{len(pred_ids)} {ms:.0f} ms"
        print(line, flush=True)
    for name, t in totals.items():
        print(f"{name}: recall {t['hit'] / max(t['gt'], 1):.3f} ({t['hit']}/{t['gt']}), precision "
              f"{t['prec'] / max(t['pred'], 1):.3f}, median {np.median(t['ms']):.0f} ms")
    for level, rows in by_level.items():
        print(level, " ".join(f"{n} {h}/{g}" for n, (h, g) in rows.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
