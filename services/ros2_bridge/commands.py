"""`leafgrasp record`: the bridge package's sub-command (light at import: it loads what it runs when it runs)."""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path

__all__ = ["register"]


def cmd_record(args: argparse.Namespace) -> int:
    from services.ros2_bridge.record import record

    summary = asyncio.run(record(args.connect, args.out, duration_s=args.duration, gantry=args.gantry))
    for line in summary.lines():
        print(line, flush=True)
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add `record` (the site's traffic into MCAP with ROS 2 schemas)."""
    p = sub.add_parser("record", help="record the site's traffic into an MCAP file with ROS 2 schemas (ros2msg)")
    p.add_argument("--out", type=Path, required=True, help="the .mcap file to write")
    p.add_argument("--duration", type=float, default=None, help="seconds to record (default: until Ctrl-C)")
    p.add_argument("--gantry", default=None, help="only this gantry (default: every gantry)")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the site's Zenoh router")
    p.set_defaults(func=cmd_record)
