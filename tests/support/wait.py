"""Waiting on conditions in tests: a deadline, never a fixed sleep.

`wait_for` polls a predicate from a thread, `async_wait_for` from a coroutine (a predicate that
returns an awaitable is awaited, and an exception it raises counts as "not yet"). Both fail
with the last thing they saw, so a timeout says what was wrong.
"""

from __future__ import annotations

import asyncio
import inspect
import time
from collections.abc import Callable
from typing import Any

__all__ = ["wait_for", "async_wait_for"]


def wait_for(
    predicate: Callable[[], object], timeout_s: float = 3.0, what: str = "condition", interval_s: float = 0.002
) -> Any:
    """Poll `predicate` until it returns something true (returned); AssertionError after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what} (last: {value!r})")
        time.sleep(interval_s)


async def async_wait_for(
    predicate: Callable[[], object],
    timeout_s: float = 10.0,
    what: str = "condition",
    interval_s: float = 0.002,
    retry_on: tuple[type[BaseException], ...] = (),
) -> Any:
    """`wait_for` on the event loop; `predicate` may be a coroutine function. Exceptions of the
    `retry_on` types count as "not yet" (a service still starting, say)."""
    deadline = time.monotonic() + timeout_s
    last: object = None
    while True:
        try:
            value = predicate()
            if inspect.isawaitable(value):
                value = await value
            last = value
            if value:
                return value
        except retry_on as exc:
            last = exc
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what} (last: {last!r})")
        await asyncio.sleep(interval_s)
