"""The whole site as child processes on 127.0.0.1 (`leafgrasp up`), and the keys and credentials it needs."""

from __future__ import annotations

import asyncio
import contextlib
import signal
from pathlib import Path

from services.site.stack import StackLayout, stack_specs
from services.site.supervisor import Supervisor

__all__ = ["ensure_keys", "provision_site", "run_stack"]

def ensure_keys(layout: StackLayout) -> None:
    """The site's release-signing key pair (trainer: private; gantries: public), made once, and
    fresh Zenoh credentials for every service (a new start rotates them)."""
    from shared.signing import generate_keypair
    from shared.zenoh_io.access import generate_credentials

    if not layout.private_key.exists():
        generate_keypair(layout.keys_dir)
    generate_credentials(layout.zenoh_dir, layout.gantry_ids, ros2_bridges=layout.ros2_domain is not None)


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
        print(f"leafgrasp: stack up ({layout.gantries} gantr{'y' if layout.gantries == 1 else 'ies'}); "
              f"ops API and dashboard on http://{layout.host}:{layout.ops_port}/; Ctrl-C stops it",
              flush=True)
        await stop.wait()
    finally:
        await supervisor.stop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(Exception):
                loop.remove_signal_handler(sig)
    return 0


def provision_site(
    *,
    zenoh_dir: Path,
    gantry_ids: list[str],
    private_key_dir: Path,
    public_key_dir: Path,
    router_listen: str,
    router_config: Path,
    router_dictionary_path: str | None = None,
) -> None:
    """What a container deployment provisions before anything starts (compose's `provision`):
    fresh Zenoh credentials and the router's config, and the release key pair made once, with
    the private key where only the trainer mounts it and the public key where the gantries do."""
    import json
    import shutil

    from shared.signing import PUBLIC_KEY_PEM_FILENAME, generate_keypair
    from shared.zenoh_io.access import generate_credentials
    from shared.zenoh_io.session import router_config_dict

    generate_credentials(zenoh_dir, gantry_ids)
    config = router_config_dict(router_listen, auth_dir=zenoh_dir, dictionary_path=router_dictionary_path)
    router_config.write_text(json.dumps(config, indent=2))
    if not (private_key_dir / "release_signing_key.pem").exists():
        generate_keypair(private_key_dir)
    public_key_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(private_key_dir / PUBLIC_KEY_PEM_FILENAME, public_key_dir / PUBLIC_KEY_PEM_FILENAME)
    # The public half is all a gantry may hold: leave no private key beside it.
    for stray in public_key_dir.glob("*.pem"):
        if stray.name != PUBLIC_KEY_PEM_FILENAME:
            stray.unlink()
