"""Choosing planner values on validation scenes only: perceive each scene once, plan it with every
candidate configuration, judge every plan on the simulator's ground truth.

The validation seeds (`VALIDATION_SEEDS`) are disjoint from every benchmark seed (`bench.grasp_bench`
starts at 50000) and from training (1000–1999): a value chosen here was never looked at on the
benchmark. Each row of the output is one configuration: its success rate per set and its failures
by the judge's rule.

    python -m bench.validation --n 24 --variants default,no_stem_clearance
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from bench.judge import judge_record, scene_oracle, truth_from_scene
from services.grasp.config import GraspConfig

__all__ = ["VALIDATION_SEEDS", "VARIANTS", "main"]

# (set name, difficulty or None for the mixed cycle, first seed): n scenes each from there.
VALIDATION_SEEDS: tuple[tuple[str, str | None, int], ...] = (
    ("mixed", None, 40000),
    ("dense", "dense", 45000),
)

# Named candidate configurations: what a validation run compares.
VARIANTS: dict[str, Callable[[], GraspConfig]] = {
    "default": lambda: GraspConfig(mode="geometric"),
    "no_edge_rule": lambda: GraspConfig(mode="geometric", min_point_edge_mm=0.0),
    "no_stem_clearance": lambda: GraspConfig(mode="geometric", stem_clearance_mm=0.0),
    "short_corridor": lambda: GraspConfig(mode="geometric", corridor_height_m=0.02),
    "more_leaves": lambda: GraspConfig(mode="geometric", leaves_to_try=8),
    "no_vertical_estimate": lambda: GraspConfig(mode="geometric", estimate_vertical=False),
    "area_rank_200": lambda: GraspConfig(mode="geometric", graspable_area_ref_mm2=200.0),
    "area_rank_600": lambda: GraspConfig(mode="geometric", graspable_area_ref_mm2=600.0),
    "area_rank_600_more_leaves": lambda: GraspConfig(mode="geometric", graspable_area_ref_mm2=600.0, leaves_to_try=8),
}


@dataclass
class _Perceived:
    name: str
    set_name: str
    difficulty: str
    truth: Any
    oracle: Any
    scene: Any  # LeafScene


def _perceive_all(n: int, *, drop_pose: bool) -> list[_Perceived]:
    from services.perception.pipeline import Perception
    from services.sim.scenes import generate_scene

    perception = Perception()
    out = []
    for set_name, level, first in VALIDATION_SEEDS:
        for seed in range(first, first + n):
            generated = generate_scene(seed, level)
            truth = truth_from_scene(generated)
            pose = None if drop_pose else generated.camera_pose
            scene = perception.perceive(generated.pair.left_bgr, generated.pair.right_bgr, generated.calibration,
                                        scene_id=generated.name, camera_pose=pose)
            out.append(_Perceived(generated.name, set_name, generated.world.difficulty, truth,
                                  scene_oracle(truth), scene))
            print(f"perceived {generated.name} ({set_name})", file=sys.stderr, flush=True)
    return out


def _evaluate(scenes: list[_Perceived], config: GraspConfig) -> dict[str, Any]:
    from services.grasp.planner import GraspPlanner

    planner = GraspPlanner(config)
    by_set: dict[str, list[bool]] = {}
    reasons: dict[str, Counter[str]] = {}
    grasp_ms: list[float] = []
    for p in scenes:
        plan = planner.plan(p.scene).plan
        g = plan.grasp
        rec = judge_record(p.truth, p.oracle, scene=p.name, difficulty=p.difficulty, status=plan.status,
                           pixel=g.pixel if g else None, point_m=g.point_m if g else None)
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
    parser.add_argument("--no-pose", action="store_true", help="perceive without the camera pose (tilted, no pose)")
    args = parser.parse_args(argv)
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown or args.n < 1:
        print(f"bench.validation: unknown variant(s) {unknown} or --n < 1", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    scenes = _perceive_all(args.n, drop_pose=args.no_pose)
    print(f"| variant | {' | '.join(s for s, _, _ in VALIDATION_SEEDS)} | failures by rule | grasp ms |")
    print(f"|---|{'---|' * len(VALIDATION_SEEDS)}---|---|")
    for name in names:
        r = _evaluate(scenes, VARIANTS[name]())
        cells = [f"{r['osr'].get(s, float('nan')):.1f} ({r['n'].get(s, 0)})" for s, _, _ in VALIDATION_SEEDS]
        fails = "; ".join(f"{s}: {d}" for s, d in r["failures"].items()) or "none"
        print(f"| {name} | {' | '.join(cells)} | {fails} | {r['grasp_ms_median']:.1f} |", flush=True)
    print(f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
