"""Liveliness: a service's token, who is alive now, and a live view kept current (discovery)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from types import TracebackType
from typing import Self

import zenoh

from shared.zenoh_io.keys import alive_key, alive_pattern
from shared.zenoh_io.pubsub import AsyncSubscriber

__all__ = ["Discovery", "alive_keys", "declare_alive"]

log = logging.getLogger(__name__)


def declare_alive(session: zenoh.Session, gantry_id: str, service: str) -> zenoh.LivelinessToken:
    """Announce `service` of `gantry_id` as alive until the token is undeclared or the session ends.

    Keep the returned token referenced: Zenoh undeclares a token whose Python object is dropped.
    """
    return session.liveliness().declare_token(alive_key(gantry_id, service))


async def alive_keys(
    session: zenoh.Session, pattern: str | None = None, *, timeout_s: float = 1.0
) -> list[str]:
    """The liveliness keys alive now under `pattern` (default: every gantry's services), sorted.

    Zenoh 1.10 quirk (measured here): a session that itself has a liveliness subscriber on
    these keys can get an empty answer for a moment after declaring it (~1 in 6 tries), even
    once the subscriber has seen the tokens. Use `Discovery` there, or ask from another session.
    """
    key = pattern if pattern is not None else alive_pattern()

    def run() -> list[str]:
        replies = session.liveliness().get(key, timeout=timeout_s)
        return sorted({str(r.ok.key_expr) for r in replies if r.ok is not None})

    return await asyncio.to_thread(run)


class Discovery:
    """The set of liveliness keys alive under a pattern, kept current by a background task."""

    def __init__(self, session: zenoh.Session, pattern: str | None = None, *, maxsize: int = 1024) -> None:
        self.pattern = pattern if pattern is not None else alive_pattern()
        self._alive: set[str] = set()
        self._changed = asyncio.Condition()
        self._sub = AsyncSubscriber(session, self.pattern, maxsize=maxsize, liveliness=True, history=True)
        self._task = asyncio.create_task(self._follow(), name=f"discovery {self.pattern}")

    @property
    def alive(self) -> frozenset[str]:
        return frozenset(self._alive)

    async def _follow(self) -> None:
        async for sample in self._sub:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
            else:
                self._alive.discard(key)
            if self._sub.dropped:
                log.warning(
                    "discovery on %s dropped %d events; its view may be stale",
                    self.pattern,
                    self._sub.dropped,
                )
            async with self._changed:
                self._changed.notify_all()

    async def wait_for(self, key: str, *, present: bool = True, timeout_s: float = 5.0) -> None:
        """Return once `key` is alive (or gone, with ``present=False``); TimeoutError otherwise."""
        async with asyncio.timeout(timeout_s), self._changed:
            await self._changed.wait_for(lambda: (key in self._alive) == present)

    async def close(self) -> None:
        self._sub.close()
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()
