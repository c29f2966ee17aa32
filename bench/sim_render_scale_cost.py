"""What the sim's opt-in working scale costs perception: the same scenes rendered at full size and smaller.

    python -m bench.sim_render_scale_cost [--n 9] [--seed 20000] [--scales 1.0 0.5] [--out FILE]

``LEAFGRASP_SIM_RENDER_SCALE`` (default 1.0) makes the sim render and serve its pairs at a share of
the calibration's size (with the calibration scaled to match), which is cheaper to render. For each
scale this renders the same generated scenes (seeds from 20000: held out, as in
`bench.perception_bench`), runs the default perception on them with the calibration they were
rendered with, and scores them as `bench.perception_bench` does; a leaf counts for recall when it
shows as many full-resolution pixels as there (`MIN_VISIBLE_PX`, scaled by the area). The render
time is the process's CPU time of one uncached `render_pair` (every field formed).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.perception_bench import (
    DEPTH_TOLERANCE_M,
    IOU_MATCH,
    MIN_VISIBLE_PX,
    SceneResult,
    machine_info,
    match_instances,
    summarise,
)
from services.perception.pipeline import Perception, PerceptionConfig
from services.sim.plant import generate_world
from services.sim.render import render_pair
from services.sim.scenes import DEFAULT_CALIBRATION, difficulty_for
from shared.calibration import StereoCalibration
from shared.threads import apply_thread_budget

__all__ = ["main", "run_benchmark"]


def evaluate(seed: int, difficulty: str, perception: Perception, calib: StereoCalibration,
             scale: float) -> tuple[SceneResult, float]:
    """`bench.perception_bench.evaluate_scene` at `calib` (the calibration scaled by `scale`); also
    the render's CPU seconds."""
    t0 = time.perf_counter()
    world = generate_world(seed, difficulty)
    t1 = time.perf_counter()
    cpu0 = time.process_time()
    pair = render_pair(world, calib)
    render_cpu_s = time.process_time() - cpu0
    t2 = time.perf_counter()
    scene = perception.perceive(pair.left_bgr, pair.right_bgr, calib, scene_id=f"scene_{seed:05d}")
    iou, gt_px, pred_px = match_instances(pair.labels, scene.labels)
    min_px = MIN_VISIBLE_PX * scale * scale
    gt_ids = [i for i in range(1, len(gt_px)) if gt_px[i] >= min_px]
    pred_ids = [j for j in range(1, len(pred_px)) if pred_px[j] > 0]
    leaf = pair.labels > 0
    z_gt, z = pair.depth_m[leaf], scene.depth_m[leaf]
    known = np.isfinite(z)
    err = np.abs(z[known] - z_gt[known])
    result = SceneResult(
        seed=seed, difficulty=difficulty, gt_leaves=len(gt_ids),
        recalled=sum(bool(iou[i, 1:].max(initial=0.0) >= IOU_MATCH) for i in gt_ids),
        predicted=len(pred_ids),
        precise=sum(bool(iou[1:, j].max(initial=0.0) >= IOU_MATCH) for j in pred_ids),
        leaf_px=int(leaf.sum()), known_px=int(known.sum()), within_1cm_px=int((err <= DEPTH_TOLERANCE_M).sum()),
        median_absrel=float(np.median(err / z_gt[known])) if err.size else float("nan"),
        world_s=t1 - t0, render_s=t2 - t1, timing_ms=dict(scene.info.timing_ms),
    )
    return result, render_cpu_s


def run_benchmark(n: int, seed: int, scales: Sequence[float]) -> dict[str, Any]:
    apply_thread_budget(1)
    report: dict[str, Any] = {"command": f"python -m bench.sim_render_scale_cost --n {n} --seed {seed} --scales "
                                         + " ".join(f"{s:g}" for s in scales),
                              "machine": machine_info(), "scales": {}}
    for scale in scales:
        calib = DEFAULT_CALIBRATION if scale == 1.0 else DEFAULT_CALIBRATION.scaled(scale)
        perception = Perception(PerceptionConfig())
        warm = render_pair(generate_world(seed - 1, "medium"), calib)  # first calls build matchers
        perception.perceive(warm.left_bgr, warm.right_bgr, calib)
        rows = [evaluate(seed + i, difficulty_for(i), perception, calib, scale) for i in range(n)]
        results = [r for r, _ in rows]
        print(f"scale {scale:g}: {summarise(results)}", file=sys.stderr)
        report["scales"][f"{scale:g}"] = {
            "resolution": [calib.width, calib.height],
            "overall": summarise(results),
            "render_cpu_ms_median": round(1000 * statistics.median(c for _, c in rows), 1),
            "perception_total_ms_median": round(statistics.median(r.timing_ms.get("total", 0.0) for r in results), 1),
        }
    return report


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.sim_render_scale_cost", description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=9, help="generated scenes (easy, medium, hard in turn)")
    parser.add_argument("--seed", type=int, default=20000)
    parser.add_argument("--scales", type=float, nargs="+", default=[1.0, 0.5])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    report = run_benchmark(args.n, args.seed, args.scales)
    print(json.dumps(report["scales"], indent=1))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
