"""The model registry: `graspcnn/<N>/model.onnx` + `manifest.json` (Triton's layout) plus aliases.

Versions are integers that never change once written: a version is assembled in a staging folder
beside the versions and renamed into place (one atomic rename; the folder and its files are then
made read-only). Aliases (`champion` = what gantries serve, `challenger` = under evaluation) and
the champion history (for rollback) live in `graspcnn/aliases.json`, replaced atomically. An
optional `evaluation.json` beside the manifest records the evaluation gate's numbers
(ModelManifest's `metrics` is the training report and takes no extra fields).
"""

from __future__ import annotations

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
    "DECISIONS_FILENAME",
    "EVALUATION_FILENAME",
    "MODEL_NAME",
    "Alias",
    "Aliases",
    "ModelRegistry",
    "ModelVersion",
]

log = logging.getLogger(__name__)

MODEL_NAME = "graspcnn"
ALIASES_FILENAME = "aliases.json"
EVALUATION_FILENAME = "evaluation.json"
DECISIONS_FILENAME = "decisions.jsonl"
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


class ModelVersion(BaseModel):
    """One registered version as the API lists it."""

    version: int
    path: str
    manifest: ModelManifest
    evaluation: dict[str, Any] | None = None
    aliases: list[str] = Field(default_factory=list)


class ModelRegistry:
    """A registry rooted at `root` (the model lives in `root/graspcnn/`). Thread-safe in-process;
    one trainer per site writes it (no cross-process lock)."""

    def __init__(self, root: Path, name: str = MODEL_NAME) -> None:
        self.root = Path(root)
        self.model_root = self.root / name
        self.model_root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._clean_staging()

    # ------------------------------------------------------------------ versions

    def _clean_staging(self) -> None:
        # A crash mid-assembly leaves a staging folder; it never became a version.
        for path in self.model_root.glob(f"{_STAGING_PREFIX}*"):
            _make_writable(path)
            shutil.rmtree(path, ignore_errors=True)
            log.warning("removed unfinished staging folder %s", path)

    def versions(self) -> list[int]:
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
        """The manifest exactly as stored (what a release signs)."""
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

    def list(self) -> list[ModelVersion]:
        """Every readable version (a broken manifest is logged and left out)."""
        out = []
        for version in self.versions():
            try:
                out.append(self.get(version))
            except ModelError as exc:
                log.error("registry version %d unreadable: %s", version, exc.message)
        return out

    def next_version(self) -> int:
        versions = self.versions()
        return (versions[-1] + 1) if versions else 1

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

    def commit(self, staging: Path, version: int | None = None) -> int:
        """Turn a staging folder (model.onnx + manifest.json whose sha256 matches) into version
        `version` (default: the next one) by renaming it; Conflict if that version exists."""
        staging = Path(staging)
        if staging.parent.resolve() != self.model_root.resolve():
            raise BadInput(f"{staging} is not a staging folder of {self.model_root}")
        manifest = load_manifest(staging / MANIFEST_FILENAME)
        model_path = staging / MODEL_FILENAME
        if not model_path.is_file():
            raise ModelError(f"{staging}: no {MODEL_FILENAME}")
        digest = sha256_file(model_path)
        if digest != manifest.sha256:
            raise ModelError(f"{staging}: model sha256 {digest[:12]}… does not match its manifest")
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

    def seed(self, default_model_dir: Path) -> bool:
        """On an empty registry: the shipped default model becomes version 1 and champion."""
        with self._lock:
            if self.versions():
                return False
            version = self.add(default_model_dir, 1)
            self.promote(version)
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

    def resolve(self, name: str | int) -> int:
        """An alias or a version number (as int or digits) → a registered version; NotFound else."""
        if isinstance(name, int) or (isinstance(name, str) and name.isdigit()):
            version = int(name)
            self.model_dir(version)
            return version
        if name not in ALIASES:
            raise NotFound(f"unknown alias {name!r}; aliases are {', '.join(ALIASES)}")
        version = getattr(self.aliases(), name)
        if version is None:
            raise NotFound(f"alias {name!r} is not set")
        return int(version)

    def set_challenger(self, version: int | None) -> None:
        with self._lock:
            if version is not None:
                self.model_dir(version)
            self._write_aliases(self.aliases().model_copy(update={"challenger": version}))

    def promote(self, version: int) -> Aliases:
        """Make `version` champion (appended to the history); clears challenger if it was that."""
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
            return updated

    def rollback(self) -> int:
        """Champion ← the champion before it (history popped); Conflict when there is none."""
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
            return previous


    # ------------------------------------------------------------------ decisions (issue 11)

    @property
    def decisions_path(self) -> Path:
        return self.model_root / DECISIONS_FILENAME

    def record_decision(self, kind: str, version: int | None, **numbers: Any) -> dict[str, Any]:
        """Append one gate / release / rollback decision with the numbers it was taken on
        (`graspcnn/decisions.jsonl`, one JSON object a line, fsynced: an audit trail, never rewritten)."""
        entry = {"at": utc_now().isoformat(), "kind": kind, "version": version, **numbers}
        line = json.dumps(entry, separators=(",", ":"), default=str) + "\n"
        with self._lock, open(self.decisions_path, "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
        return entry

    def decisions(self) -> builtins.list[dict[str, Any]]:
        path = self.decisions_path
        if not path.exists():
            return []
        return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def _make_writable(path: Path) -> None:
    with contextlib.suppress(OSError):
        path.chmod(0o755)
        for child in path.iterdir():
            child.chmod(0o644)
