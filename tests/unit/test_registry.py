"""Model registry: immutable integer versions, atomic aliases, champion history, seeding."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from services.trainer.registry import ALIASES_FILENAME, EVALUATION_FILENAME, ModelRegistry
from services.trainer.settings import DEFAULT_MODEL_DIR
from shared.errors import BadInput, Conflict, ModelError, NotFound
from shared.model_manifest import MANIFEST_FILENAME, MODEL_FILENAME, load_manifest, sha256_file


@pytest.fixture
def registry(tmp_path: Path) -> ModelRegistry:
    reg = ModelRegistry(tmp_path / "registry")
    assert reg.seed(DEFAULT_MODEL_DIR)
    return reg


def test_seeded_with_default_model_as_version_1_champion(registry: ModelRegistry) -> None:
    assert registry.versions() == [1]
    assert registry.resolve("champion") == 1
    assert registry.aliases().champion_history == [1]
    with pytest.raises(NotFound, match="challenger"):
        registry.resolve("challenger")
    model_dir = registry.model_dir(1)
    assert model_dir == registry.root / "graspcnn" / "1"
    assert (model_dir / MODEL_FILENAME).read_bytes() == (DEFAULT_MODEL_DIR / MODEL_FILENAME).read_bytes()
    assert registry.manifest_json(1) == (DEFAULT_MODEL_DIR / MANIFEST_FILENAME).read_text()
    assert registry.manifest(1).version == load_manifest(DEFAULT_MODEL_DIR / MANIFEST_FILENAME).version
    # Seeding again (every start) changes nothing; a reopened registry sees the same state.
    assert not registry.seed(DEFAULT_MODEL_DIR)
    again = ModelRegistry(registry.root)
    assert again.versions() == [1] and again.resolve("champion") == 1


def test_versions_are_immutable(registry: ModelRegistry) -> None:
    v2 = registry.add(registry.model_dir(1))
    assert v2 == 2 and registry.next_version() == 3
    with pytest.raises(Conflict, match="immutable"):
        registry.add(registry.model_dir(1), version=2)
    with pytest.raises(Conflict):
        registry.add(registry.model_dir(1), version=1)
    assert sha256_file(registry.model_dir(2) / MODEL_FILENAME) == registry.manifest(2).sha256
    # Committed files are read-only (a signal to humans and tools; root may still write).
    mode = (registry.model_dir(2) / MODEL_FILENAME).stat().st_mode & 0o777
    assert mode == 0o444
    assert not list(registry.model_root.glob(".staging-*"))


def test_staging_is_removed_unless_committed_and_checked(registry: ModelRegistry, tmp_path: Path) -> None:
    with pytest.raises(RuntimeError), registry.staging() as staging:
        (staging / MODEL_FILENAME).write_bytes(b"half a model")
        raise RuntimeError("export crashed")
    assert not staging.exists()
    assert registry.versions() == [1]
    with registry.staging() as staging:
        (staging / MODEL_FILENAME).write_bytes(b"not the model the manifest describes")
        (staging / MANIFEST_FILENAME).write_text(registry.manifest_json(1))
        with pytest.raises(ModelError, match="sha256"):
            registry.commit(staging)
    with pytest.raises(BadInput):
        registry.commit(tmp_path)  # not a staging folder of this registry
    # A staging folder left by a crash is cleaned at the next open and never listed.
    leftover = registry.model_root / ".staging-crashed"
    leftover.mkdir()
    (leftover / MODEL_FILENAME).write_bytes(b"x")
    assert ModelRegistry(registry.root).versions() == [1]
    assert not leftover.exists()


def test_commit_with_evaluation_lists_it(registry: ModelRegistry) -> None:
    with registry.staging() as staging:
        for name in (MODEL_FILENAME, MANIFEST_FILENAME):
            (staging / name).write_bytes((registry.model_dir(1) / name).read_bytes())
        (staging / EVALUATION_FILENAME).write_text(json.dumps({"gate": {"passed": True}}))
        version = registry.commit(staging)
    listed = {v.version: v for v in registry.list()}
    assert listed[version].evaluation == {"gate": {"passed": True}}
    assert listed[1].evaluation is None and listed[1].aliases == ["champion"]


def test_aliases_promote_and_rollback(registry: ModelRegistry) -> None:
    v2 = registry.add(registry.model_dir(1))
    v3 = registry.add(registry.model_dir(1))
    registry.set_challenger(v2)
    assert registry.resolve("challenger") == v2
    registry.promote(v2)
    aliases = registry.aliases()
    assert (aliases.champion, aliases.challenger, aliases.champion_history) == (v2, None, [1, v2])
    registry.promote(v3)
    registry.promote(v3)  # promoting the champion again does not grow the history
    assert registry.aliases().champion_history == [1, v2, v3]
    assert registry.rollback() == v2
    assert registry.rollback() == 1
    assert registry.resolve("champion") == 1
    with pytest.raises(Conflict, match="previous champion"):
        registry.rollback()
    with pytest.raises(NotFound):
        registry.promote(99)
    with pytest.raises(NotFound):
        registry.resolve("winner")
    assert registry.resolve("3") == 3 and registry.resolve(2) == 2
    with pytest.raises(NotFound):
        registry.resolve(7)


def test_alias_writes_are_atomic(registry: ModelRegistry, monkeypatch: pytest.MonkeyPatch) -> None:
    v2 = registry.add(registry.model_dir(1))
    path = registry.model_root / ALIASES_FILENAME
    before = path.read_text()

    def failing_replace(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        registry.promote(v2)
    monkeypatch.undo()
    # The old file is intact and no temp file is left behind.
    assert path.read_text() == before
    assert registry.resolve("champion") == 1
    assert [p.name for p in registry.model_root.iterdir() if p.name.startswith(".")] == []
    registry.promote(v2)
    assert json.loads(path.read_text())["champion"] == v2


def test_broken_aliases_file_is_a_model_error(registry: ModelRegistry) -> None:
    (registry.model_root / ALIASES_FILENAME).write_text("{not json")
    with pytest.raises(ModelError, match="aliases"):
        registry.resolve("champion")
