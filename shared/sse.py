"""Server-sent events (motion's stream, the ops service's merged one): numbered events, a bounded replay ring, subscribers.

Every event gets the next integer id (monotonically increasing within a process). A client that
reconnects with ``Last-Event-ID: N`` is replayed the ring's events after N; when N is older than
the ring (events were dropped) or from another process (N beyond the newest id), it first gets
one ``gap`` event saying so, then the replay and live events.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
from collections import deque
from collections.abc import AsyncGenerator, AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from shared.errors import BadInput

__all__ = ["Event", "EventHub", "format_sse", "parse_last_event_id", "sse_stream"]

log = logging.getLogger(__name__)

_SUBSCRIBER_QUEUE = 1000


@dataclass(frozen=True)
class Event:
    id: int
    type: str  # job | cycle | state | estop | gap
    data: dict[str, Any]


def format_sse(event: Event) -> bytes:
    payload = json.dumps(event.data, separators=(",", ":"), default=str)
    return f"id: {event.id}\nevent: {event.type}\ndata: {payload}\n\n".encode()


class EventHub:
    """Publish from the event loop (or any thread: it hops onto the loop); subscribe in a route."""

    def __init__(self, ring_size: int = 1000) -> None:
        self._ring: deque[Event] = deque(maxlen=ring_size)
        self._next_id = 1
        self._lock = threading.Lock()
        self._subscribers: set[asyncio.Queue[Event | None]] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = False

    def bind_loop(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    @property
    def last_id(self) -> int:
        with self._lock:
            return self._next_id - 1

    def publish(self, type_: str, data: dict[str, Any]) -> Event:
        """Number and keep an event, and hand it to every subscriber."""
        body = {"at": datetime.now(UTC).isoformat(), **data}
        with self._lock:
            event = Event(self._next_id, type_, body)
            self._next_id += 1
            self._ring.append(event)
        loop = self._loop
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if loop is not None and running is not loop:
            loop.call_soon_threadsafe(self._fan_out, event)
        else:
            self._fan_out(event)
        return event

    def _fan_out(self, event: Event | None) -> None:
        for queue in list(self._subscribers):
            try:
                queue.put_nowait(event)
            except asyncio.QueueFull:
                # A subscriber that stopped reading loses its stream (it can resume by id).
                log.warning("event subscriber too slow; ending its stream at event %s", event.id if event else None)
                self._subscribers.discard(queue)
                _end(queue)

    def replay_after(self, last_id: int | None) -> list[Event]:
        """Events after `last_id` still in the ring, preceded by a ``gap`` event when some are lost."""
        with self._lock:
            ring = list(self._ring)
            newest = self._next_id - 1
        if last_id is None:
            return []
        out: list[Event] = []
        oldest = ring[0].id if ring else newest + 1
        if last_id > newest or last_id < oldest - 1:
            reason = "unknown event id (another process?)" if last_id > newest else "events dropped from the ring"
            out.append(Event(0, "gap", {"last_event_id": last_id, "oldest_kept": oldest, "reason": reason}))
            if last_id > newest:
                return out + ring
        out.extend(e for e in ring if e.id > last_id)
        return out

    async def subscribe(self, last_event_id: int | None = None) -> AsyncGenerator[Event, None]:
        """Replay (see `replay_after`) then live events until `close()`."""
        queue: asyncio.Queue[Event | None] = asyncio.Queue(maxsize=_SUBSCRIBER_QUEUE)
        # Register before taking the replay so nothing published in between is missed.
        self._subscribers.add(queue)
        try:
            sent = 0 if last_event_id is None else last_event_id
            for event in self.replay_after(last_event_id):
                if event.type != "gap":
                    sent = max(sent, event.id)
                yield event
            if last_event_id is None:
                sent = self.last_id
            while not self._closed:
                item = await queue.get()
                if item is None:
                    return
                if item.id <= sent:
                    continue  # already replayed
                sent = item.id
                yield item
        finally:
            self._subscribers.discard(queue)

    def close(self) -> None:
        """End every subscription (shutdown)."""
        self._closed = True
        for queue in list(self._subscribers):
            _end(queue)


def _end(queue: asyncio.Queue[Event | None]) -> None:
    """Put the end marker, making room for it if the queue is full."""
    if queue.full():
        with contextlib.suppress(asyncio.QueueEmpty):
            queue.get_nowait()
    queue.put_nowait(None)


def parse_last_event_id(header: str | None) -> int | None:
    """The ``Last-Event-ID`` a reconnecting EventSource sends (None when absent); BadInput otherwise."""
    if header is None or not header.strip():
        return None
    try:
        return int(header)
    except ValueError:
        raise BadInput(f"Last-Event-ID must be an event id (integer), got {header!r}") from None


async def sse_stream(
    hub: EventHub, resume: int | None, is_disconnected: Callable[[], Awaitable[bool]], *, keepalive_s: float = 15.0
) -> AsyncIterator[bytes]:
    """The body of a ``text/event-stream`` response: a retry hint, then `hub`'s events after
    `resume` and live ones, with a comment line every `keepalive_s` of silence (proxies and
    browsers drop idle streams; the keep-alive is also where a gone client is noticed)."""
    yield b"retry: 2000\n\n"
    events = hub.subscribe(resume)
    pending: asyncio.Future[Event] = asyncio.ensure_future(events.__anext__())
    try:
        while True:
            done, _ = await asyncio.wait({pending}, timeout=keepalive_s)
            if not done:
                if await is_disconnected():
                    return
                yield b": keep-alive\n\n"
                continue
            try:
                event = pending.result()
            except StopAsyncIteration:
                return
            yield format_sse(event)
            pending = asyncio.ensure_future(events.__anext__())
    finally:
        pending.cancel()
        with contextlib.suppress(asyncio.CancelledError, StopAsyncIteration):
            await pending
        await events.aclose()
