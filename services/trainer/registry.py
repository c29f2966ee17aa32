"""The model registry: one interface (`Registry`), two stores.

`ModelRegistry` (this module) is one machine's, on files: `graspcnn/<N>/model.onnx` +
`manifest.json` (Triton's layout) plus aliases. `DatabaseRegistry` (`registry_db`) keeps the same
things in the site's database, for trainers on several hosts (`open_registry` picks).

Versions are integers that never change once written: a version is assembled in a staging folder
beside the versions and renamed into place (one atomic rename; the folder and its files are then
made read-only). Aliases (`champion` = what gantries serve, `challenger` = under evaluation) and
the champion history (for rollback) live in `graspcnn/aliases.json`, replaced atomically; every
promote and rollback is also appended, with its time and reason, to
`graspcnn/champion_changes.jsonl`. An optional `evaluation.json` beside the manifest records the
evaluation gate's numbers (ModelManifest's `metrics` is the training report and takes no extra fields).
"""

from __future__ import annotations

import abc
import builtins
import contextlib
import json
import logging
import os
import shutil
import tempfile
import threading
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, ValidationError

from shared.errors import BadInput, Conflict, ModelError, NotFound
from shared.files import fsync_dir, write_json_atomic
from shared.model_manifest import (
    MANIFEST_FILENAME,
    MODEL_FILENAME,
    ModelManifest,
    load_manifest,
    sha256_file,
    utc_now,
)

__all__ = [
    "ALIASES",
    "ALIASES_FILENAME",
    "CHAMPION_CHANGES_FILENAME",
    "DECISIONS_FILENAME",
    "EVALUATION_FILENAME",
    "MODEL_NAME",
    "Alias",
    "Aliases",
    "ChampionChange",
    "ModelRegistry",
    "ModelVersion",
    "Registry",
]

log = logging.getLogger(__name__)

MODEL_NAME = "graspcnn"
ALIASES_FILENAME = "aliases.json"
EVALUATION_FILENAME = "evaluation.json"
DECISIONS_FILENAME = "decisions.jsonl"
CHAMPION_CHANGES_FILENAME = "champion_changes.jsonl"
Alias = Literal["champion", "challenger"]
ALIASES: tuple[str, ...] = ("champion", "challenger")
_STAGING_PREFIX = ".staging-"
_READ_ONLY_FILE = 0o444
_READ_ONLY_DIR = 0o555


class Aliases(BaseModel):
    """`aliases.json`: movable names for versions, and the champions in the order they served."""

    champion: int | None = None
    challenger: int | None = None
    champion_history: list[int] = Field(default_factory=list)  # oldest first; last == champion
    updated_at: datetime | None = None


class ChampionChange(BaseModel):
    """One move of the champion alias: a promote (a release, the seeding included) or a rollback."""

    seq: int = Field(description="1, 2, …: the order the changes were made in")
    at: datetime
    action: Literal["promote", "rollback"]
    version: int = Field(description="the champion from then on")
    previous: int | None = Field(None, description="the champion before")
    reason: str | None = None
    sequence: int | None = Field(None, description="the release sequence it went out with, if released")
    by: str | None = Field(None, description="the trainer that made it (host:pid:port)")


def replay_history(changes: builtins.list[ChampionChange]) -> builtins.list[int]:
    """The champion stack (oldest first) the changes leave: a promote pushes, a rollback pops."""
    stack: builtins.list[int] = []
    for change in changes:
        if change.action == "rollback" and stack:
            stack.pop()
        if not stack or stack[-1] != change.version:
            stack.append(change.version)
    return stack


class ModelVersion(BaseModel):
    """One registered version as the API lists it."""

    version: int
    path: str
    manifest: ModelManifest
    evaluation: dict[str, Any] | None = None
    aliases: list[str] = Field(default_factory=list)


class Registry(abc.ABC):
    """What the trainer, its jobs and the benches use of a registry, whichever store holds it.

    `model_root` is a local folder in both: staging folders are made there, and `model_dir(N)` is
    a folder holding version N's files (the registry itself, or a verified local copy of it)."""

    root: Path
    model_root: Path
    name: str
    actor: str | None

    # ---- versions
    @abc.abstractmethod
    def versions(self) -> builtins.list[int]:
        """Registered versions, ascending."""

    @abc.abstractmethod
    def model_dir(self, version: int) -> Path:
        """A local folder with the version's model.onnx, manifest.json (and evaluation.json); NotFound."""

    @abc.abstractmethod
    def manifest_json(self, version: int) -> str:
        """The manifest exactly as stored (what a release signs)."""

    @abc.abstractmethod
    def model_bytes(self, version: int) -> bytes: ...

    @abc.abstractmethod
    def evaluation(self, version: int) -> dict[str, Any] | None: ...

    @abc.abstractmethod
    def next_version(self) -> int:
        """The number the next unnumbered commit would get (a peek: nothing is reserved)."""

    @abc.abstractmethod
    def reserve_version(self) -> int:
        """A number no other commit, in this process or another, will be given: for a version
        whose manifest must carry its number before it is committed. Not handed out twice, even
        when the candidate is rejected (its number stays a gap)."""

    @abc.abstractmethod
    def commit(self, staging: Path, version: int | None = None) -> int:
        """Turn a staging folder (model.onnx + manifest.json whose sha256 matches, optional
        evaluation.json) into version `version` (default: the next one); Conflict if it exists."""

    @abc.abstractmethod
    def seed(self, default_model_dir: Path) -> bool:
        """On an empty registry: the shipped default model becomes version 1 and champion."""

    # ---- aliases and the champion's history
    @abc.abstractmethod
    def aliases(self) -> Aliases: ...

    @abc.abstractmethod
    def set_challenger(self, version: int | None) -> None: ...

    @abc.abstractmethod
    def promote(self, version: int, *, reason: str | None = None, sequence: int | None = None) -> Aliases:
        """Make `version` champion (appended to the history); clears challenger if it was that."""

    @abc.abstractmethod
    def rollback(self, *, reason: str | None = None, sequence: int | None = None) -> int:
        """Champion ← the champion before it (history popped); Conflict when there is none."""

    @abc.abstractmethod
    def champion_changes(self) -> builtins.list[ChampionChange]:
        """Every promote and rollback, oldest first."""

    # ---- decisions
    @abc.abstractmethod
    def record_decision(self, kind: str, version: int | None, **numbers: Any) -> dict[str, Any]:
        """Append one gate / release / rollback decision with the numbers it was taken on (never rewritten)."""

    @abc.abstractmethod
    def decisions(self) -> builtins.list[dict[str, Any]]: ...

    # ---- shared behaviour
    def manifest(self, version: int) -> ModelManifest:
        try:
            return ModelManifest.model_validate_json(self.manifest_json(version))
        except ValidationError as exc:
            raise ModelError(f"model version {version}: manifest does not match the schema: {exc}") from exc

    def get(self, version: int) -> ModelVersion:
        aliases = self.aliases()
        names = [a for a in ALIASES if getattr(aliases, a) == version]
        return ModelVersion(
            version=version,
            path=str(self.model_dir(version)),
            manifest=self.manifest(version),
            evaluation=self.evaluation(version),
            aliases=names,
        )

    def list(self) -> builtins.list[ModelVersion]:
        """Every readable version (a broken manifest is logged and left out)."""
        out = []
        for version in self.versions():
            try:
                out.append(self.get(version))
            except ModelError as exc:
                log.error("registry version %d unreadable: %s", version, exc.message)
        return out

    def resolve(self, name: str | int) -> int:
        """An alias or a version number (as int or digits) → a registered version; NotFound else."""
        if isinstance(name, int) or (isinstance(name, str) and name.isdigit()):
            version = int(name)
            self._require(version)
            return version
        if name not in ALIASES:
            raise NotFound(f"unknown alias {name!r}; aliases are {', '.join(ALIASES)}")
        version = getattr(self.aliases(), name)
        if version is None:
            raise NotFound(f"alias {name!r} is not set")
        return int(version)

    def _require(self, version: int) -> None:
        """NotFound unless `version` is registered."""
        self.model_dir(version)

    @contextlib.contextmanager
    def staging(self) -> Iterator[Path]:
        """A fresh folder beside the versions to assemble one in; removed unless committed."""
        path = Path(tempfile.mkdtemp(dir=self.model_root, prefix=_STAGING_PREFIX))
        try:
            yield path
        finally:
            if path.exists():
                _make_writable(path)
                shutil.rmtree(path, ignore_errors=True)

    def add(self, model_dir: Path, version: int | None = None) -> int:
        """Copy a model folder (model.onnx, manifest.json, optional evaluation.json) in as a new version."""
        model_dir = Path(model_dir)
        with self.staging() as staging:
            for name in (MODEL_FILENAME, MANIFEST_FILENAME, EVALUATION_FILENAME):
                src = model_dir / name
                if src.is_file():
                    shutil.copyfile(src, staging / name)
                elif name != EVALUATION_FILENAME:
                    raise ModelError(f"{model_dir}: no {name}")
            return self.commit(staging, version)

    def _clean_staging(self) -> None:
        # A crash mid-assembly leaves a staging folder; it never became a version.
        for path in self.model_root.glob(f"{_STAGING_PREFIX}*"):
            _make_writable(path)
            shutil.rmtree(path, ignore_errors=True)
            log.warning("removed unfinished staging folder %s", path)

    def _check_staging(self, staging: Path) -> tuple[ModelManifest, Path]:
        """The staging folder's manifest and model file, checked against each other."""
        if staging.parent.resolve() != self.model_root.resolve():
            raise BadInput(f"{staging} is not a staging folder of {self.model_root}")
        manifest = load_manifest(staging / MANIFEST_FILENAME)
        model_path = staging / MODEL_FILENAME
        if not model_path.is_file():
            raise ModelError(f"{staging}: no {MODEL_FILENAME}")
        digest = sha256_file(model_path)
        if digest != manifest.sha256:
            raise ModelError(f"{staging}: model sha256 {digest[:12]}… does not match its manifest")
        return manifest, model_path


class ModelRegistry(Registry):
    """A registry on files rooted at `root` (the model lives in `root/graspcnn/`). Thread-safe
    in-process; one trainer per site writes it (no cross-process lock): trainers sharing a site
    use `DatabaseRegistry`."""

    def __init__(self, root: Path, name: str = MODEL_NAME, *, actor: str | None = None) -> None:
        self.root = Path(root)
        self.name = name
        self.actor = actor
        self.model_root = self.root / name
        self.model_root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._reserved = 0  # the highest number reserve_version handed out in this process
        self._clean_staging()

    # ------------------------------------------------------------------ versions

    def versions(self) -> builtins.list[int]:
        """Registered versions, ascending (integer-named folders holding a manifest)."""
        found = []
        for path in self.model_root.iterdir():
            if path.is_dir() and path.name.isdigit() and (path / MANIFEST_FILENAME).is_file():
                found.append(int(path.name))
        return sorted(found)

    def model_dir(self, version: int) -> Path:
        path = self.model_root / str(int(version))
        if not (path / MANIFEST_FILENAME).is_file():
            raise NotFound(f"model version {version} is not in the registry")
        return path

    def manifest(self, version: int) -> ModelManifest:
        return load_manifest(self.model_dir(version) / MANIFEST_FILENAME)

    def manifest_json(self, version: int) -> str:
        return (self.model_dir(version) / MANIFEST_FILENAME).read_text(encoding="utf-8")

    def model_bytes(self, version: int) -> bytes:
        return (self.model_dir(version) / MODEL_FILENAME).read_bytes()

    def evaluation(self, version: int) -> dict[str, Any] | None:
        path = self.model_dir(version) / EVALUATION_FILENAME
        if not path.is_file():
            return None
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            log.warning("%s unreadable: %s", path, exc)
            return None
        return data if isinstance(data, dict) else None

    def next_version(self) -> int:
        with self._lock:
            versions = self.versions()
            return max((versions[-1] + 1) if versions else 1, self._reserved + 1)

    def reserve_version(self) -> int:
        # One process writes a file registry: a counter in memory is enough (numbers above the
        # highest folder; a reserved number whose job was rejected may come again after a restart).
        with self._lock:
            number = self.next_version()
            self._reserved = number
            return number

    def commit(self, staging: Path, version: int | None = None) -> int:
        """By renaming the staging folder into place (atomic); Conflict if that version exists."""
        staging = Path(staging)
        manifest, _ = self._check_staging(staging)
        with self._lock:
            number = self.next_version() if version is None else int(version)
            if number < 1:
                raise BadInput(f"versions start at 1, got {number}")
            target = self.model_root / str(number)
            if target.exists():
                raise Conflict(f"model version {number} already exists; versions are immutable")
            for f in staging.iterdir():
                with open(f, "rb") as fh:
                    os.fsync(fh.fileno())
                f.chmod(_READ_ONLY_FILE)
            staging.chmod(_READ_ONLY_DIR)
            # rename(2) of a directory is atomic; it fails rather than replace a non-empty one.
            os.rename(staging, target)
            fsync_dir(self.model_root)
        log.info("registered %s as version %d (sha256 %s)", manifest.version, number, manifest.sha256[:12])
        return number

    def seed(self, default_model_dir: Path) -> bool:
        with self._lock:
            if self.versions():
                return False
            version = self.add(default_model_dir, 1)
            self.promote(version, reason="seeded with the shipped default model")
            log.info("registry seeded with the default model %s as version 1 champion", default_model_dir)
            return True

    # ------------------------------------------------------------------ aliases

    @property
    def aliases_path(self) -> Path:
        return self.model_root / ALIASES_FILENAME

    def aliases(self) -> Aliases:
        path = self.aliases_path
        if not path.exists():
            return Aliases()
        try:
            return Aliases.model_validate_json(path.read_text(encoding="utf-8"))
        except (OSError, ValidationError) as exc:
            raise ModelError(f"{path}: aliases file unreadable: {exc}") from exc

    def _write_aliases(self, aliases: Aliases) -> None:
        aliases = aliases.model_copy(update={"updated_at": utc_now()})
        write_json_atomic(self.aliases_path, aliases.model_dump(mode="json"), sync_dir=True)

    def set_challenger(self, version: int | None) -> None:
        with self._lock:
            if version is not None:
                self.model_dir(version)
            self._write_aliases(self.aliases().model_copy(update={"challenger": version}))

    def promote(self, version: int, *, reason: str | None = None, sequence: int | None = None) -> Aliases:
        with self._lock:
            self.model_dir(version)
            current = self.aliases()
            history = list(current.champion_history)
            if current.champion != version:
                history.append(version)
            challenger = None if current.challenger == version else current.challenger
            updated = current.model_copy(
                update={"champion": version, "challenger": challenger, "champion_history": history}
            )
            self._write_aliases(updated)
            if current.champion != version:
                self._append_change("promote", version, current.champion, reason, sequence)
            return updated

    def rollback(self, *, reason: str | None = None, sequence: int | None = None) -> int:
        with self._lock:
            current = self.aliases()
            history = list(current.champion_history)
            if len(history) < 2:
                raise Conflict("there is no previous champion to roll back to")
            history.pop()
            previous = history[-1]
            self.model_dir(previous)
            self._write_aliases(
                current.model_copy(update={"champion": previous, "champion_history": history})
            )
            self._append_change("rollback", previous, current.champion, reason, sequence)
            return previous

    # The changes are appended after aliases.json is replaced (a failed write records none); a
    # crash between the two loses the line, not the alias: files give no transaction (the
    # database store does).
    @property
    def champion_changes_path(self) -> Path:
        return self.model_root / CHAMPION_CHANGES_FILENAME

    def _append_change(
        self, action: Literal["promote", "rollback"], version: int, previous: int | None,
        reason: str | None, sequence: int | None,
    ) -> None:
        change = ChampionChange(seq=len(self.champion_changes()) + 1, at=utc_now(), action=action,
                                version=version, previous=previous, reason=reason, sequence=sequence,
                                by=self.actor)
        _append_line(self.champion_changes_path, change.model_dump_json())

    def champion_changes(self) -> builtins.list[ChampionChange]:
        path = self.champion_changes_path
        if not path.exists():
            return []
        return [ChampionChange.model_validate_json(line)
                for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]

    # ------------------------------------------------------------------ decisions (issue 11)

    @property
    def decisions_path(self) -> Path:
        return self.model_root / DECISIONS_FILENAME

    def record_decision(self, kind: str, version: int | None, **numbers: Any) -> dict[str, Any]:
        """`graspcnn/decisions.jsonl`, one JSON object a line, fsynced: an audit trail, never rewritten."""
        entry = decision_entry(kind, version, numbers)
        with self._lock:
            _append_line(self.decisions_path, json.dumps(entry, separators=(",", ":"), default=str))
        return entry

    def decisions(self) -> builtins.list[dict[str, Any]]:
        path = self.decisions_path
        if not path.exists():
            return []
        return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def decision_entry(kind: str, version: int | None, numbers: dict[str, Any]) -> dict[str, Any]:
    """One decision as both stores keep and list it (JSON types only: what a reader gets back)."""
    entry = {"at": utc_now().isoformat(), "kind": kind, "version": version, **numbers}
    loaded: dict[str, Any] = json.loads(json.dumps(entry, default=str))
    return loaded


def _append_line(path: Path, line: str) -> None:
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(line + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def _make_writable(path: Path) -> None:
    with contextlib.suppress(OSError):
        path.chmod(0o755)
        for child in path.iterdir():
            child.chmod(0o644)
