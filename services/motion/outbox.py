"""Grasp outcomes waiting for grasp's acknowledgement, kept in SQLite so that a restart loses none.

The outbox is one of the motion service's outcome sinks: a finished cycle's outcome is stored
here before anything is sent. The motion Zenoh node (`zenoh_node.py`) delivers what is pending
and deletes each row once grasp's ``…/grasp/outcome`` queryable has answered (it answers only
after storing the outcome): Zenoh loses puts while the router is away, never the outbox.

A row grasp *refuses* (an error reply) `max_refusals` times is dead-lettered: kept, no longer
sent, counted in `counts()` / ``GET /v1/outbox`` / the metrics. A row that merely timed out
(grasp or the router away) is never dead-lettered: it waits, with backoff, like every other.
When the disk refuses a write (full, read-only) the outcome waits in memory, `writable` turns
false (readiness says so) and every later call tries to write it again: no outcome is lost.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import sqlite3
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from services.motion.outcome_sink import OutcomeSink
from shared.messages import GraspOutcome
from shared.sqlite import open_wal
from shared.wire import encode

__all__ = ["DeadLetter", "OutcomeOutbox"]

log = logging.getLogger(__name__)

_SCHEMA = (
    "CREATE TABLE IF NOT EXISTS outbox (outcome_id TEXT PRIMARY KEY, body BLOB NOT NULL, delivered_at REAL, "
    "refusals INTEGER NOT NULL DEFAULT 0, last_error TEXT, dead_at REAL)"
)
# Outboxes written before dead letters existed have only the first three columns.
_MIGRATIONS = {
    "refusals": "ALTER TABLE outbox ADD COLUMN refusals INTEGER NOT NULL DEFAULT 0",
    "last_error": "ALTER TABLE outbox ADD COLUMN last_error TEXT",
    "dead_at": "ALTER TABLE outbox ADD COLUMN dead_at REAL",
}


@dataclass(frozen=True)
class DeadLetter:
    outcome_id: str
    refusals: int
    last_error: str | None
    dead_at: float | None  # wall time (for people reading it), seconds since the epoch


class OutcomeOutbox(OutcomeSink):
    """Encoded outcomes (the wire format grasp receives) until grasp confirms them.

    `emit` is called on the event loop and stores through a worker thread; `pending`,
    `confirm`, `refused` and `counts` block (SQLite) and are called through `asyncio.to_thread`.
    `wakeup` is set when an outcome arrives so the deliverer need not poll. `db` is the SQLite
    connection to use (tests hand in one whose writes fail); by default `path` is opened.
    """

    def __init__(self, path: Path, *, max_refusals: int = 5, db: sqlite3.Connection | None = None) -> None:
        # FULL: an outcome acknowledged to the job must survive a power cut, not only a crash.
        self._db = db if db is not None else open_wal(path, synchronous="FULL")
        self._db.execute(_SCHEMA)
        columns = {str(r[1]) for r in self._db.execute("PRAGMA table_info(outbox)")}
        for column, ddl in _MIGRATIONS.items():
            if column not in columns:
                self._db.execute(ddl)
        self.max_refusals = max_refusals
        self._lock = threading.Lock()
        # Outcomes the disk refused, oldest first, until they can be written.
        self._unwritten: OrderedDict[str, bytes] = OrderedDict()
        self.last_write_error: str | None = None
        self.wakeup = asyncio.Event()
        with self._lock:
            self._try(lambda: self._db.execute("DELETE FROM outbox WHERE delivered_at IS NOT NULL"))

    @property
    def writable(self) -> bool:
        """False while an outcome waits in memory because the disk refused it."""
        return not self._unwritten and self.last_write_error is None

    def _try(self, write: Callable[[], object]) -> bool:
        """Run a write (caller holds the lock); False, remembered, when the disk refuses it."""
        try:
            write()
        except sqlite3.Error as exc:
            if self.last_write_error is None:
                log.error("outbox write failed (%s); outcomes wait in memory until it can be written", exc)
            self.last_write_error = f"{type(exc).__name__}: {exc}"
            return False
        return True

    def _probe_locked(self) -> bool:
        """Can the file grow by a page again? (A DELETE succeeds on a full disk; only a write
        that needs a new page tells.) Rolled back: the probe leaves nothing behind."""
        try:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.execute("CREATE TABLE IF NOT EXISTS outbox_probe (b BLOB)")
                self._db.execute("INSERT INTO outbox_probe VALUES (zeroblob(16384))")
            finally:
                self._db.execute("ROLLBACK")
        except sqlite3.Error as exc:
            self.last_write_error = f"{type(exc).__name__}: {exc}"
            return False
        return True

    def _flush_locked(self) -> None:
        if self.last_write_error is not None and not self._unwritten and not self._probe_locked():
            return
        while self._unwritten:
            outcome_id, body = next(iter(self._unwritten.items()))
            ok = self._try(
                functools.partial(
                    self._db.execute, "INSERT OR IGNORE INTO outbox (outcome_id, body) VALUES (?, ?)", (outcome_id, body)
                )
            )
            if not ok:
                return
            del self._unwritten[outcome_id]
            if self.last_write_error is not None:
                log.warning("outbox: outcome %s written after waiting in memory", outcome_id)
        if self.last_write_error is not None:
            log.warning("outbox writable again (was: %s)", self.last_write_error)
        self.last_write_error = None

    def _insert(self, outcome_id: str, body: bytes) -> None:
        with self._lock:
            self._unwritten[outcome_id] = body
            self._flush_locked()

    def flush(self) -> bool:
        """Write what waits in memory; True when nothing waits and the disk takes writes."""
        with self._lock:
            self._flush_locked()
            return self.writable

    async def emit(self, outcome: GraspOutcome) -> None:
        await asyncio.to_thread(self._insert, outcome.outcome_id, encode(outcome))
        self.wakeup.set()

    def pending(self, limit: int = 64) -> list[tuple[str, bytes]]:
        """Outcomes to deliver, oldest first: (outcome_id, encoded body); dead letters excluded,
        those still in memory included (delivering them does not need the disk)."""
        with self._lock:
            self._flush_locked()
            rows = self._db.execute(
                "SELECT outcome_id, body FROM outbox WHERE delivered_at IS NULL AND dead_at IS NULL "
                "ORDER BY rowid LIMIT ?",
                (limit,),
            ).fetchall()
            found = [(str(r[0]), bytes(r[1])) for r in rows]
            found += list(self._unwritten.items())[: max(0, limit - len(found))]
        return found

    def confirm(self, outcome_id: str) -> None:
        """Grasp stored it: the row goes (delivered rows are not kept)."""
        with self._lock:
            self._unwritten.pop(outcome_id, None)
            self._try(lambda: self._db.execute("DELETE FROM outbox WHERE outcome_id = ?", (outcome_id,)))

    mark_delivered = confirm

    def refused(self, outcome_id: str, error: str) -> bool:
        """Grasp answered with an error; True when this made the row a dead letter."""
        with self._lock:
            self._flush_locked()
            row = self._db.execute("SELECT refusals FROM outbox WHERE outcome_id = ?", (outcome_id,)).fetchone()
            if row is None:
                return False
            refusals = int(row[0]) + 1
            dead = refusals >= self.max_refusals
            self._try(
                lambda: self._db.execute(
                    "UPDATE outbox SET refusals = ?, last_error = ?, dead_at = ? WHERE outcome_id = ?",
                    (refusals, error[:500], time.time() if dead else None, outcome_id),
                )
            )
        if dead:
            log.error("outbox: outcome %s dead-lettered after %d refusals: %s", outcome_id, refusals, error)
        return dead

    def dead_letters(self, limit: int = 100) -> list[DeadLetter]:
        with self._lock:
            rows = self._db.execute(
                "SELECT outcome_id, refusals, last_error, dead_at FROM outbox WHERE dead_at IS NOT NULL "
                "ORDER BY rowid LIMIT ?",
                (limit,),
            ).fetchall()
        return [DeadLetter(str(r[0]), int(r[1]), r[2], r[3]) for r in rows]

    def counts(self) -> dict[str, int]:
        """pending (stored, to send), dead (refused for good), unwritten (in memory: disk refused)."""
        with self._lock:
            pending, dead = self._db.execute(
                "SELECT COALESCE(SUM(dead_at IS NULL), 0), COALESCE(SUM(dead_at IS NOT NULL), 0) FROM outbox"
            ).fetchone()
            unwritten = len(self._unwritten)
        return {"pending": int(pending) + unwritten, "dead": int(dead), "unwritten": unwritten}

    async def aclose(self) -> None:
        with self._lock:
            if self._unwritten:
                self._flush_locked()
            if self._unwritten:
                log.error(
                    "outbox closing with %d outcome(s) the disk refused (%s); see outcomes.jsonl",
                    len(self._unwritten), self.last_write_error,
                )
            self._db.close()
