"""`leafgrasp …`: the command line. Runs the same library code as the services, in one process.

Exit status (CONTRACTS.md): 0 when every scene was processed (whatever each scene's status),
2 for bad arguments or unreadable inputs, 1 for an internal failure.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from shared.errors import BadInput, LeafGraspError

__all__ = ["main"]

logger = logging.getLogger("leafgrasp")


def make_perception(args: argparse.Namespace) -> Any:
    from services.perception.depth import DepthConfig
    from services.perception.pipeline import Perception, PerceptionConfig
    from services.perception.segmentation import SegmentationConfig

    depth = DepthConfig(backend=args.depth, raft_model_path=args.raft_model)
    seg = SegmentationConfig(backend=args.segmentation, yolo_model_path=args.yolo_model)
    return Perception(PerceptionConfig(depth=depth, segmentation=seg))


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


def cmd_sim_scenes(args: argparse.Namespace) -> int:
    from services.sim.scenes import generate_scene, write_scene_folder

    if args.n < 1:
        raise BadInput("--n must be at least 1")
    for i in range(args.n):
        t0 = time.perf_counter()
        scene = generate_scene(args.seed + i, args.difficulty)
        folder = write_scene_folder(scene, args.out)
        print(f"{folder}  {scene.world.difficulty:6s} {len(scene.world.leaves):2d} leaves  "
              f"{time.perf_counter() - t0:.2f} s")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    if args.offline:
        from services.demo_offline import run_offline_demo

        return run_offline_demo(args.out, args.seed, args.difficulty)
    import asyncio

    from services.demo import run_demo

    if args.plants < 1:
        raise BadInput("--plants must be at least 1")
    return asyncio.run(run_demo(args.root, args.out, plants=args.plants, timeout_s=args.timeout_s))


def add_backend_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--depth", choices=["sgbm", "raft_onnx"], default="sgbm")
    p.add_argument("--segmentation", choices=["classical", "yolo_onnx"], default="classical")
    p.add_argument("--raft-model", type=Path, help="RAFT-Stereo ONNX file (depth raft_onnx)")
    p.add_argument("--yolo-model", type=Path, help="YOLOv8-seg ONNX file (segmentation yolo_onnx)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="leafgrasp", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("perceive", help="stereo pair(s) → depth, leaf instances, per-leaf 3D models")
    p.add_argument("left", type=Path, nargs="?")
    p.add_argument("right", type=Path, nargs="?")
    p.add_argument("--calib", type=Path)
    p.add_argument("--scenes", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--picture", action="store_true", help="also write perception.png")
    add_backend_args(p)
    p.set_defaults(func=cmd_perceive)

    sim = sub.add_parser("sim", help="the simulated greenhouse").add_subparsers(dest="sim_command", required=True)
    p = sim.add_parser("scenes", help="write generated stereo scenes with ground truth")
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--difficulty", choices=["easy", "medium", "hard", "dense"], help="default: mixed (easy, medium, hard in turn)")
    p.set_defaults(func=cmd_sim_scenes)

    p = sub.add_parser("demo", help="the main job on the embedded default (simulated greenhouse)")
    p.add_argument("--offline", action="store_true", help="one scene → perception → plan in this process")
    p.add_argument("--out", type=Path, default=Path("runs/demo"))
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--difficulty", choices=["easy", "medium", "hard", "dense"])
    p.add_argument("--plants", type=int, default=4, help="plants of the simulated bed to sample")
    p.add_argument("--root", type=Path, default=Path("runs/stack"), help="runtime folder of the stack")
    p.add_argument("--timeout-s", type=float, default=900.0)
    p.set_defaults(func=cmd_demo)

    for register in _extra_commands():
        register(sub)
    return parser


def _extra_commands() -> list[Callable[[argparse._SubParsersAction], None]]:  # type: ignore[type-arg]
    """Sub-commands other packages register (imported lazily so `--help` stays fast)."""
    from bench.cli import register as register_bench
    from services.grasp.commands import register as register_plan
    from services.trainer.commands import register as register_train
    from services.up import register as register_up

    return [register_plan, register_train, register_bench, register_up]


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except BadInput as exc:
        print(f"leafgrasp: error: {exc.message}", file=sys.stderr)
        return 2
    except LeafGraspError as exc:
        print(f"leafgrasp: error: {exc.message}", file=sys.stderr)
        return 2 if exc.http_status < 500 else 1
    except KeyboardInterrupt:
        return 130
    except Exception:  # the contract: an internal failure is exit status 1, with the traceback logged
        logger.exception("internal failure")
        return 1


if __name__ == "__main__":
    sys.exit(main())
