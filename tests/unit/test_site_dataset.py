"""Site dataset: de-duplication by sample id, samples and cursor in one transaction, reopening,
migrations — every test on SQLite and on PostgreSQL (a real server, a fresh database each)."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa

from services.trainer.site_dataset import SiteDataset, sqlite_url
from shared.errors import BadInput
from shared.messages import SampleRecord
from shared.patch_spec import SCORE_MAPS_VERSION
from tests.support.postgres import fresh_database, server_available


def page(
    gantry: str, start: int, n: int, *, label: int | None = 1, scene_every: int = 4,
    maps_version: int = SCORE_MAPS_VERSION,
) -> tuple[list[SampleRecord], np.ndarray]:
    """`n` records with cursors start+1..start+n and patches whose values encode the cursor;
    `label` 2 alternates labels 0/1 by cursor, None leaves them unlabelled."""
    now = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)
    records = [
        SampleRecord(
            sample_id=f"{gantry}/plan{c // 3}/{c % 3}",
            cursor=c,
            gantry_id=gantry,
            plan_id=f"plan{c // 3}",
            scene_id=f"{gantry}-scene{c // scene_every}",
            candidate_index=c % 3,
            chosen=c % 3 == 0,
            geometric=0.5,
            cnn=None,
            outcome={1: "held", 0: "empty"}.get(label) if label is not None else None,
            label=None if label is None else (c % 2 if label == 2 else label),
            created_at=now,
            maps_version=maps_version,
        )
        for c in range(start + 1, start + n + 1)
    ]
    patches = np.stack([np.full((9, 32, 32), c, np.float32) for c in range(start + 1, start + n + 1)])
    return records, patches.reshape(n, 9, 32, 32)


@pytest.fixture(params=["sqlite", "postgresql"])
def dataset_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        (tmp_path / "site").mkdir()
        yield sqlite_url(tmp_path / "site" / "dataset.db")
        return
    why_not = server_available()
    if why_not is not None:
        pytest.skip(why_not)
    with fresh_database() as url:
        yield url


@pytest.fixture
def store(dataset_url: str) -> Iterator[SiteDataset]:
    s = SiteDataset(dataset_url)
    yield s
    s.close()


def test_dedup_by_sample_id(store: SiteDataset) -> None:
    records, patches = page("g1", 0, 10)
    first = store.store_batch("g1", records, patches, 10)
    assert (first.inserted, first.duplicates, first.cursor) == (10, 0, 10)
    again = store.store_batch("g1", records, patches, 10)  # a re-sent page (its ack was lost)
    assert (again.inserted, again.duplicates) == (0, 10)
    overlap_r, overlap_p = page("g1", 5, 10)  # half old, half new
    mixed = store.store_batch("g1", overlap_r, overlap_p, 15)
    assert (mixed.inserted, mixed.duplicates, mixed.cursor) == (5, 5, 15)
    # A page repeating a sample inside itself stores it once.
    r, p = page("g1", 15, 2)
    dup = store.store_batch("g1", [*r, r[0]], np.concatenate([p, p[:1]]), 17)
    assert (dup.inserted, dup.duplicates) == (2, 1)
    assert store.count() == store.count("g1") == 17
    (cur,) = store.cursors()
    assert (cur.gantry_id, cur.cursor, cur.samples_pulled, cur.duplicates) == ("g1", 17, 17, 16)
    # The stored patch is the first one seen, bit for bit.
    ds = store.to_dataset()
    row = ds.sample_ids.tolist().index(records[3].sample_id)
    assert np.all(ds.patches[row] == 4.0)


def test_unlabelled_samples_are_skipped_and_labels_kept(store: SiteDataset) -> None:
    r_unl, p_unl = page("g2", 0, 3, label=None)
    r_mix, p_mix = page("g2", 3, 6, label=2)
    result = store.store_batch("g2", [*r_unl, *r_mix], np.concatenate([p_unl, p_mix]), 9)
    assert (result.inserted, result.unlabelled) == (6, 3)
    ds = store.to_dataset()
    assert len(ds) == 6 and set(ds.sources.tolist()) == {"outcome"}
    by_id = dict(zip(ds.sample_ids.tolist(), ds.labels.tolist(), strict=True))
    assert all(by_id[r.sample_id] == r.label for r in r_mix)
    held_out = store.to_dataset(exclude_scenes={r_mix[0].scene_id})
    assert r_mix[0].scene_id not in held_out.scene_ids.tolist() and 0 < len(held_out) < 6


def test_patches_of_other_score_maps_are_skipped(store: SiteDataset) -> None:
    old_r, old_p = page("g3", 0, 4, maps_version=SCORE_MAPS_VERSION - 1)  # logged before the maps changed
    new_r, new_p = page("g3", 4, 2)
    result = store.store_batch("g3", [*old_r, *new_r], np.concatenate([old_p, new_p]), 6)
    assert (result.inserted, result.stale_maps, result.cursor) == (2, 4, 6)
    assert sorted(store.to_dataset().sample_ids.tolist()) == sorted(r.sample_id for r in new_r)


def test_cursor_and_samples_commit_together(store: SiteDataset) -> None:
    records, patches = page("g1", 0, 4)
    store.store_batch("g1", records, patches, 4)

    def fail_on_cursor_update(conn: Any, cursor: Any, statement: str, *args: Any) -> None:
        if statement.lstrip().upper().startswith("UPDATE CURSORS"):
            raise RuntimeError("power cut between samples and cursor")

    sa.event.listen(store.engine, "before_cursor_execute", fail_on_cursor_update)
    more_r, more_p = page("g1", 4, 4)
    with pytest.raises(RuntimeError, match="power cut"):
        store.store_batch("g1", more_r, more_p, 8)
    sa.event.remove(store.engine, "before_cursor_execute", fail_on_cursor_update)
    # Neither the samples nor the cursor moved: the page will be pulled again, nothing is lost.
    assert store.cursor("g1") == 4 and store.count() == 4
    result = store.store_batch("g1", more_r, more_p, 8)
    assert (result.inserted, store.cursor("g1"), store.count()) == (4, 8, 8)


def test_malformed_pages_write_nothing(store: SiteDataset) -> None:
    records, patches = page("g1", 0, 3)
    with pytest.raises(BadInput, match="float32"):
        store.store_batch("g1", records, patches[:2], 3)
    with pytest.raises(BadInput, match="float32"):
        store.store_batch("g1", records, patches.astype(np.float64), 3)
    with pytest.raises(BadInput, match="gantry"):
        store.store_batch("g2", records, patches, 3)
    assert store.count() == 0 and store.cursor("g1") == 0 and store.cursors() == []


def test_reopen_keeps_samples_cursors_and_meta(dataset_url: str) -> None:
    url = dataset_url
    store = SiteDataset(url)
    for g in ("g1", "g2"):
        records, patches = page(g, 0, 5)
        store.store_batch(g, records, patches, 5)
    store.set_meta("labelled_at_last_train", "7")
    store.set_meta("labelled_at_last_train", "10")
    ids = store.sample_ids()
    store.close()

    reopened = SiteDataset(url)
    try:
        assert reopened.sample_ids() == ids and reopened.count() == 10
        assert {c.gantry_id: c.cursor for c in reopened.cursors()} == {"g1": 5, "g2": 5}
        assert reopened.get_meta("labelled_at_last_train") == "10"
        assert reopened.get_meta("missing", "d") == "d"
        last = reopened.cursors()[0].last_pull_at
        assert last is not None and last.tzinfo is not None
        ds = reopened.to_dataset()
        assert ds.patches.shape == (10, 9, 32, 32) and ds.patches.dtype == np.float32
        reopened.set_cursor("g1", 2)  # a gantry whose log restarted
        assert reopened.cursor("g1") == 2
    finally:
        reopened.close()


def test_schema_is_the_migrations_head_and_matches_the_tables(store: SiteDataset) -> None:
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    from services.trainer.schema import current_revision, head_revision
    from services.trainer.site_dataset import metadata

    assert current_revision(store.engine) == head_revision() == store.schema_revision
    with store.engine.connect() as conn:
        diffs = compare_metadata(MigrationContext.configure(conn), metadata)
    assert diffs == [], diffs  # the migrations build exactly the tables the code declares


def test_a_dataset_from_before_migrations_is_stamped_and_upgraded(dataset_url: str) -> None:
    from services.trainer.schema import current_revision, head_revision
    from services.trainer.site_dataset import cursors, meta, samples

    engine = sa.create_engine(dataset_url)
    old = sa.MetaData()
    for table in (cursors, meta):  # what `create_all` made before alembic
        table.to_metadata(old)
    added_later = {"plant_id", "validated", "propensity", "reason"}  # revision 0004
    sa.Table("samples", old, *(sa.Column(c.name, c.type, primary_key=c.primary_key, nullable=c.nullable)
                               for c in samples.columns if c.name not in added_later))
    old.create_all(engine)
    with engine.begin() as conn:
        conn.execute(meta.insert().values(key="labelled_at_last_train", value="3"))
    engine.dispose()
    store = SiteDataset(dataset_url)
    try:
        assert current_revision(store.engine) == head_revision()
        assert store.get_meta("labelled_at_last_train") == "3"  # its rows survived
    finally:
        store.close()


def test_a_full_disk_fails_the_page_keeps_the_cursor_and_shows_until_a_commit(tmp_path: Path) -> None:
    """SQLite may not grow the file (a full disk): the page is refused as a whole, the cursor
    stays where it was (the gantry keeps the page), `writable` is false until a commit succeeds."""
    (tmp_path / "site").mkdir()
    store = SiteDataset(sqlite_url(tmp_path / "site" / "dataset.db"))
    full = {"on": False}

    @sa.event.listens_for(store.engine, "connect")
    def _limit(dbapi_conn: Any, _record: Any) -> None:
        if full["on"]:
            pages = dbapi_conn.execute("PRAGMA page_count").fetchone()[0]
            dbapi_conn.execute(f"PRAGMA max_page_count = {pages}")

    try:
        store.store_batch("g1", *page("g1", 0, 3), 3)
        full["on"] = True
        store.engine.dispose()  # new connections: the limit applies to them
        with pytest.raises(sa.exc.OperationalError, match="full"):
            store.store_batch("g1", *page("g1", 3, 40), 43)
        assert not store.writable and "full" in (store.last_write_error or "")
        assert store.cursor("g1") == 3 and store.count() == 3
        full["on"] = False
        store.engine.dispose()
        result = store.store_batch("g1", *page("g1", 3, 40), 43)
        assert result.inserted == 40 and store.writable and store.cursor("g1") == 43
    finally:
        store.close()


def _logged_plan_page(gantry: str, plan: str, plant: str | None, scene: str, executed: int, outcome: str,
                      cursor0: int) -> tuple[list[SampleRecord], np.ndarray]:
    """One schema-4 plan of 3 candidates as a grasp service's `include=all` page sends it."""
    now = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)
    records = [SampleRecord(sample_id=f"{gantry}/{plan}/{i}", cursor=cursor0 + i, gantry_id=gantry, plan_id=plan,
                            scene_id=scene, candidate_index=i, chosen=i == executed, geometric=0.1 * i,
                            outcome=outcome, label=({"held": 1, "empty": 0}[outcome] if i == executed else None),
                            created_at=now, validated=i != 2, propensity=(0.9 if i == executed else 0.05),
                            reason="blocked" if outcome == "empty" else None, plant_id=plant,
                            maps_version=SCORE_MAPS_VERSION)
               for i in range(3)]
    patches = np.stack([np.full((9, 32, 32), 10 * cursor0 + i, np.float32) for i in range(3)])
    return records, patches


def test_plants_split_the_dataset_and_logged_plans_keep_their_candidates(store: SiteDataset) -> None:
    r1, p1 = _logged_plan_page("g1", "pa", "plant-A", "frame-1", 1, "held", 1)
    r2, p2 = _logged_plan_page("g1", "pb", "plant-A", "frame-2", 0, "empty", 4)  # the same plant, another frame
    r3, p3 = _logged_plan_page("g1", "pc", None, "frame-3", 2, "held", 7)  # an older service: no plant
    result = store.store_batch("g1", [*r1, *r2, *r3], np.concatenate([p1, p2, p3]), 9)
    # Only executed candidates are labels; their neighbours are kept apart, never as labels.
    assert (result.inserted, result.unlabelled) == (3, 6)
    ds = store.to_dataset()
    assert sorted(ds.scene_ids.tolist()) == ["frame-3", "plant-A", "plant-A"]
    assert ds.scene_count == 2  # both frames of plant-A land on one side of any split
    plans = {p.plan_id: p for p in store.logged_outcomes()}
    assert set(plans) == {"g1/pa", "g1/pb", "g1/pc"}
    pb = plans["g1/pb"]
    assert pb.plant == "plant-A" and pb.reward == 0 and pb.reason == "blocked"
    assert pb.executed == 0 and pb.propensity == pytest.approx(0.9)
    assert pb.candidate_index.tolist() == [0, 1, 2] and pb.valid.tolist() == [True, True, False]
    np.testing.assert_array_equal(pb.patches[:, 0, 0, 0], [40, 41, 42])  # each candidate's own patch
    assert plans["g1/pc"].plant == "frame-3"
    assert [p.plan_id for p in store.logged_outcomes({"plant-A"})] == ["g1/pa", "g1/pb"]
    # A re-sent page stores nothing twice.
    again = store.store_batch("g1", r1, p1, 9)
    assert again.inserted == 0 and len(store.logged_outcomes()) == 3
