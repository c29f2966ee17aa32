"""Child-process supervisor for `leafgrasp up`: start in order, prefix logs, restart crashes, stop cleanly.

Each child is one service process (`python -m services.<name>` or the router). A child that
exits while the stack runs is reported and restarted with exponential backoff (bounded); Ctrl-C
or SIGTERM stops every child: SIGTERM first, SIGKILL after a grace period.

A child's output comes through a pipe the supervisor owns and closes itself once the child is
gone (after a short drain), not when the pipe reaches end of file: whatever a child spawned
inherits that pipe (the sim's read-ahead render worker, multiprocessing's resource tracker) and
may hold it open after the child exits. Waiting for that end of file left the pipe and its
transport open for ever (an "unclosed file" warning at some later garbage collection), and on
Python 3.11 an asyncio `Process.wait()` with pipes does not return before they close, so a child
that had exited at SIGTERM was reported as ignoring it and "killed" after the grace period.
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


# How long a gone child's output may still drain before its pipe is closed: what it wrote before
# exiting is read at once; only a pipe held by something it spawned waits this long.
_DRAIN_S = 2.0


@dataclass
class _Output:
    """One child process's output: the pipe's read transport and the task that copies its lines."""

    transport: asyncio.ReadTransport
    pump: asyncio.Task[None]


@dataclass
class _Child:
    spec: ChildSpec
    process: asyncio.subprocess.Process | None = None
    restarts: int = 0
    started_at: float = 0.0
    output: _Output | None = None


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
        loop = asyncio.get_running_loop()
        read_fd, write_fd = os.pipe()
        pipe = open(read_fd, "rb", buffering=0)  # noqa: SIM115 - the transport below owns it, `_close_output` closes it
        try:
            try:
                child.process = await asyncio.create_subprocess_exec(
                    *child.spec.argv, env=env, stdout=write_fd, stderr=asyncio.subprocess.STDOUT,
                    start_new_session=True,  # Ctrl-C reaches us, and we stop children in order
                )
            finally:
                os.close(write_fd)  # the child has its copy; ours would keep the pipe open for ever
            reader = asyncio.StreamReader()
            transport, _ = await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), pipe)
        except BaseException:
            pipe.close()
            raise
        child.started_at = time.monotonic()
        pump = asyncio.create_task(self._pump(child.spec.name, reader), name=f"log-{child.spec.name}")
        child.output = _Output(transport, pump)

    async def _pump(self, name: str, reader: asyncio.StreamReader) -> None:
        prefix = f"[{name}] "
        async for raw in reader:
            line = raw.decode(errors="replace").rstrip()
            print(prefix + line, file=self._stream, flush=True)

    @staticmethod
    async def _close_output(output: _Output | None, drain_s: float = _DRAIN_S) -> None:
        """Once its process is gone: copy what is left of its output (up to `drain_s`), then close the pipe."""
        if output is None:
            return
        try:
            await asyncio.wait({output.pump}, timeout=drain_s)  # never cancels the pump
        finally:  # a stop that cancels this waiter still closes the pipe
            output.transport.close()  # whatever holds the other end: the pump now reads end of file
        await asyncio.wait({output.pump}, timeout=drain_s)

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
                    await self._close_output(child.output)
                    child.output = None
                    continue
                delay = min(30.0, 0.5 * 2**child.restarts)
                logger.error("%s exited with status %s; restarting in %.1f s", child.spec.name, proc.returncode, delay)
                child.restarts += 1
                child.process = None
                started = time.monotonic()
                # Closed within the restart delay; detached only once closed (a stop may cancel this).
                await self._close_output(child.output, min(_DRAIN_S, delay))
                child.output = None
                await asyncio.sleep(max(0.0, delay - (time.monotonic() - started)))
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
        outputs = [child.output for child in self._children]
        for child in self._children:
            child.output = None
        await asyncio.gather(*(self._close_output(output) for output in outputs))

    def alive(self) -> dict[str, bool]:
        return {c.spec.name: c.process is not None and c.process.returncode is None for c in self._children}

    def pid(self, name: str) -> int | None:
        for child in self._children:
            if child.spec.name == name and child.process is not None:
                return child.process.pid
        return None
