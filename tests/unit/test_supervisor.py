"""The supervisor closes each child's output pipe itself: a pipe held open by something the child
spawned (the sim's read-ahead worker, multiprocessing's resource tracker) neither stays open after
the stack stops nor holds up the stop.

Before, such a pipe's transport was left open when the supervisor's event loop closed; a later
garbage collection (in whatever test ran next: the schemathesis test after the e2e stacks) raised
"unclosed file <_io.FileIO name=N mode='rb' closefd=True>", and on Python 3.11 `Process.wait()`
waited for the pipe, so a child that had exited at SIGTERM was reported as ignoring it and killed.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import io
import logging
import os
import re
import signal
import sys
import time
from collections.abc import Iterator
from typing import Any

import pytest

from services.site.supervisor import ChildSpec, Supervisor
from tests.support.wait import async_wait_for

GRACE_S = 6.0


@contextlib.contextmanager
def unraisables() -> Iterator[list[str]]:
    """What the interpreter could not raise meanwhile (a ResourceWarning from a finalizer, say)."""
    seen: list[str] = []
    previous = sys.unraisablehook

    def hook(u: Any) -> None:
        seen.append(f"{getattr(u.exc_type, '__name__', u.exc_type)}: {u.exc_value}")

    sys.unraisablehook = hook
    try:
        yield seen
    finally:
        sys.unraisablehook = previous


def _kill_groups(output: str) -> None:
    """The leftover grandchildren: each child printed its process group ("pgid N")."""
    for pgid in {int(g) for g in re.findall(r"pgid (\d+)", output)}:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pgid, signal.SIGKILL)


def _run_on_own_loop(scenario: Any) -> None:
    """As `tests/support/stack_thread.py` runs a stack: a loop of its own, closed afterwards."""
    loop = asyncio.new_event_loop()
    try:
        loop.run_until_complete(scenario())
    finally:
        loop.close()


def test_a_child_whose_own_child_holds_its_output_stops_at_once_and_leaves_no_pipe_open(
    caplog: pytest.LogCaptureFixture,
) -> None:
    stream = io.StringIO()
    # The child's own child inherits its stdout and outlives it by far.
    spec = ChildSpec("x", ("sh", "-c", "sleep 20 & echo pgid $$; exec sleep 60"))
    took: list[float] = []

    async def scenario() -> None:
        supervisor = Supervisor([spec], stream=stream, grace_s=GRACE_S)
        await supervisor.start()
        await async_wait_for(lambda: "pgid" in stream.getvalue(), 10.0, "the child's first line")
        t0 = time.monotonic()
        await supervisor.stop()
        took.append(time.monotonic() - t0)

    try:
        with unraisables() as seen, caplog.at_level(logging.ERROR, logger="services.site.supervisor"):
            _run_on_own_loop(scenario)
            gc.collect()
        assert seen == [], seen
        assert "ignored SIGTERM" not in caplog.text  # it did not: it exited at once
        assert took[0] < GRACE_S, f"stop took {took[0]:.1f} s"
        assert "[x] pgid" in stream.getvalue()  # the output still came through
    finally:
        _kill_groups(stream.getvalue())


def test_a_restarted_childs_output_pipe_is_closed_too() -> None:
    stream = io.StringIO()
    # Up for a moment (start() sees it running), then gone with its pipe still held.
    spec = ChildSpec("x", ("sh", "-c", "sleep 20 & echo pgid $$; sleep 1; exit 3"))
    crashes: list[tuple[str, int]] = []

    async def scenario() -> None:
        supervisor = Supervisor([spec], stream=stream, max_restarts=1, grace_s=GRACE_S)
        await supervisor.start()
        # The first run exits, is restarted once, exits again and is given up on.
        await async_wait_for(lambda: len(supervisor.crashes) == 2 and not supervisor.alive()["x"], 15.0,
                             "two exits seen")
        await supervisor.stop()
        crashes.extend(supervisor.crashes)

    try:
        with unraisables() as seen:
            _run_on_own_loop(scenario)
            gc.collect()
        assert crashes == [("x", 3), ("x", 3)]
        assert seen == [], seen
        assert stream.getvalue().count("[x] pgid") == 2
    finally:
        _kill_groups(stream.getvalue())
