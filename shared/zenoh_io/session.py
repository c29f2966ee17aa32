"""Zenoh sessions on LeafGrasp's terms: the client and router configs PLATFORM.md found to work
here, opening with retries (blocking calls in worker threads), closing, and waiting for a router.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from pathlib import Path
from typing import Any

import zenoh

from shared.errors import DependencyUnavailable
from shared.zenoh_io.access import ROUTER_DICTIONARY, ZenohCredentials, acl_config, read_dictionary

__all__ = [
    "SHM_POOL_BYTES",
    "client_config",
    "close_session",
    "connect_until_available",
    "open_session",
    "open_session_async",
    "router_config",
    "router_config_dict",
]

log = logging.getLogger(__name__)

def _endpoints(endpoint: str | list[str]) -> list[str]:
    eps = [endpoint] if isinstance(endpoint, str) else list(endpoint)
    if not eps or not all(isinstance(e, str) and "/" in e for e in eps):
        raise ValueError(f"zenoh endpoints look like 'tcp/127.0.0.1:7447', got {endpoint!r}")
    return eps


SHM_POOL_BYTES = 48 * 1024 * 1024


def client_config(
    endpoint: str | list[str], *, connect_timeout_ms: int = -1, credentials: ZenohCredentials | None = None
) -> zenoh.Config:
    """A client session config connected to the router at `endpoint`.

    ``connect_timeout_ms=-1`` makes `zenoh.open` wait for the router instead of failing at once
    (compose and ``leafgrasp up`` start services and router together); give a finite timeout
    where failing fast is better (CLI tools). After a loss the session reconnects by itself
    (retry 100 ms doubling to 500 ms) and re-declares its subscribers, queryables and tokens.
    With `credentials` the session authenticates with user/password (a router with a dictionary
    refuses sessions without them).
    """
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps(_endpoints(endpoint)))
    cfg.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_ms)))
    cfg.insert_json5("connect/retry", "{period_init_ms: 100, period_max_ms: 500, period_increase_factor: 2}")
    cfg.insert_json5("scouting/multicast/enabled", "false")
    # Large puts travel through this process's shared-memory pool when a buffer is free. At the
    # default 16 MiB only one 10.9 MB scene fits: while a receiver still holds the last one the next
    # falls back to the socket (3 → 17 ms). Four scenes' worth; pages are only touched when used.
    cfg.insert_json5("transport/shared_memory/transport_optimization/pool_size", str(SHM_POOL_BYTES))
    if credentials is not None:
        cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": credentials.user,
                                                              "password": credentials.password}))
    return cfg


def router_config_dict(
    listen_endpoint: str | list[str], *, auth_dir: Path | None = None, dictionary_path: str | None = None
) -> dict[str, Any]:
    """The router's config as JSON-able data (what `router_config` loads, what compose's zenohd reads).

    With `auth_dir` (made by `access.generate_credentials`) the router authenticates every
    session against ``router/usrpwd.txt`` and applies the access control derived from its user
    names: deny by default, each service its grants. `dictionary_path` is where the router
    process finds that file, when it differs from here (a container's mount).
    """
    config: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": _endpoints(listen_endpoint)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    if auth_dir is not None:
        dictionary = auth_dir / ROUTER_DICTIONARY
        users = read_dictionary(dictionary)
        config["transport"] = {"auth": {"usrpwd": {"dictionary_file": dictionary_path or str(dictionary)}}}
        config["access_control"] = acl_config(users)
    return config


def router_config(listen_endpoint: str | list[str], *, auth_dir: Path | None = None) -> zenoh.Config:
    """A router-mode config listening on `listen_endpoint`; no scouting, no gossip; with `auth_dir`
    user/password authentication and deny-by-default access control (`router_config_dict`)."""
    cfg = zenoh.Config()
    for key, value in router_config_dict(listen_endpoint, auth_dir=auth_dir).items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def _describe(config: zenoh.Config) -> str:
    try:
        mode = config.get_json("mode")
        where = config.get_json("listen/endpoints" if mode == "router" else "connect/endpoints")
        return f"{mode} {where}"
    except zenoh.ZError:
        return "zenoh session"


def open_session(
    config: zenoh.Config, *, attempts: int = 5, retry_delay_s: float = 0.5, max_delay_s: float = 5.0
) -> zenoh.Session:
    """Open a session, retrying `attempts` times with doubling delays; DependencyUnavailable after.

    Blocking: call it from a thread (`open_session_async`) in async code. With a client config
    whose connect timeout is -1 an attempt lasts until the router is up.
    """
    what = _describe(config)
    delay = retry_delay_s
    for attempt in range(1, attempts + 1):
        try:
            session = zenoh.open(config)
        except zenoh.ZError as exc:
            if attempt >= attempts:
                raise DependencyUnavailable(
                    f"could not open {what} after {attempts} attempts: {exc}"
                ) from exc
            log.warning(
                "opening %s failed (attempt %d/%d): %s; retrying in %.1f s",
                what,
                attempt,
                attempts,
                exc,
                delay,
            )
            time.sleep(delay)
            delay = min(delay * 2, max_delay_s)
        else:
            log.info("zenoh session %s open (%s)", session.zid(), what)
            return session
    raise DependencyUnavailable(f"could not open {what}: no attempts allowed ({attempts})")


async def open_session_async(config: zenoh.Config, **kwargs: Any) -> zenoh.Session:
    """`open_session` in a worker thread, so that the event loop keeps running meanwhile."""
    return await asyncio.to_thread(open_session, config, **kwargs)


async def close_session(session: zenoh.Session | None, token: zenoh.LivelinessToken | None = None) -> None:
    """Withdraw a service's liveliness token, then close its session off the event loop.

    Undeclaring first tells the site at once that the service left; a router that is already
    gone must not stop the shutdown.
    """
    if token is not None:
        with contextlib.suppress(zenoh.ZError):
            token.undeclare()  # type: ignore[no-untyped-call]
    if session is not None:
        await asyncio.to_thread(session.close)  # type: ignore[arg-type]


async def connect_until_available(
    endpoint: str | list[str], *, max_delay_s: float = 2.0, credentials: ZenohCredentials | None = None
) -> zenoh.Session:
    """Open a client session, retrying with backoff until the router answers (or the task is cancelled).

    Services start before (or survive without) the router: they report not-ready meanwhile and
    connect as soon as it appears, logging the first failure and every 30th after it.
    """
    config = client_config(endpoint, connect_timeout_ms=1000, credentials=credentials)
    delay, tries = 0.2, 0
    while True:
        try:
            return await asyncio.to_thread(open_session, config, attempts=1)
        except DependencyUnavailable as exc:
            tries += 1
            if tries == 1 or tries % 30 == 0:
                log.warning("zenoh router %s not reachable yet (%d tries): %s", endpoint, tries, exc.message)
            await asyncio.sleep(delay)
            delay = min(delay * 2, max_delay_s)
