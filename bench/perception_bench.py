"""Perception benchmark: default backends on generated scenes never used for tuning, and on Middlebury.

    python -m bench.perception_bench --n 30 --seed 20000 --out bench/results/perception.json

Seeds from 20000 are held out (tuning used 100–114, tests use 9001–9010). Prints a markdown
report and writes the same numbers, plus per-scene rows and the machine, as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bench.middlebury import DATA_DIR, StereoSample, disparity_errors, load_aloe, load_jadeplant_q, plain_sgbm
from services.perception.depth import DepthConfig, SgbmDepth
from services.perception.pipeline import Perception, PerceptionConfig
from services.sim.plant import ALL_DIFFICULTIES, generate_world
from services.sim.render import render_pair
from services.sim.scenes import DEFAULT_CALIBRATION, difficulty_for

__all__ = ["main", "run_benchmark", "match_instances", "markdown_report"]

MIN_VISIBLE_PX = 3000  # GT leaves smaller than this (full resolution) are not counted for recall
IOU_MATCH = 0.5
DEPTH_TOLERANCE_M = 0.01
TIMED_STAGES = ("depth", "segmentation", "fusion", "depth_fill", "total")
# Working depth ranges for the Middlebury pairs (Aloe's nominal calibration has fx·b = 100).
MIDDLEBURY = (("jadeplant_Q", load_jadeplant_q, 1.6, 4.0), ("aloe", load_aloe, 1.2, 25.0))


def match_instances(gt: np.ndarray, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IoU of every GT instance with every predicted one: (iou[G+1, P+1], gt_pixels[G+1], pred_pixels[P+1]).

    Row/column 0 is background. One joint histogram, no loop over instances.
    """
    g = gt.astype(np.int64).ravel()
    p = pred.astype(np.int64).ravel()
    n_g, n_p = int(g.max()) + 1, int(p.max()) + 1
    inter = np.bincount(g * n_p + p, minlength=n_g * n_p).reshape(n_g, n_p).astype(np.float64)
    gt_px, pred_px = inter.sum(axis=1), inter.sum(axis=0)
    union = gt_px[:, None] + pred_px[None, :] - inter
    iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    return iou, gt_px, pred_px


@dataclass
class SceneResult:
    seed: int
    difficulty: str
    gt_leaves: int  # GT leaves with >= MIN_VISIBLE_PX visible pixels
    recalled: int
    predicted: int
    precise: int  # predicted instances matching some GT leaf at IoU >= IOU_MATCH
    leaf_px: int
    known_px: int
    within_1cm_px: int
    median_absrel: float
    world_s: float
    render_s: float
    timing_ms: dict[str, float] = field(default_factory=dict)


def evaluate_scene(seed: int, difficulty: str, perception: Perception) -> SceneResult:
    t0 = time.perf_counter()
    world = generate_world(seed, difficulty)
    t1 = time.perf_counter()
    pair = render_pair(world, DEFAULT_CALIBRATION)
    t2 = time.perf_counter()
    scene = perception.perceive(pair.left_bgr, pair.right_bgr, DEFAULT_CALIBRATION, scene_id=f"scene_{seed:05d}")

    iou, gt_px, pred_px = match_instances(pair.labels, scene.labels)
    gt_ids = [i for i in range(1, len(gt_px)) if gt_px[i] >= MIN_VISIBLE_PX]
    pred_ids = [j for j in range(1, len(pred_px)) if pred_px[j] > 0]
    recalled = sum(bool(iou[i, 1:].max(initial=0.0) >= IOU_MATCH) for i in gt_ids)
    # A prediction is right when it matches any GT leaf, however small that leaf is.
    precise = sum(bool(iou[1:, j].max(initial=0.0) >= IOU_MATCH) for j in pred_ids)

    leaf = pair.labels > 0
    z_gt = pair.depth_m[leaf]
    z = scene.depth_m[leaf]
    known = np.isfinite(z)
    err = np.abs(z[known] - z_gt[known])
    return SceneResult(
        seed=seed,
        difficulty=difficulty,
        gt_leaves=len(gt_ids),
        recalled=recalled,
        predicted=len(pred_ids),
        precise=precise,
        leaf_px=int(leaf.sum()),
        known_px=int(known.sum()),
        within_1cm_px=int((err <= DEPTH_TOLERANCE_M).sum()),
        median_absrel=float(np.median(err / z_gt[known])) if err.size else float("nan"),
        world_s=t1 - t0,
        render_s=t2 - t1,
        timing_ms=dict(scene.info.timing_ms),
    )


def _ratio(num: float, den: float) -> float:
    return float(num / den) if den else float("nan")


def summarise(results: Sequence[SceneResult]) -> dict[str, Any]:
    """Segmentation and depth metrics over `results` (pooled over pixels / instances)."""
    return {
        "scenes": len(results),
        "gt_leaves": sum(r.gt_leaves for r in results),
        "predicted_instances": sum(r.predicted for r in results),
        "recall_iou50": _ratio(sum(r.recalled for r in results), sum(r.gt_leaves for r in results)),
        "precision_iou50": _ratio(sum(r.precise for r in results), sum(r.predicted for r in results)),
        "median_scene_median_absrel": float(np.nanmedian([r.median_absrel for r in results])),
        "within_1cm_of_known": _ratio(sum(r.within_1cm_px for r in results), sum(r.known_px for r in results)),
        "within_1cm_of_all": _ratio(sum(r.within_1cm_px for r in results), sum(r.leaf_px for r in results)),
        "depth_coverage": _ratio(sum(r.known_px for r in results), sum(r.leaf_px for r in results)),
    }


def _median_p90(values: Sequence[float]) -> dict[str, float]:
    return {"median": float(np.median(values)), "p90": float(np.percentile(values, 90))}


def _disparity(backend: SgbmDepth | None, sample: StereoSample) -> np.ndarray:
    """Our backend's disparity, or plain OpenCV SGBM's when `backend` is None."""
    if backend is None:
        return plain_sgbm(sample)
    return backend.disparity(sample.left_bgr, sample.right_bgr, sample.calibration)


def run_middlebury(log: Callable[[str], None]) -> dict[str, Any]:
    """bad-2 / EPE of our SGBM at the default scale and at full scale, next to plain OpenCV SGBM."""
    if not DATA_DIR.is_dir():
        log(f"Middlebury data not found at {DATA_DIR}: skipped")
        return {"skipped": f"{DATA_DIR} is absent"}
    out: dict[str, Any] = {}
    default_scale = DepthConfig().downscale
    for name, load, lo, hi in MIDDLEBURY:
        sample: StereoSample = load()
        methods: dict[str, SgbmDepth | None] = {
            f"ours, downscale {scale:g}": SgbmDepth(DepthConfig(downscale=scale, min_depth_m=lo, max_depth_m=hi))
            for scale in (default_scale, 1.0)
        }
        methods["plain OpenCV SGBM"] = None
        rows = {}
        for method, backend in methods.items():
            _disparity(backend, sample)  # warm-up: matcher creation and first-touch allocations
            t0 = time.perf_counter()
            disparity = _disparity(backend, sample)
            elapsed_ms = (time.perf_counter() - t0) * 1000
            rows[method] = {**disparity_errors(disparity, sample), "time_ms": elapsed_ms}
        out[name] = {"size": [sample.calibration.width, sample.calibration.height],
                     "depth_range_m": [lo, hi], "methods": rows}
        log(f"middlebury {name}: done")
    return out


def machine_info() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "cpus_available": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "cv2_threads": cv2.getNumThreads(),
        "load_average_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "note": "shared machine: other jobs may run at the same time, so timings are noisy (medians and p90 reported)",
    }


def run_benchmark(n: int, seed: int, *, middlebury: bool = True, difficulty: str | None = None,
                  segmentation: str | None = None, perception_overrides: dict[str, Any] | None = None,
                  log: Callable[[str], None] = lambda s: print(s, file=sys.stderr)) -> dict[str, Any]:
    """`difficulty` None: easy, medium, hard in turn; else every scene at that generator level.

    `segmentation` names a segmentation backend other than the default (e.g. classical, learned);
    `perception_overrides` changes the perception config (e.g. ``{"fill": {"enabled": False}}``).
    """
    cv2.setNumThreads(2)
    machine = machine_info()
    config = PerceptionConfig.model_validate(perception_overrides or {})
    if segmentation is not None:
        config.segmentation.backend = segmentation
    perception = Perception(config)
    # Warm up once on a scene outside the benchmark's seeds: first calls allocate and build matchers.
    warm = render_pair(generate_world(seed - 1, "medium"), DEFAULT_CALIBRATION)
    perception.perceive(warm.left_bgr, warm.right_bgr, DEFAULT_CALIBRATION)
    results: list[SceneResult] = []
    for i in range(n):
        result = evaluate_scene(seed + i, difficulty or difficulty_for(i), perception)
        results.append(result)
        log(f"scene {result.seed} {result.difficulty:6s}: recall {result.recalled}/{result.gt_leaves}, "
            f"total {result.timing_ms['total']:.0f} ms, render {result.render_s:.2f} s")
    report: dict[str, Any] = {
        "command": f"python -m bench.perception_bench --n {n} --seed {seed}"
                   + (f" --difficulty {difficulty}" if difficulty else "")
                   + (f" --segmentation {segmentation}" if segmentation else "")
                   + (f" --perception '{json.dumps(perception_overrides)}'" if perception_overrides else ""),
        "machine": machine,
        "config": {
            "scenes": n, "seeds": [seed, seed + n - 1],
            "difficulty": difficulty or "mixed: easy, medium, hard in turn",
            "resolution": [DEFAULT_CALIBRATION.width, DEFAULT_CALIBRATION.height],
            "min_visible_px": MIN_VISIBLE_PX, "iou_match": IOU_MATCH, "depth_tolerance_m": DEPTH_TOLERANCE_M,
            "depth_backend": perception.depth.name, "segmentation_backend": perception.segmenter.name,
            "perception": perception.config.model_dump(mode="json"),
        },
        "overall": summarise(results),
        "by_difficulty": {d: summarise([r for r in results if r.difficulty == d])
                          for d in ALL_DIFFICULTIES if any(r.difficulty == d for r in results)},
        "timing_ms": {stage: _median_p90([r.timing_ms.get(stage, 0.0) for r in results]) for stage in TIMED_STAGES},
        "generation_s": {"render": _median_p90([r.render_s for r in results]),
                         "world": _median_p90([r.world_s for r in results])},
        "per_scene": [vars(r) for r in results],
    }
    report["middlebury"] = run_middlebury(log) if middlebury else {"skipped": "--no-middlebury"}
    machine["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return report


def _f(value: float, digits: int = 3) -> str:
    return "n/a" if value != value else f"{value:.{digits}f}"  # NaN check without numpy


def _load(values: list[float] | None) -> str:
    return "n/a" if values is None else "/".join(f"{v:.2f}" for v in values)


def markdown_report(report: dict[str, Any]) -> str:
    m, cfg = report["machine"], report["config"]
    groups = {"all": report["overall"], **report["by_difficulty"]}
    head = "| metric | " + " | ".join(groups) + " |"
    rule = "|---|" + "---:|" * len(groups)

    def row(label: str, key: str, fmt: Callable[[Any], str] = _f) -> str:
        return f"| {label} | " + " | ".join(fmt(g[key]) for g in groups.values()) + " |"

    lines = [
        f"## Perception benchmark: {cfg['scenes']} generated scenes (seeds {cfg['seeds'][0]}–{cfg['seeds'][1]}, "
        f"{cfg['difficulty']}), {cfg['resolution'][0]}×{cfg['resolution'][1]}, "
        f"{cfg['depth_backend']} + {cfg['segmentation_backend']}",
        "",
        f"Machine: {m['platform']}, {m['cpu_count']} CPUs ({m['cpus_available']} available), Python {m['python']}, "
        f"OpenCV {m['opencv']}, cv2 threads {m['cv2_threads']}; {m['note']}. Load average (1/5/15 min) "
        f"at start {_load(m['load_average_start'])}, at end {_load(m['load_average_end'])}.",
        "",
        head,
        rule,
        row("scenes", "scenes", str),
        row(f"GT leaves ≥ {cfg['min_visible_px']} visible px", "gt_leaves", str),
        row(f"leaf recall @ IoU ≥ {cfg['iou_match']}", "recall_iou50"),
        row(f"precision @ IoU ≥ {cfg['iou_match']}", "precision_iou50"),
        row("predicted instances", "predicted_instances", str),
        row("depth AbsRel on leaves (median of scene medians)", "median_scene_median_absrel", lambda v: _f(v, 4)),
        row("leaf px within 1 cm, of known depth", "within_1cm_of_known"),
        row("leaf px within 1 cm, of all (unknown = miss)", "within_1cm_of_all"),
        row("depth coverage of leaf px", "depth_coverage"),
        "",
        "| perception time per pair | median ms | p90 ms |",
        "|---|---:|---:|",
        *[f"| {stage} | {v['median']:.1f} | {v['p90']:.1f} |" for stage, v in report["timing_ms"].items()],
        "",
        f"Scene generation (render only, in memory): median {report['generation_s']['render']['median']:.2f} s, "
        f"p90 {report['generation_s']['render']['p90']:.2f} s; world generation median "
        f"{report['generation_s']['world']['median'] * 1000:.1f} ms.",
        "",
    ]
    mb = report["middlebury"]
    if "skipped" in mb:
        lines.append(f"Middlebury: skipped ({mb['skipped']}).")
    else:
        lines += ["| Middlebury pair | method | bad-2 known | bad-2 all | EPE known px | coverage | time ms |",
                  "|---|---|---:|---:|---:|---:|---:|"]
        for name, entry in mb.items():
            size = "×".join(str(v) for v in entry["size"])
            for method, r in entry["methods"].items():
                lines.append(f"| {name} ({size}) | {method} | {r['bad2_known']:.3f} | {r['bad2_all']:.3f} | "
                             f"{r['epe_known_px']:.2f} | {r['coverage']:.3f} | {r['time_ms']:.1f} |")
        lines += ["", "bad-2: share of non-occluded GT pixels off by > 2 px; 'all' counts unknown as bad."]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.perception_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=30, help="generated scenes (mixed difficulty)")
    parser.add_argument("--seed", type=int, default=20000, help="first seed; keep clear of tuning and test seeds")
    parser.add_argument("--out", type=Path, default=Path("bench/results/perception.json"))
    parser.add_argument("--no-middlebury", action="store_true")
    parser.add_argument("--difficulty", choices=ALL_DIFFICULTIES, default=None,
                        help="every scene at this generator level (default: easy, medium, hard in turn)")
    parser.add_argument("--segmentation", choices=("classical", "cascade", "learned"), default=None,
                        help="segmentation backend (default: the perception default)")
    parser.add_argument("--perception", default="{}", metavar="JSON",
                        help='perception config overrides, e.g. \'{"fill": {"enabled": false}}\'')
    args = parser.parse_args(argv)
    if args.n < 1:
        parser.error("--n must be at least 1")
    try:
        overrides = json.loads(args.perception)
    except json.JSONDecodeError as exc:
        parser.error(f"--perception is not JSON: {exc}")
    report = run_benchmark(args.n, args.seed, middlebury=not args.no_middlebury, difficulty=args.difficulty,
                           segmentation=args.segmentation, perception_overrides=overrides)
    report["command"] += f" --out {args.out}"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(markdown_report(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
