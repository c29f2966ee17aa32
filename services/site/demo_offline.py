"""`leafgrasp demo --offline`: one generated plant → perception → grasp plan, in this process.

Writes the perception picture (leaf instances beside depth) and the plan picture, and prints the
leaf table and the chosen grasp. The full demo (`leafgrasp demo`) runs the same through the stack.
"""

from __future__ import annotations

import json
from pathlib import Path

from services.grasp.commands import load_planner
from services.perception.outputs import leaf_table, write_perceive_outputs
from services.perception.pipeline import Perception
from services.sim.scenes import generate_scene, write_scene_folder
from shared.images import write_png
from shared.plan_picture import plan_picture

__all__ = ["run_offline_demo"]


def run_offline_demo(out_dir: Path, seed: int, difficulty: str | None) -> int:
    """Write the scene, the perception outputs, plan.png and plan.json under `out_dir`; exit status 0."""
    out_dir.mkdir(parents=True, exist_ok=True)
    generated = generate_scene(seed, difficulty)
    folder = write_scene_folder(generated, out_dir / "scenes")
    scene = Perception().perceive(generated.pair.left_bgr, generated.pair.right_bgr, generated.calibration,
                                  scene_id=generated.name)
    write_perceive_outputs(scene, out_dir / "perception", picture=True)
    plan = load_planner("hybrid", [], None).plan(scene).plan
    write_png(out_dir / "plan.png", plan_picture(scene, plan))
    (out_dir / "plan.json").write_text(plan.model_dump_json(indent=1, exclude_none=True))
    print(f"scene {generated.name} ({generated.world.difficulty}, {len(generated.world.leaves)} leaves generated) "
          f"in {folder}")
    print(leaf_table(scene))
    summary: dict[str, object] = {"status": plan.status, "leaf_id": plan.leaf_id, "decided_by": plan.decided_by,
               "model_version": plan.model_version, "timing_ms": {k: round(v, 1) for k, v in plan.timing_ms.items()}}
    if plan.grasp is not None:
        summary["pixel"] = plan.grasp.pixel
        summary["point_m"] = [round(c, 4) for c in plan.grasp.point_m]
        summary["score"] = round(plan.grasp.score, 3)
    else:
        summary["reason"] = plan.reason
    print(json.dumps(summary))
    print(f"pictures: {out_dir / 'perception' / 'perception.png'}  {out_dir / 'plan.png'}")
    return 0
