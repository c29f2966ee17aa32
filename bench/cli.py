"""`leafgrasp bench`: the grasp benchmark as a sub-command (services/cli.py adds it via `register`).

Kept free of heavy imports: building the `leafgrasp` parser must not load OpenCV or the sim.
"""

from __future__ import annotations

import argparse

from bench.grasp_bench_options import add_arguments

__all__ = ["register"]


def _cmd_bench(args: argparse.Namespace) -> int:
    from bench.grasp_bench import run_from_args  # lazy: perception and the sim load only when it runs

    return run_from_args(args)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add `bench` (Tables 2 and 3 on generated scenes, judged on ground truth) to `sub`."""
    p = sub.add_parser("bench", help="grasp benchmark: the paper's Tables 2 and 3 on generated scenes")
    add_arguments(p)
    p.set_defaults(func=_cmd_bench)
