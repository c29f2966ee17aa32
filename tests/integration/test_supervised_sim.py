"""The real sim under the supervisor, as every e2e stack runs it: one camera render starts its
read-ahead worker (a spawned process that inherits the sim's stdout, beside multiprocessing's
resource tracker); the stack then stops.

Before: the worker outlived the sim for ever (an orphan waiting on its own task queue) and held
the supervisor's log pipe open, so the stop waited out the 8 s grace, reported the sim (which had
exited at SIGTERM) as ignoring it, and left the pipe's transport open, to be found by a later
garbage collection as "unclosed file <_io.FileIO name=N mode='rb' closefd=True>": the warning the
schemathesis test tripped on after the e2e stacks. Now: no ResourceWarning, a stop well inside the
grace period, and nothing of the sim left.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import io
import logging
import os
import signal
import sys
import time
from pathlib import Path

import httpx
import pytest

from services.site.supervisor import ChildSpec, Supervisor
from tests.integration.conftest import free_port
from tests.support.wait import async_wait_for, wait_for
from tests.unit.test_supervisor import unraisables

pytestmark = pytest.mark.timeout(180)

GRACE_S = 8.0  # the supervisor's default


def _children(pid: int) -> set[int]:
    found: set[int] = set()
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            found |= {int(c) for c in f.read().split()}
    return found


def test_the_sim_stops_inside_the_grace_period_leaving_no_process_and_no_open_pipe(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    port = free_port()
    spec = ChildSpec("sim", (sys.executable, "-m", "services.sim"), health_url=f"http://127.0.0.1:{port}/healthz",
                     env={"LEAFGRASP_DATA_DIR": str(tmp_path), "LEAFGRASP_SIM_HTTP_PORT": str(port),
                          "LEAFGRASP_SIM_RENDER_SCALE": "0.5"}, start_timeout_s=120.0)
    stream = io.StringIO()
    spawned: set[int] = set()
    took: list[float] = []

    async def scenario() -> None:
        supervisor = Supervisor([spec], stream=stream, grace_s=GRACE_S)
        try:
            await supervisor.start()
            async with httpx.AsyncClient(timeout=120.0) as http:
                assert (await http.get(f"http://127.0.0.1:{port}/v1/camera/stereo")).status_code == 200
            sim = supervisor.pid("sim")
            assert sim is not None
            # The read-ahead of the next plant starts right after the view: its worker appears.
            await async_wait_for(lambda: len(_children(sim)) >= 1, 30.0, "the sim's read-ahead worker")
            spawned.update(_children(sim))
        finally:
            t0 = time.monotonic()
            await supervisor.stop()
            took.append(time.monotonic() - t0)

    loop = asyncio.new_event_loop()  # its own loop, closed after, as tests/support/stack_thread.py runs a stack
    with unraisables() as seen, caplog.at_level(logging.ERROR, logger="services.site.supervisor"):
        try:
            loop.run_until_complete(scenario())
        finally:
            loop.close()
        gc.collect()
    assert seen == [], seen
    assert "ignored SIGTERM" not in caplog.text, caplog.text
    assert took[0] < GRACE_S, f"the stop took {took[0]:.1f} s"
    try:
        wait_for(lambda: not any(os.path.exists(f"/proc/{p}") for p in spawned), 10.0,
                 f"the sim's processes {sorted(spawned)} gone", interval_s=0.05)
    finally:
        for p in spawned:  # never leave an orphan behind, even when the test fails
            with contextlib.suppress(OSError), open(f"/proc/{p}/cmdline", "rb") as f:
                if b"multiprocessing" in f.read():
                    os.kill(p, signal.SIGKILL)
    print(f"stop {took[0]:.2f} s; the sim's spawned processes {sorted(spawned)} gone")

