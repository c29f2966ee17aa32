"""Child-process supervisor for `leafgrasp up`: start in order, prefix logs, restart crashes, stop cleanly.

Each child is one service process (`python -m services.<name>` or the router). A child that
exits while the stack runs is reported and restarted with exponential backoff (bounded); Ctrl-C
or SIGTERM stops every child: SIGTERM first, SIGKILL after a grace period.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TextIO

import httpx

__all__ = ["ChildSpec", "Supervisor"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ChildSpec:
    name: str
    argv: tuple[str, ...]
    env: Mapping[str, str] = field(default_factory=dict)
    health_url: str | None = None  # GET → 200 when the child is up
    tcp_port: int | None = None  # or: a TCP port that accepts connections when it is up
    start_timeout_s: float = 60.0


@dataclass
class _Child:
    spec: ChildSpec
    process: asyncio.subprocess.Process | None = None
    restarts: int = 0
    started_at: float = 0.0
    pump: asyncio.Task[None] | None = None


class Supervisor:
    def __init__(self, specs: Sequence[ChildSpec], *, max_restarts: int = 5, grace_s: float = 8.0,
                 stream: TextIO | None = None) -> None:
        self._children = [_Child(spec) for spec in specs]
        self._max_restarts = max_restarts
        self._grace_s = grace_s
        self._stream = stream or sys.stdout
        self._stopping = asyncio.Event()
        self._watch: asyncio.Task[None] | None = None
        self.crashes: list[tuple[str, int]] = []

    async def _spawn(self, child: _Child) -> None:
        env = {**os.environ, **child.spec.env, "PYTHONUNBUFFERED": "1"}
        child.process = await asyncio.create_subprocess_exec(
            *child.spec.argv, env=env, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
            start_new_session=True,  # Ctrl-C reaches us, and we stop children in order
        )
        child.started_at = time.monotonic()
        child.pump = asyncio.create_task(self._pump(child), name=f"log-{child.spec.name}")

    async def _pump(self, child: _Child) -> None:
        assert child.process is not None and child.process.stdout is not None
        prefix = f"[{child.spec.name}] "
        async for raw in child.process.stdout:
            line = raw.decode(errors="replace").rstrip()
            print(prefix + line, file=self._stream, flush=True)

    async def _wait_up(self, child: _Child) -> None:
        spec = child.spec
        deadline = time.monotonic() + spec.start_timeout_s
        async with httpx.AsyncClient(timeout=2.0) as client:
            while time.monotonic() < deadline:
                if child.process is not None and child.process.returncode is not None:
                    raise RuntimeError(f"{spec.name} exited with status {child.process.returncode} while starting")
                if spec.health_url:
                    with contextlib.suppress(httpx.HTTPError):
                        if (await client.get(spec.health_url)).status_code == 200:
                            return
                elif spec.tcp_port:
                    try:
                        _, writer = await asyncio.open_connection("127.0.0.1", spec.tcp_port)
                        writer.close()
                        return
                    except OSError:
                        pass
                else:
                    return
                await asyncio.sleep(0.2)
        raise TimeoutError(f"{spec.name} did not come up within {spec.start_timeout_s:.0f} s")

    async def start(self) -> None:
        """Start children in the given order, each only once the previous one is up."""
        for child in self._children:
            await self._spawn(child)
            await self._wait_up(child)
            logger.warning("%s is up (pid %s)", child.spec.name, child.process.pid if child.process else "?")
        self._watch = asyncio.create_task(self._watchdog(), name="supervisor-watchdog")

    async def _watchdog(self) -> None:
        while not self._stopping.is_set():
            for child in self._children:
                proc = child.process
                if proc is None or proc.returncode is None:
                    continue
                self.crashes.append((child.spec.name, proc.returncode))
                if child.restarts >= self._max_restarts:
                    logger.error("%s exited with %s and was restarted %d times: giving up", child.spec.name,
                                 proc.returncode, child.restarts)
                    child.process = None
                    continue
                delay = min(30.0, 0.5 * 2**child.restarts)
                logger.error("%s exited with status %s; restarting in %.1f s", child.spec.name, proc.returncode, delay)
                child.restarts += 1
                child.process = None
                await asyncio.sleep(delay)
                if not self._stopping.is_set():
                    await self._spawn(child)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._stopping.wait(), 0.5)

    async def stop(self) -> None:
        """Stop every child, last started first."""
        self._stopping.set()
        if self._watch is not None:
            self._watch.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._watch
        for child in reversed(self._children):
            proc = child.process
            if proc is None or proc.returncode is not None:
                continue
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)
            try:
                await asyncio.wait_for(proc.wait(), self._grace_s)
            except TimeoutError:
                logger.error("%s ignored SIGTERM for %.0f s: killing it", child.spec.name, self._grace_s)
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
                await proc.wait()
        for child in self._children:
            if child.pump is not None:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(child.pump, 2.0)

    def alive(self) -> dict[str, bool]:
        return {c.spec.name: c.process is not None and c.process.returncode is None for c in self._children}

    def pid(self, name: str) -> int | None:
        for child in self._children:
            if child.spec.name == name and child.process is not None:
                return child.process.pid
        return None
