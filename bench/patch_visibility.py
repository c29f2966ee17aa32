"""Can GraspPointCNN's patch see what blocks a grasp? On validation twins (never a benchmark seed),
for every plan of frozen geometric that the physics judges `blocked` by another leaf: where the
blocking leaf's visible pixels lie against the chosen candidate's 9-channel patch (the square of
`patch_footprint_m` around the point that the CNN is given), and what the patch's channels say there.

    python -m bench.patch_visibility --n 40

Per blocked plan: the blocker's visible GT pixels inside the patch square; of those, the share that
perception labelled as the target's own instance (the `mask` channel reads 1: merged into it), as
another instance, or as nothing; and the blocker's median GT height above the point along the
camera axis (the `depth` channel saturates at ±`DEPTH_SCALE_M`). A blocker the patch cannot tell
from the target (merged, level) is one no model of this input can learn to avoid.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Sequence

import numpy as np

from bench.judge import physics_truth_from_scene, truth_from_scene
from bench.seeds import VALIDATION_SEEDS
from services.grasp.config import GraspConfig
from services.grasp.planner import GraspPlanner
from shared.patch_spec import DEPTH_SCALE_M

__all__ = ["main"]

TWINS = {"crowded": VALIDATION_SEEDS.start + 1000, "compound": VALIDATION_SEEDS.start + 2000}
_LEAF = re.compile(r"^leaf (\d+)")


def _row(level: str, seed: int, perception: object, planner: GraspPlanner, footprint_m: float) -> str | None:
    from services.sim.scenes import generate_scene

    generated = generate_scene(seed, level)
    physics = physics_truth_from_scene(generated)
    truth = truth_from_scene(generated)
    scene = perception.perceive(generated.pair.left_bgr, generated.pair.right_bgr,  # type: ignore[attr-defined]
                                generated.calibration, scene_id=generated.name, camera_pose=generated.camera_pose)
    plan = planner.plan(scene).plan
    g = plan.grasp
    if plan.status != "ok" or g is None:
        return None
    check = physics.check_plan(g.point_m, g.leaf_axis_rad)
    if check.rule != "blocked":
        return None
    found = _LEAF.match(check.blocked_by or "")
    if found is None:
        return f"| {generated.name} | {check.blocked_by} | – | – | – | – | – |"
    blocker = int(found.group(1))
    u, v = (int(round(c)) for c in g.pixel)
    z = float(g.point_m[2])
    half_px = 0.5 * footprint_m * generated.calibration.fx / z
    h, w = truth.labels.shape
    r0, r1 = max(0, int(v - half_px)), min(h, int(v + half_px) + 1)
    c0, c1 = max(0, int(u - half_px)), min(w, int(u + half_px) + 1)
    in_patch = truth.labels[r0:r1, c0:c1] == blocker
    n = int(in_patch.sum())
    if n == 0:
        return f"| {generated.name} | {check.blocked_by} | 0 | – | – | – | – |"
    seen = scene.labels[r0:r1, c0:c1][in_patch]
    merged = float(np.mean(seen == plan.leaf_id))
    other = float(np.mean((seen != 0) & (seen != plan.leaf_id)))
    above_mm = float(np.median(z - truth.depth_m[r0:r1, c0:c1][in_patch])) * 1000.0
    saturated = abs(above_mm) >= DEPTH_SCALE_M * 1000.0
    return (f"| {generated.name} | {check.blocked_by} | {n} | {merged:.2f} | {other:.2f} | {1 - merged - other:.2f} "
            f"| {above_mm:+.1f}{' (saturated)' if saturated else ''} |")


def main(argv: Sequence[str] | None = None) -> int:
    from services.perception.pipeline import Perception

    parser = argparse.ArgumentParser(prog="python -m bench.patch_visibility", description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=40, help="scenes per twin")
    args = parser.parse_args(argv)
    config = GraspConfig(mode="geometric")
    planner = GraspPlanner(config)
    perception = Perception()
    print(f"patch square {config.patch_footprint_m * 1000:.0f} mm; depth channel saturates at "
          f"±{DEPTH_SCALE_M * 1000:.0f} mm")
    print("| scene | blocked by | blocker px in the patch | merged into the target | another instance | "
          "unlabelled | blocker above the point, mm (median) |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for level, first in TWINS.items():
        for seed in range(first, first + args.n):
            row = _row(level, seed, perception, planner, config.patch_footprint_m)
            if row is not None:
                print(row, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
