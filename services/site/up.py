"""The whole site as child processes on 127.0.0.1 (`leafgrasp up`), and the keys and credentials it needs."""

from __future__ import annotations

import asyncio
import contextlib
import signal

from services.site.stack import StackLayout, stack_specs
from services.site.supervisor import Supervisor

__all__ = ["ensure_keys", "run_stack"]

def ensure_keys(layout: StackLayout) -> None:
    """The site's release-signing key pair (trainer: private; gantries: public), made once, and
    fresh Zenoh credentials for every service (a new start rotates them)."""
    from shared.signing import generate_keypair
    from shared.zenoh_io.access import generate_credentials

    if not layout.private_key.exists():
        generate_keypair(layout.keys_dir)
    generate_credentials(layout.zenoh_dir, layout.gantry_ids)


async def run_stack(layout: StackLayout, *, until: asyncio.Event | None = None) -> int:
    """Start the stack and keep it up until `until` is set, SIGINT or SIGTERM; exit status 0."""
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
