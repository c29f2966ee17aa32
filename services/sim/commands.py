"""`leafgrasp sim scenes`: generated stereo scenes with ground truth, written as scene folders.

Light at import: the renderer loads only when the command runs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from services.sim.levels import ALL_DIFFICULTIES
from shared.errors import BadInput
from shared.progress import progress_bar

__all__ = ["register"]


def cmd_sim_scenes(args: argparse.Namespace) -> int:
    from services.sim.scenes import generate_scene, write_scene_folder

    if args.n < 1:
        raise BadInput("--n must be at least 1")
    with progress_bar(args.n, "sim scenes") as bar:
        for i in range(args.n):
            t0 = time.perf_counter()
            scene = generate_scene(args.seed + i, args.difficulty)
            folder = write_scene_folder(scene, args.out)
            bar.write(f"{folder}  {scene.world.difficulty:13s} {len(scene.world.leaves):2d} leaves  "
                      f"{time.perf_counter() - t0:.2f} s", file=sys.stdout)
            bar.update(1)
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add `sim` (with its own sub-commands) to the `leafgrasp` sub-commands."""
    sim = sub.add_parser("sim", help="the simulated greenhouse").add_subparsers(dest="sim_command", required=True)
    p = sim.add_parser("scenes", help="write generated stereo scenes with ground truth")
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--difficulty", choices=list(ALL_DIFFICULTIES),
                   help="default: mixed (easy, medium, hard in turn); the wider world: compound, crowded, tilted, "
                        "tilted_nopose, wild (README: nuisances)")
    p.set_defaults(func=cmd_sim_scenes)
