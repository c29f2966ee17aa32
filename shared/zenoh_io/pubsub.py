"""A Zenoh subscriber whose samples arrive on an asyncio queue (Zenoh's threads never wait)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator
from types import TracebackType
from typing import Final, Self

import zenoh

from shared.errors import DependencyUnavailable

__all__ = ["AsyncSubscriber"]

log = logging.getLogger(__name__)


class _Closed:
    """Queue sentinel: the subscriber was closed."""


_CLOSED: Final = _Closed()


class AsyncSubscriber:
    """A Zenoh subscriber whose samples arrive on an asyncio queue of `maxsize`.

    When the consumer falls behind, the oldest sample is dropped (counted in `dropped`): a
    stale frame is worth less than a fresh one, and the Zenoh thread must never wait. Create it
    inside the event loop that consumes it; close it there (or use ``async with``) to undeclare:
    a subscriber with a Python callback otherwise runs on in the background.
    With ``liveliness=True`` it follows liveliness tokens (PUT = appeared, DELETE = gone).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        *,
        maxsize: int = 64,
        liveliness: bool = False,
        history: bool = False,
    ) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be at least 1, got {maxsize}")
        self.key_expr = key_expr
        self.dropped = 0
        self.received = 0
        self._loop = asyncio.get_running_loop()
        self._queue: asyncio.Queue[zenoh.Sample | _Closed] = asyncio.Queue(maxsize)
        self._closed = False
        if liveliness:
            self._sub: zenoh.Subscriber[None] = session.liveliness().declare_subscriber(
                key_expr, self._on_sample, history=history
            )
        else:
            self._sub = session.declare_subscriber(key_expr, self._on_sample)

    # Zenoh thread: hand over and return.
    def _on_sample(self, sample: zenoh.Sample) -> None:
        # RuntimeError: the loop is closed, this subscriber is being torn down.
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._push, sample)

    # Loop thread from here on.
    def _push(self, item: zenoh.Sample | _Closed) -> None:
        if self._closed and not isinstance(item, _Closed):
            return
        if self._queue.full():
            self._queue.get_nowait()
            if not isinstance(item, _Closed):
                self.dropped += 1
                if self.dropped == 1 or self.dropped % 100 == 0:
                    log.warning("subscriber %s is behind: %d samples dropped", self.key_expr, self.dropped)
        self._queue.put_nowait(item)
        if not isinstance(item, _Closed):
            self.received += 1

    def qsize(self) -> int:
        return self._queue.qsize()

    async def recv(self, timeout_s: float | None = None) -> zenoh.Sample:
        """The next sample; TimeoutError after `timeout_s`; DependencyUnavailable once closed."""
        if self._closed and self._queue.empty():
            raise DependencyUnavailable(f"subscriber on {self.key_expr} is closed")
        async with asyncio.timeout(timeout_s):
            item = await self._queue.get()
        if isinstance(item, _Closed):
            self._push(item)  # wake the next waiter too
            raise DependencyUnavailable(f"subscriber on {self.key_expr} is closed")
        return item

    def __aiter__(self) -> AsyncIterator[zenoh.Sample]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[zenoh.Sample]:
        while True:
            try:
                yield await self.recv()
            except DependencyUnavailable:
                return

    def close(self) -> None:
        """Undeclare (idempotent); waiting `recv` calls end with DependencyUnavailable."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()  # type: ignore[no-untyped-call]  # zenoh's stub lacks "-> None"
        self._push(_CLOSED)

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
