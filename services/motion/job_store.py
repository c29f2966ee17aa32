"""Sampling jobs in SQLite (WAL) under the motion service's data directory.

A restarted service still answers ``GET /v1/jobs/{id}`` for old jobs; jobs it finds unfinished
(queued or running when the previous process ended) are failed with a reason at start-up rather
than resumed — the machine's state after a crash is unknown. Idempotency keys are stored with a
hash of the request body, so a replayed POST finds its job across restarts too.

An update the disk refuses (full, read-only) is kept in memory, answered from there and
written by the next write that succeeds (`writable` is false meanwhile; readiness shows it): a
job's cycles and its final status are never lost to a full disk, and a job never stays
``running`` in the API because its last write failed.

Blocking (sqlite3): the service calls it through `asyncio.to_thread`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import sqlite3
import threading
from datetime import UTC, datetime
from pathlib import Path

from services.motion.records import JobRecord
from shared.errors import Conflict, DependencyUnavailable
from shared.sqlite import open_wal

__all__ = ["JobStore", "request_hash"]

log = logging.getLogger(__name__)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT NOT NULL UNIQUE,
    idempotency_key TEXT UNIQUE,
    request_hash TEXT,
    status TEXT NOT NULL,
    record TEXT NOT NULL,
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL
);
"""


def request_hash(body: object) -> str:
    """A stable hash of a request body (canonical JSON)."""
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


class JobStore:
    def __init__(self, path: Path, *, db: sqlite3.Connection | None = None) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._db = db if db is not None else open_wal(self.path)
        self._db.executescript(_SCHEMA)
        self._unwritten: dict[str, JobRecord] = {}  # job_id → the update the disk refused
        self.last_write_error: str | None = None

    @property
    def writable(self) -> bool:
        return not self._unwritten

    def _write_locked(self, job: JobRecord) -> None:
        self._db.execute(
            "UPDATE jobs SET status = ?, record = ?, updated_at = ? WHERE job_id = ?",
            (job.status, job.model_dump_json(), datetime.now(UTC).isoformat(), job.job_id),
        )

    def _flush_locked(self) -> None:
        for job_id in list(self._unwritten):
            self._write_locked(self._unwritten[job_id])
            del self._unwritten[job_id]
            if self.last_write_error is not None:
                log.warning("job store: job %s written after waiting in memory", job_id)
        if self.last_write_error is not None:
            log.warning("job store writable again (was: %s)", self.last_write_error)
        self.last_write_error = None

    def flush(self) -> bool:
        """Write what waits in memory; True when nothing waits any more."""
        with self._lock:
            try:
                self._flush_locked()
            except sqlite3.Error as exc:
                self.last_write_error = f"{type(exc).__name__}: {exc}"
        return self.writable

    def close(self) -> None:
        with self._lock:
            try:
                self._flush_locked()
            except sqlite3.Error as exc:
                log.error("job store closing with %d unwritten update(s): %s", len(self._unwritten), exc)
            self._db.close()

    def insert(self, job: JobRecord, *, idempotency_key: str | None = None, body_hash: str | None = None) -> None:
        now = datetime.now(UTC).isoformat()
        with self._lock:
            try:
                self._db.execute(
                    "INSERT INTO jobs (job_id, idempotency_key, request_hash, status, record, created_at, updated_at)"
                    " VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (job.job_id, idempotency_key, body_hash, job.status, job.model_dump_json(), now, now),
                )
            except sqlite3.IntegrityError as exc:
                raise Conflict(f"job {job.job_id} or its idempotency key exists already", code="idempotency_conflict") from exc
            except sqlite3.Error as exc:
                # A new job is refused, not kept in memory: nothing is lost, the caller retries.
                raise DependencyUnavailable(
                    f"the job store cannot write ({exc}); the job was not queued", code="store_unwritable"
                ) from exc

    def update(self, job: JobRecord) -> None:
        """Write `job`; when the disk refuses, keep it in memory (never raises for that)."""
        with self._lock:
            self._unwritten[job.job_id] = job.model_copy(deep=True)
            try:
                self._flush_locked()
            except sqlite3.Error as exc:
                if self.last_write_error is None:
                    log.error("job store write failed (%s); job updates wait in memory", exc)
                self.last_write_error = f"{type(exc).__name__}: {exc}"

    def get(self, job_id: str) -> JobRecord | None:
        with self._lock:
            waiting = self._unwritten.get(job_id)
            if waiting is not None:
                return waiting.model_copy(deep=True)
            row = self._db.execute("SELECT record FROM jobs WHERE job_id = ?", (job_id,)).fetchone()
        return None if row is None else JobRecord.model_validate_json(row[0])

    def by_idempotency_key(self, key: str) -> tuple[JobRecord, str | None] | None:
        with self._lock:
            row = self._db.execute(
                "SELECT record, request_hash FROM jobs WHERE idempotency_key = ?", (key,)
            ).fetchone()
        return None if row is None else (JobRecord.model_validate_json(row[0]), row[1])

    def recent(self, limit: int = 50) -> list[JobRecord]:
        with self._lock:
            rows = self._db.execute("SELECT record FROM jobs ORDER BY seq DESC LIMIT ?", (limit,)).fetchall()
            jobs = [JobRecord.model_validate_json(r[0]) for r in rows]
            return [self._unwritten.get(j.job_id, j).model_copy(deep=True) for j in jobs]

    def fail_unfinished(self, reason: str) -> list[str]:
        """Fail every job a previous process left queued or running; returns their ids."""
        with self._lock:
            rows = self._db.execute(
                "SELECT record FROM jobs WHERE status IN ('queued', 'running')"
            ).fetchall()
        failed = []
        for (text,) in rows:
            job = JobRecord.model_validate_json(text)
            job.status, job.reason, job.finished_at = "failed", reason, datetime.now(UTC)
            self.update(job)
            failed.append(job.job_id)
        return failed
