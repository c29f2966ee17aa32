"""The site's Zenoh router as a Python process (no ``zenohd`` binary exists here).

``python -m shared.router --listen tcp/127.0.0.1:7447`` (what ``leafgrasp router`` runs) prints
``router listening on <endpoint>`` once the session is open, then serves until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from shared.errors import DependencyUnavailable
from shared.logging_setup import configure_logging
from shared.zenoh_io.access import generate_credentials
from shared.zenoh_io.session import open_session, router_config, router_config_dict

__all__ = ["DEFAULT_LISTEN", "main", "run_router"]

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def run_router(
    listen: str = DEFAULT_LISTEN,
    stop: threading.Event | None = None,
    *,
    attempts: int = 3,
    auth_dir: Path | None = None,
) -> None:
    """Serve as the Zenoh router on `listen` until `stop` is set or SIGTERM/SIGINT arrives.

    Signal handlers are installed only when called from the main thread (Python allows no
    other); from another thread pass `stop`. Opening is tried `attempts` times (a port that a
    dying predecessor still holds frees up quickly), then DependencyUnavailable. With `auth_dir`
    (credentials from `access.generate_credentials`) only those users get in, each with its grants.
    """
    stop = stop if stop is not None else threading.Event()
    restore: dict[int, Callable[[int, FrameType | None], Any] | int | None] = {}
    if threading.current_thread() is threading.main_thread():

        def on_signal(signum: int, _frame: FrameType | None) -> None:
            log.info("router got signal %d, stopping", signum)
            stop.set()

        for sig in (signal.SIGTERM, signal.SIGINT):
            restore[sig] = signal.signal(sig, on_signal)
    try:
        config = router_config(listen, auth_dir=auth_dir)
        session = open_session(config, attempts=attempts, retry_delay_s=0.2, max_delay_s=1.0)
        try:
            locked = f" (users and access control from {auth_dir})" if auth_dir is not None else " (open: no auth)"
            print(f"router listening on {listen}{locked}", flush=True)
            log.info("router %s listening on %s", session.zid(), listen)
            # A timed wait keeps the main thread responsive to signals.
            while not stop.wait(0.5):
                pass
        finally:
            session.close()  # type: ignore[no-untyped-call]  # zenoh's stub lacks "-> None"
            log.info("router on %s closed", listen)
    finally:
        for signum, handler in restore.items():
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m shared.router", description=__doc__)
    parser.add_argument("--listen", default=DEFAULT_LISTEN, help="zenoh endpoint, e.g. tcp/0.0.0.0:7447")
    parser.add_argument("--auth-dir", type=Path, help="credentials directory: authenticate users, apply the ACL")
    parser.add_argument("--generate-credentials", nargs="+", metavar="GANTRY_ID",
                        help="first write fresh credentials for these gantries (and the site) into --auth-dir")
    parser.add_argument("--write-config", type=Path, metavar="FILE",
                        help="write the router config (JSON5, for zenohd -c FILE) and exit")
    parser.add_argument("--dictionary-path", help="where the router process finds router/usrpwd.txt "
                        "(in --write-config's file; default: under --auth-dir)")
    args = parser.parse_args(argv)
    configure_logging("router", json=os.environ.get("LEAFGRASP_LOG_JSON", "").lower() in ("1", "true", "yes"))
    if (args.generate_credentials or args.dictionary_path) and args.auth_dir is None:
        parser.error("--generate-credentials and --dictionary-path need --auth-dir")
    if args.generate_credentials:
        generate_credentials(args.auth_dir, args.generate_credentials)
    if args.write_config is not None:
        config = router_config_dict(args.listen, auth_dir=args.auth_dir, dictionary_path=args.dictionary_path)
        args.write_config.write_text(json.dumps(config, indent=2))
        print(f"router config written to {args.write_config}", flush=True)
        return 0
    try:
        run_router(args.listen, auth_dir=args.auth_dir)
    except DependencyUnavailable as exc:  # e.g. the port is held by another process
        log.error("router could not start: %s", exc)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
