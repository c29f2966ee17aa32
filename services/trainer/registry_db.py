"""The model registry in the site's database: what trainers on several hosts share.

Everything a version is lives in its row: the manifest text exactly as written (what a release
signs), the ONNX bytes (a ``bytea`` / BLOB column: the shipped model is 0.48 MB, so a hundred
versions are 50 MB, and PostgreSQL keeps values this size out of line in TOAST), the gate's
evaluation. A standby on another host therefore serves and releases any version the leader
registered, with no shared file system; a file store would leave the leader's versions on the
leader's disk. `model_dir(N)` writes a local, read-only copy (checked against the row's sha256)
under ``<root>/db-cache/`` for what needs a folder (onnxruntime loads the champion from one).

Consistency with two trainers on one database (SQLAlchemy Core, portable SQL only, SQLite and
PostgreSQL): every writing transaction starts by updating the model's row in `registry_models`,
which takes that row's lock on PostgreSQL (and SQLite's write lock); writers of one model are
serialised from their first statement on. Version numbers come from that row's `last_version`
(never handed out twice, a rejected candidate's included); an alias move, the champion change it
records and the release sequence are one transaction each. `gate_decisions` and
`champion_changes` are append-only: triggers (migration 0003) refuse UPDATE and DELETE.
"""

from __future__ import annotations

import builtins
import contextlib
import json
import logging
import os
import shutil
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import sqlalchemy as sa
from pydantic import ValidationError
from sqlalchemy.engine import Connection, Engine

from services.trainer.registry import (
    ALIASES,
    EVALUATION_FILENAME,
    MODEL_NAME,
    Aliases,
    ChampionChange,
    ModelRegistry,
    ModelVersion,
    Registry,
    _make_writable,
    decision_entry,
    replay_history,
)
from services.trainer.site_dataset import metadata
from shared.errors import BadInput, Conflict, DependencyUnavailable, ModelError, NotFound
from shared.files import fsync_dir
from shared.model_manifest import MANIFEST_FILENAME, MODEL_FILENAME, ModelManifest, sha256_bytes, utc_now

__all__ = ["CACHE_DIRNAME", "DatabaseRegistry", "DatabaseReleaseSequence", "open_registry"]

log = logging.getLogger(__name__)

CACHE_DIRNAME = "db-cache"

# One row per model name: the version counter, the aliases, the release sequence.
registry_models = sa.Table(
    "registry_models",
    metadata,
    sa.Column("name", sa.String(64), primary_key=True),
    sa.Column("last_version", sa.Integer, nullable=False),
    sa.Column("champion", sa.Integer, nullable=True),
    sa.Column("challenger", sa.Integer, nullable=True),
    sa.Column("release_sequence", sa.BigInteger, nullable=False),
    sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
)

model_versions = sa.Table(
    "model_versions",
    metadata,
    sa.Column("name", sa.String(64), primary_key=True),
    sa.Column("version", sa.Integer, primary_key=True),
    sa.Column("manifest_json", sa.Text, nullable=False),
    sa.Column("sha256", sa.String(64), nullable=False),
    sa.Column("model_onnx", sa.LargeBinary, nullable=False),
    sa.Column("evaluation_json", sa.Text, nullable=True),
    sa.Column("registered_at", sa.DateTime(timezone=True), nullable=False),
    sa.Column("registered_by", sa.String(255), nullable=True),
)

champion_changes = sa.Table(
    "champion_changes",
    metadata,
    sa.Column("seq", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("name", sa.String(64), nullable=False, index=True),
    sa.Column("at", sa.DateTime(timezone=True), nullable=False),
    sa.Column("action", sa.String(16), nullable=False),
    sa.Column("version", sa.Integer, nullable=False),
    sa.Column("previous", sa.Integer, nullable=True),
    sa.Column("reason", sa.Text, nullable=True),
    sa.Column("sequence", sa.BigInteger, nullable=True),
    sa.Column("by", sa.String(255), nullable=True),
)

gate_decisions = sa.Table(
    "gate_decisions",
    metadata,
    sa.Column("seq", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("name", sa.String(64), nullable=False, index=True),
    sa.Column("at", sa.DateTime(timezone=True), nullable=False),
    sa.Column("kind", sa.String(32), nullable=False),
    sa.Column("version", sa.Integer, nullable=True),
    sa.Column("entry_json", sa.Text, nullable=False),  # the whole entry, as `decisions()` lists it
    sa.Column("recorded_by", sa.String(255), nullable=True),
)


def _utc(value: datetime) -> datetime:
    # SQLite hands back naive datetimes; everything stored here was UTC.
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class DatabaseRegistry(Registry):
    """The registry of model `name` in the database behind `engine` (schema brought to head here).
    `root` is a local folder for staging and the verified copies `model_dir` hands out."""

    def __init__(self, engine: Engine, root: Path, name: str = MODEL_NAME, *, actor: str | None = None) -> None:
        from services.trainer.schema import upgrade

        self.engine = engine
        self.root = Path(root)
        self.name = name
        self.actor = actor
        self.model_root = self.root / CACHE_DIRNAME / name
        self.model_root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()  # one local copy written at a time
        try:
            upgrade(engine)
            self._ensure_row()
        except sa.exc.OperationalError as exc:
            raise DependencyUnavailable(f"model registry database unavailable: {exc.orig}") from exc
        self._clean_staging()

    def _ensure_row(self) -> None:
        try:
            with self.engine.begin() as conn:
                if conn.execute(sa.select(registry_models.c.name).where(registry_models.c.name == self.name)).first():
                    return
                conn.execute(registry_models.insert().values(
                    name=self.name, last_version=0, champion=None, challenger=None, release_sequence=0,
                    updated_at=utc_now()))
        except sa.exc.IntegrityError:
            pass  # another trainer inserted it first: the row is what we wanted

    # ------------------------------------------------------------------ transactions

    @contextlib.contextmanager
    def _writing(self) -> Any:
        """A transaction that holds the model row's lock from its first statement on."""
        with self.engine.begin() as conn:
            conn.execute(registry_models.update().where(registry_models.c.name == self.name)
                         .values(updated_at=utc_now()))
            row = conn.execute(sa.select(registry_models).where(registry_models.c.name == self.name)).mappings().one()
            yield conn, row

    def _exists(self, conn: Connection, version: int) -> bool:
        return conn.execute(sa.select(model_versions.c.version).where(
            model_versions.c.name == self.name, model_versions.c.version == int(version))).first() is not None

    def _row(self, version: int, *columns: sa.Column[Any]) -> tuple[Any, ...]:
        with self.engine.connect() as conn:
            row = conn.execute(sa.select(*columns).where(
                model_versions.c.name == self.name, model_versions.c.version == int(version))).first()
        if row is None:
            raise NotFound(f"model version {version} is not in the registry")
        return tuple(row)

    # ------------------------------------------------------------------ versions

    def versions(self) -> builtins.list[int]:
        with self.engine.connect() as conn:
            return [int(v) for v in conn.execute(sa.select(model_versions.c.version).where(
                model_versions.c.name == self.name).order_by(model_versions.c.version)).scalars()]

    def _require(self, version: int) -> None:
        self._row(version, model_versions.c.version)

    def manifest_json(self, version: int) -> str:
        return str(self._row(version, model_versions.c.manifest_json)[0])

    def model_bytes(self, version: int) -> bytes:
        data, digest = self._row(version, model_versions.c.model_onnx, model_versions.c.sha256)
        data = bytes(data)
        if sha256_bytes(data) != digest:
            raise ModelError(f"model version {version}: stored bytes do not match their sha256")
        return data

    def evaluation(self, version: int) -> dict[str, Any] | None:
        return _json_object(self._row(version, model_versions.c.evaluation_json)[0])

    def list(self) -> builtins.list[ModelVersion]:
        """One query for every version's manifest and evaluation (not their bytes); `path` is
        where `model_dir` keeps the local copy, which listing does not write."""
        aliases = self.aliases()
        with self.engine.connect() as conn:
            rows = conn.execute(sa.select(model_versions.c.version, model_versions.c.manifest_json,
                                          model_versions.c.evaluation_json)
                                .where(model_versions.c.name == self.name).order_by(model_versions.c.version)).all()
        out = []
        for version, manifest_json, evaluation_json in rows:
            try:
                manifest = ModelManifest.model_validate_json(manifest_json)
            except ValidationError as exc:
                log.error("registry version %d unreadable: %s", version, exc)
                continue
            evaluation = _json_object(evaluation_json)
            out.append(ModelVersion(version=version, path=str(self.model_root / str(version)), manifest=manifest,
                                    evaluation=evaluation,
                                    aliases=[a for a in ALIASES if getattr(aliases, a) == version]))
        return out

    def model_dir(self, version: int) -> Path:
        """A local read-only copy of the version's files, written once and checked on every call
        against the database's manifest (a folder left by another database is replaced)."""
        manifest_json = self.manifest_json(version)
        target = self.model_root / str(int(version))
        with self._lock:
            if _same_text(target / MANIFEST_FILENAME, manifest_json):
                return target
            if target.exists():
                log.warning("local copy %s is not this database's version %d: replacing it", target, version)
                _make_writable(target)
                shutil.rmtree(target, ignore_errors=True)
            with self.staging() as staging:
                (staging / MODEL_FILENAME).write_bytes(self.model_bytes(version))
                (staging / MANIFEST_FILENAME).write_text(manifest_json, encoding="utf-8")
                evaluation = self.evaluation(version)
                if evaluation is not None:
                    (staging / EVALUATION_FILENAME).write_text(json.dumps(evaluation), encoding="utf-8")
                self._place(staging, target)
        return target

    def _place(self, staging: Path, target: Path) -> None:
        for f in staging.iterdir():
            f.chmod(0o444)
        staging.chmod(0o555)
        try:
            os.rename(staging, target)
        except OSError:
            # Another process sharing this folder placed the same version first.
            if not (target / MANIFEST_FILENAME).is_file():
                raise
        fsync_dir(self.model_root)

    def next_version(self) -> int:
        with self.engine.connect() as conn:
            last = conn.execute(sa.select(registry_models.c.last_version).where(
                registry_models.c.name == self.name)).scalar_one()
        return int(last) + 1

    def reserve_version(self) -> int:
        with self._writing() as (conn, row):
            number = int(row["last_version"]) + 1
            conn.execute(registry_models.update().where(registry_models.c.name == self.name)
                         .values(last_version=number))
        log.info("reserved version number %d", number)
        return number

    def commit(self, staging: Path, version: int | None = None) -> int:
        staging = Path(staging)
        manifest, model_path = self._check_staging(staging)
        files = {
            "manifest_json": (staging / MANIFEST_FILENAME).read_text(encoding="utf-8"),
            "model_onnx": model_path.read_bytes(),
            "sha256": manifest.sha256,
            "evaluation_json": _read_optional(staging / EVALUATION_FILENAME),
        }
        with self._writing() as (conn, row):
            number = self._insert_version(conn, row, version, files)
        # The version is in the database now; the local copy is a convenience (written again on
        # demand by model_dir), so failing to place it must not fail the commit.
        with self._lock:
            try:
                self._place(staging, self.model_root / str(number))
            except OSError as exc:
                log.warning("version %d registered; its local copy was not placed: %s", number, exc)
        log.info("registered %s as version %d (sha256 %s) in the database", manifest.version, number,
                 manifest.sha256[:12])
        return number

    def _insert_version(self, conn: Connection, row: Any, version: int | None, files: dict[str, Any]) -> int:
        number = int(row["last_version"]) + 1 if version is None else int(version)
        if number < 1:
            raise BadInput(f"versions start at 1, got {number}")
        if self._exists(conn, number):
            raise Conflict(f"model version {number} already exists; versions are immutable")
        conn.execute(model_versions.insert().values(
            name=self.name, version=number, registered_at=utc_now(), registered_by=self.actor, **files))
        if number > int(row["last_version"]):
            conn.execute(registry_models.update().where(registry_models.c.name == self.name)
                         .values(last_version=number))
        return number

    def seed(self, default_model_dir: Path) -> bool:
        default_model_dir = Path(default_model_dir)
        manifest_json = (default_model_dir / MANIFEST_FILENAME).read_text(encoding="utf-8")
        model_onnx = (default_model_dir / MODEL_FILENAME).read_bytes()
        parsed = ModelManifest.model_validate_json(manifest_json)
        if sha256_bytes(model_onnx) != parsed.sha256:
            raise ModelError(f"{default_model_dir}: model sha256 does not match its manifest")
        files = {"manifest_json": manifest_json, "model_onnx": model_onnx, "sha256": parsed.sha256,
                 "evaluation_json": _read_optional(default_model_dir / EVALUATION_FILENAME)}
        # One transaction: two trainers starting on an empty database seed it once.
        with self._writing() as (conn, row):
            if conn.execute(sa.select(sa.func.count()).select_from(model_versions).where(
                    model_versions.c.name == self.name)).scalar():
                return False
            number = self._insert_version(conn, row, 1, files)
            self._move_champion(conn, row, "promote", number,
                                "seeded with the shipped default model", None)
        log.info("registry seeded with the default model %s as version 1 champion", default_model_dir)
        return True

    def import_files(self, files: ModelRegistry) -> bool:
        """Into an empty database: the file registry's versions under their numbers, its champion
        history (as promotes), challenger and decisions (as written). One transaction; False and
        nothing done when the database holds versions already (another trainer imported first)."""
        versions = files.versions()
        if not versions:
            return False
        aliases = files.aliases()
        with self._writing() as (conn, row):
            if conn.execute(sa.select(sa.func.count()).select_from(model_versions).where(
                    model_versions.c.name == self.name)).scalar():
                return False
            for number in versions:
                self._insert_version(conn, row, number, {
                    "manifest_json": files.manifest_json(number), "model_onnx": files.model_bytes(number),
                    "sha256": files.manifest(number).sha256, "evaluation_json": _read_optional(
                        files.model_dir(number) / EVALUATION_FILENAME)})
            previous = None
            for number in aliases.champion_history:
                conn.execute(champion_changes.insert().values(
                    name=self.name, at=aliases.updated_at or utc_now(), action="promote", version=number,
                    previous=previous, reason="imported from the file registry", sequence=None, by=self.actor))
                previous = number
            conn.execute(registry_models.update().where(registry_models.c.name == self.name).values(
                champion=aliases.champion, challenger=aliases.challenger, last_version=max(versions)))
            for entry in files.decisions():
                conn.execute(gate_decisions.insert().values(
                    name=self.name, at=_parse_at(entry.get("at")), kind=str(entry.get("kind")),
                    version=entry.get("version"), entry_json=json.dumps(entry, separators=(",", ":")),
                    recorded_by=self.actor))
        log.warning("imported the file registry %s into the database: versions %s, champion %s",
                    files.model_root, versions, aliases.champion)
        return True

    # ------------------------------------------------------------------ aliases

    def aliases(self) -> Aliases:
        with self.engine.connect() as conn:
            if conn.dialect.name == "postgresql":
                # One snapshot for both reads: the champion and the history it ends with agree.
                conn = conn.execution_options(isolation_level="REPEATABLE READ")
            row = conn.execute(sa.select(registry_models).where(registry_models.c.name == self.name)).mappings().one()
            changes = self._changes(conn)
        return Aliases(champion=row["champion"], challenger=row["challenger"],
                       champion_history=replay_history(changes), updated_at=_utc(row["updated_at"]))

    def set_challenger(self, version: int | None) -> None:
        with self._writing() as (conn, _row):
            if version is not None and not self._exists(conn, version):
                raise NotFound(f"model version {version} is not in the registry")
            conn.execute(registry_models.update().where(registry_models.c.name == self.name)
                         .values(challenger=version))

    def promote(self, version: int, *, reason: str | None = None, sequence: int | None = None) -> Aliases:
        with self._writing() as (conn, row):
            if not self._exists(conn, version):
                raise NotFound(f"model version {version} is not in the registry")
            self._move_champion(conn, row, "promote", int(version), reason, sequence)
        return self.aliases()

    def rollback(self, *, reason: str | None = None, sequence: int | None = None) -> int:
        with self._writing() as (conn, row):
            history = replay_history(self._changes(conn))
            if len(history) < 2:
                raise Conflict("there is no previous champion to roll back to")
            previous = history[-2]
            if not self._exists(conn, previous):
                raise NotFound(f"model version {previous} is not in the registry")
            self._move_champion(conn, row, "rollback", previous, reason, sequence)
        return previous

    def _move_champion(self, conn: Connection, row: Any, action: Literal["promote", "rollback"], version: int,
                       reason: str | None, sequence: int | None) -> None:
        current = row["champion"]
        challenger = None if row["challenger"] == version else row["challenger"]
        conn.execute(registry_models.update().where(registry_models.c.name == self.name)
                     .values(champion=version, challenger=challenger))
        if action == "promote" and current == version:
            return  # promoting the champion again changes nothing on record
        conn.execute(champion_changes.insert().values(
            name=self.name, at=utc_now(), action=action, version=version, previous=current, reason=reason,
            sequence=sequence, by=self.actor))

    def _changes(self, conn: Connection) -> builtins.list[ChampionChange]:
        rows = conn.execute(sa.select(champion_changes).where(champion_changes.c.name == self.name)
                            .order_by(champion_changes.c.seq)).mappings().all()
        return [ChampionChange(seq=i, at=_utc(r["at"]), action=r["action"], version=r["version"],
                               previous=r["previous"], reason=r["reason"], sequence=r["sequence"], by=r["by"])
                for i, r in enumerate(rows, start=1)]

    def champion_changes(self) -> builtins.list[ChampionChange]:
        with self.engine.connect() as conn:
            return self._changes(conn)

    # ------------------------------------------------------------------ decisions

    def record_decision(self, kind: str, version: int | None, **numbers: Any) -> dict[str, Any]:
        entry = decision_entry(kind, version, numbers)
        with self.engine.begin() as conn:
            conn.execute(gate_decisions.insert().values(
                name=self.name, at=datetime.fromisoformat(entry["at"]), kind=kind, version=version,
                entry_json=json.dumps(entry, separators=(",", ":")), recorded_by=self.actor))
        return entry

    def decisions(self) -> builtins.list[dict[str, Any]]:
        with self.engine.connect() as conn:
            texts = conn.execute(sa.select(gate_decisions.c.entry_json).where(gate_decisions.c.name == self.name)
                                 .order_by(gate_decisions.c.seq)).scalars().all()
        return [json.loads(t) for t in texts]


class DatabaseReleaseSequence:
    """The site's release counter in the registry's row: every trainer on the database takes the
    next number in one transaction, so a new leader releases above the old one whatever the
    hosts' clocks say (at least the wall clock in ms, as `ReleaseSequence`)."""

    def __init__(self, registry: DatabaseRegistry, floor: int = 0) -> None:
        self.registry = registry
        if floor:
            with registry._writing() as (conn, row):
                if int(row["release_sequence"]) < floor:
                    conn.execute(registry_models.update().where(registry_models.c.name == registry.name)
                                 .values(release_sequence=floor))

    @property
    def last(self) -> int:
        with self.registry.engine.connect() as conn:
            return int(conn.execute(sa.select(registry_models.c.release_sequence).where(
                registry_models.c.name == self.registry.name)).scalar_one())

    def next(self) -> int:
        with self.registry._writing() as (conn, row):
            value = max(int(row["release_sequence"]) + 1, time.time_ns() // 1_000_000)
            conn.execute(registry_models.update().where(registry_models.c.name == self.registry.name)
                         .values(release_sequence=value))
        return value


def open_registry(root: Path, engine: Engine | None, *, actor: str | None = None) -> Registry:
    """The database store on `engine`, else the file store at `root`. A site moving to the
    database with a file registry at `root` brings it along (`import_files`, once)."""
    if engine is None:
        return ModelRegistry(root, actor=actor)
    registry = DatabaseRegistry(engine, root, actor=actor)
    if any(p.name.isdigit() for p in (Path(root) / registry.name).glob("*")):
        registry.import_files(ModelRegistry(root, registry.name))
    return registry


def _parse_at(value: object) -> datetime:
    try:
        return _utc(datetime.fromisoformat(str(value)))
    except ValueError:
        return utc_now()


def _json_object(text: str | None) -> dict[str, Any] | None:
    if text is None:
        return None
    try:
        data = json.loads(text)
    except ValueError as exc:
        log.warning("a version's evaluation is unreadable: %s", exc)
        return None
    return data if isinstance(data, dict) else None


def _same_text(path: Path, text: str) -> bool:
    try:
        return path.read_text(encoding="utf-8") == text
    except OSError:
        return False


def _read_optional(path: Path) -> str | None:
    return path.read_text(encoding="utf-8") if path.is_file() else None
