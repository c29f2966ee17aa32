"""Where grasp outcomes go once a cycle ends: an interface, an in-memory list and a JSONL file.

Zenoh drops puts made while the router is away (PLATFORM.md), so the JSONL log is the local
durable record; with Zenoh configured the service adds the outbox (`outbox.py`), from which its
Zenoh node delivers every outcome to grasp until grasp confirms it.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Iterable
from pathlib import Path

from shared.messages import GraspOutcome

__all__ = ["OutcomeSink", "MemoryOutcomeSink", "JsonlOutcomeSink", "FanoutOutcomeSink"]

log = logging.getLogger(__name__)


class OutcomeSink(ABC):
    @abstractmethod
    async def emit(self, outcome: GraspOutcome) -> None:
        """Record one outcome; must not block the event loop."""

    async def aclose(self) -> None:
        """Flush and release; the default holds nothing."""
        return None


class MemoryOutcomeSink(OutcomeSink):
    """The latest `maxlen` outcomes, for tests and the service's own inspection."""

    def __init__(self, maxlen: int = 10_000) -> None:
        self._items: deque[GraspOutcome] = deque(maxlen=maxlen)
        self._lock = threading.Lock()

    async def emit(self, outcome: GraspOutcome) -> None:
        with self._lock:
            self._items.append(outcome)

    @property
    def outcomes(self) -> list[GraspOutcome]:
        with self._lock:
            return list(self._items)


class JsonlOutcomeSink(OutcomeSink):
    """One JSON line per outcome, appended and flushed to the OS before `emit` returns."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()

    def _append(self, line: str) -> None:
        with self._lock:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a", encoding="utf-8") as fh:
                fh.write(line + "\n")
                fh.flush()

    async def emit(self, outcome: GraspOutcome) -> None:
        await asyncio.to_thread(self._append, outcome.model_dump_json())

    def read(self) -> list[GraspOutcome]:
        if not self.path.exists():
            return []
        with self._lock:
            lines = self.path.read_text(encoding="utf-8").splitlines()
        return [GraspOutcome.model_validate_json(line) for line in lines if line.strip()]


class FanoutOutcomeSink(OutcomeSink):
    """Every outcome to every sink; one sink failing is logged and does not stop the others."""

    def __init__(self, sinks: Iterable[OutcomeSink]) -> None:
        self.sinks = list(sinks)

    async def emit(self, outcome: GraspOutcome) -> None:
        for sink in self.sinks:
            try:
                await sink.emit(outcome)
            except Exception:
                log.exception("outcome sink %s failed on outcome %s", type(sink).__name__, outcome.outcome_id)

    async def aclose(self) -> None:
        for sink in self.sinks:
            await sink.aclose()
