"""Motion's safety and durability on a real Zenoh router: the e-stop follower survives a device
that raises, one refused outcome holds back no other and is dead-lettered, confirmed outcomes
leave the outbox, and a second motion service under a taken gantry id exits 2."""

from __future__ import annotations

import asyncio
import os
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
                await asyncio.sleep(0)  # let the deliverer settle before stop
                assert refused == svc.outbox.max_refusals  # type: ignore[union-attr]  # never sent again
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
