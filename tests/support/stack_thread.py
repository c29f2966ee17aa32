"""A whole site under the supervisor on its own event loop and thread, so e2e tests can be plain
blocking code (the fault matrix) or use Playwright's sync API (the dashboard)."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Sequence
from pathlib import Path

from services.site.supervisor import ChildSpec, Supervisor

__all__ = ["StackThread"]


class StackThread:
    def __init__(self, specs: Sequence[ChildSpec], log: Path, *, max_restarts: int = 5) -> None:
        self.specs = specs
        self.log_path = log
        self.max_restarts = max_restarts
        self.supervisor: Supervisor | None = None
        self.started = threading.Event()
        self.error: BaseException | None = None
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="stack", daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        finally:
            self._loop.close()

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        with open(self.log_path, "w") as log:
            self.supervisor = Supervisor(self.specs, stream=log, max_restarts=self.max_restarts)
            try:
                await self.supervisor.start()
                self.started.set()
                await self._stop.wait()
            except BaseException as exc:
                self.error = exc
                self.started.set()
            finally:
                await self.supervisor.stop()

    def start(self) -> None:
        self._thread.start()
        self.started.wait(600)
        if self.error is not None:
            raise RuntimeError(f"the stack did not come up: {self.error}") from self.error

    def stop(self) -> None:
        if self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(60)

    def pid(self, name: str) -> int | None:
        assert self.supervisor is not None
        return self.supervisor.pid(name)

    def alive(self, name: str) -> bool:
        assert self.supervisor is not None
        return self.supervisor.alive().get(name, False)
