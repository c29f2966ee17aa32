"""Fixtures for tests against real processes: a Zenoh router subprocess and client sessions.

``zenoh_router`` gives a fresh router's endpoint per test; ``zenoh_router_proc`` gives the
process handle (``kill()``, ``start()``, ``restart()``) for tests that take the router away;
``zenoh_session()`` opens client sessions that are closed after the test.
"""

from __future__ import annotations

import collections
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from shared.zenoh_io.session import client_config, open_session

REPO_ROOT = Path(__file__).resolve().parents[2]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        port: int = sock.getsockname()[1]
        return port


class RouterProcess:
    """``python -m shared.router`` on a fixed endpoint, startable again after a kill."""

    def __init__(self, port: int, host: str = "127.0.0.1", extra_args: tuple[str, ...] = ()) -> None:
        self.endpoint = f"tcp/{host}:{port}"
        self.extra_args = extra_args  # e.g. ("--auth-dir", DIR): a locked-down router
        self.proc: subprocess.Popen[str] | None = None
        self.output: collections.deque[str] = collections.deque(maxlen=200)
        self._drainer: threading.Thread | None = None

    def _drain(self, proc: subprocess.Popen[str], ready: threading.Event) -> None:
        # Keep reading so that the pipe never fills up and blocks the router.
        assert proc.stdout is not None
        for line in proc.stdout:
            self.output.append(line.rstrip())
            if line.startswith("router listening on"):
                ready.set()

    def start(self, timeout_s: float = 20.0) -> None:
        """Start the router and return once it prints that it listens."""
        if self.proc is not None and self.proc.poll() is None:
            raise RuntimeError(f"router on {self.endpoint} is already running")
        ready = threading.Event()
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "shared.router", "--listen", self.endpoint, *self.extra_args],
            cwd=REPO_ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self._drainer = threading.Thread(
            target=self._drain, args=(self.proc, ready), name="router output", daemon=True
        )
        self._drainer.start()
        deadline = time.monotonic() + timeout_s
        while not ready.wait(0.05):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(f"router on {self.endpoint} did not start:\n" + "\n".join(self.output))

    def kill(self) -> None:
        """SIGKILL: the router vanishes as in a crash (no goodbye to its clients)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self._reap()

    def _reap(self) -> None:
        # The pipe ends with the process; close it once drained (an open one is a ResourceWarning).
        if self._drainer is not None:
            self._drainer.join(5)
            self._drainer = None
        if self.proc is not None and self.proc.stdout is not None:
            self.proc.stdout.close()

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGTERM, then SIGKILL if it does not exit within `timeout_s`."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        self._reap()

    def restart(self, timeout_s: float = 20.0) -> None:
        """Kill the router and start a new one on the same endpoint."""
        self.kill()
        self.start(timeout_s)


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture
def zenoh_router_proc() -> Iterator[RouterProcess]:
    router = RouterProcess(free_port())
    router.start()
    try:
        yield router
    finally:
        router.kill()


@pytest.fixture
def zenoh_router(zenoh_router_proc: RouterProcess) -> str:
    """The endpoint of a router that lives for this test, e.g. ``tcp/127.0.0.1:41234``."""
    return zenoh_router_proc.endpoint


@pytest.fixture
def zenoh_session(zenoh_router: str) -> Iterator[Callable[[], zenoh.Session]]:
    """A factory of client sessions on this test's router; all are closed after the test."""
    sessions: list[zenoh.Session] = []

    def open_client() -> zenoh.Session:
        session = open_session(client_config(zenoh_router, connect_timeout_ms=10_000), attempts=2)
        sessions.append(session)
        return session

    yield open_client
    for session in sessions:
        session.close()  # type: ignore[no-untyped-call]
