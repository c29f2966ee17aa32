"""Choosing planner values on validation scenes only: perceive each scene once, plan it with every
candidate configuration, judge every plan on the simulator's ground truth.

Each benchmark set of `bench.seeds.BENCH_SETS` has a validation twin: the same difficulty and the
same pose rule, its seeds inside `bench.seeds.VALIDATION_SEEDS` (disjoint from every benchmark,
training and test seed, asserted by the tests): a value chosen here was never looked at on the
benchmark. Plans are judged by the grasp physics (`bench.judge`, physics mode). Each row of the
output is one configuration: its success rate per set and its failures by the physics' rule.

    python -m bench.validation --n 24 --variants default,no_stem_clearance
"""

from __future__ import annotations

import argparse
import copy
import json
import pickle
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from bench.judge import judge_record, physics_truth_from_scene, scene_oracle, truth_from_scene
from bench.seeds import BENCH_SETS, VALIDATION_SEEDS
from services.grasp.config import GraspConfig

__all__ = ["VALIDATION_SETS", "VARIANTS", "main"]

# Each benchmark set's validation twin: (set, difficulty, pose reported, first seed), 1000 seeds apart.
VALIDATION_SETS: tuple[tuple[str, str | None, bool, int], ...] = tuple(
    (s.name, s.difficulty, s.camera_pose_reported, VALIDATION_SEEDS.start + 1000 * i)
    for i, s in enumerate(BENCH_SETS.values())
)

# Named candidates, each the shipped GraspConfig (geometric mode) with these values changed: what a
# validation run compares against "default".
_OVERRIDES: dict[str, dict[str, Any]] = {
    "default": {},
    "no_merged_order": {"min_leaf_solidity": 0.0},
    "no_slot_tilt": {"max_slot_tilt_deg": 90.0},
    "no_edge_rule": {"min_point_edge_mm": 0.0},
    "edge_6": {"min_point_edge_mm": 6.0},
    "edge_7": {"min_point_edge_mm": 7.0},
    "edge_9": {"min_point_edge_mm": 9.0},
    "no_stem_clearance": {"stem_clearance_mm": 0.0},
    "short_corridor": {"corridor_height_m": 0.02},
    "radius_17": {"gripper_clearance_radius_m": 0.017},
    "radius_19": {"gripper_clearance_radius_m": 0.019},
    "radius_19_own_8": {"gripper_clearance_radius_m": 0.019, "corridor_own_margin_m": 0.008},
    "slot_double_check": {"corridor_slot_below_m": 0.006},
    "no_vertical_estimate": {"estimate_vertical": False},
    "more_leaves": {"leaves_to_try": 8},
    "no_area_rank": {"graspable_area_ref_mm2": 0.0},
    "area_rank_100": {"graspable_area_ref_mm2": 100.0},
    "area_rank_400": {"graspable_area_ref_mm2": 400.0},
    "no_point_tilt": {"max_point_tilt_deg": 90.0},
    # With --model: the learned half, as the service runs it, and its fusion's weight.
    "hybrid": {"mode": "hybrid"},
    "hybrid_no_veto": {"mode": "hybrid", "cnn_leaf_veto": 0.0},
    "hybrid_veto_30": {"mode": "hybrid", "cnn_leaf_veto": 0.3},
    "hybrid_veto_40": {"mode": "hybrid", "cnn_leaf_veto": 0.4},
    "hybrid_veto_50": {"mode": "hybrid", "cnn_leaf_veto": 0.5},
    "hybrid_cap_45": {"mode": "hybrid", "cnn_cap": 0.45},
    "hybrid_cap_60": {"mode": "hybrid", "cnn_cap": 0.6},
    "hybrid_gain_1_cap_60": {"mode": "hybrid", "cnn_cap": 0.6, "cnn_confidence_gain": 1.0},
    "hybrid_gain_1_cap_80": {"mode": "hybrid", "cnn_cap": 0.8, "cnn_confidence_gain": 1.0},
    "neural": {"mode": "neural"},
    "hybrid_solid_90": {"mode": "hybrid", "min_leaf_solidity": 0.9},
    "hybrid_cap_60_solid_90": {"mode": "hybrid", "cnn_cap": 0.6, "min_leaf_solidity": 0.9},
    "neural_solid_90": {"mode": "neural", "min_leaf_solidity": 0.9},
    "no_finger_check": {"finger_check": False},
    "finger_margin_0": {"finger_margin_m": 0.0},
    "finger_margin_5": {"finger_margin_m": 0.005},
    "finger_margin_2": {"finger_margin_m": 0.002},
    "finger_margin_0_leaves_8": {"finger_margin_m": 0.0, "leaves_to_try": 8},
    "finger_margin_2_leaves_8": {"finger_margin_m": 0.002, "leaves_to_try": 8},
    "finger_margin_0_leaves_16": {"finger_margin_m": 0.0, "leaves_to_try": 16},
    "leaves_16": {"leaves_to_try": 16},
    "finger_margin_3": {"finger_margin_m": 0.003},
    "finger_margin_4": {"finger_margin_m": 0.004},
    "finger_area_4": {"finger_max_blocked_mm2": 4.0},
    "finger_area_16": {"finger_max_blocked_mm2": 16.0},
    "finger_error_0": {"finger_error_mm": 0.0},
    "finger_error_4": {"finger_error_mm": 4.0},
    "finger_area_25": {"finger_max_blocked_mm2": 25.0},
    "finger_own_4": {"finger_own_margin_m": 0.004},
    "finger_own_6": {"finger_own_margin_m": 0.006},
    "finger_own_8": {"finger_own_margin_m": 0.008},
    "finger_stems": {"finger_stems": True},
    "finger_stems_3": {"finger_stems": True, "finger_stem_below_mm": 3.0},
    "finger_stems_only": {"finger_stems": True, "finger_margin_m": 1.0},
    "finger_stems_margin_5": {"finger_stems": True, "finger_margin_m": 0.005},
    "finger_stems_margin_8": {"finger_stems": True, "finger_margin_m": 0.008},
    "finger_stems_own_6": {"finger_stems": True, "finger_own_margin_m": 0.006},
    "min_area_3": {"min_leaf_area_cm2": 3.0},
    "min_area_2": {"min_leaf_area_cm2": 2.0},
    "point_tilt_20": {"max_point_tilt_deg": 20.0},
    "point_tilt_16": {"max_point_tilt_deg": 16.0},
    "point_tilt_14": {"max_point_tilt_deg": 14.0},
    "slot_tilt_16": {"max_slot_tilt_deg": 16.0},
    "slot_tilt_18": {"max_slot_tilt_deg": 18.0},
    "slot_tilt_20": {"max_slot_tilt_deg": 20.0},
    "slot_tilt_21": {"max_slot_tilt_deg": 21.0},
    "grasp_on_filled": {"grasp_on_filled_depth": True},
    "solid_90_close_0": {"min_leaf_solidity": 0.9, "solidity_close_mm": 0.0},
    "solid_90_close_4": {"min_leaf_solidity": 0.9, "solidity_close_mm": 4.0},
    "solid_92_close_4": {"min_leaf_solidity": 0.92, "solidity_close_mm": 4.0},
    "solid_94": {"min_leaf_solidity": 0.94},
    "solid_95": {"min_leaf_solidity": 0.95},
    "solid_96": {"min_leaf_solidity": 0.96},
    "solid_94_close_4": {"min_leaf_solidity": 0.94, "solidity_close_mm": 4.0},
    "solid_94_close_1": {"min_leaf_solidity": 0.94, "solidity_close_mm": 1.0},
    "hybrid_solid_94": {"mode": "hybrid", "min_leaf_solidity": 0.94},
    "hybrid_cap_60_solid_94": {"mode": "hybrid", "cnn_cap": 0.6, "min_leaf_solidity": 0.94},
    "solid_80": {"min_leaf_solidity": 0.8},
    "solid_85": {"min_leaf_solidity": 0.85},
    "solid_88": {"min_leaf_solidity": 0.88},
    "solid_90": {"min_leaf_solidity": 0.9},
    "solid_92": {"min_leaf_solidity": 0.92},
}
VARIANTS: dict[str, Callable[[], GraspConfig]] = {
    name: (lambda o=overrides: GraspConfig(**{"mode": "geometric", **o})) for name, overrides in _OVERRIDES.items()
}


@dataclass
class _Perceived:
    name: str
    set_name: str
    difficulty: str
    truth: Any
    oracle: Any
    physics: Any
    scene: Any  # LeafScene


def _perceive_all(n: int, sets: list[str], perception_overrides: dict[str, Any]) -> list[_Perceived]:
    from services.perception.pipeline import Perception, PerceptionConfig
    from services.sim.scenes import generate_scene

    perception = Perception(PerceptionConfig.model_validate(perception_overrides))
    out = []
    for set_name, level, pose_reported, first in VALIDATION_SETS:
        if set_name not in sets:
            continue
        for seed in range(first, first + n):
            generated = generate_scene(seed, level)
            truth = truth_from_scene(generated)
            physics = physics_truth_from_scene(generated)
            pose = generated.camera_pose if pose_reported else None
            scene = perception.perceive(generated.pair.left_bgr, generated.pair.right_bgr, generated.calibration,
                                        scene_id=generated.name, camera_pose=pose)
            oracle = scene_oracle(truth, physics=physics)
            out.append(_Perceived(generated.name, set_name, generated.world.difficulty, _slim(truth), oracle,
                                  physics, replace(scene, left_bgr=None)))
            print(f"perceived {generated.name} ({set_name})", file=sys.stderr, flush=True)
    return out


def _slim(truth: Any) -> Any:
    """The ground truth without what judging a plan by the physics no longer needs once the oracle is
    built (normals, 3D points, caches: 50 of a scene's 73 MB), so a cache of a few hundred scenes fits."""
    slim = copy.copy(truth)  # not dataclasses.replace: __post_init__ would measure the dropped normals
    slim.normals = slim.points_m = np.zeros((0, 0, 3), np.float32)
    slim._cache = {}
    return slim


def _evaluate(scenes: list[_Perceived], config: GraspConfig, cnn: Any = None) -> dict[str, Any]:
    from services.grasp.planner import GraspPlanner

    if config.mode != "geometric" and cnn is None:
        raise SystemExit(f"bench.validation: mode {config.mode} needs --model")
    planner = GraspPlanner(config, cnn=cnn if config.mode != "geometric" else None)
    by_set: dict[str, list[bool]] = {}
    reasons: dict[str, Counter[str]] = {}
    grasp_ms: list[float] = []
    for p in scenes:
        plan = planner.plan(p.scene).plan
        g = plan.grasp
        rec = judge_record(p.truth, p.oracle, scene=p.name, difficulty=p.difficulty, status=plan.status,
                           pixel=g.pixel if g else None, point_m=g.point_m if g else None,
                           leaf_axis_rad=g.leaf_axis_rad if g else 0.0, physics=p.physics)
        grasp_ms.append(plan.timing_ms.get("grasp", 0.0))
        if not p.oracle.graspable:
            continue
        by_set.setdefault(p.set_name, []).append(rec.success)
        if not rec.success:
            reasons.setdefault(p.set_name, Counter())[rec.reason or "?"] += 1
    grasp_ms.sort()
    return {
        "osr": {k: 100.0 * sum(v) / len(v) for k, v in by_set.items() if v},
        "n": {k: len(v) for k, v in by_set.items()},
        "failures": {k: dict(c) for k, c in reasons.items()},
        "grasp_ms_median": grasp_ms[len(grasp_ms) // 2] if grasp_ms else None,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.validation", description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=24, help="scenes per validation set")
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    parser.add_argument("--sets", default=",".join(BENCH_SETS), help="comma-separated validation twins of these sets")
    parser.add_argument("--model", metavar="DIR", help="GraspPointCNN model folder for the hybrid/neural variants")
    parser.add_argument("--cache", metavar="PATH", help=(
        "keep the perceived scenes in this pickle and reuse them when it exists (same --n, --sets and "
        "--perception: the file records them); for comparing many variants over several runs"))
    parser.add_argument("--perception", default="{}", metavar="JSON",
                        help='perception config overrides for every variant, e.g. \'{"depth": {"min_depth_m": 0.2}}\'')
    args = parser.parse_args(argv)
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    sets = [s.strip() for s in args.sets.split(",") if s.strip()]
    unknown = [v for v in names if v not in VARIANTS] + [s for s in sets if s not in BENCH_SETS]
    if unknown or args.n < 1:
        print(f"bench.validation: unknown variant(s)/set(s) {unknown} or --n < 1", file=sys.stderr)
        return 2
    try:
        perception_overrides = json.loads(args.perception)
    except json.JSONDecodeError as exc:
        print(f"bench.validation: --perception is not JSON: {exc}", file=sys.stderr)
        return 2
    cnn = None
    if args.model:
        from services.grasp.cnn import GraspCNN

        cnn = GraspCNN(args.model)
    t0 = time.perf_counter()
    key = {"n": args.n, "sets": sets, "perception": perception_overrides}
    scenes = None
    if args.cache:
        try:
            with open(args.cache, "rb") as f:
                cached_key, cached = pickle.load(f)
            scenes = cached if cached_key == key else None
        except FileNotFoundError:
            pass
    if scenes is None:
        scenes = _perceive_all(args.n, sets, perception_overrides)
        if args.cache:
            with open(args.cache, "wb") as f:
                pickle.dump((key, scenes), f)
    print(f"| variant | {' | '.join(sets)} | failures by rule | grasp ms |")
    print(f"|---|{'---|' * len(sets)}---|---|")
    for name in names:
        r = _evaluate(scenes, VARIANTS[name](), cnn)
        cells = [f"{r['osr'].get(s, float('nan')):.1f} ({r['n'].get(s, 0)})" for s in sets]
        fails = "; ".join(f"{s}: {d}" for s, d in r["failures"].items()) or "none"
        print(f"| {name} | {' | '.join(cells)} | {fails} | {r['grasp_ms_median']:.1f} |", flush=True)
    print(f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
