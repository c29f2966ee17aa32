"""Motion's safety and durability on a real Zenoh router: the e-stop follower survives a device
that raises, one refused outcome holds back no other and is dead-lettered, confirmed outcomes
leave the outbox, and a second motion service under a taken gantry id exits 2."""

from __future__ import annotations

import asyncio
import os
import sqlite3
import subprocess
import sys
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
from prometheus_client import generate_latest

from services.motion.outbox import OutcomeOutbox
from services.sim.app import SimTwin
from shared.errors import BadInput
from shared.messages import EstopReport, EstopRequest, GraspOutcome
from shared.wire import decode, encode
from shared.zenoh_io.keys import Topic, alive_key, alive_pattern, key_for
from shared.zenoh_io.liveliness import Discovery
from shared.zenoh_io.pubsub import AsyncSubscriber
from shared.zenoh_io.query import QueryRequest, declare_queryable
from tests.integration.conftest import REPO_ROOT, free_port
from tests.support.wait import async_wait_for
from tests.unit.test_motion_jobs import motion_service, sim_settings

pytestmark = pytest.mark.anyio


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


def _zenoh_estops(svc: Any) -> float:
    return float(svc.metrics.estops.labels(source="zenoh")._value.get())


async def test_the_zenoh_estop_follower_survives_a_lost_gripper_port(
    tmp_path: Path, zenoh_router: str, zenoh_session: Callable[[], Any]
) -> None:
    peer = zenoh_session()
    results = AsyncSubscriber(peer, key_for("g1", Topic.MOTION_ESTOP_RESULT), maxsize=16)
    with SimTwin(sim_settings(tmp_path)) as twin:
        async with (
            motion_service(tmp_path, None, zenoh_connect=zenoh_router) as svc,
            Discovery(peer, alive_pattern("g1", "motion")) as discovery,
        ):
            await discovery.wait_for(alive_key("g1", "motion"), timeout_s=10.0)
            twin.servo.unplug()
            for n in (1, 2, 3):
                peer.put(key_for("g1", Topic.MOTION_ESTOP), encode(EstopRequest(reason=f"drill {n}")))
                await async_wait_for(lambda n=n: _zenoh_estops(svc) >= n, what=f"zenoh e-stop {n} followed")
                assert svc.latch is not None and svc.latch.reason == "drill 1"
                # Each e-stop's device-by-device result comes back on Zenoh.
                report, _ = decode((await results.recv(timeout_s=10.0)).payload.to_bytes(), EstopReport)
                assert report.estopped and report.reason == f"drill {n}" and report.source == "zenoh"
                devices = {d.device: d for d in report.devices}
                assert devices["gantry"].ok and not devices["gripper"].ok and devices["gripper"].error
            twin.servo.replug()
            await async_wait_for(lambda: svc.readiness()["gripper_serial"], 15.0, what="gripper back")
            await svc.reset()
            peer.put(key_for("g1", Topic.MOTION_ESTOP), encode(EstopRequest(reason="after the replug")))
            await async_wait_for(lambda: svc.latch is not None, what="latched again over zenoh")
            assert svc.latch is not None and svc.latch.reason == "after the replug"


def _outcome(outcome_id: str) -> GraspOutcome:
    return GraspOutcome(outcome_id=outcome_id, plan_id=f"p-{outcome_id}", cycle_id=f"c-{outcome_id}",
                        gantry_id="g1", outcome="held", at=datetime.now(UTC))


async def test_a_refused_outcome_is_dead_lettered_and_holds_back_no_other(
    tmp_path: Path, zenoh_router: str, zenoh_session: Callable[[], Any]
) -> None:
    # Left by an earlier run: the refused outcome is the oldest row.
    outbox = OutcomeOutbox(tmp_path / "motion" / "outbox.sqlite3")
    for outcome_id in ("poison", "good-1", "good-2"):
        await outbox.emit(_outcome(outcome_id))
    await outbox.aclose()
    peer = zenoh_session()
    stored: list[str] = []
    refused = 0

    async def grasp_stand_in(query: QueryRequest) -> bytes:
        nonlocal refused
        assert query.payload is not None
        outcome, _ = decode(query.payload, GraspOutcome)
        if outcome.outcome_id == "poison":
            refused += 1
            raise BadInput("this outcome names a plan of another gantry")
        stored.append(outcome.outcome_id)
        return b"stored"

    stand_in = declare_queryable(peer, key_for("g1", Topic.GRASP_OUTCOME), grasp_stand_in)
    try:
        with SimTwin(sim_settings(tmp_path)):
            async with motion_service(tmp_path, None, zenoh_connect=zenoh_router) as svc:
                assert (svc.settings.motion_dir() / "outbox.sqlite3") == tmp_path / "motion" / "outbox.sqlite3"
                await async_wait_for(lambda: sorted(stored) == ["good-1", "good-2"], 15.0,
                                     what="the later outcomes delivered past the refused one")
                assert refused <= 2  # delivered while the first row was still being retried
                await async_wait_for(lambda: svc.outbox is not None and svc.outbox.counts()["dead"] == 1, 20.0,
                                     what="the refused outcome dead-lettered")
                status = await svc.outbox_status()
                assert (status.pending, status.dead) == (0, 1) and refused == svc.outbox.max_refusals  # type: ignore[union-attr]
                assert status.dead_letters[0].outcome_id == "poison"
                assert "another gantry" in (status.dead_letters[0].last_error or "")
                assert 'leafgrasp_outbox_outcomes{state="dead"} 1.0' in generate_latest(svc.registry).decode()
                # Confirmed rows are gone from the file, the dead letter stays.
                rows = svc.outbox._db.execute("SELECT outcome_id FROM outbox").fetchall()  # type: ignore[union-attr]
                assert rows == [("poison",)]
                # Never sent again: an outcome emitted now is delivered by a pass of the deliverer
                # over the whole outbox, which must skip the dead letter.
                assert svc.outbox is not None
                await svc.outbox.emit(_outcome("good-3"))
                await async_wait_for(lambda: "good-3" in stored, 15.0, what="a later outcome delivered")
                assert refused == svc.outbox.max_refusals
    finally:
        stand_in.close()


async def test_a_second_motion_service_with_a_taken_gantry_id_exits_2(
    tmp_path: Path, zenoh_router: str, zenoh_session: Callable[[], Any]
) -> None:
    peer = zenoh_session()
    with SimTwin(sim_settings(tmp_path)):
        async with (
            motion_service(tmp_path, None, zenoh_connect=zenoh_router),
            Discovery(peer, alive_pattern("g1", "motion")) as discovery,
        ):
            await discovery.wait_for(alive_key("g1", "motion"), timeout_s=10.0)
            env = {
                **os.environ,
                "LEAFGRASP_GANTRY_ID": "g1",
                "LEAFGRASP_ZENOH_CONNECT": zenoh_router,
                "LEAFGRASP_DATA_DIR": str(tmp_path / "second"),
                "LEAFGRASP_MOTION_HTTP_PORT": str(free_port()),
                "LEAFGRASP_MOTION_PLAN_SOURCE": "none",
            }
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "services.motion", cwd=REPO_ROOT, env=env,
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            )
            try:
                _, err = await asyncio.wait_for(proc.communicate(), 60.0)
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
            assert proc.returncode == 2, err.decode()[-2000:]
            assert "another motion service is already alive as gantry 'g1'" in err.decode()
            # The first one is untouched.
            await discovery.wait_for(alive_key("g1", "motion"), timeout_s=1.0)


class FullDisk:
    """A store's real SQLite connection behind a switch: while `full`, every statement that
    writes fails as SQLite fails on a full disk (SQLITE_FULL); reads and rollbacks go through."""

    _WRITES = ("INSERT", "UPDATE", "DELETE", "REPLACE", "CREATE")

    def __init__(self, db: sqlite3.Connection) -> None:
        self.db = db
        self.full = False
        self.refused = 0

    def execute(self, sql: str, *args: Any) -> sqlite3.Cursor:
        if self.full and sql.lstrip().upper().startswith(self._WRITES):
            self.refused += 1
            raise sqlite3.OperationalError("database or disk is full")
        return self.db.execute(sql, *args)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.db, name)


async def test_a_full_disk_fails_readiness_and_loses_no_label(
    tmp_path: Path, zenoh_router: str, zenoh_session: Callable[[], Any]
) -> None:
    """Both of motion's SQLite stores refuse every write while a job runs (SQLITE_FULL):
    the job still ends (`done`, answered from memory), readiness is false, the outcome waits in
    memory; once the disk takes writes again both are written, and grasp gets the outcome."""
    from tests.unit.test_motion_jobs import FixedPlans, no_target

    peer = zenoh_session()
    stored: list[str] = []
    grasp_up = asyncio.Event()

    async def grasp_stand_in(query: QueryRequest) -> bytes:
        await grasp_up.wait()  # grasp is slow to come back: the outcome must wait somewhere
        assert query.payload is not None
        stored.append(decode(query.payload, GraspOutcome)[0].outcome_id)
        return b"stored"

    stand_in = declare_queryable(peer, key_for("g1", Topic.GRASP_OUTCOME), grasp_stand_in)
    try:
        with SimTwin(sim_settings(tmp_path)):
            async with motion_service(
                tmp_path, FixedPlans({"A03": no_target, "A04": no_target}), zenoh_connect=zenoh_router
            ) as svc:
                assert svc.outbox is not None and svc.jobs.store is not None
                outbox_db, jobs_db = FullDisk(svc.outbox._db), FullDisk(svc.jobs.store._db)
                svc.outbox._db, svc.jobs.store._db = outbox_db, jobs_db  # type: ignore[assignment]
                job, _ = await svc.jobs.submit(["A03", "A04"])
                outbox_db.full = jobs_db.full = True
                done = await svc.jobs.wait(job.job_id, 30.0)
                assert done.status == "done" and [c.outcome for c in done.cycles] == ["no_target", "no_target"]
                ready = svc.readiness()
                assert not ready["outbox_writable"] and not ready["job_store_writable"]
                assert svc.outbox.counts()["unwritten"] >= 1
                # A new job is refused while the job store cannot write (nothing half-queued).
                with pytest.raises(Exception, match="cannot write"):
                    await svc.jobs.submit(["A01"])
                assert outbox_db.refused and jobs_db.refused
                outbox_db.full = jobs_db.full = False
                await async_wait_for(lambda: svc.readiness()["outbox_writable"] and svc.readiness()["job_store_writable"],
                                     10.0, what="both stores written")
                on_disk = svc.jobs.store._db.execute("SELECT status, record FROM jobs WHERE job_id = ?",
                                                     (job.job_id,)).fetchone()
                assert on_disk[0] == "done" and on_disk[1].count('"outcome":"no_target"') == 2
                grasp_up.set()
                await async_wait_for(lambda: len(stored) == 2, 30.0, what="both outcomes delivered")
                assert sorted(stored) == sorted(o.outcome_id for o in svc.memory_sink.outcomes)  # counts conserved
                await async_wait_for(lambda: svc.outbox is not None and svc.outbox.counts()["pending"] == 0,
                                     what="outbox empty")
    finally:
        stand_in.close()
