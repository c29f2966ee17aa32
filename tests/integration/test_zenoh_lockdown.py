"""The stranger test: a real router locked down by `leafgrasp up`'s credentials and access control.

Sessions without credentials, with a wrong password or an unknown user are refused at the door;
an authenticated service that reaches for another's keys (perception posing as an operator,
as grasp, as motion, as the trainer) is stopped by the router's deny-by-default ACL, while the
legitimate flows (operator e-stop, motion asking grasp for a plan, outcome delivery, the
trainer's pull and release, liveliness discovery) go through. The same script against an open
router lets every forgery through: the test can tell the two apart.

Absence is shown without sleeping: the forger's last, permitted message (a scene) travels the
same session behind its forgeries, so once grasp sees that scene the router has judged them all.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from shared.errors import DependencyUnavailable
from shared.zenoh_io.access import ZenohCredentials, generate_credentials
from shared.zenoh_io.keys import SiteTopic, Topic, alive_key, alive_pattern, key_for, site_key
from shared.zenoh_io.session import client_config, open_session
from tests.integration.conftest import REPO_ROOT, RouterProcess, free_port
from tests.support.wait import wait_for

pytestmark = pytest.mark.timeout(120)

G = "g1"
ESTOP, PLAN_REQ = key_for(G, Topic.MOTION_ESTOP), key_for(G, Topic.GRASP_PLAN_REQUEST)
OUTCOME, SAMPLES = key_for(G, Topic.MOTION_OUTCOME), key_for(G, Topic.GRASP_SAMPLES)
PLAN, SCENE = key_for(G, Topic.GRASP_PLAN), key_for(G, Topic.PERCEPTION_SCENE)
RELEASE = site_key(SiteTopic.MODELS_GRASPCNN)


class Inbox:
    """Payloads received on one key, from a Zenoh callback thread."""

    def __init__(self) -> None:
        self.items: list[bytes] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append(sample.payload.to_bytes())

    def got(self) -> list[bytes]:
        with self._lock:
            return list(self.items)


@pytest.fixture(params=["locked", "open"])
def site(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[str, dict[str, ZenohCredentials] | None]]:
    creds = generate_credentials(tmp_path / "zenoh", [G])
    extra = ("--auth-dir", str(tmp_path / "zenoh")) if request.param == "locked" else ()
    router = RouterProcess(free_port(), extra_args=extra)
    router.start()
    try:
        yield router.endpoint, (creds if request.param == "locked" else None)
    finally:
        router.kill()


def _open(endpoint: str, creds: ZenohCredentials | None, timeout_ms: int = 5000) -> zenoh.Session:
    return open_session(client_config(endpoint, connect_timeout_ms=timeout_ms, credentials=creds), attempts=1)


def test_a_stranger_can_neither_stop_nor_forge_while_the_site_works(
    site: tuple[str, dict[str, ZenohCredentials] | None],
) -> None:
    endpoint, creds = site
    locked = creds is not None

    def as_(user: str) -> ZenohCredentials | None:
        return creds[user] if creds is not None else None

    if locked:
        # At the door: no credentials, a wrong password, an unknown user.
        for who in (None, ZenohCredentials("motion@g1", "not-the-password"), ZenohCredentials("mallory", "x")):
            with pytest.raises(DependencyUnavailable):
                _open(endpoint, who, timeout_ms=1500).close()  # type: ignore[no-untyped-call]

    sessions: list[zenoh.Session] = []
    try:
        def session(user: str) -> zenoh.Session:
            s = _open(endpoint, as_(user))
            sessions.append(s)
            return s

        motion, grasp, trainer, operator = (session(u) for u in ("motion@g1", "grasp@g1", "trainer", "operator"))
        forger = session("perception@g1")  # authenticated, but only as perception

        estops, outcomes, releases, scenes, plans = Inbox(), Inbox(), Inbox(), Inbox(), Inbox()
        motion.declare_subscriber(ESTOP, estops)
        grasp.declare_subscriber(OUTCOME, outcomes)
        grasp.declare_subscriber(RELEASE, releases)
        grasp.declare_subscriber(SCENE, scenes)
        operator.declare_subscriber(PLAN, plans)  # (not on the forger's: a session hears its own puts locally)

        def answer(text: bytes):  # noqa: ANN202
            def reply(query: zenoh.Query) -> None:
                query.reply(str(query.key_expr), text)
            return reply

        grasp.declare_queryable(PLAN_REQ, answer(b"plan from grasp"))
        grasp.declare_queryable(SAMPLES, answer(b"samples from grasp"))
        grasp_token = grasp.liveliness().declare_token(alive_key(G, "grasp"))
        seen_alive = Inbox()
        trainer.liveliness().declare_subscriber(alive_pattern(service="grasp"), seen_alive, history=True)
        wait_for(lambda: seen_alive.got() or None, 10.0, "the trainer sees grasp@g1 alive")

        # The forgeries, then a permitted scene behind them on the same session.
        forger.declare_queryable(PLAN_REQ, answer(b"forged plan"))
        forger.declare_queryable(SAMPLES, answer(b"forged samples, cursor 2**62"))
        fake = forger.liveliness().declare_token(alive_key("g9", "grasp"))  # a fake gantry
        forger.put(ESTOP, b"forged e-stop")
        forger.put(OUTCOME, b"forged outcome")
        forger.put(RELEASE, b"forged release")
        forger.put(PLAN, b"forged plan broadcast")
        forger.put(SCENE, b"marker scene")
        wait_for(lambda: b"marker scene" in scenes.got(), 10.0, "grasp receives perception's own scene")

        # The site's own flows.
        operator.put(ESTOP, b"operator e-stop")
        wait_for(lambda: b"operator e-stop" in estops.got(), 10.0, "motion receives the operator's e-stop")
        # Target ALL, no consolidation: every queryable the router lets the query reach answers, and
        # every answer is kept (motion's own query takes the best-matching one, which on an open
        # router may be the forger's; replies on one key would otherwise be merged into one).
        def everyone(session: zenoh.Session, key: str) -> list[bytes]:
            replies = session.get(key, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                                  timeout=2.0)
            return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

        plan_replies, sample_replies = everyone(motion, PLAN_REQ), everyone(trainer, SAMPLES)
        motion.put(OUTCOME, b"motion outcome")
        trainer.put(RELEASE, b"trainer release")
        grasp.put(PLAN, b"grasp plan")
        wait_for(lambda: b"motion outcome" in outcomes.got() and b"trainer release" in releases.got()
                 and b"grasp plan" in plans.got(), 10.0, "outcome, release and plan reach their listeners")
        def grasp_tokens() -> list[str]:
            return sorted(str(r.ok.key_expr) for r in trainer.liveliness().get(alive_pattern(service="grasp"),
                                                                              timeout=2.0) if r.ok is not None)

        # On a loaded machine the real grasp's token can reach the router after the first query:
        # wait for it (the condition asserted below), then judge the stranger's on the same answer.
        alive_now: list[str] = []

        def grasp_alive() -> bool:
            alive_now[:] = grasp_tokens()
            return alive_key(G, "grasp") in alive_now

        wait_for(grasp_alive, 10.0, "the real grasp service's liveliness token")

        forged_seen = {
            "estop": b"forged e-stop" in estops.got(),
            "outcome": b"forged outcome" in outcomes.got(),
            "release": b"forged release" in releases.got(),
            "plan broadcast": b"forged plan broadcast" in plans.got(),
            "plan reply": b"forged plan" in plan_replies,
            "samples reply": any(p.startswith(b"forged") for p in sample_replies),
            "fake gantry": alive_key("g9", "grasp") in alive_now,
        }
        assert alive_key(G, "grasp") in alive_now
        if locked:
            assert not any(forged_seen.values()), forged_seen
            assert plan_replies == [b"plan from grasp"] and sample_replies == [b"samples from grasp"]
        else:  # the open router of the probe: every forgery lands
            assert all(forged_seen.values()), forged_seen
        del fake, grasp_token
    finally:
        for s in sessions:
            s.close()  # type: ignore[no-untyped-call]


@pytest.mark.anyio
async def test_the_real_motion_service_latches_only_on_the_operators_e_stop(tmp_path: Path) -> None:
    """Motion, as it runs in the stack (its own credentials file), on the locked router: a forged
    e-stop from another service's session never latches it; the operator's does; its duplicate
    gantry id check still sees a motion service already alive."""
    from services.sim.app import SimTwin
    from shared.messages import EstopRequest
    from shared.wire import encode
    from tests.support.wait import async_wait_for
    from tests.unit.test_motion_jobs import motion_service, sim_settings

    zdir = tmp_path / "zenoh"
    creds = generate_credentials(zdir, [G])
    router = RouterProcess(free_port(), extra_args=("--auth-dir", str(zdir)))
    router.start()
    sessions: list[zenoh.Session] = []
    try:
        forger, observer, operator = (_open(router.endpoint, creds[u]) for u in ("perception@g1", "grasp@g1", "operator"))
        sessions += [forger, observer, operator]
        scenes = Inbox()
        observer.declare_subscriber(SCENE, scenes)
        with SimTwin(sim_settings(tmp_path)) as twin:
            twin.world.warm()
            async with motion_service(tmp_path, None, zenoh_connect=router.endpoint,
                                      zenoh_credentials=str(zdir / "motion@g1" / "zenoh.json")) as svc:
                assert svc.zenoh is not None
                await async_wait_for(lambda: svc.zenoh is not None and svc.zenoh.node.ready, 15.0, "motion on zenoh")
                alive = [str(r.ok.key_expr) for r in operator.liveliness().get(alive_pattern(G, "motion"), timeout=2.0)
                         if r.ok is not None]
                assert alive == [alive_key(G, "motion")]
                forger.put(ESTOP, encode(EstopRequest(reason="forged by perception")))
                forger.put(SCENE, b"marker scene")
                await async_wait_for(lambda: b"marker scene" in scenes.got(), 10.0, "the forger's marker scene")
                operator.put(ESTOP, encode(EstopRequest(reason="operator drill")))
                await async_wait_for(lambda: svc.latch is not None, 10.0, "the operator's e-stop latches motion")
                assert svc.latch is not None and svc.latch.reason == "operator drill"
                # The duplicate-gantry check (a liveliness query) is granted too: a second motion
                # service under g1, same credentials, sees the first and exits 2.
                proc = await asyncio.create_subprocess_exec(
                    sys.executable, "-m", "services.motion", cwd=REPO_ROOT,
                    env={**os.environ, "LEAFGRASP_GANTRY_ID": G, "LEAFGRASP_ZENOH_CONNECT": router.endpoint,
                         "LEAFGRASP_ZENOH_CREDENTIALS": str(zdir / "motion@g1" / "zenoh.json"),
                         "LEAFGRASP_DATA_DIR": str(tmp_path / "second"), "LEAFGRASP_MOTION_PLAN_SOURCE": "none",
                         "LEAFGRASP_MOTION_HTTP_PORT": str(free_port())},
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
    finally:
        for s in sessions:
            s.close()  # type: ignore[no-untyped-call]
        router.kill()


@pytest.mark.anyio
async def test_the_ops_service_finds_follows_and_stops_a_gantry_on_the_locked_router(tmp_path: Path) -> None:
    """The ops service with its own credentials ('ops': the operator's grants plus the HTTP-address
    keys), on the locked router beside the real motion service and a trainer's node: it sees g1
    alive, asks motion and the trainer where their HTTP APIs are (each serves its own
    ``…/<service>/http`` under its own credentials), follows motion's state, and its e-stop reaches
    motion over Zenoh (latch source ``zenoh``, not the HTTP fallback)."""
    from services.ops.config import OpsSettings
    from services.ops.service import OpsService
    from services.sim.app import SimTwin
    from shared.zenoh_io.access import credentials_path
    from shared.zenoh_io.node import ZenohNode
    from tests.support.wait import async_wait_for
    from tests.unit.test_motion_jobs import motion_service, sim_settings

    zdir = tmp_path / "zenoh"
    creds = generate_credentials(zdir, [G])
    router = RouterProcess(free_port(), extra_args=("--auth-dir", str(zdir)))
    router.start()
    trainer = ZenohNode(service="trainer", gantry_id=None, endpoint=router.endpoint,
                        http_url="http://127.0.0.1:9/trainer", credentials=creds["trainer"])
    ops = OpsService(OpsSettings(http_port=free_port(), zenoh_connect=router.endpoint, environment="test",
                                 zenoh_credentials=credentials_path(zdir, "ops"), api_token="ops-lockdown-token-0123",
                                 data_dir=tmp_path / "ops"))
    try:
        with SimTwin(sim_settings(tmp_path)) as twin:
            twin.world.warm()
            async with motion_service(tmp_path, None, zenoh_connect=router.endpoint, http_port=free_port(),
                                      zenoh_credentials=str(zdir / "motion@g1" / "zenoh.json")) as svc:
                assert svc.zenoh is not None
                await async_wait_for(lambda: svc.zenoh is not None and svc.zenoh.node.ready, 15.0, "motion on zenoh")
                trainer.start()
                await ops.start()
                view = ops.view

                def motion_found() -> bool:
                    entry = view.gantries.get(G)
                    return entry is not None and "motion" in entry.services and "motion" in entry.urls

                await async_wait_for(motion_found, 15.0, "ops: g1's motion alive and its HTTP address")
                assert view.gantries[G].urls["motion"] == svc.settings.advertised_http_url()
                await async_wait_for(lambda: view.gantries[G].state is not None, 10.0, "ops: motion's state")
                await async_wait_for(lambda: trainer.ready, 10.0, "the trainer's node")
                assert await view.resolve_trainer() == "http://127.0.0.1:9/trainer"
                await ops.estop([G], "ops drill")
                await async_wait_for(lambda: svc.latch is not None, 10.0, "ops' e-stop latches motion")
                assert svc.latch is not None and svc.latch.reason == "ops drill"
                assert svc.latch.source == "zenoh"
    finally:
        await ops.stop()
        await trainer.stop()
        router.kill()
