"""Grasp outcomes waiting for grasp's acknowledgement, kept in SQLite so that a restart loses none.

The outbox is one of the motion service's outcome sinks: a finished cycle's outcome is stored
here before anything is sent. The motion Zenoh node (`zenoh_node.py`) delivers what is pending
and marks it delivered once grasp's ``…/grasp/outcome`` queryable has answered (it answers
only after storing the outcome): Zenoh loses puts while the router is away, never the outbox.
"""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path

from services.motion.outcome_sink import OutcomeSink
from shared.messages import GraspOutcome
from shared.sqlite import open_wal
from shared.wire import encode

__all__ = ["OutcomeOutbox"]

_SCHEMA = "CREATE TABLE IF NOT EXISTS outbox (outcome_id TEXT PRIMARY KEY, body BLOB NOT NULL, delivered_at REAL)"


class OutcomeOutbox(OutcomeSink):
    """Encoded outcomes (the wire format grasp receives) with the time each was delivered.

    `emit` is called on the event loop and stores through a worker thread; `pending`,
    `mark_delivered` and `counts` block (SQLite) and are called through `asyncio.to_thread`.
    `wakeup` is set when an outcome arrives so the deliverer need not poll.
    """

    def __init__(self, path: Path) -> None:
        # FULL: an outcome acknowledged to the job must survive a power cut, not only a crash.
        self._db = open_wal(path, synchronous="FULL")
        self._db.execute(_SCHEMA)
        self._lock = threading.Lock()
        self.wakeup = asyncio.Event()

    def _insert(self, outcome_id: str, body: bytes) -> None:
        with self._lock:
            self._db.execute("INSERT OR IGNORE INTO outbox (outcome_id, body) VALUES (?, ?)", (outcome_id, body))

    async def emit(self, outcome: GraspOutcome) -> None:
        await asyncio.to_thread(self._insert, outcome.outcome_id, encode(outcome))
        self.wakeup.set()

    def pending(self, limit: int = 64) -> list[tuple[str, bytes]]:
        """Undelivered outcomes, oldest first: (outcome_id, encoded body)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT outcome_id, body FROM outbox WHERE delivered_at IS NULL ORDER BY rowid LIMIT ?", (limit,)
            ).fetchall()
        return [(str(r[0]), bytes(r[1])) for r in rows]

    def mark_delivered(self, outcome_id: str) -> None:
        with self._lock:
            self._db.execute("UPDATE outbox SET delivered_at = ? WHERE outcome_id = ?", (time.time(), outcome_id))

    def counts(self) -> dict[str, int]:
        with self._lock:
            total, pending = self._db.execute("SELECT COUNT(*), SUM(delivered_at IS NULL) FROM outbox").fetchone()
        return {"total": int(total or 0), "pending": int(pending or 0)}

    async def aclose(self) -> None:
        with self._lock:
            self._db.close()
