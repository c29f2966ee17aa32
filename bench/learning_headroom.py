"""Where can a learned score change a grasp's outcome? On validation twins (never a benchmark seed),
for every plan frozen geometric makes: the physics' verdict on each validated candidate of the
planning leaf (within-leaf headroom: would another validated point on that leaf have sampled?), and,
where the greedy point fails, on the next ranked leaves' greedy points (leaf headroom: the leaf veto's).

    python -m bench.learning_headroom --n 40
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Sequence

from bench.judge import judge_physics, physics_truth_from_scene
from bench.seeds import VALIDATION_SEEDS
from services.grasp.config import GraspConfig
from services.grasp.planner import GraspPlanner
from shared.scene import LeafScene

__all__ = ["main"]

# The validation twins of the crowded and compound sets (bench/validation.py: 1000 seeds apart).
TWINS = {"crowded": VALIDATION_SEEDS.start + 1000, "compound": VALIDATION_SEEDS.start + 2000}


def _without(scene: LeafScene, leaf_ids: set[int]) -> LeafScene:
    info = scene.info.model_copy(update={"leaves": [leaf for leaf in scene.leaves if leaf.id not in leaf_ids]})
    return LeafScene(info, scene.depth_m, scene.labels, scene.stem_mask, scene.left_bgr, scene.extras)


def main(argv: Sequence[str] | None = None) -> int:
    from services.perception.pipeline import Perception
    from services.sim.scenes import DEFAULT_CALIBRATION, generate_scene

    parser = argparse.ArgumentParser(prog="python -m bench.learning_headroom", description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=40, help="scenes per twin")
    parser.add_argument("--scale", type=float, default=0.5, help="render scale (the learning bench's 0.5)")
    args = parser.parse_args(argv)
    calib = DEFAULT_CALIBRATION.scaled(args.scale)
    perception = Perception()
    planner = GraspPlanner(GraspConfig(mode="geometric"))
    print("| twin | plans | greedy sampled | another validated point on the leaf would | "
          "a next leaf's greedy point would | greedy failures by rule |")
    print("|---|---|---|---|---|---|")
    for level, first in TWINS.items():
        plans = greedy = within = across = 0
        rules: Counter[str] = Counter()
        for seed in range(first, first + args.n):
            generated = generate_scene(seed, level, calib)
            physics = physics_truth_from_scene(generated)
            scene = perception.perceive(generated.pair.left_bgr, generated.pair.right_bgr, generated.calibration,
                                        scene_id=generated.name, camera_pose=generated.camera_pose)
            result = planner.plan(scene, validate_all=True)
            if result.plan.status != "ok" or result.leaf_id is None:
                continue
            plans += 1
            leaf = scene.leaf(result.leaf_id)
            verdicts = []
            for i in result.valid_indices:
                u, v = (int(c) for c in result.pixels[i])
                verdicts.append(judge_physics(physics, GraspPlanner._point(scene, u, v), leaf.axis_angle_rad))
            if verdicts[0].success:
                greedy += 1
                continue
            rules[verdicts[0].reason or "?"] += 1
            within += any(v.success for v in verdicts[1:])
            excluded = {result.leaf_id}
            for _ in range(GraspConfig().leaves_to_try - 1):
                nxt = planner.plan(_without(scene, excluded))
                g = nxt.plan.grasp
                if nxt.plan.status != "ok" or g is None or nxt.leaf_id is None:
                    break
                excluded.add(nxt.leaf_id)
                if judge_physics(physics, g.point_m, g.leaf_axis_rad).success:
                    across += 1
                    break
            print(f"{generated.name} {level}: greedy fails ({verdicts[0].reason})", file=sys.stderr, flush=True)
        fails = plans - greedy
        print(f"| {level} ({first}–{first + args.n - 1}) | {plans} | {greedy} | {within} of {fails} | "
              f"{across} of {fails} | {dict(rules)} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
