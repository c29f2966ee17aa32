"""The grasp service's durable sample log (SQLite, WAL): plans, their candidates' patches, outcomes.

Every plan's candidates are logged with their 9×32×32 float32 patches under stable sample ids
``<gantry>/<plan_id>/<candidate index>``. They wait in ``candidates`` until motion's
GraspOutcome for the plan arrives (``…/motion/outcome``, joined by plan_id, in either order):

- ``held`` → the chosen candidate gets label 1, ``empty`` → label 0; the plan's other
  candidates move along without a label (they were not tried);
- ``fault`` / ``no_target`` say nothing about the grasp point: the plan's candidates stay
  unlabelled and are never offered;

A plan with a ``held``/``empty`` outcome moves into ``samples``, whose INTEGER PRIMARY KEY
AUTOINCREMENT ``cursor`` is the position in the trainer's feed: it only grows (never reused after
pruning), and a sample gets it when it becomes labelled, so a late outcome is never behind a
trainer that already paged past its plan. `batch` pages that feed (``after``/``limit``) and
returns only labelled samples unless asked for all (the trainer wants outcome labels; the
unlabelled neighbours of a tried candidate are there for teacher relabelling).

A sample stays until the trainer acknowledges its cursor (SampleAck) *and* the retention has
passed; candidates that never got a usable outcome are dropped after `pending_retention_s`.
That pending age is measured on a clock that cannot jump (`monotonic`, within this process): a
wall-clock step (NTP, a dead RTC battery) never prunes candidates still waiting for their
outcome, and after a restart every pending plan's age starts again from zero (kept longer,
never dropped early). The acknowledged samples' retention stays on wall time: the trainer has
those already, so a jump costs nothing there.
Thread-safe (one connection, one lock); every method blocks on disk: call from a worker thread.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from shared.errors import BadInput
from shared.messages import GraspOutcome, OutcomeKind, SampleRecord
from shared.patch_spec import PATCH_CHANNELS, PATCH_SIZE_PX, SCORE_MAPS_VERSION
from shared.plan import GraspPlan
from shared.sqlite import open_wal

__all__ = ["LABELS", "LoggedCandidate", "PruneResult", "SampleLog", "SampleLogStats", "sample_id"]

log = logging.getLogger(__name__)

PATCH_SHAPE = (len(PATCH_CHANNELS), PATCH_SIZE_PX, PATCH_SIZE_PX)
_PATCH_BYTES = int(np.prod(PATCH_SHAPE)) * 4
# Outcome → label of the chosen candidate; outcomes not listed give no label.
LABELS: dict[str, int] = {"held": 1, "empty": 0}
# 2: candidates and samples record the score maps version of their patch (1 before the column).
# 3: candidates and samples record whether validation passed them and the probability the plan's
#    policy had of executing them (exploration, issue 11); samples the outcome's reason.
# 4: plans, candidates, samples and outcomes record the plant (the plan's, else the outcome's), so
#    the trainer splits by plant, not by camera frame: two frames of one plant on both sides of a
#    split would leak (issue 11). Rows from before say NULL: the trainer falls back to the scene.
_SCHEMA_VERSION = 4
_ADDED_COLUMNS = {"plans": ("plant_id TEXT",),
                  "candidates": ("maps_version INTEGER NOT NULL DEFAULT 1", "validated INTEGER", "propensity REAL",
                                 "plant_id TEXT"),
                  "samples": ("maps_version INTEGER NOT NULL DEFAULT 1", "validated INTEGER", "propensity REAL",
                              "reason TEXT", "plant_id TEXT"),
                  "outcomes": ("plant_id TEXT",)}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS plans (
    plan_id TEXT PRIMARY KEY,
    scene_id TEXT NOT NULL,
    cycle_id TEXT,
    status TEXT NOT NULL,
    chosen_index INTEGER,
    created_at REAL NOT NULL,
    plan_json TEXT NOT NULL,
    plant_id TEXT
);
CREATE INDEX IF NOT EXISTS plans_created ON plans(created_at);
CREATE TABLE IF NOT EXISTS candidates (
    sample_id TEXT PRIMARY KEY,
    plan_id TEXT NOT NULL,
    scene_id TEXT NOT NULL,
    candidate_index INTEGER NOT NULL,
    chosen INTEGER NOT NULL,
    geometric REAL NOT NULL,
    cnn REAL,
    valid_depth_fraction REAL NOT NULL,
    created_at REAL NOT NULL,
    patch BLOB NOT NULL,
    maps_version INTEGER NOT NULL DEFAULT 1,
    validated INTEGER,
    propensity REAL,
    plant_id TEXT
);
CREATE INDEX IF NOT EXISTS candidates_plan ON candidates(plan_id);
CREATE INDEX IF NOT EXISTS candidates_created ON candidates(created_at);
CREATE TABLE IF NOT EXISTS samples (
    cursor INTEGER PRIMARY KEY AUTOINCREMENT,
    sample_id TEXT NOT NULL UNIQUE,
    plan_id TEXT NOT NULL,
    scene_id TEXT NOT NULL,
    candidate_index INTEGER NOT NULL,
    chosen INTEGER NOT NULL,
    geometric REAL NOT NULL,
    cnn REAL,
    valid_depth_fraction REAL NOT NULL,
    created_at REAL NOT NULL,
    outcome TEXT NOT NULL,
    label INTEGER,
    labelled_at REAL NOT NULL,
    patch BLOB NOT NULL,
    maps_version INTEGER NOT NULL DEFAULT 1,
    validated INTEGER,
    propensity REAL,
    reason TEXT,
    plant_id TEXT
);
CREATE TABLE IF NOT EXISTS outcomes (
    plan_id TEXT PRIMARY KEY,
    outcome_id TEXT NOT NULL,
    cycle_id TEXT NOT NULL,
    outcome TEXT NOT NULL,
    reason TEXT,
    received_at REAL NOT NULL,
    plant_id TEXT
);
CREATE INDEX IF NOT EXISTS outcomes_received ON outcomes(received_at);
"""

_SAMPLE_COLUMNS = (
    "cursor, sample_id, plan_id, scene_id, candidate_index, chosen, geometric, cnn, "
    "valid_depth_fraction, created_at, outcome, label, patch, maps_version, validated, propensity, reason, plant_id"
)


def _plan_json(plan: GraspPlan) -> str:
    return json.dumps(plan.model_dump(mode="json"), separators=(",", ":"))


def sample_id(gantry_id: str, plan_id: str, index: int) -> str:
    return f"{gantry_id}/{plan_id}/{index}"


@dataclass(frozen=True, slots=True)
class LoggedCandidate:
    """What `record_plan` needs per candidate beyond the plan itself."""

    index: int
    geometric: float
    cnn: float | None
    valid_depth_fraction: float
    validated: bool | None = None
    propensity: float | None = None  # P(this candidate is executed) under the plan's policy


@dataclass(frozen=True, slots=True)
class SampleLogStats:
    """Counts and cursors of the log; also the body of the grasp service's ``GET /v1/samples/stats``."""

    plans: int
    pending_candidates: int
    samples: int
    labelled_samples: int
    max_cursor: int
    acked_cursor: int


@dataclass(frozen=True, slots=True)
class PruneResult:
    samples: int
    candidates: int
    plans: int
    outcomes: int


# A plan's candidates are ~37 KB each (9x32x32 float32 patches), 20 to a plan at most: a probe
# of twice that tells whether the next plan can be recorded.
_PROBE_BYTES = 2 * 1024 * 1024


def _ts(at: datetime) -> float:
    return at.timestamp()


class SampleLog:
    """One gantry's sample log in one SQLite file (created with its folder if missing)."""

    def __init__(
        self,
        path: Path,
        gantry_id: str,
        *,
        retention_s: float = 7 * 24 * 3600.0,
        pending_retention_s: float = 24 * 3600.0,
        clock: Any = time.time,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        self.gantry_id = gantry_id
        self.retention_s = float(retention_s)
        self.pending_retention_s = float(pending_retention_s)
        self._clock = clock
        self._monotonic = monotonic
        self._lock = threading.Lock()
        self.last_write_error: str | None = None
        # FULL: an acknowledged-or-not sample must survive a power cut, not only a crash.
        self._db = open_wal(self.path, synchronous="FULL", busy_timeout_s=10.0, foreign_keys=True)
        self._init_schema()
        # plan_id → monotonic time this process first saw it waiting (candidates or an early
        # outcome not yet joined): what pending ages are measured from.
        self._pending_since: dict[str, float] = {}
        with self._lock:
            now = self._monotonic()
            waiting = self._db.execute(
                "SELECT plan_id FROM candidates UNION SELECT plan_id FROM outcomes"
                " WHERE plan_id NOT IN (SELECT plan_id FROM samples)"
                " UNION SELECT plan_id FROM plans WHERE plan_id NOT IN (SELECT plan_id FROM samples)"
            ).fetchall()
            self._pending_since = {str(r[0]): now for r in waiting}

    # ---------------------------------------------------------------------------------------

    def _init_schema(self) -> None:
        with self._lock:
            # executescript commits on its own; the statements are idempotent.
            self._db.executescript(_SCHEMA)
            row = self._db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if row is None:
                self._db.execute("INSERT INTO meta(key, value) VALUES ('schema_version', ?)", (str(_SCHEMA_VERSION),))
                self._db.execute("INSERT OR IGNORE INTO meta(key, value) VALUES ('acked_cursor', '0')")
                self._db.execute("INSERT OR IGNORE INTO meta(key, value) VALUES ('gantry_id', ?)", (self.gantry_id,))
            elif int(row[0]) in (1, 2, 3):
                # Schema 1 logs hold version-1 patches: the column's default says so. Rows logged
                # before schema 3 know neither validation nor propensity, before 4 not the plant:
                # NULL says so.
                for table, columns in _ADDED_COLUMNS.items():
                    have = {r[1] for r in self._db.execute(f"PRAGMA table_info({table})").fetchall()}
                    for column in columns:
                        if column.split()[0] not in have:
                            self._db.execute(f"ALTER TABLE {table} ADD COLUMN {column}")
                self._db.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(_SCHEMA_VERSION),))
                log.warning("%s: sample log migrated to schema %d", self.path, _SCHEMA_VERSION)
            elif int(row[0]) != _SCHEMA_VERSION:
                raise BadInput(f"{self.path}: sample log schema {row[0]}, this code knows {_SCHEMA_VERSION}")
            owner = self._db.execute("SELECT value FROM meta WHERE key='gantry_id'").fetchone()
            if owner is not None and owner[0] != self.gantry_id:
                raise BadInput(
                    f"{self.path} is the sample log of gantry {owner[0]!r}, not {self.gantry_id!r}",
                    code="bad_config",
                )

    class _Tx:
        def __init__(self, db: sqlite3.Connection, owner: SampleLog) -> None:
            self.db = db
            self.owner = owner

        def __enter__(self) -> sqlite3.Connection:
            self.db.execute("BEGIN IMMEDIATE")
            return self.db

        def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
            try:
                if exc_type is None:
                    self.db.execute("COMMIT")
                elif self.db.in_transaction:  # SQLITE_FULL has rolled it back already
                    self.db.execute("ROLLBACK")
            except sqlite3.Error as commit_exc:
                self.owner.last_write_error = f"{type(commit_exc).__name__}: {commit_exc}"
                raise
            if exc_type is None:
                self.owner.last_write_error = None
            elif isinstance(exc, sqlite3.Error):
                # A full disk: the caller's write is refused (an outcome's delivery fails and
                # motion keeps it); readiness shows it until a write succeeds again.
                if self.owner.last_write_error is None:
                    log.error("%s: sample log write failed: %s", self.owner.path, exc)
                self.owner.last_write_error = f"{type(exc).__name__}: {exc}"

    def _tx(self) -> SampleLog._Tx:
        return SampleLog._Tx(self._db, self)

    @property
    def writable(self) -> bool:
        """False since a write failed (a full disk) until one succeeds: grasp's readiness."""
        return self.last_write_error is None

    def probe(self) -> bool:
        """While unwritable: can the log take a plan's write again? A write of `_PROBE_BYTES`,
        rolled back (it leaves nothing behind); True, and `writable` again, when it went through.
        (Reads and deletes succeed on a full disk: only growth tells; and a failed write leaves
        some WAL blocks behind, so a probe of a page or two passes where a plan's write fails.)
        Blocking."""
        if self.last_write_error is None:
            return True
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    self._db.execute("CREATE TABLE IF NOT EXISTS write_probe (b BLOB)")
                    self._db.execute("INSERT INTO write_probe VALUES (zeroblob(?))", (_PROBE_BYTES,))
                finally:
                    if self._db.in_transaction:
                        self._db.execute("ROLLBACK")
            except sqlite3.Error as exc:
                self.last_write_error = f"{type(exc).__name__}: {exc}"
                return False
            log.warning("%s: sample log writable again (was: %s)", self.path, self.last_write_error)
            self.last_write_error = None
            return True

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> SampleLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------------------------------
    # Writing

    def record_plan(
        self,
        plan: GraspPlan,
        patches: np.ndarray,
        candidates: Iterable[LoggedCandidate],
        chosen_index: int | None,
        *,
        created_at: datetime | None = None,
    ) -> int:
        """Log a plan and its candidates' patches ([K, 9, 32, 32] float32); returns K.

        Idempotent per plan_id. If the plan's outcome arrived first it is joined now.
        """
        if not plan.plan_id:
            raise BadInput("a logged plan needs a plan_id")
        patches = np.ascontiguousarray(patches, dtype=np.float32)
        cands = list(candidates)
        if patches.ndim != 4 or patches.shape[1:] != PATCH_SHAPE or patches.shape[0] != len(cands):
            raise BadInput(f"patches must be [{len(cands)}, 9, 32, 32] float32, got {list(patches.shape)}")
        now = _ts(created_at) if created_at is not None else self._clock()
        rows = [
            (
                sample_id(self.gantry_id, plan.plan_id, c.index),
                plan.plan_id,
                plan.scene,
                c.index,
                int(c.index == chosen_index),
                float(c.geometric),
                None if c.cnn is None else float(c.cnn),
                float(c.valid_depth_fraction),
                now,
                patches[k].tobytes(),
                SCORE_MAPS_VERSION,
                None if c.validated is None else int(c.validated),
                c.propensity,
                plan.plant_id,
            )
            for k, c in enumerate(cands)
        ]
        with self._lock, self._tx() as db:
            cur = db.execute(
                "INSERT OR IGNORE INTO plans(plan_id, scene_id, cycle_id, status, chosen_index, created_at, plan_json,"
                " plant_id) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (plan.plan_id, plan.scene, plan.cycle_id, plan.status, chosen_index, now, _plan_json(plan),
                 plan.plant_id),
            )
            if cur.rowcount == 0:
                return 0  # logged before
            self._pending_since.setdefault(plan.plan_id, self._monotonic())
            db.executemany(
                "INSERT OR IGNORE INTO candidates(sample_id, plan_id, scene_id, candidate_index, chosen, geometric,"
                " cnn, valid_depth_fraction, created_at, patch, maps_version, validated, propensity, plant_id)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                rows,
            )
            early = db.execute("SELECT outcome, reason, plant_id FROM outcomes WHERE plan_id = ?",
                               (plan.plan_id,)).fetchone()
            if early is not None:
                self._join(db, plan.plan_id, early[0], early[1], early[2])
        return len(rows)

    def record_outcome(self, outcome: GraspOutcome) -> int:
        """Join an outcome to its plan; returns how many samples became labelled (0 or 1).

        The first outcome of a plan wins; a repeat is ignored (logged when it disagrees).
        """
        if outcome.plan_id is None:
            return 0
        if outcome.gantry_id != self.gantry_id:
            log.warning("outcome %s is for gantry %s, not %s: ignored", outcome.outcome_id, outcome.gantry_id,
                        self.gantry_id)
            return 0
        with self._lock, self._tx() as db:
            known = db.execute("SELECT outcome FROM outcomes WHERE plan_id = ?", (outcome.plan_id,)).fetchone()
            if known is not None:
                if known[0] != outcome.outcome:
                    log.warning("plan %s already has outcome %s; %s (%s) ignored", outcome.plan_id, known[0],
                                outcome.outcome, outcome.outcome_id)
                return 0
            self._pending_since.setdefault(outcome.plan_id, self._monotonic())
            db.execute(
                "INSERT INTO outcomes(plan_id, outcome_id, cycle_id, outcome, reason, received_at, plant_id)"
                " VALUES (?, ?, ?, ?, ?, ?, ?)",
                (outcome.plan_id, outcome.outcome_id, outcome.cycle_id, outcome.outcome, outcome.reason,
                 self._clock(), outcome.plant_id),
            )
            return self._join(db, outcome.plan_id, outcome.outcome, outcome.reason, outcome.plant_id)

    def _join(self, db: sqlite3.Connection, plan_id: str, outcome: OutcomeKind | str, reason: str | None = None,
              plant_id: str | None = None) -> int:
        label = LABELS.get(outcome)
        if label is None:
            return 0  # fault / no_target: the candidates stay unlabelled until they expire
        now = self._clock()
        # Candidate order inside a plan keeps cursors deterministic.
        moved = db.execute(
            "INSERT OR IGNORE INTO samples(sample_id, plan_id, scene_id, candidate_index, chosen, geometric, cnn,"
            " valid_depth_fraction, created_at, outcome, label, labelled_at, patch, maps_version, validated,"
            " propensity, reason, plant_id)"
            " SELECT sample_id, plan_id, scene_id, candidate_index, chosen, geometric, cnn, valid_depth_fraction,"
            " created_at, ?, CASE WHEN chosen = 1 THEN ? ELSE NULL END, ?, patch, maps_version, validated,"
            " propensity, ?, COALESCE(plant_id, ?)"  # the plan's plant; else the outcome's (motion knows it)
            " FROM candidates WHERE plan_id = ? ORDER BY candidate_index",
            (outcome, label, now, reason, plant_id, plan_id),
        ).rowcount
        db.execute("DELETE FROM candidates WHERE plan_id = ?", (plan_id,))
        if moved:
            self._pending_since.pop(plan_id, None)  # labelled: no longer waiting
            labelled = db.execute(
                "SELECT COUNT(*) FROM samples WHERE plan_id = ? AND label IS NOT NULL", (plan_id,)
            ).fetchone()[0]
            return int(labelled)
        return 0

    def acknowledge(self, up_to_cursor: int) -> int:
        """The trainer has stored every sample up to `up_to_cursor`; returns the acked cursor.

        Clamped to the highest cursor handed out, so an ack from the future cannot mark samples
        that do not exist yet (and would then be pruned unseen).
        """
        with self._lock, self._tx() as db:
            acked = int(db.execute("SELECT value FROM meta WHERE key='acked_cursor'").fetchone()[0])
            top = self._max_cursor(db)
            new = max(acked, min(int(up_to_cursor), top))
            if new != acked:
                db.execute("UPDATE meta SET value = ? WHERE key='acked_cursor'", (str(new),))
            return new

    def prune(self, now: float | None = None) -> PruneResult:
        """Delete acknowledged samples older than the retention (wall time `now`), and what has
        waited for an outcome longer than `pending_retention_s` on the monotonic clock."""
        now = self._clock() if now is None else now
        with self._lock, self._tx() as db:
            acked = int(db.execute("SELECT value FROM meta WHERE key='acked_cursor'").fetchone()[0])
            samples = db.execute(
                "DELETE FROM samples WHERE cursor <= ? AND labelled_at < ?", (acked, now - self.retention_s)
            ).rowcount
            mono = self._monotonic()
            expired = [
                (pid,) for pid, since in self._pending_since.items() if mono - since > self.pending_retention_s
            ]
            db.execute("CREATE TEMP TABLE IF NOT EXISTS expired_plans (plan_id TEXT PRIMARY KEY)")
            db.execute("DELETE FROM expired_plans")
            db.executemany("INSERT OR IGNORE INTO expired_plans(plan_id) VALUES (?)", expired)
            candidates = db.execute(
                "DELETE FROM candidates WHERE plan_id IN (SELECT plan_id FROM expired_plans)"
            ).rowcount
            # A plan is kept as long as any sample of it is, so GET /v1/plans/{id} works for those.
            plans = db.execute(
                "DELETE FROM plans WHERE plan_id IN (SELECT plan_id FROM expired_plans)"
                " AND plan_id NOT IN (SELECT plan_id FROM samples)"
            ).rowcount
            outcomes = db.execute(
                "DELETE FROM outcomes WHERE plan_id IN (SELECT plan_id FROM expired_plans)"
                " AND plan_id NOT IN (SELECT plan_id FROM samples)"
            ).rowcount
            db.execute("DELETE FROM expired_plans")
            for (pid,) in expired:
                self._pending_since.pop(pid, None)
        result = PruneResult(samples, candidates, plans, outcomes)
        if any((samples, candidates, plans, outcomes)):
            log.info("sample log pruned: %s", result)
        return result

    # ---------------------------------------------------------------------------------------
    # Reading

    @staticmethod
    def _max_cursor(db: sqlite3.Connection) -> int:
        # sqlite_sequence survives deleting every row: the feed's high-water mark.
        row = db.execute("SELECT seq FROM sqlite_sequence WHERE name = 'samples'").fetchone()
        return int(row[0]) if row is not None else 0

    def batch(
        self, after: int = 0, limit: int = 100, *, labelled_only: bool = True
    ) -> tuple[list[SampleRecord], np.ndarray, int, bool]:
        """Samples with cursor > `after`, in cursor order, at most `limit`.

        Returns (records, patches [N, 9, 32, 32] float32, next_cursor, more). `next_cursor` is the
        cursor to pass as `after` next time: the last one returned, or past every sample
        examined when the filter skipped them.
        """
        if limit < 1:
            raise BadInput(f"limit must be at least 1, got {limit}")
        where = "cursor > ?" + (" AND label IS NOT NULL" if labelled_only else "")
        with self._lock:
            rows = self._db.execute(
                f"SELECT {_SAMPLE_COLUMNS} FROM samples WHERE {where} ORDER BY cursor LIMIT ?",
                (int(after), int(limit) + 1),
            ).fetchall()
            top = self._max_cursor(self._db)
        more = len(rows) > limit
        rows = rows[:limit]
        records: list[SampleRecord] = []
        patches = np.empty((len(rows), *PATCH_SHAPE), np.float32)
        for k, row in enumerate(rows):
            (cursor, sid, plan_id, scene_id, index, chosen, geometric, cnn, valid, created, outcome, label,
             blob, maps_version, validated, propensity, reason, plant_id) = row
            if len(blob) != _PATCH_BYTES:
                raise BadInput(f"sample {sid} has a patch of {len(blob)} bytes, not {_PATCH_BYTES}")
            patches[k] = np.frombuffer(blob, np.float32).reshape(PATCH_SHAPE)
            records.append(
                SampleRecord(
                    sample_id=sid,
                    cursor=cursor,
                    gantry_id=self.gantry_id,
                    plan_id=plan_id,
                    scene_id=scene_id,
                    candidate_index=index,
                    chosen=bool(chosen),
                    geometric=geometric,
                    cnn=cnn,
                    outcome=outcome,
                    label=label,
                    valid_depth_fraction=valid,
                    created_at=datetime.fromtimestamp(created, UTC),
                    maps_version=maps_version,
                    validated=None if validated is None else bool(validated),
                    propensity=propensity,
                    reason=reason,
                    plant_id=plant_id,
                )
            )
        if more:
            next_cursor = records[-1].cursor
        else:
            # Nothing more matches: every sample up to the top was examined (skipped ones are
            # unlabelled for good, since a sample enters the feed with its label).
            next_cursor = max(int(after), top, records[-1].cursor if records else 0)
        return records, patches, next_cursor, more

    def plan(self, plan_id: str) -> GraspPlan | None:
        with self._lock:
            row = self._db.execute("SELECT plan_json FROM plans WHERE plan_id = ?", (plan_id,)).fetchone()
        # Python's json reads back the NaN scores pydantic's JSON would have turned into null.
        return GraspPlan.model_validate(json.loads(row[0])) if row is not None else None

    def outcome_of(self, plan_id: str) -> str | None:
        with self._lock:
            row = self._db.execute("SELECT outcome FROM outcomes WHERE plan_id = ?", (plan_id,)).fetchone()
        return None if row is None else str(row[0])

    def stats(self) -> SampleLogStats:
        with self._lock:
            db = self._db
            plans = db.execute("SELECT COUNT(*) FROM plans").fetchone()[0]
            pending = db.execute("SELECT COUNT(*) FROM candidates").fetchone()[0]
            samples, labelled = db.execute("SELECT COUNT(*), COUNT(label) FROM samples").fetchone()
            acked = int(db.execute("SELECT value FROM meta WHERE key='acked_cursor'").fetchone()[0])
            top = self._max_cursor(db)
        return SampleLogStats(int(plans), int(pending), int(samples), int(labelled), top, acked)

    def dump_meta(self) -> dict[str, str]:
        with self._lock:
            return dict(self._db.execute("SELECT key, value FROM meta").fetchall())
