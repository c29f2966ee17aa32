"""The grasp sample log on a real SQLite file: cursors, outcome joins, the labelled feed, ack/prune, reopen."""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from services.grasp.sample_log import LoggedCandidate, PruneResult, SampleLog
from shared.errors import BadInput
from shared.messages import GraspOutcome
from shared.plan import Candidate, GraspPlan

GANTRY = "g1"


class Clock:
    def __init__(self, t: float = 1_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def make_plan(plan_id: str, k: int = 3, chosen: int = 1) -> tuple[GraspPlan, np.ndarray, list[LoggedCandidate]]:
    rng = np.random.default_rng(abs(hash(plan_id)) % 2**32)
    patches = rng.random((k, 9, 32, 32), dtype=np.float32)
    cands = [Candidate(pixel=(10 * i, 20), geometric=0.1 * i, cnn=0.5, score=0.2) for i in range(k)]
    plan = GraspPlan(scene=f"scene-{plan_id}", plan_id=plan_id, cycle_id=f"c-{plan_id}", status="ok",
                     leaf_id=1, candidates=cands)
    logged = [LoggedCandidate(i, c.geometric, c.cnn, 0.9) for i, c in enumerate(cands)]
    return plan, patches, logged


def outcome(plan_id: str | None, kind: str, gantry: str = GANTRY) -> GraspOutcome:
    return GraspOutcome(outcome_id=f"o-{plan_id}-{kind}", plan_id=plan_id, cycle_id=f"c-{plan_id}",
                        gantry_id=gantry, outcome=kind, at=datetime.now(UTC))  # type: ignore[arg-type]


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def db(tmp_path: Path, clock: Clock) -> Iterator[SampleLog]:
    log = SampleLog(tmp_path / "grasp" / "samples.sqlite3", GANTRY, retention_s=100.0,
                    pending_retention_s=50.0, clock=clock, monotonic=clock)
    yield log
    log.close()


def record(db: SampleLog, plan_id: str, k: int = 3, chosen: int = 1) -> np.ndarray:
    plan, patches, cands = make_plan(plan_id, k, chosen)
    assert db.record_plan(plan, patches, cands, chosen) == k
    return patches


def test_wal_mode_and_stable_ids(db: SampleLog) -> None:
    mode = sqlite3.connect(db.path).execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal"
    record(db, "p1")
    db.record_outcome(outcome("p1", "held"))
    records, _, _, _ = db.batch(0, 10, labelled_only=False)
    assert [r.sample_id for r in records] == ["g1/p1/0", "g1/p1/1", "g1/p1/2"]


def test_join_held_empty_fault_no_target(db: SampleLog) -> None:
    patches = {pid: record(db, pid) for pid in ("held", "empty", "fault", "none")}
    assert db.record_outcome(outcome("held", "held")) == 1
    assert db.record_outcome(outcome("empty", "empty")) == 1
    assert db.record_outcome(outcome("fault", "fault")) == 0
    assert db.record_outcome(outcome("none", "no_target")) == 0
    records, got, _, _ = db.batch(0, 100)
    assert [(r.plan_id, r.candidate_index, r.label, r.outcome, r.chosen) for r in records] == [
        ("held", 1, 1, "held", True),
        ("empty", 1, 0, "empty", True),
    ]
    np.testing.assert_array_equal(got[0], patches["held"][1])
    np.testing.assert_array_equal(got[1], patches["empty"][1])
    everything, _, _, _ = db.batch(0, 100, labelled_only=False)
    # The tried candidate's neighbours come along unlabelled; fault/no_target plans never do.
    assert {r.plan_id for r in everything} == {"held", "empty"}
    assert [r.label for r in everything if r.plan_id == "held"] == [None, 1, None]
    stats = db.stats()
    assert stats.pending_candidates == 6 and stats.samples == 6 and stats.labelled_samples == 2


def test_outcome_before_plan_repeats_and_strangers(db: SampleLog) -> None:
    assert db.record_outcome(outcome("early", "held")) == 0  # plan not logged yet
    record(db, "early")
    assert [r.plan_id for r in db.batch(0, 10)[0]] == ["early"]
    assert db.record_outcome(outcome("early", "empty")) == 0  # the first outcome wins
    assert db.batch(0, 10)[0][0].label == 1
    plan, patches, cands = make_plan("early")
    assert db.record_plan(plan, patches, cands, 1) == 0  # logged once
    record(db, "other")
    assert db.record_outcome(outcome("other", "held", gantry="g2")) == 0
    assert db.record_outcome(outcome(None, "no_target")) == 0
    assert db.stats().labelled_samples == 1


def test_cursor_is_monotonic_in_label_order_and_never_reused(db: SampleLog, clock: Clock) -> None:
    for pid in ("a", "b", "c"):
        record(db, pid)
    db.record_outcome(outcome("c", "held"))
    db.record_outcome(outcome("a", "empty"))
    records, _, next_cursor, more = db.batch(0, 10)
    cursors = [r.cursor for r in records]
    assert [r.plan_id for r in records] == ["c", "a"] and cursors == sorted(cursors) and not more
    # A trainer that paged to the end still gets a plan labelled later.
    db.record_outcome(outcome("b", "held"))
    late, _, next2, _ = db.batch(next_cursor, 10)
    assert [r.plan_id for r in late] == ["b"] and late[0].cursor > next_cursor and next2 == db.stats().max_cursor
    # After everything is acked and pruned, new samples still get higher cursors.
    top = db.stats().max_cursor
    db.acknowledge(top)
    clock.t += 1000
    assert db.prune().samples == 9
    record(db, "d")
    db.record_outcome(outcome("d", "held"))
    (new,), _, _, _ = db.batch(0, 10)
    assert new.cursor > top


def test_paging_with_limit(db: SampleLog) -> None:
    for i in range(5):
        record(db, f"p{i}")
        db.record_outcome(outcome(f"p{i}", "held" if i % 2 else "empty"))
    seen: list[str] = []
    after, pages = 0, 0
    while True:
        records, patches, after, more = db.batch(after, 2)
        assert patches.shape == (len(records), 9, 32, 32) and patches.dtype == np.float32
        seen += [r.plan_id for r in records]
        pages += 1
        if not more:
            break
    assert seen == [f"p{i}" for i in range(5)] and pages == 3
    assert db.batch(after, 2)[0] == []
    with pytest.raises(BadInput):
        db.batch(0, 0)
    # With unlabelled neighbours included the same feed is 15 samples long.
    assert len(db.batch(0, 100, labelled_only=False)[0]) == 15


def test_ack_then_prune_keeps_everything_not_acked(db: SampleLog, clock: Clock) -> None:
    for pid in ("a", "b", "c"):
        record(db, pid)
        db.record_outcome(outcome(pid, "held"))
    clock.t += 10_000  # far past every retention
    assert db.prune().samples == 0  # nothing acked: nothing lost
    assert db.stats().labelled_samples == 3
    cursors = [r.cursor for r in db.batch(0, 10)[0]]
    assert db.acknowledge(cursors[1]) == cursors[1]
    assert db.acknowledge(cursors[0]) == cursors[1]  # an ack never goes back
    pruned = db.prune()
    # Everything up to b's labelled sample: a's three and b's first two (b's third is after it).
    assert pruned.samples == 5
    assert [r.plan_id for r in db.batch(0, 10)[0]] == ["c"]
    # An ack beyond what exists is clamped: samples logged later stay until acked themselves.
    assert db.acknowledge(10**9) == db.stats().max_cursor
    record(db, "d")
    db.record_outcome(outcome("d", "held"))
    clock.t += 10_000
    db.prune()
    assert [r.plan_id for r in db.batch(0, 10)[0]] == ["d"]


def test_acked_samples_wait_for_the_retention(db: SampleLog, clock: Clock) -> None:
    record(db, "a")
    db.record_outcome(outcome("a", "held"))
    db.acknowledge(db.stats().max_cursor)
    clock.t += 99  # retention is 100 s
    assert db.prune().samples == 0
    clock.t += 2
    assert db.prune().samples == 3


def test_pending_candidates_expire_but_plans_with_samples_stay(db: SampleLog, clock: Clock) -> None:
    record(db, "never")
    record(db, "tried")
    db.record_outcome(outcome("tried", "held"))
    clock.t += 49
    assert db.prune().candidates == 0
    clock.t += 2  # pending retention is 50 s
    result = db.prune()
    assert result.candidates == 3 and result.plans == 1
    assert db.plan("never") is None
    assert db.plan("tried") is not None and db.plan("tried").plan_id == "tried"  # type: ignore[union-attr]


def test_a_wall_clock_jump_prunes_no_candidate_waiting_for_its_outcome(tmp_path: Path) -> None:
    wall, mono = Clock(), Clock()
    path = tmp_path / "s.sqlite3"
    log = SampleLog(path, GANTRY, retention_s=100.0, pending_retention_s=50.0, clock=wall, monotonic=mono)
    record(log, "waiting")
    log.record_outcome(outcome("early", "held"))  # an outcome ahead of its plan waits too
    wall.t += 30 * 24 * 3600.0  # NTP corrects a month-slow clock (or an RTC battery died)
    assert log.prune() == PruneResult(0, 0, 0, 0)
    record(log, "early")  # the plan arrives: its early outcome still labels it
    assert [r.plan_id for r in log.batch(0, 10)[0]] == ["early"]
    log.close()
    # After a restart the waiting plan's age starts again: kept longer, never dropped early.
    mono.t += 49
    log = SampleLog(path, GANTRY, retention_s=100.0, pending_retention_s=50.0, clock=wall, monotonic=mono)
    mono.t += 49
    assert log.prune().candidates == 0
    log.record_outcome(outcome("waiting", "empty"))
    assert {r.plan_id for r in log.batch(0, 10)[0]} == {"early", "waiting"}
    record(log, "never")
    mono.t += 51  # pending retention is 50 s of monotonic time
    assert log.prune().candidates == 3 and log.plan("never") is None
    log.close()


def test_survives_reopen(tmp_path: Path, clock: Clock) -> None:
    path = tmp_path / "s.sqlite3"
    with SampleLog(path, GANTRY, clock=clock) as db:
        patches = record(db, "a")
        record(db, "b")
        db.record_outcome(outcome("a", "held"))
        db.acknowledge(1)
        top = db.stats().max_cursor
    with SampleLog(path, GANTRY, clock=clock) as db:
        records, got, _, _ = db.batch(0, 10)
        assert [r.plan_id for r in records] == ["a"]
        np.testing.assert_array_equal(got[0], patches[1])
        assert db.stats().acked_cursor == 1 and db.stats().max_cursor == top
        assert db.stats().pending_candidates == 3
        db.record_outcome(outcome("b", "empty"))  # the pending plan is joined after the restart
        assert [r.plan_id for r in db.batch(0, 10)[0]] == ["a", "b"]
        assert db.plan("a") is not None
    with pytest.raises(BadInput, match="gantry 'g1'"):
        SampleLog(path, "g2")


def test_samples_carry_the_score_maps_version_and_schema_1_logs_migrate(tmp_path: Path, clock: Clock) -> None:
    from shared.patch_spec import SCORE_MAPS_VERSION

    path = tmp_path / "old.sqlite3"
    log = SampleLog(path, GANTRY, clock=clock)
    record(log, "p1")
    log.record_outcome(outcome("p1", "held"))
    assert {r.maps_version for r in log.batch(0, 10, labelled_only=False)[0]} == {SCORE_MAPS_VERSION}
    log.close()
    # Turn it into a schema-1 log (no maps_version column) holding one sample and one pending plan.
    con = sqlite3.connect(path)
    for table in ("samples", "candidates"):
        con.execute(f"ALTER TABLE {table} DROP COLUMN maps_version")
    con.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    log = SampleLog(path, GANTRY, clock=clock)
    assert {r.maps_version for r in log.batch(0, 10, labelled_only=False)[0]} == {1}  # written before versions
    record(log, "p2")
    log.record_outcome(outcome("p2", "held"))
    by_plan = {r.plan_id: r.maps_version for r in log.batch(0, 10, labelled_only=False)[0]}
    assert by_plan == {"p1": 1, "p2": SCORE_MAPS_VERSION}
    log.close()


def test_bad_patch_shapes_are_refused(db: SampleLog) -> None:
    plan, patches, cands = make_plan("x")
    with pytest.raises(BadInput, match="patches"):
        db.record_plan(plan, patches[:, :8], cands, 1)
    with pytest.raises(BadInput, match="patches"):
        db.record_plan(plan, patches[:2], cands, 1)


def test_concurrent_writers_and_readers(db: SampleLog) -> None:
    errors: list[BaseException] = []

    def writer(prefix: str) -> None:
        try:
            for i in range(10):
                record(db, f"{prefix}{i}", k=2)
                db.record_outcome(outcome(f"{prefix}{i}", "held"))
                db.batch(0, 5)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(p,)) for p in "xyz"]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors
    records, _, _, _ = db.batch(0, 1000)
    cursors = [r.cursor for r in records]
    assert len(records) == 30 and cursors == sorted(set(cursors))


def test_plans_with_nan_scores_read_back(db: SampleLog) -> None:
    plan, patches, cands = make_plan("nan")
    plan.candidates[0].geometric = float("nan")
    db.record_plan(plan, patches, cands, 1)
    back = db.plan("nan")
    assert back is not None and np.isnan(back.candidates[0].geometric)
    assert db.plan("unknown") is None


def test_a_full_disk_refuses_the_outcome_and_shows_until_a_write_succeeds(db: SampleLog) -> None:
    record(db, "p1")
    pages = db._db.execute("PRAGMA page_count").fetchone()[0]
    db._db.execute(f"PRAGMA max_page_count = {pages}")
    with pytest.raises(sqlite3.OperationalError, match="full"):
        for i in range(50):  # until the log needs a page it may not have
            record(db, f"more-{i}")
    assert not db.writable
    db._db.execute("PRAGMA max_page_count = 1073741823")
    assert db.record_outcome(outcome("p1", "held")) == 1 and db.writable


def test_a_probe_turns_the_log_writable_again_once_the_disk_frees(db: SampleLog) -> None:
    """Grasp probes an unwritable log every second: readiness comes back without waiting for the
    next plan or outcome; the probe leaves nothing behind."""
    pages = db._db.execute("PRAGMA page_count").fetchone()[0]
    db._db.execute(f"PRAGMA max_page_count = {pages}")
    db.last_write_error = "OperationalError: database or disk is full"
    assert db.probe() is False and not db.writable
    db._db.execute("PRAGMA max_page_count = 1073741823")
    assert db.probe() is True and db.writable
    tables = {r[0] for r in db._db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert "write_probe" not in tables


def test_samples_carry_the_plant_of_the_plan_else_of_the_outcome(db: SampleLog) -> None:
    plan, patches, cands = make_plan("with-plant")
    db.record_plan(plan.model_copy(update={"plant_id": "A03"}), patches, cands, 1)
    db.record_outcome(outcome("with-plant", "held").model_copy(update={"plant_id": "B07"}))
    # A plan whose scene named no plant gets the plant motion's outcome names, in either order.
    db.record_outcome(outcome("early", "empty").model_copy(update={"plant_id": "C01"}))
    record(db, "early")
    record(db, "unknown")
    db.record_outcome(outcome("unknown", "held"))
    plants = {(r.plan_id, r.candidate_index): r.plant_id for r in db.batch(0, 100, labelled_only=False)[0]}
    assert {plants[("with-plant", i)] for i in range(3)} == {"A03"}  # the plan's own plant wins
    assert {plants[("early", i)] for i in range(3)} == {"C01"}
    assert {plants[("unknown", i)] for i in range(3)} == {None}


def test_a_schema_3_log_migrates_to_plants_and_keeps_its_rows(tmp_path: Path, clock: Clock) -> None:
    path = tmp_path / "v3.sqlite3"
    log = SampleLog(path, GANTRY, clock=clock)
    record(log, "old")
    log.record_outcome(outcome("old", "held"))
    record(log, "pending")
    log.close()
    con = sqlite3.connect(path)  # back to schema 3: no plant columns anywhere
    for table in ("plans", "candidates", "samples", "outcomes"):
        con.execute(f"ALTER TABLE {table} DROP COLUMN plant_id")
    con.execute("UPDATE meta SET value = '3' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    log = SampleLog(path, GANTRY, clock=clock)
    assert log.dump_meta()["schema_version"] == "4"
    log.record_outcome(outcome("pending", "empty").model_copy(update={"plant_id": "P9"}))
    by_plan = {r.plan_id: r.plant_id for r in log.batch(0, 10)[0]}
    assert by_plan == {"old": None, "pending": "P9"}  # logged before: unknown, said as None
    log.close()
