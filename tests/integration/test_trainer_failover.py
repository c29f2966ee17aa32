"""Two trainer processes on one PostgreSQL database: one leads (advisory lock), the other stands
by; the leader is killed (SIGKILL) while it pulls from a gantry, and the standby takes over within
10 s, pulls the rest, and publishes the champion again. Every sample lands in the dataset exactly
once, and the release a late gantry asks for is the champion's.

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
from shared.signing import generate_keypair
from shared.wire import decode
from shared.zenoh_io.query import get_one
from tests.integration.conftest import REPO_ROOT, RouterProcess, free_port
from tests.integration.test_trainer_service import FakeGantry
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


class Trainer:
    def __init__(self, name: str, root: Path, shared: Path, router: str, database: str) -> None:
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
            "LEAFGRASP_TRAINER_DATABASE_URL": database,
            # One site: the registry (models, aliases) and the signing key are shared storage.
            "LEAFGRASP_TRAINER_REGISTRY_DIR": str(shared / "registry"),
            "LEAFGRASP_TRAINER_PRIVATE_KEY_PATH": str(shared / "keys" / "release_signing_key.pem"),
            "LEAFGRASP_TRAINER_RETRAIN_EVERY_N": "0",
            "LEAFGRASP_TRAINER_PULL_PAGE_SIZE": "8",
            "LEAFGRASP_TRAINER_PULL_INTERVAL_S": "0.3",
            "LEAFGRASP_TRAINER_LEADER_RETRY_S": "0.5",
        }
        self.proc = subprocess.Popen([sys.executable, "-m", "services.trainer"], cwd=REPO_ROOT, env=env,
                                     stdout=self.log, stderr=subprocess.STDOUT)

    async def get(self, client: httpx.AsyncClient, path: str) -> dict:
        reply = await client.get(self.url + path)
        reply.raise_for_status()
        return reply.json()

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
            for t in trainers:
                await wait(lambda t=t: t.get(client, "/healthz"), 120, f"trainer {t.name} up", interval_s=0.2,
                           retry_on=(httpx.HTTPError,))

            async def roles() -> dict[str, str]:
                return {t.name: (await t.get(client, "/v1/leadership"))["role"] for t in trainers}
            seen = await wait(lambda: _one_leader(roles()), 60, "exactly one leader", interval_s=0.2,
                              retry_on=(httpx.HTTPError,))
            leader = next(t for t in trainers if seen[t.name] == "leader")
            standby = next(t for t in trainers if t is not leader)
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

                async def all_pulled() -> bool:
                    return (await standby.get(client, "/v1/gantries"))["total_samples"] >= SAMPLES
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

