"""Model registry: immutable integer versions, atomic aliases, champion history, seeding,
decisions — every contract test on the three stores: files (one machine), the database store on
SQLite and on PostgreSQL (a real server, a fresh database each); then what only one store does."""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path

import pytest
import sqlalchemy as sa

from services.trainer.registry import ALIASES_FILENAME, EVALUATION_FILENAME, ModelRegistry, Registry
from services.trainer.registry_db import DatabaseRegistry, DatabaseReleaseSequence
from services.trainer.settings import DEFAULT_MODEL_DIR
from services.trainer.site_dataset import SiteDataset, sqlite_url
from shared.errors import BadInput, Conflict, ModelError, NotFound
from shared.model_manifest import MANIFEST_FILENAME, MODEL_FILENAME, load_manifest, sha256_file
from tests.support.postgres import fresh_database, server_available

Opener = Callable[[Path], Registry]  # a registry of the same store, with its local folder at the path


@pytest.fixture(params=["files", "sqlite", "postgresql"])
def opener(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Opener]:
    """Opens registries of one store: for the database ones, each with its own engine (as two
    trainer processes would) and its own local folder (as two hosts would)."""
    if request.param == "files":
        yield lambda root: ModelRegistry(tmp_path / "registry")
        return
    engines: list[sa.Engine] = []

    def database_opener(url: str) -> Opener:
        def open_(root: Path) -> Registry:
            dataset = SiteDataset(url)  # the trainer's engine: SQLite pragmas, migrations
            engines.append(dataset.engine)
            return DatabaseRegistry(dataset.engine, root)
        return open_

    try:
        if request.param == "sqlite":
            yield database_opener(sqlite_url(tmp_path / "site.db"))
            return
        why_not = server_available()
        if why_not is not None:
            pytest.skip(why_not)
        with fresh_database() as url:
            yield database_opener(url)
    finally:
        for engine in engines:
            engine.dispose()


@pytest.fixture
def registry(opener: Opener, tmp_path: Path) -> Registry:
    reg = opener(tmp_path / "host-a")
    assert reg.seed(DEFAULT_MODEL_DIR)
    return reg


def test_seeded_with_default_model_as_version_1_champion(registry: Registry, opener: Opener, tmp_path: Path) -> None:
    assert registry.versions() == [1]
    assert registry.resolve("champion") == 1
    assert registry.aliases().champion_history == [1]
    with pytest.raises(NotFound, match="challenger"):
        registry.resolve("challenger")
    model_dir = registry.model_dir(1)
    assert model_dir == registry.model_root / "1"
    assert (model_dir / MODEL_FILENAME).read_bytes() == (DEFAULT_MODEL_DIR / MODEL_FILENAME).read_bytes()
    assert registry.manifest_json(1) == (DEFAULT_MODEL_DIR / MANIFEST_FILENAME).read_text()
    assert registry.model_bytes(1) == (DEFAULT_MODEL_DIR / MODEL_FILENAME).read_bytes()
    assert registry.manifest(1).version == load_manifest(DEFAULT_MODEL_DIR / MANIFEST_FILENAME).version
    (change,) = registry.champion_changes()
    assert (change.action, change.version, change.previous) == ("promote", 1, None)
    assert change.reason and "default" in change.reason
    # Seeding again (every start) changes nothing; a reopened registry (another host's, for the
    # database stores) sees the same state.
    assert not registry.seed(DEFAULT_MODEL_DIR)
    again = opener(tmp_path / "host-b")
    assert not again.seed(DEFAULT_MODEL_DIR)
    assert again.versions() == [1] and again.resolve("champion") == 1
    assert (again.model_dir(1) / MODEL_FILENAME).read_bytes() == (DEFAULT_MODEL_DIR / MODEL_FILENAME).read_bytes()
    assert len(again.champion_changes()) == 1


def test_versions_are_immutable(registry: Registry) -> None:
    v2 = registry.add(registry.model_dir(1))
    assert v2 == 2 and registry.next_version() == 3
    with pytest.raises(Conflict, match="immutable"):
        registry.add(registry.model_dir(1), version=2)
    with pytest.raises(Conflict):
        registry.add(registry.model_dir(1), version=1)
    assert sha256_file(registry.model_dir(2) / MODEL_FILENAME) == registry.manifest(2).sha256
    # Committed files (or their local copies) are read-only (a signal to humans and tools).
    mode = (registry.model_dir(2) / MODEL_FILENAME).stat().st_mode & 0o777
    assert mode == 0o444
    assert not list(registry.model_root.glob(".staging-*"))


def test_reserved_numbers_are_never_handed_out_again(registry: Registry) -> None:
    first = registry.reserve_version()
    second = registry.reserve_version()
    assert (first, second) == (2, 3)
    assert registry.next_version() == 4
    # A reserved number is the version its commit gets; an unnumbered commit goes above them all.
    with registry.staging() as staging:
        for name in (MODEL_FILENAME, MANIFEST_FILENAME):
            (staging / name).write_bytes((registry.model_dir(1) / name).read_bytes())
        assert registry.commit(staging, second) == 3
    assert registry.add(registry.model_dir(1)) == 4
    assert registry.versions() == [1, 3, 4]  # 2 stays a gap (its candidate was rejected)


def test_staging_is_removed_unless_committed_and_checked(registry: Registry, tmp_path: Path) -> None:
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
    assert type(registry)(*_reopen_args(registry)).versions() == [1]
    assert not leftover.exists()


def _reopen_args(registry: Registry) -> tuple[object, ...]:
    return (registry.engine, registry.root) if isinstance(registry, DatabaseRegistry) else (registry.root,)


def test_commit_with_evaluation_lists_it(registry: Registry) -> None:
    with registry.staging() as staging:
        for name in (MODEL_FILENAME, MANIFEST_FILENAME):
            (staging / name).write_bytes((registry.model_dir(1) / name).read_bytes())
        (staging / EVALUATION_FILENAME).write_text(json.dumps({"gate": {"passed": True}}))
        version = registry.commit(staging)
    listed = {v.version: v for v in registry.list()}
    assert listed[version].evaluation == {"gate": {"passed": True}}
    assert listed[1].evaluation is None and listed[1].aliases == ["champion"]


def test_aliases_promote_and_rollback(registry: Registry) -> None:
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


def test_every_champion_change_is_on_record_with_time_and_reason(registry: Registry) -> None:
    v2 = registry.add(registry.model_dir(1))
    v3 = registry.add(registry.model_dir(1))
    t0 = datetime.now(UTC)
    registry.promote(v2, reason="passed the gate", sequence=10)
    registry.promote(v2, reason="released again")  # not a change of champion: not recorded
    registry.promote(v3, reason="deployed by hand", sequence=11)
    registry.rollback(reason="field success dropped", sequence=12)
    changes = registry.champion_changes()
    assert [(c.seq, c.action, c.version, c.previous, c.reason, c.sequence) for c in changes[1:]] == [
        (2, "promote", v2, 1, "passed the gate", 10),
        (3, "promote", v3, v2, "deployed by hand", 11),
        (4, "rollback", v2, v3, "field success dropped", 12),
    ]
    assert all(c.at >= t0 and c.at.tzinfo is not None for c in changes[1:])
    assert registry.aliases().champion_history == [1, v2]


def test_decisions_are_appended_in_order_with_their_numbers(registry: Registry) -> None:
    first = registry.record_decision("reject", None, candidate="graspcnn-2", deltas={"auc": -0.1}, reasons=["worse"])
    second = registry.record_decision("pass", 2, champion=1, at_epoch=7)
    got = registry.decisions()
    assert got == [first, second]
    assert got[0]["kind"] == "reject" and got[0]["version"] is None and got[0]["deltas"] == {"auc": -0.1}
    assert got[1]["champion"] == 1 and datetime.fromisoformat(got[1]["at"]).tzinfo is not None


# ---------------------------------------------------------------- the file store only


@pytest.fixture
def file_registry(tmp_path: Path) -> ModelRegistry:
    reg = ModelRegistry(tmp_path / "registry")
    assert reg.seed(DEFAULT_MODEL_DIR)
    return reg


def test_file_store_keeps_tritons_layout(file_registry: ModelRegistry) -> None:
    assert file_registry.model_dir(1) == file_registry.root / "graspcnn" / "1"


def test_alias_writes_are_atomic(file_registry: ModelRegistry, monkeypatch: pytest.MonkeyPatch) -> None:
    registry = file_registry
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


def test_broken_aliases_file_is_a_model_error(file_registry: ModelRegistry) -> None:
    registry = file_registry
    (registry.model_root / ALIASES_FILENAME).write_text("{not json")
    with pytest.raises(ModelError, match="aliases"):
        registry.resolve("champion")


# ---------------------------------------------------------------- the database store only


@pytest.fixture
def db_opener(opener: Opener, request: pytest.FixtureRequest) -> Opener:
    if request.node.callspec.params["opener"] == "files":
        pytest.skip("the file store is one process's")
    return opener


def test_two_trainers_never_get_the_same_version_number(db_opener: Opener, tmp_path: Path) -> None:
    """Two registries on one database (separate engines, separate local folders), reserving and
    committing at once from threads: every number once, every commit in, none refused."""
    regs = [db_opener(tmp_path / f"host-{i}") for i in range(2)]
    assert regs[0].seed(DEFAULT_MODEL_DIR) is True and regs[1].seed(DEFAULT_MODEL_DIR) is False
    source = regs[0].model_dir(1)
    got: list[list[int]] = [[], []]
    errors: list[BaseException] = []
    start = threading.Barrier(2)

    def work(i: int) -> None:
        try:
            start.wait()
            for n in range(6):
                if n % 2:
                    got[i].append(regs[i].reserve_version())  # a candidate that may be rejected
                else:
                    got[i].append(regs[i].add(source))
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    numbers = got[0] + got[1]
    assert len(numbers) == len(set(numbers)) == 12, got
    assert sorted(numbers) == list(range(2, 14))
    committed = {n for i in range(2) for k, n in enumerate(got[i]) if k % 2 == 0}
    assert set(regs[1].versions()) == committed | {1} == set(regs[0].versions())


def test_alias_moves_and_decisions_from_two_trainers_are_all_kept(db_opener: Opener, tmp_path: Path) -> None:
    regs = [db_opener(tmp_path / f"host-{i}") for i in range(2)]
    regs[0].seed(DEFAULT_MODEL_DIR)
    versions = [regs[0].add(regs[0].model_dir(1)) for _ in range(4)]
    errors: list[BaseException] = []
    start = threading.Barrier(2)

    def work(i: int) -> None:
        try:
            start.wait()
            for n in range(10):
                regs[i].promote(versions[(n + i) % 4], reason=f"t{i}-{n}")
                regs[i].record_decision("pass", versions[n % 4], trainer=i, n=n)
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    decisions = regs[1].decisions()
    assert sorted((d["trainer"], d["n"]) for d in decisions) == [(i, n) for i in range(2) for n in range(10)]
    changes = regs[0].champion_changes()
    # Each change's `previous` is the champion the one before it left: the moves were serialised.
    for before, after in zip(changes, changes[1:], strict=False):
        assert after.previous == before.version, (before, after)
    assert regs[1].aliases().champion == changes[-1].version


def test_a_standby_host_serves_the_leaders_version_from_the_database(db_opener: Opener, tmp_path: Path) -> None:
    leader = db_opener(tmp_path / "leader")
    leader.seed(DEFAULT_MODEL_DIR)
    with leader.staging() as staging:
        for name in (MODEL_FILENAME, MANIFEST_FILENAME):
            (staging / name).write_bytes((DEFAULT_MODEL_DIR / name).read_bytes())
        (staging / EVALUATION_FILENAME).write_text(json.dumps({"gate": {"passed": True}}))
        v2 = leader.commit(staging, leader.reserve_version())
    leader.promote(v2, reason="passed the gate")
    standby = db_opener(tmp_path / "standby")  # nothing of the leader's folder is visible to it
    assert standby.resolve("champion") == v2
    assert standby.model_bytes(v2) == (DEFAULT_MODEL_DIR / MODEL_FILENAME).read_bytes()
    assert standby.manifest_json(v2) == leader.manifest_json(v2)
    local = standby.model_dir(v2)
    assert local.is_relative_to(tmp_path / "standby")
    assert sha256_file(local / MODEL_FILENAME) == standby.manifest(v2).sha256
    assert json.loads((local / EVALUATION_FILENAME).read_text()) == {"gate": {"passed": True}}
    assert standby.get(v2).aliases == ["champion"] and standby.get(v2).evaluation == {"gate": {"passed": True}}


def test_a_local_copy_from_another_database_is_replaced(db_opener: Opener, tmp_path: Path) -> None:
    reg = db_opener(tmp_path / "host")
    reg.seed(DEFAULT_MODEL_DIR)
    stale = reg.model_root / "2"
    stale.mkdir()
    (stale / MANIFEST_FILENAME).write_text('{"version": "someone else\'s"}')
    (stale / MODEL_FILENAME).write_bytes(b"not this model")
    v2 = reg.add(reg.model_dir(1))
    assert v2 == 2
    assert reg.model_dir(2) == stale
    assert (stale / MANIFEST_FILENAME).read_text() == reg.manifest_json(2)
    assert sha256_file(stale / MODEL_FILENAME) == reg.manifest(2).sha256


@pytest.mark.parametrize("statement", [
    "UPDATE gate_decisions SET kind = 'pass'",
    "DELETE FROM gate_decisions",
    "UPDATE champion_changes SET version = 1",
    "DELETE FROM champion_changes",
    "UPDATE model_versions SET sha256 = 'x'",
])
def test_decisions_and_history_are_append_only_and_versions_immutable(registry: Registry, statement: str) -> None:
    if not isinstance(registry, DatabaseRegistry):
        pytest.skip("the database's triggers")
    registry.record_decision("reject", None, candidate="graspcnn-2")
    with pytest.raises(sa.exc.DBAPIError, match="refused"), registry.engine.begin() as conn:
        conn.execute(sa.text(statement))
    assert len(registry.decisions()) == 1 and len(registry.champion_changes()) == 1
    assert registry.model_bytes(1) == (DEFAULT_MODEL_DIR / MODEL_FILENAME).read_bytes()


def test_release_sequence_is_shared_and_only_grows(db_opener: Opener, tmp_path: Path) -> None:
    regs = [db_opener(tmp_path / f"host-{i}") for i in range(2)]
    assert isinstance(regs[0], DatabaseRegistry) and isinstance(regs[1], DatabaseRegistry)
    far = 10**15  # above any wall clock in ms: the counter, not the clock, decides
    a = DatabaseReleaseSequence(regs[0], floor=far)
    b = DatabaseReleaseSequence(regs[1])
    got = [a.next(), b.next(), a.next(), b.next()]
    assert got == [far + 1, far + 2, far + 3, far + 4]
    assert b.last == far + 4
    DatabaseReleaseSequence(regs[1], floor=5)  # a lower floor never moves it back
    assert a.next() == far + 5


def test_the_registry_migration_goes_down_and_up(db_opener: Opener, tmp_path: Path) -> None:
    from alembic import command

    from services.trainer.schema import _config, current_revision, head_revision

    reg = db_opener(tmp_path / "host")
    assert isinstance(reg, DatabaseRegistry)
    reg.seed(DEFAULT_MODEL_DIR)
    cfg = _config()
    with reg.engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.downgrade(cfg, "0002")
    with reg.engine.connect() as conn:
        assert "model_versions" not in sa.inspect(conn).get_table_names()
    again = DatabaseRegistry(reg.engine, tmp_path / "host")  # upgrades to head on open
    assert current_revision(reg.engine) == head_revision()
    assert again.versions() == [] and again.seed(DEFAULT_MODEL_DIR)


def test_a_file_registry_moves_into_the_database_once(db_opener: Opener, tmp_path: Path) -> None:
    """A site switching to the database keeps its versions, champion history, challenger and
    decisions: the first trainer to open it imports the file registry at its registry folder."""
    from services.trainer.registry_db import open_registry

    root = tmp_path / "host"
    files = ModelRegistry(root)
    files.seed(DEFAULT_MODEL_DIR)
    v2, v3, v4 = (files.add(files.model_dir(1)) for _ in range(3))
    files.promote(v2)
    files.promote(v3)
    files.rollback()
    files.set_challenger(v4)
    files.record_decision("pass", v2, job_id="j2")
    files.record_decision("reject", None, candidate="graspcnn-x")
    probe = db_opener(tmp_path / "probe")  # the database's engine (and its schema)
    assert isinstance(probe, DatabaseRegistry) and probe.versions() == []
    moved = open_registry(root, probe.engine)
    assert isinstance(moved, DatabaseRegistry)
    assert moved.versions() == [1, 2, 3, 4]
    aliases = moved.aliases()
    assert (aliases.champion, aliases.challenger, aliases.champion_history) == (v2, v4, [1, v2])
    assert moved.decisions() == files.decisions()
    assert all(moved.model_bytes(v) == files.model_bytes(v) and moved.manifest_json(v) == files.manifest_json(v)
               for v in (1, 2, 3, 4))
    assert moved.reserve_version() == 5
    moved.promote(v3, reason="after the move")
    # Opened again (every start, or the second trainer): nothing imported twice.
    again = open_registry(root, probe.engine)
    assert again.versions() == [1, 2, 3, 4] and len(again.decisions()) == 2
    assert again.aliases().champion_history == [1, v2, v3]
