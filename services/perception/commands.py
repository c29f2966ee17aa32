"""`leafgrasp perceive`: stereo pair(s) → depth, leaf instances, per-leaf 3D models, per CONTRACTS.md.

Also the perception options every command that perceives shares (`add_backend_args`,
`make_perception`). Light at import: `leafgrasp --help` must not load OpenCV or onnxruntime.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from shared.errors import BadInput, LeafGraspError

if TYPE_CHECKING:
    from services.perception.pipeline import Perception

__all__ = ["register", "add_backend_args", "make_perception"]

logger = logging.getLogger(__name__)


def add_backend_args(p: argparse.ArgumentParser) -> None:
    """The depth and segmentation backend options (`make_perception` reads them)."""
    p.add_argument("--depth", choices=["sgbm", "raft_onnx"], default="sgbm")
    p.add_argument("--segmentation", choices=["classical", "cascade", "learned", "yolo_onnx"], default=None,
                   help="segmentation backend (default: perception's default, SegmentationConfig.backend)")
    p.add_argument("--raft-model", type=Path, help="RAFT-Stereo ONNX file (depth raft_onnx)")
    p.add_argument("--yolo-model", type=Path, help="YOLOv8-seg ONNX file (segmentation yolo_onnx)")
    p.add_argument("--fill-depth", action="store_true",
                   help="fill each leaf's stereo holes from its fitted surface (marked in depth_filled.png)")


def make_perception(args: argparse.Namespace) -> Perception:
    """The pipeline with the backends `add_backend_args` parsed; a bad model file fails on first use."""
    from services.perception.depth import DepthConfig
    from services.perception.leaf_depth_fill import LeafDepthFillConfig
    from services.perception.pipeline import Perception, PerceptionConfig
    from services.perception.segmentation import SegmentationConfig

    depth = DepthConfig(backend=args.depth, raft_model_path=args.raft_model)
    seg = SegmentationConfig(yolo_model_path=args.yolo_model)
    if args.segmentation is not None:
        seg.backend = args.segmentation
    fill = LeafDepthFillConfig(enabled=bool(getattr(args, "fill_depth", False)))
    return Perception(PerceptionConfig(depth=depth, segmentation=seg, fill=fill))


def cmd_perceive(args: argparse.Namespace) -> int:
    from services.perception.outputs import leaf_table, write_perceive_outputs
    from shared.scene_folders import load_stereo_input, scene_dirs

    perception = make_perception(args)
    if args.scenes:
        ok = failed = 0
        for folder in scene_dirs(args.scenes):
            try:
                stereo = load_stereo_input(folder / "left.png", folder / "right.png", folder / "calib.json")
                scene = perception.perceive(stereo.left_bgr, stereo.right_bgr, stereo.calibration, scene_id=folder.name)
                write_perceive_outputs(scene, args.out / folder.name, picture=args.picture)
                print(json.dumps({"scene": folder.name, "status": "ok", "leaves": len(scene.leaves),
                                  "timing_ms": scene.info.timing_ms}))
                ok += 1
            except LeafGraspError as exc:
                print(json.dumps({"scene": folder.name, "status": "error", "error": exc.message}))
                failed += 1
            except Exception as exc:  # one scene's internal failure must not abort the batch (CONTRACTS)
                logger.exception("scene %s failed", folder.name)
                print(json.dumps({"scene": folder.name, "status": "error", "error": f"internal error: {exc}"}))
                failed += 1
        print(f"perceived {ok} scenes, {failed} errors", file=sys.stderr)
        return 0
    if not (args.left and args.right and args.calib):
        raise BadInput("give LEFT RIGHT --calib CALIB, or --scenes DIR")
    stereo = load_stereo_input(args.left, args.right, args.calib)
    scene = perception.perceive(stereo.left_bgr, stereo.right_bgr, stereo.calibration, scene_id=args.left.stem)
    write_perceive_outputs(scene, args.out, picture=args.picture)
    print(leaf_table(scene))
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add `perceive` to the `leafgrasp` sub-commands."""
    p = sub.add_parser("perceive", help="stereo pair(s) → depth, leaf instances, per-leaf 3D models")
    p.add_argument("left", type=Path, nargs="?")
    p.add_argument("right", type=Path, nargs="?")
    p.add_argument("--calib", type=Path)
    p.add_argument("--scenes", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--picture", action="store_true", help="also write perception.png")
    add_backend_args(p)
    p.set_defaults(func=cmd_perceive)
