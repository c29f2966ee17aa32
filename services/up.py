"""`leafgrasp up` and `leafgrasp router`: the whole site as child processes on 127.0.0.1."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
from pathlib import Path

from services.stack import StackLayout, stack_specs
from services.supervisor import Supervisor

__all__ = ["register", "ensure_keys", "run_stack"]

logger = logging.getLogger(__name__)


def ensure_keys(layout: StackLayout) -> None:
    """The site's release-signing key pair (trainer: private; gantries: public), made once."""
    from shared.signing import generate_keypair

    if not layout.private_key.exists():
        generate_keypair(layout.keys_dir)


async def run_stack(layout: StackLayout, *, until: asyncio.Event | None = None) -> int:
    ensure_keys(layout)
    supervisor = Supervisor(stack_specs(layout))
    stop = until or asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        await supervisor.start()
        print(f"leafgrasp: stack up ({layout.gantries} gantr{'y' if layout.gantries == 1 else 'ies'}); Ctrl-C stops it",
              flush=True)
        await stop.wait()
    finally:
        await supervisor.stop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(Exception):
                loop.remove_signal_handler(sig)
    return 0


def cmd_up(args: argparse.Namespace) -> int:
    layout = StackLayout(root=args.root.resolve(), gantries=args.gantries)
    return asyncio.run(run_stack(layout))


def cmd_router(args: argparse.Namespace) -> int:
    from shared.router import run_router

    run_router(args.listen)
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("up", help="router, sim, perception/grasp/motion per gantry and the trainer, as processes")
    p.add_argument("--gantries", type=int, default=1)
    p.add_argument("--root", type=Path, default=Path("runs/stack"), help="runtime folder (data, keys)")
    p.set_defaults(func=cmd_up)
    p = sub.add_parser("router", help="a Zenoh router (zenoh-python in router mode)")
    p.add_argument("--listen", default="tcp/127.0.0.1:7447")
    p.set_defaults(func=cmd_router)
