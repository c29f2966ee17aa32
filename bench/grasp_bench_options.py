"""The grasp benchmark's options, shared by `leafgrasp bench` (bench/cli.py) and `python -m bench.grasp_bench`.

A module of its own so that both front ends can import it without importing each other, and
light: building the `leafgrasp` parser must not load OpenCV or the sim.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_arguments"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the benchmark's options to `parser` (`bench.grasp_bench.run_from_args` reads them)."""
    parser.add_argument("--n", type=int, default=100, help="generated scenes (mixed difficulty)")
    parser.add_argument("--seed", type=int, default=50000, help="first scene seed (never training 1000–1999)")
    parser.add_argument("--dense", type=int, default=30, help="extra crowded-canopy scenes, reported apart")
    parser.add_argument("--dense-seed", type=int, default=55000, help="first seed of the crowded-canopy set")
    parser.add_argument("--compound", type=int, default=30, help="compound-leaf scenes (set 'compound'), reported apart")
    parser.add_argument("--compound-seed", type=int, default=None, help="first seed of the compound set (bench/seeds.py)")
    parser.add_argument("--tilted", type=int, default=30,
                        help="tilted-camera scenes with no reported pose (set 'tilted-without-pose'), reported apart")
    parser.add_argument("--tilted-seed", type=int, default=None, help="first seed of the tilted set (bench/seeds.py)")
    parser.add_argument("--model", type=Path, default=Path("services/grasp/default_model"),
                        help="GraspPointCNN folder (model.onnx + manifest.json)")
    parser.add_argument("--out", type=Path, default=Path("bench/results/grasp.json"), help="JSON report")
    parser.add_argument("--segmentation", choices=("classical", "cascade", "learned"), default=None,
                        help="perception's segmentation backend (default: perception's default)")
    parser.add_argument("--quiet", action="store_true", help="no per-scene progress on stderr")
