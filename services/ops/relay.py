"""Following one motion service's event stream (``GET /v1/events``) as a client that never loses
its place: it reconnects with ``Last-Event-ID`` after any break, with bounded backoff."""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import httpx

__all__ = ["UpstreamEvent", "follow_events", "parse_sse"]

log = logging.getLogger(__name__)

_BACKOFF_INITIAL_S, _BACKOFF_MAX_S = 0.2, 5.0


@dataclass(frozen=True)
class UpstreamEvent:
    id: int | None
    type: str
    data: dict[str, Any]


async def parse_sse(lines: AsyncIterator[str]) -> AsyncIterator[UpstreamEvent]:
    """Events of a ``text/event-stream`` body (the WHATWG grammar's subset motion writes:
    ``id``, ``event``, ``data`` lines, comments, a blank line ending each event)."""
    event_id: int | None = None
    event_type = "message"
    data: list[str] = []
    async for raw in lines:
        line = raw.rstrip("\r")
        if not line:
            if data:
                try:
                    body = json.loads("\n".join(data))
                except json.JSONDecodeError:
                    body = {"text": "\n".join(data)}
                yield UpstreamEvent(event_id, event_type, body if isinstance(body, dict) else {"value": body})
            event_type, data = "message", []
            continue
        if line.startswith(":"):
            continue
        field, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if field == "id":
            try:
                event_id = int(value)
            except ValueError:
                event_id = None
        elif field == "event":
            event_type = value
        elif field == "data":
            data.append(value)


async def follow_events(
    client: httpx.AsyncClient,
    url: Callable[[], str | None],
    handle: Callable[[UpstreamEvent], Awaitable[None]],
    *,
    name: str,
) -> None:
    """Stream `url()`'s events into `handle` until cancelled; resume after the last id seen.

    `url` is asked again before each connection: a service that moved (restarted elsewhere) is
    followed to its new address."""
    last_id: int | None = None
    backoff = _BACKOFF_INITIAL_S
    while True:
        target = url()
        if target is None:
            await asyncio.sleep(backoff)
            backoff = min(_BACKOFF_MAX_S, backoff * 2)
            continue
        headers = {"Accept": "text/event-stream"}
        if last_id is not None:
            headers["Last-Event-ID"] = str(last_id)
        try:
            async with client.stream("GET", target, headers=headers, timeout=httpx.Timeout(5.0, read=None)) as reply:
                if reply.status_code != 200:
                    raise httpx.HTTPStatusError(f"{target} answered {reply.status_code}", request=reply.request,
                                                response=reply)
                backoff = _BACKOFF_INITIAL_S
                async for event in parse_sse(reply.aiter_lines()):
                    if event.type == "gap":
                        # The upstream restarted or dropped events: its ids start over.
                        last_id = None
                    elif event.id is not None:
                        last_id = event.id
                    await handle(event)
        except asyncio.CancelledError:
            raise
        except (httpx.HTTPError, OSError) as exc:
            log.info("%s: event stream broke (%s); reconnecting in %.1f s", name, exc, backoff)
        await asyncio.sleep(backoff)
        backoff = min(_BACKOFF_MAX_S, backoff * 2)
