"""`leafgrasp bench`: the grasp benchmark as a sub-command (services/cli.py adds it via `register`).

Kept free of heavy imports: building the `leafgrasp` parser must not load OpenCV or the sim.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register", "add_arguments"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's options, shared by `leafgrasp bench` and `python -m bench.grasp_bench`."""
    parser.add_argument("--n", type=int, default=100, help="generated scenes (mixed difficulty)")
    parser.add_argument("--seed", type=int, default=50000, help="first scene seed (never training 1000–1999)")
    parser.add_argument("--dense", type=int, default=30, help="extra crowded-canopy scenes, reported apart")
    parser.add_argument("--dense-seed", type=int, default=55000, help="first seed of the crowded-canopy set")
    parser.add_argument("--model", type=Path, default=Path("services/grasp/default_model"),
                        help="GraspPointCNN folder (model.onnx + manifest.json)")
    parser.add_argument("--out", type=Path, default=Path("bench/results/grasp.json"), help="JSON report")
    parser.add_argument("--quiet", action="store_true", help="no per-scene progress on stderr")


def _cmd_bench(args: argparse.Namespace) -> int:
    from bench.grasp_bench import run_from_args  # lazy: perception and the sim load only when it runs

    return run_from_args(args)


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add `bench` (Tables 2 and 3 on generated scenes, judged on ground truth) to `sub`."""
    p = sub.add_parser("bench", help="grasp benchmark: the paper's Tables 2 and 3 on generated scenes")
    add_arguments(p)
    p.set_defaults(func=_cmd_bench)
