"""`leafgrasp plan`: stereo pair(s) → grasp plan(s), in one process, per CONTRACTS.md.

Planning a stereo pair needs perception first, and grasp never imports perception (DESIGN.md:
the two meet in `shared/` types): the command line hands its perception front end in
(`PerceptionFrontEnd`: the backend options and the pipeline they build) when it registers `plan`.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from services.grasp.settings import DEFAULT_MODEL_DIR
from shared.calibration import Rectifier, StereoCalibration
from shared.errors import BadInput, LeafGraspError
from shared.scene import LeafScene

if TYPE_CHECKING:
    from services.grasp.planner import GraspPlanner

__all__ = ["Perceiver", "PerceptionFrontEnd", "register", "load_planner"]


class Perceiver(Protocol):
    """What `plan` needs of perception: a rectified pair in, a LeafScene out."""

    def perceive(
        self, left_bgr: np.ndarray, right_bgr: np.ndarray, calibration: StereoCalibration | Rectifier, *, scene_id: str
    ) -> LeafScene: ...


@dataclass(frozen=True)
class PerceptionFrontEnd:
    """The perception options `plan` accepts and the pipeline they make (perception's commands)."""

    add_arguments: Callable[[argparse.ArgumentParser], None]
    make: Callable[[argparse.Namespace], Perceiver]


def load_planner(mode: str, without: list[str], model_dir: Path | None, threads: int = 1) -> GraspPlanner:
    """The planner with its model (none needed in geometric mode); model errors name the file."""
    from pydantic import ValidationError

    from services.grasp.cnn import GraspCNN
    from services.grasp.config import GraspConfig
    from services.grasp.planner import GraspPlanner

    try:
        config = GraspConfig(mode=mode, without=frozenset(without))  # type: ignore[arg-type]
    except ValidationError as exc:
        raise BadInput(str(exc.errors()[0]["msg"])) from exc
    cnn = None
    if mode != "geometric":
        cnn = GraspCNN(model_dir or DEFAULT_MODEL_DIR, num_threads=threads)
    return GraspPlanner(config, cnn)


def _plan_one(perception: Perceiver, planner: GraspPlanner, left: Path, right: Path, calib: Path, name: str,
              picture_dir: Path | None) -> dict[str, Any]:
    from shared.images import write_png
    from shared.plan_picture import plan_picture
    from shared.scene_folders import load_stereo_input

    stereo = load_stereo_input(left, right, calib)
    scene = perception.perceive(stereo.left_bgr, stereo.right_bgr, stereo.calibration, scene_id=name)
    result = planner.plan(scene)
    if picture_dir is not None:
        picture_dir.mkdir(parents=True, exist_ok=True)
        write_png(picture_dir / f"{name}.png", plan_picture(scene, result.plan))
    out: dict[str, Any] = result.plan.model_dump(mode="json", exclude_none=True)
    return out


def cmd_plan(front_end: PerceptionFrontEnd, args: argparse.Namespace) -> int:
    perception = front_end.make(args)
    planner = load_planner(args.mode, args.without or [], args.model)
    if args.scenes:
        from shared.scene_folders import scene_dirs

        if args.out is None:
            raise BadInput("--scenes needs --out RESULTS.jsonl")
        folders = scene_dirs(args.scenes)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with open(args.out, "w") as sink:
            for folder in folders:
                try:
                    line = _plan_one(perception, planner, folder / "left.png", folder / "right.png",
                                     folder / "calib.json", folder.name, args.picture)
                except LeafGraspError as exc:
                    line = {"scene": folder.name, "status": "error", "error": exc.message, "mode": args.mode}
                except Exception as exc:  # one scene's internal failure must not abort the batch (CONTRACTS)
                    logging.getLogger(__name__).exception("scene %s failed", folder.name)
                    line = {"scene": folder.name, "status": "error", "error": f"internal error: {exc}", "mode": args.mode}
                sink.write(json.dumps(line) + "\n")
                print(f"{folder.name}: {line['status']}", file=sys.stderr)
        return 0
    if not (args.left and args.right and args.calib):
        raise BadInput("give LEFT RIGHT --calib CALIB, or --scenes DIR --out RESULTS.jsonl")
    line = _plan_one(perception, planner, args.left, args.right, args.calib, args.left.stem, args.picture)
    if args.json:
        print(json.dumps(line))
    else:
        grasp = line.get("grasp")
        if grasp:
            print(f"{line['status']}: leaf {line['leaf_id']} at pixel {grasp['pixel']} point {grasp['point_m']} m "
                  f"score {grasp['score']:.3f} ({line['decided_by']}); total {line['timing_ms']['total']:.1f} ms")
        else:
            print(f"{line['status']}: {line.get('reason') or line.get('error')}")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser], perception: PerceptionFrontEnd) -> None:
    """Add `plan` to the `leafgrasp` sub-commands, perceiving with `perception`."""
    from services.grasp.config import ABLATIONS

    p = sub.add_parser("plan", help="stereo pair(s) → grasp plan (JSON)")
    p.add_argument("left", type=Path, nargs="?")
    p.add_argument("right", type=Path, nargs="?")
    p.add_argument("--calib", type=Path)
    p.add_argument("--scenes", type=Path)
    p.add_argument("--out", type=Path, help="RESULTS.jsonl for --scenes")
    p.add_argument("--mode", choices=["hybrid", "geometric", "neural", "static"], default="hybrid")
    p.add_argument("--without", action="append", choices=ABLATIONS, help="ablate a score term (repeatable)")
    p.add_argument("--model", type=Path, help=f"GraspPointCNN model folder (default {DEFAULT_MODEL_DIR})")
    p.add_argument("--json", action="store_true", help="print the plan result as JSON")
    p.add_argument("--picture", type=Path, help="write a picture of each decision into this folder")
    perception.add_arguments(p)
    p.set_defaults(func=partial(cmd_plan, perception))
