"""Two trainer processes on one PostgreSQL database: one leads (advisory lock), the other stands
by; the leader is killed (SIGKILL) while it pulls from a gantry, and the standby takes over within
10 s, pulls the rest, and publishes the champion again. Every sample lands in the dataset exactly
once, and the release a late gantry asks for is the champion's.

The registry is in that database too, and the trainers share no folder (each has its own data and
registry folder, as on two hosts): the leader trains and registers a version and is killed; the
standby takes over, lists, serves and releases that version, registers the next number, and
every gate decision and champion change of both is on record.

Real parts: a Zenoh router process, the trainers as `python -m services.trainer`, the machine's
PostgreSQL server (a fresh database); the gantry's sample side is the in-test fake the trainer's
own integration test uses.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import sqlalchemy as sa

from services.trainer.service import LATEST_KEY
from shared.messages import ModelRelease
from shared.model_manifest import ModelManifest, sha256_bytes
from shared.signing import generate_keypair
from shared.wire import decode
from shared.zenoh_io.query import get_one
from tests.integration.conftest import REPO_ROOT, RouterProcess, free_port
from tests.integration.test_trainer_service import AUTH, TOKEN, FakeGantry
from tests.support.postgres import fresh_database, server_available
from tests.support.wait import async_wait_for

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(300)]

SAMPLES = 240
TAKEOVER_LIMIT_S = 10.0


@pytest.fixture
def database() -> Iterator[str]:
    why_not = server_available()
    if why_not is not None:
        pytest.skip(why_not)
    with fresh_database() as url:
        yield url


# The tiny recipe of the trainer's own integration test: outcome samples only, one scene each for
# the gate's frozen set and benchmark, a few epochs, tolerances that let any candidate through.
TINY_RECIPE = {
    "LEAFGRASP_TRAINER_TEACHER_SCENES": "0",
    "LEAFGRASP_TRAINER_FROZEN_VAL_SCENES": "1",
    "LEAFGRASP_TRAINER_BENCHMARK_SCENES": "1",
    "LEAFGRASP_TRAINER_TRAIN_MAX_EPOCHS": "3",
    "LEAFGRASP_TRAINER_TRAIN_PATIENCE": "3",
    "LEAFGRASP_TRAINER_TRAIN_AUGMENT_COPIES": "0",
    "LEAFGRASP_TRAINER_GATE_VAL_TOLERANCE": "1.0",
    "LEAFGRASP_TRAINER_GATE_BENCH_TOLERANCE": "1.0",
    # The release gate (fleet_gate): one frozen physics plant, one plant of tolerance — the tiny
    # test model's S_ML means nothing, and this test is about who releases, not what.
    "LEAFGRASP_TRAINER_PHYSICS_GATE_PLANTS": "1",
    "LEAFGRASP_TRAINER_GATE_FROZEN_TOLERANCE": "1",
    "LEAFGRASP_API_TOKEN": TOKEN,
}


class Trainer:
    def __init__(self, name: str, root: Path, shared: Path, router: str, database: str,
                 extra_env: dict[str, str] | None = None) -> None:
        self.name = name
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(root / f"{name}.log", "w")  # noqa: SIM115 - closed in stop()
        env = {
            **os.environ,
            "PYTHONUNBUFFERED": "1",
            "LEAFGRASP_ENVIRONMENT": "development",
            "LEAFGRASP_THREADS": "1",
            "LEAFGRASP_ZENOH_CONNECT": router,
            "LEAFGRASP_TRAINER_HTTP_PORT": str(self.port),
            "LEAFGRASP_TRAINER_DATA_DIR": str(root / name),
            # One site: dataset, registry (versions with their weights, aliases, decisions) and
            # leadership in the database; the signing key is the one secret both hosts are given.
            # Nothing else is shared: each trainer's registry folder is its own data dir's.
            "LEAFGRASP_TRAINER_DATABASE_URL": database,
            "LEAFGRASP_TRAINER_PRIVATE_KEY_PATH": str(shared / "keys" / "release_signing_key.pem"),
            "LEAFGRASP_TRAINER_RETRAIN_EVERY_N": "0",
            "LEAFGRASP_TRAINER_PULL_PAGE_SIZE": "8",
            "LEAFGRASP_TRAINER_PULL_INTERVAL_S": "0.3",
            "LEAFGRASP_TRAINER_LEADER_RETRY_S": "0.5",
            **(extra_env or {}),
        }
        self.proc = subprocess.Popen([sys.executable, "-m", "services.trainer"], cwd=REPO_ROOT, env=env,
                                     stdout=self.log, stderr=subprocess.STDOUT)

    async def get(self, client: httpx.AsyncClient, path: str) -> dict:
        reply = await client.get(self.url + path)
        reply.raise_for_status()
        return reply.json()

    async def post(self, client: httpx.AsyncClient, path: str, body: dict | None = None) -> dict:
        reply = await client.post(self.url + path, json=body, headers=AUTH)
        assert reply.status_code in (200, 202), reply.text
        return reply.json()

    async def job_done(self, client: httpx.AsyncClient, job_id: str) -> dict | None:
        job = await self.get(client, f"/v1/jobs/{job_id}")
        return job if job["state"] not in ("queued", "running") else None

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.log.close()


async def test_standby_takes_over_without_losing_or_repeating(
    tmp_path: Path, zenoh_router_proc: RouterProcess, zenoh_session, database: str  # noqa: ANN001
) -> None:
    shared = tmp_path / "shared"
    generate_keypair(shared / "keys")
    session = zenoh_session()
    wait = async_wait_for
    trainers = [Trainer(n, tmp_path, shared, zenoh_router_proc.endpoint, database) for n in ("a", "b")]
    try:
        async with httpx.AsyncClient(timeout=5.0) as client:
            leader, standby = await _leader_and_standby(client, trainers)
            assert (await standby.get(client, "/v1/leadership"))["role"] == "standby"
            champion = (await leader.get(client, "/v1/models"))["champion"]
            before, _ = decode((await get_one(session, LATEST_KEY, timeout_s=5.0)).payload, ModelRelease)
            # The gantry appears once both trainers are up and their roles settled: the leader
            # pulls from then on, and is killed part-way.
            async with FakeGantry(session, "g1", SAMPLES, seed=3) as gantry:

                # Kill the leader part-way through the pull (pages of 8, one every 0.3 s).
                async def part_pulled() -> bool:
                    view = await leader.get(client, "/v1/gantries")
                    return 0 < view["total_samples"] < SAMPLES // 2
                await wait(part_pulled, 60, "the leader to pull part of the samples", interval_s=0.05,
                           retry_on=(httpx.HTTPError,))
                leader.kill()
                killed_at = time.monotonic()

                async def standby_leads() -> bool:
                    return (await standby.get(client, "/v1/leadership"))["role"] == "leader"
                await wait(standby_leads, TAKEOVER_LIMIT_S + 5, "the standby to take over", interval_s=0.05,
                           retry_on=(httpx.HTTPError,))
                takeover_s = time.monotonic() - killed_at
                print(f"takeover after the leader's SIGKILL: {takeover_s:.2f} s")
                assert takeover_s <= TAKEOVER_LIMIT_S, takeover_s

                # The acknowledgement follows the store: wait for both (the count alone raced the
                # last ack under load: acked 232 of 240).
                async def all_pulled() -> bool:
                    stored = (await standby.get(client, "/v1/gantries"))["total_samples"] >= SAMPLES
                    return stored and gantry.acked == gantry.last_cursor
                await wait(all_pulled, 120, "the new leader to pull the rest", interval_s=0.2,
                           retry_on=(httpx.HTTPError,))
                assert gantry.acked == gantry.last_cursor

                # A late gantry asking for the latest release gets the champion, from the new leader.
                reply = await get_one(session, LATEST_KEY, timeout_s=5.0)
                release, _ = decode(reply.payload, ModelRelease)
                models = await standby.get(client, "/v1/models")
                assert models["champion"] == champion
                expected = next(m["model_version"] for m in models["models"] if m["version"] == champion)
                assert release.version == expected
                # Signed again by the new leader with a higher sequence: the gantries that hold the dead
                # leader's release do not refuse it as replayed.
                assert release.sequence > before.sequence, (release.sequence, before.sequence)

        engine = sa.create_engine(database)
        try:
            with engine.connect() as conn:
                ids = list(conn.execute(sa.text("SELECT sample_id FROM samples")).scalars())
                terms = conn.execute(sa.text("SELECT holder FROM leaders ORDER BY term")).scalars().all()
        finally:
            engine.dispose()
        # Every sample exactly once (a page the dead leader stored but never acknowledged came
        # again and was recognised), none missing.
        assert len(ids) == len(set(ids)) == SAMPLES
        assert set(ids) == {r.sample_id for r in gantry.records}
        assert len(terms) == 2 and terms[0] != terms[1], terms
    finally:
        for t in trainers:
            t.stop()


async def _one_leader(pending: object) -> dict[str, str] | None:
    roles = await pending  # type: ignore[misc]
    return roles if sorted(roles.values()) == ["leader", "standby"] else None



async def _leader_and_standby(client: httpx.AsyncClient, trainers: list[Trainer]) -> tuple[Trainer, Trainer]:
    for t in trainers:
        await async_wait_for(lambda t=t: t.get(client, "/healthz"), 120, f"trainer {t.name} up", interval_s=0.2,
                             retry_on=(httpx.HTTPError,))

    async def roles() -> dict[str, str]:
        return {t.name: (await t.get(client, "/v1/leadership"))["role"] for t in trainers}
    seen = await async_wait_for(lambda: _one_leader(roles()), 60, "exactly one leader", interval_s=0.2,
                                retry_on=(httpx.HTTPError,))
    leader = next(t for t in trainers if seen[t.name] == "leader")
    return leader, next(t for t in trainers if t is not leader)


def _release_of(payload: bytes) -> tuple[ModelRelease, ModelManifest]:
    release, arrays = decode(payload, ModelRelease)
    manifest = ModelManifest.model_validate_json(release.manifest_json)
    assert sha256_bytes(arrays["model"].tobytes()) == manifest.sha256  # the weights travelled whole
    return release, manifest


@pytest.mark.timeout(480)
async def test_standby_releases_the_version_the_dead_leader_registered(
    tmp_path: Path, zenoh_router_proc: RouterProcess, zenoh_session, database: str  # noqa: ANN001
) -> None:
    shared = tmp_path / "shared"
    generate_keypair(shared / "keys")
    session = zenoh_session()
    wait = async_wait_for
    trainers = [Trainer(n, tmp_path, shared, zenoh_router_proc.endpoint, database, TINY_RECIPE) for n in ("a", "b")]
    try:
        async with httpx.AsyncClient(timeout=10.0) as client, FakeGantry(session, "g1", 60, seed=5) as gantry:
            leader, standby = await _leader_and_standby(client, trainers)
            # A standby releases nothing: the leader alone moves the champion.
            refused = await client.post(standby.url + "/v1/models/1/deploy", headers=AUTH)
            assert refused.status_code == 409 and "stands by" in refused.json()["error"]["message"], refused.text

            async def pulled() -> bool:
                return (await leader.get(client, "/v1/gantries"))["total_samples"] >= 60
            await wait(pulled, 60, "the leader to pull the gantry's samples", interval_s=0.1,
                       retry_on=(httpx.HTTPError,))

            # The leader trains, gates, registers version 2 and releases it; then it dies.
            job = await leader.post(client, "/v1/train", {"note": "before the failover"})
            done = await wait(lambda: leader.job_done(client, job["job_id"]), 240, "the leader's job", interval_s=0.2,
                              retry_on=(httpx.HTTPError,))
            assert done["state"] == "succeeded" and done["version"] == 2, done
            models = await leader.get(client, "/v1/models")
            assert models["champion"] == 2 and models["store"] == "database"
            before, _ = _release_of((await get_one(session, LATEST_KEY, timeout_s=5.0)).payload)
            assert before.version == "graspcnn-2"
            leader.kill()
            killed_at = time.monotonic()

            async def standby_leads() -> bool:
                return (await standby.get(client, "/v1/leadership"))["role"] == "leader"
            await wait(standby_leads, TAKEOVER_LIMIT_S + 5, "the standby to take over", interval_s=0.05,
                       retry_on=(httpx.HTTPError,))
            takeover_s = time.monotonic() - killed_at

            # It serves the dead leader's version: re-signed, higher sequence, the same weights.
            async def serves_v2() -> tuple[ModelRelease, ModelManifest] | None:
                release, manifest = _release_of((await get_one(session, LATEST_KEY, timeout_s=5.0)).payload)
                return (release, manifest) if release.sequence > before.sequence else None
            served, served_manifest = await wait(serves_v2, 30, "the new leader's release of version 2",
                                                 interval_s=0.1, retry_on=(Exception,))
            serving_s = time.monotonic() - killed_at
            print(f"\nregistry failover: standby led {takeover_s:.2f} s after the SIGKILL, "
                  f"served the dead leader's version {serving_s:.2f} s after it")
            assert takeover_s <= TAKEOVER_LIMIT_S, takeover_s
            assert served.version == "graspcnn-2" and served.manifest_json == before.manifest_json

            # It lists it, with the leader's gate evaluation, and releases it (deploy 1, roll back to 2).
            models = await standby.get(client, "/v1/models")
            assert [m["version"] for m in models["models"]] == [1, 2]
            assert models["champion"] == 2 and models["models"][1]["evaluation"]["gate"]["passed"] is True
            assert (await standby.post(client, "/v1/models/1/deploy"))["champion"] == 1
            rolled = await standby.post(client, "/v1/models/rollback")
            assert rolled["version"] == 2 and rolled["model_version"] == "graspcnn-2"
            release, _ = _release_of((await get_one(session, LATEST_KEY, timeout_s=5.0)).payload)
            assert release.version == "graspcnn-2" and release.sequence == rolled["sequence"] > served.sequence

            # Its own job registers the next number: none reused.
            job = await standby.post(client, "/v1/train", {"note": "after the failover"})
            done = await wait(lambda: standby.job_done(client, job["job_id"]), 240, "the new leader's job",
                              interval_s=0.2, retry_on=(httpx.HTTPError,))
            assert done["state"] == "succeeded" and done["version"] == 3, done
            models = await standby.get(client, "/v1/models")
            decisions = (await standby.get(client, "/v1/decisions"))["decisions"]
        assert [m["version"] for m in models["models"]] == [1, 2, 3] and models["champion"] == 3
        # Both leaders' gate decisions, in order; every champion change, with who made it.
        assert [(d["kind"], d["version"], d["job_id"]) for d in decisions] == [
            ("pass", 2, done_before_id(models, 2)), ("pass", 3, job["job_id"])]
        changes = [(c["action"], c["version"], c["previous"]) for c in models["champion_changes"]]
        assert changes == [("promote", 1, None), ("promote", 2, 1), ("promote", 1, 2), ("rollback", 2, 1),
                           ("promote", 3, 2)]
        makers = [c["by"] for c in models["champion_changes"][1:]]
        assert makers[0] != makers[1] == makers[2] == makers[3], makers
        assert all(c["reason"] for c in models["champion_changes"])

        engine = sa.create_engine(database)
        try:
            with engine.connect() as conn:
                numbers = list(conn.execute(sa.text("SELECT version FROM model_versions")).scalars())
                rows = conn.execute(sa.text("SELECT count(*) FROM gate_decisions")).scalar()
        finally:
            engine.dispose()
        assert sorted(numbers) == [1, 2, 3] and rows == 2
        assert gantry.acked == gantry.last_cursor
    finally:
        for t in trainers:
            t.stop()


def done_before_id(models: dict, version: int) -> str:
    """The job that produced `version`, from its gate evaluation as the registry holds it."""
    entry = next(m for m in models["models"] if m["version"] == version)
    return str(entry["evaluation"]["job_id"])
