"""The site dataset: every labelled outcome sample pulled from the gantries, and the pull cursors.

SQLAlchemy Core with portable SQL only (no dialect-specific upserts), so one schema runs on
SQLite (the default, WAL mode) and PostgreSQL (a ``postgresql+psycopg://`` URL, psycopg 3; the
same tests run against both). The schema is alembic's (`services.trainer.schema`, migrations in
``migrations/``), brought to head on open. A sample's `sample_id` is its primary
key, which de-duplicates re-sent pages; a gantry's batch and its cursor are written in ONE
transaction (at-least-once: the trainer acknowledges the cursor to the gantry only after this
commit, so a crash in between costs a re-send, never a loss).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

from services.trainer.dataset import PatchDataset
from shared.errors import BadInput, DependencyUnavailable
from shared.messages import SampleRecord
from shared.patch_spec import SCORE_MAPS_VERSION, PatchSpec

__all__ = ["GantryCursor", "LoggedOutcome", "SiteDataset", "StoreResult", "plant_of", "sqlite_url"]

log = logging.getLogger(__name__)

_SPEC = PatchSpec()
_PATCH_BYTES = int(np.prod(_SPEC.shape)) * 4
# SQLite limits bound parameters per statement (32766 on current builds; 999 on old ones).
_IN_CHUNK = 500

metadata = sa.MetaData()

samples = sa.Table(
    "samples",
    metadata,
    sa.Column("sample_id", sa.String(255), primary_key=True),
    sa.Column("gantry_id", sa.String(64), nullable=False, index=True),
    sa.Column("gantry_cursor", sa.BigInteger, nullable=False),
    sa.Column("plan_id", sa.String(128), nullable=False),
    sa.Column("scene_id", sa.String(255), nullable=False, index=True),
    sa.Column("candidate_index", sa.Integer, nullable=False),
    sa.Column("chosen", sa.Boolean, nullable=False),
    sa.Column("label", sa.SmallInteger, nullable=False),
    sa.Column("outcome", sa.String(16), nullable=True),
    sa.Column("source", sa.String(16), nullable=False),
    sa.Column("geometric", sa.Float, nullable=False),
    sa.Column("cnn", sa.Float, nullable=True),
    sa.Column("valid_depth_fraction", sa.Float, nullable=False),
    sa.Column("patch", sa.LargeBinary, nullable=False),  # float32 [9, 32, 32], C order, little-endian
    sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    sa.Column("stored_at", sa.DateTime(timezone=True), nullable=False),
    # Revision 0004 (issue 11); NULL on rows stored before it.
    sa.Column("plant_id", sa.String(255), nullable=True),
    sa.Column("validated", sa.Boolean, nullable=True),
    sa.Column("propensity", sa.Float, nullable=True),
    sa.Column("reason", sa.String(64), nullable=True),
)

# The candidates of a labelled plan that were not executed (revision 0004): not training labels,
# but what the gate's off-policy estimate needs to replay another policy on the logged plan.
plan_candidates = sa.Table(
    "plan_candidates",
    metadata,
    sa.Column("sample_id", sa.String(255), primary_key=True),
    sa.Column("gantry_id", sa.String(64), nullable=False),
    sa.Column("plan_id", sa.String(128), nullable=False, index=True),
    sa.Column("plant_id", sa.String(255), nullable=True),
    sa.Column("scene_id", sa.String(255), nullable=False),
    sa.Column("candidate_index", sa.Integer, nullable=False),
    sa.Column("geometric", sa.Float, nullable=False),
    sa.Column("validated", sa.Boolean, nullable=True),
    sa.Column("propensity", sa.Float, nullable=True),
    sa.Column("patch", sa.LargeBinary, nullable=False),
    sa.Column("stored_at", sa.DateTime(timezone=True), nullable=False),
)

cursors = sa.Table(
    "cursors",
    metadata,
    sa.Column("gantry_id", sa.String(64), primary_key=True),
    sa.Column("cursor", sa.BigInteger, nullable=False),
    sa.Column("samples_pulled", sa.BigInteger, nullable=False),  # new samples stored
    sa.Column("duplicates", sa.BigInteger, nullable=False),  # re-sent samples ignored
    sa.Column("unlabelled", sa.BigInteger, nullable=False),  # samples without a label, skipped
    sa.Column("last_pull_at", sa.DateTime(timezone=True), nullable=True),
)

meta = sa.Table(
    "meta",
    metadata,
    sa.Column("key", sa.String(64), primary_key=True),
    sa.Column("value", sa.String(1024), nullable=False),
)

# One row per leadership term of the site's trainers (services.trainer.leadership).
leaders = sa.Table(
    "leaders",
    metadata,
    sa.Column("term", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("holder", sa.String(255), nullable=False),
    sa.Column("since", sa.DateTime(timezone=True), nullable=False),
)


def sqlite_url(path: Path) -> str:
    return f"sqlite:///{Path(path)}"


@dataclass(frozen=True)
class StoreResult:
    inserted: int
    duplicates: int
    unlabelled: int
    cursor: int
    stale_maps: int = 0  # patches of another score maps version: the model could not read them


@dataclass(frozen=True)
class LoggedOutcome:
    """One executed plan as stored: its candidates (executed one included) in index order."""

    plan_id: str  # <gantry>/<plan_id>
    plant: str
    candidate_index: npt.NDArray[np.int64]
    geometric: npt.NDArray[np.float32]
    valid: npt.NDArray[np.bool_]
    patches: npt.NDArray[np.float32]
    executed: int  # position of the executed candidate in the arrays
    propensity: float
    reward: int
    reason: str | None


@dataclass(frozen=True)
class GantryCursor:
    gantry_id: str
    cursor: int
    samples_pulled: int
    duplicates: int
    unlabelled: int
    last_pull_at: datetime | None


def _utc(value: datetime | None) -> datetime | None:
    if value is None:
        return None
    # SQLite hands back naive datetimes; everything stored here was UTC.
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _label(record: SampleRecord) -> int | None:
    if record.label in (0, 1):
        return int(record.label)
    if record.label is not None:
        raise BadInput(f"sample {record.sample_id}: label must be 0, 1 or null, got {record.label}")
    if not record.chosen and (record.validated is not None or record.propensity is not None):
        # A schema-3+ log labels only the executed candidate: a neighbour of a held plan was not
        # tried, and its plan's outcome is no label for it.
        return None
    return {"held": 1, "empty": 0}.get(record.outcome or "")


def plant_of(record: SampleRecord) -> str:
    """The plant a sample is split by: the logged plant, else its scene (logs before schema 4)."""
    return record.plant_id or record.scene_id


class SiteDataset:
    """The site dataset behind an SQLAlchemy URL. Thread-safe (one engine, short transactions)."""

    def __init__(self, url: str, *, echo: bool = False) -> None:
        self.url = url
        self._engine = self._make_engine(url, echo)
        self._lock = threading.Lock()  # serialises writers in this process (SQLite has one anyway)
        # Set while the last page failed to commit (a full disk, a read-only file, the database
        # away), cleared by the next commit: the trainer's readiness. Nothing is lost meanwhile:
        # the cursor did not move, so the gantry keeps the page and it is pulled again.
        self.last_write_error: str | None = None
        try:
            from services.trainer.schema import upgrade

            self.schema_revision = upgrade(self._engine)
        except sa.exc.OperationalError as exc:
            raise DependencyUnavailable(f"site dataset {self._safe_url()} unavailable: {exc}") from exc
        log.info("site dataset at %s (%d samples)", self._safe_url(), self.count())

    @staticmethod
    def _make_engine(url: str, echo: bool) -> Engine:
        parsed = sa.engine.make_url(url)
        kwargs: dict[str, Any] = {"echo": echo, "future": True}
        if parsed.get_backend_name() == "sqlite":
            database = parsed.database
            if database and database != ":memory:":
                Path(database).parent.mkdir(parents=True, exist_ok=True)
            kwargs["connect_args"] = {"check_same_thread": False, "timeout": 30}
            engine = sa.create_engine(url, **kwargs)

            @sa.event.listens_for(engine, "connect")
            def _pragmas(dbapi_conn: Any, _record: Any) -> None:
                cur = dbapi_conn.cursor()
                # WAL: readers (training exports) never block the puller's writes.
                cur.execute("PRAGMA journal_mode=WAL")
                cur.execute("PRAGMA synchronous=NORMAL")
                cur.close()

            return engine
        kwargs["pool_pre_ping"] = True
        return sa.create_engine(url, **kwargs)

    @property
    def writable(self) -> bool:
        """False while pages fail to commit (see `last_write_error`)."""
        return self.last_write_error is None

    @property
    def engine(self) -> Engine:
        return self._engine

    def _safe_url(self) -> str:
        return sa.engine.make_url(self.url).render_as_string(hide_password=True)

    def close(self) -> None:
        self._engine.dispose()

    # ------------------------------------------------------------------ writing

    def store_batch(
        self,
        gantry_id: str,
        records: Sequence[SampleRecord],
        patches: npt.NDArray[np.float32],
        next_cursor: int,
        *,
        now: datetime | None = None,
    ) -> StoreResult:
        """Store one pulled page and move the gantry's cursor to `next_cursor`, in one transaction.

        Samples already present (same sample_id) are counted as duplicates and left untouched;
        samples without a label (fault, not yet joined) are skipped and counted. BadInput for
        a malformed page (nothing is written then).
        """
        arr = np.asarray(patches)
        if arr.shape != (len(records), *_SPEC.shape) or arr.dtype != np.float32:
            raise BadInput(
                f"page from {gantry_id}: patches must be float32 [{len(records)}, 9, 32, 32], "
                f"got {arr.dtype} {list(arr.shape)}"
            )
        arr = np.ascontiguousarray(arr, dtype="<f4")
        now = now or datetime.now(UTC)
        rows: dict[str, dict[str, Any]] = {}
        neighbours: dict[str, dict[str, Any]] = {}
        unlabelled = 0
        stale_maps = 0
        in_page_dupes = 0
        for i, rec in enumerate(records):
            if rec.gantry_id != gantry_id:
                raise BadInput(
                    f"page from {gantry_id} holds sample {rec.sample_id} of gantry {rec.gantry_id}"
                )
            label = _label(rec)
            if label is None:
                unlabelled += 1
                if (not rec.chosen and rec.outcome in ("held", "empty") and rec.maps_version == SCORE_MAPS_VERSION
                        and rec.sample_id not in neighbours):
                    neighbours[rec.sample_id] = {
                        "sample_id": rec.sample_id, "gantry_id": gantry_id, "plan_id": rec.plan_id,
                        "plant_id": rec.plant_id, "scene_id": rec.scene_id, "candidate_index": rec.candidate_index,
                        "geometric": float(rec.geometric), "validated": rec.validated, "propensity": rec.propensity,
                        "patch": arr[i].tobytes(), "stored_at": now}
                continue
            if rec.maps_version != SCORE_MAPS_VERSION:
                stale_maps += 1
                continue
            if rec.sample_id in rows:
                in_page_dupes += 1
                continue
            rows[rec.sample_id] = {
                "sample_id": rec.sample_id,
                "gantry_id": gantry_id,
                "gantry_cursor": rec.cursor,
                "plan_id": rec.plan_id,
                "scene_id": rec.scene_id,
                "candidate_index": rec.candidate_index,
                "chosen": rec.chosen,
                "label": label,
                "outcome": rec.outcome,
                "source": "outcome",
                "geometric": float(rec.geometric),
                "cnn": None if rec.cnn is None else float(rec.cnn),
                "valid_depth_fraction": float(rec.valid_depth_fraction),
                "patch": arr[i].tobytes(),
                "created_at": rec.created_at.astimezone(UTC) if rec.created_at.tzinfo else rec.created_at,
                "stored_at": now,
                "plant_id": rec.plant_id,
                "validated": rec.validated,
                "propensity": rec.propensity,
                "reason": None if rec.reason is None else rec.reason[:64],
            }
        with self._lock:
            try:
                with self._engine.begin() as conn:
                    existing = self._existing_ids(conn, list(rows))
                    new_rows = [row for sid, row in rows.items() if sid not in existing]
                    if new_rows:
                        conn.execute(samples.insert(), new_rows)
                    if neighbours:
                        known = self._existing_ids(conn, list(neighbours), plan_candidates)
                        fresh = [row for sid, row in neighbours.items() if sid not in known]
                        if fresh:
                            conn.execute(plan_candidates.insert(), fresh)
                    duplicates = len(existing) + in_page_dupes
                    cursor = self._advance_cursor(
                        conn, gantry_id, next_cursor, len(new_rows), duplicates, unlabelled, now
                    )
            except sa.exc.DBAPIError as exc:
                if self.last_write_error is None:
                    log.error("site dataset refused a page from %s (%s); it is pulled again later", gantry_id,
                              exc.orig)
                self.last_write_error = f"{type(exc.orig).__name__}: {exc.orig}"
                raise
            if self.last_write_error is not None:
                log.warning("site dataset writable again (was: %s)", self.last_write_error)
                self.last_write_error = None
        if duplicates:
            log.info("page from %s: %d duplicate sample(s) ignored", gantry_id, duplicates)
        if stale_maps:
            log.warning("page from %s: %d sample(s) of score maps other than version %d skipped",
                        gantry_id, stale_maps, SCORE_MAPS_VERSION)
        return StoreResult(
            inserted=len(new_rows), duplicates=duplicates, unlabelled=unlabelled, cursor=cursor,
            stale_maps=stale_maps,
        )

    @staticmethod
    def _existing_ids(conn: Connection, ids: list[str], table: sa.Table = samples) -> set[str]:
        found: set[str] = set()
        for i in range(0, len(ids), _IN_CHUNK):
            chunk = ids[i : i + _IN_CHUNK]
            result = conn.execute(sa.select(table.c.sample_id).where(table.c.sample_id.in_(chunk)))
            found.update(result.scalars())
        return found

    @staticmethod
    def _advance_cursor(
        conn: Connection,
        gantry_id: str,
        next_cursor: int,
        inserted: int,
        duplicates: int,
        unlabelled: int,
        now: datetime,
    ) -> int:
        row = conn.execute(sa.select(cursors).where(cursors.c.gantry_id == gantry_id)).mappings().first()
        if row is None:
            conn.execute(
                cursors.insert().values(
                    gantry_id=gantry_id,
                    cursor=next_cursor,
                    samples_pulled=inserted,
                    duplicates=duplicates,
                    unlabelled=unlabelled,
                    last_pull_at=now,
                )
            )
            return next_cursor
        conn.execute(
            cursors.update()
            .where(cursors.c.gantry_id == gantry_id)
            .values(
                cursor=next_cursor,
                samples_pulled=cursors.c.samples_pulled + inserted,
                duplicates=cursors.c.duplicates + duplicates,
                unlabelled=cursors.c.unlabelled + unlabelled,
                last_pull_at=now,
            )
        )
        return next_cursor

    def set_cursor(self, gantry_id: str, cursor: int) -> None:
        """Move a gantry's cursor without storing anything (its sample log restarted)."""
        with self._lock, self._engine.begin() as conn:
            self._advance_cursor(conn, gantry_id, cursor, 0, 0, 0, datetime.now(UTC))

    def set_meta(self, key: str, value: str) -> None:
        with self._lock, self._engine.begin() as conn:
            updated = conn.execute(meta.update().where(meta.c.key == key).values(value=value)).rowcount
            if not updated:
                conn.execute(meta.insert().values(key=key, value=value))

    # ------------------------------------------------------------------ reading

    def get_meta(self, key: str, default: str | None = None) -> str | None:
        with self._engine.connect() as conn:
            value = conn.execute(sa.select(meta.c.value).where(meta.c.key == key)).scalar()
        return default if value is None else str(value)

    def cursor(self, gantry_id: str) -> int:
        """The gantry's persisted cursor (0 for a gantry never pulled from)."""
        with self._engine.connect() as conn:
            value = conn.execute(sa.select(cursors.c.cursor).where(cursors.c.gantry_id == gantry_id)).scalar()
        return int(value) if value is not None else 0

    def cursors(self) -> list[GantryCursor]:
        with self._engine.connect() as conn:
            rows = conn.execute(sa.select(cursors).order_by(cursors.c.gantry_id)).mappings().all()
        return [
            GantryCursor(
                gantry_id=r["gantry_id"],
                cursor=int(r["cursor"]),
                samples_pulled=int(r["samples_pulled"]),
                duplicates=int(r["duplicates"]),
                unlabelled=int(r["unlabelled"]),
                last_pull_at=_utc(r["last_pull_at"]),
            )
            for r in rows
        ]

    def count(self, gantry_id: str | None = None) -> int:
        """Labelled samples stored (of one gantry, or all)."""
        query = sa.select(sa.func.count()).select_from(samples)
        if gantry_id is not None:
            query = query.where(samples.c.gantry_id == gantry_id)
        with self._engine.connect() as conn:
            return int(conn.execute(query).scalar() or 0)

    def sample_ids(self) -> list[str]:
        with self._engine.connect() as conn:
            return list(conn.execute(sa.select(samples.c.sample_id).order_by(samples.c.sample_id)).scalars())

    def to_dataset(self, *, exclude_scenes: Iterable[str] = ()) -> PatchDataset:
        """Every stored sample as a PatchDataset (source "outcome"), in sample_id order.

        The dataset's `scenes` (what every split groups by) are plants: the logged plant id, or
        the scene id for samples stored before the log knew the plant. `exclude_scenes` names
        those groups."""
        excluded = set(exclude_scenes)
        query = sa.select(
            samples.c.sample_id, sa.func.coalesce(samples.c.plant_id, samples.c.scene_id).label("scene_id"),
            samples.c.label, samples.c.source, samples.c.patch
        ).order_by(samples.c.sample_id)
        ids: list[str] = []
        scenes: list[str] = []
        labels: list[int] = []
        sources: list[str] = []
        blobs: list[bytes] = []
        with self._engine.connect() as conn:
            for row in conn.execute(query):
                if row.scene_id in excluded:
                    continue
                if len(row.patch) != _PATCH_BYTES:
                    log.error("sample %s has a %d-byte patch; skipped", row.sample_id, len(row.patch))
                    continue
                ids.append(row.sample_id)
                scenes.append(row.scene_id)
                labels.append(int(row.label))
                sources.append(row.source)
                blobs.append(row.patch)
        if not ids:
            return PatchDataset.empty()
        patches = (
            np.frombuffer(b"".join(blobs), dtype="<f4").reshape(len(ids), *_SPEC.shape).astype(np.float32)
        )
        return PatchDataset(
            patches, np.array(labels, np.uint8), np.array(scenes), np.array(sources), np.array(ids)
        )

    def logged_outcomes(self, plants: Iterable[str] | None = None) -> list[LoggedOutcome]:
        """The executed plans whose candidate set is known (stored from schema 3+ logs: the
        executed sample has its validation and propensity), optionally only those of `plants`."""
        wanted = None if plants is None else set(plants)
        plant_col = sa.func.coalesce(samples.c.plant_id, samples.c.scene_id).label("plant")
        executed = sa.select(samples.c.gantry_id, samples.c.plan_id, plant_col, samples.c.candidate_index,
                             samples.c.geometric, samples.c.validated, samples.c.propensity, samples.c.label,
                             samples.c.reason, samples.c.patch).where(
            samples.c.chosen.is_(True), samples.c.propensity.is_not(None), samples.c.source == "outcome")
        out: list[LoggedOutcome] = []
        with self._engine.connect() as conn:
            plans = [r for r in conn.execute(executed) if wanted is None or r.plant in wanted]
            others: dict[tuple[str, str], list[Any]] = {}
            keys = [r.plan_id for r in plans]
            for i in range(0, len(keys), _IN_CHUNK):
                rows = conn.execute(sa.select(plan_candidates).where(
                    plan_candidates.c.plan_id.in_(keys[i : i + _IN_CHUNK])))
                for row in rows:
                    others.setdefault((row.gantry_id, row.plan_id), []).append(row)
        for r in plans:
            cands = [(r.candidate_index, r.geometric, bool(r.validated), r.patch, True),
                     *((c.candidate_index, c.geometric, bool(c.validated), c.patch, False)
                       for c in others.get((r.gantry_id, r.plan_id), []))]
            cands.sort(key=lambda c: c[0])
            if any(len(c[3]) != _PATCH_BYTES for c in cands):
                continue
            patches = np.frombuffer(b"".join(c[3] for c in cands), dtype="<f4").reshape(
                len(cands), *_SPEC.shape).astype(np.float32)
            out.append(LoggedOutcome(
                plan_id=f"{r.gantry_id}/{r.plan_id}", plant=r.plant,
                candidate_index=np.array([c[0] for c in cands], np.int64),
                geometric=np.array([c[1] for c in cands], np.float32),
                valid=np.array([c[2] for c in cands], bool), patches=patches,
                executed=next(k for k, c in enumerate(cands) if c[4]), propensity=float(r.propensity),
                reward=int(r.label), reason=r.reason))
        out.sort(key=lambda p: p.plan_id)
        return out
