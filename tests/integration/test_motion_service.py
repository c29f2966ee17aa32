"""The motion and sim HTTP APIs under real uvicorn servers, over the emulators' real ptys."""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from services.motion.app import create_app as create_motion_app
from services.motion.config import MotionSettings
from services.motion.plan_source import PlanSource
from services.perception.cameras.configs import SimCameraConfig
from services.perception.cameras.sim import SimStereoCamera
from services.sim.app import SimTwin
from services.sim.app import create_app as create_sim_app
from services.site.local_plan_source import LocalPlanSource
from shared.errors import DependencyUnavailable
from shared.http import running_server
from shared.messages import EstopRequest, GraspOutcome, MotionState, StereoFrameInfo
from shared.protocols.grbl import MachineState
from shared.wire import decode, encode
from shared.zenoh_io.keys import Topic, alive_key, alive_pattern, key_for
from shared.zenoh_io.liveliness import Discovery
from shared.zenoh_io.pubsub import AsyncSubscriber
from shared.zenoh_io.query import QueryRequest, declare_queryable
from tests.support.procs import stop_processes
from tests.support.wait import async_wait_for
from tests.unit.test_motion_jobs import (
    FAST,
    FixedPlans,
    HangingPlans,
    motion_service,
    no_target,
    sim_settings,
    world_plan,
)

pytestmark = pytest.mark.anyio

TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@dataclass
class Stack:
    twin: SimTwin
    sim: httpx.AsyncClient
    motion: httpx.AsyncClient


PlansFor = Callable[[SimTwin, str], PlanSource]


@contextlib.asynccontextmanager
async def stack(tmp_path: Path, plans: PlansFor | None = None, **motion: Any) -> AsyncIterator[Stack]:
    """A sim service and a motion service wired to its ptys (the motion side by the link paths);
    `plans(twin, sim_url)` builds the motion service's plan source once the sim runs."""
    twin = SimTwin(sim_settings(tmp_path))
    sim_app = create_sim_app(twin.settings.model_copy(update={"api_token": TOKEN}), twin=twin)
    async with running_server(sim_app) as sim_url:
        twin.world.warm()
        settings = MotionSettings(data_dir=tmp_path, api_token=TOKEN, **{**FAST, **motion})
        source = plans(twin, sim_url) if plans is not None else FixedPlans({})
        app = create_motion_app(settings, plan_source=source, wait_connected_s=10.0)
        async with (
            running_server(app) as motion_url,
            httpx.AsyncClient(base_url=sim_url, timeout=30.0) as sim_client,
            httpx.AsyncClient(base_url=motion_url, timeout=30.0) as motion_client,
        ):
            yield Stack(twin, sim_client, motion_client)


async def wait_job(client: httpx.AsyncClient, job_id: str, timeout_s: float = 60.0) -> dict[str, Any]:
    async def ended() -> dict[str, Any] | None:
        body: dict[str, Any] = (await client.get(f"/v1/jobs/{job_id}")).json()
        return body if body["status"] in ("done", "failed", "cancelled") else None

    body: dict[str, Any] = await async_wait_for(ended, timeout_s, f"job {job_id} to end", interval_s=0.05)
    return body


def error_code(response: httpx.Response) -> str:
    code: str = response.json()["error"]["code"]
    return code


async def test_home_and_jog_rules(tmp_path: Path) -> None:
    async with stack(tmp_path) as s:
        m = s.motion
        assert (await m.get("/readyz")).status_code == 200
        state = (await m.get("/v1/state")).json()
        assert state["connected"] and not state["homed"] and not state["estopped"]
        jog = {"axes": {"X": 100.0}, "feed_mm_per_min": 3000.0}
        r = await m.post("/v1/jog", json=jog, headers=AUTH)
        assert r.status_code == 409 and error_code(r) == "not_homed"
        r = await m.post("/v1/home", headers=AUTH)
        assert r.status_code == 200 and r.json()["homed"]
        lines_before = len(s.twin.gantry.snapshot_stats().lines)
        r = await m.post("/v1/jog", json={"axes": {"X": 3500.0}, "feed_mm_per_min": 3000.0}, headers=AUTH)
        assert r.status_code == 409 and error_code(r) == "outside_limits" and "X=3500" in r.json()["error"]["message"]
        r = await m.post("/v1/jog", json={"axes": {"Q": 1.0}, "feed_mm_per_min": 3000.0}, headers=AUTH)
        assert r.status_code == 422 and error_code(r) == "validation_error"
        r = await m.post("/v1/jog", json={"axes": {"X": 10.0}, "feed_mm_per_min": 99999.0}, headers=AUTH)
        assert r.status_code == 422 and error_code(r) == "bad_jog"
        # Nothing of the refused jogs reached the controller.
        assert len(s.twin.gantry.snapshot_stats().lines) == lines_before
        r = await m.post("/v1/jog", json={"axes": {"x": 50.0, "y": 20.0}, "feed_mm_per_min": 6000.0}, headers=AUTH)
        assert r.status_code == 200 and r.json()["target_mm"] == {"X": 50.0, "Y": 20.0}
        deadline = time.monotonic() + 5
        while s.twin.gantry.position()["X"] < 49.99:
            assert time.monotonic() < deadline, "jog did not arrive"
            await asyncio.sleep(0.02)
        r = await m.post("/v1/jog", json={"axes": {"X": -10.0}, "relative": True, "feed_mm_per_min": 6000.0}, headers=AUTH)
        assert r.status_code == 200 and r.json()["target_mm"]["X"] == pytest.approx(40.0, abs=0.01)
        assert "leafgrasp_estop_total" in (await m.get("/metrics")).text


async def test_bearer_token_on_mutating_routes(tmp_path: Path) -> None:
    async with stack(tmp_path) as s:
        m = s.motion
        for path, body in (
            ("/v1/home", None),
            ("/v1/jog", {"axes": {"X": 1.0}, "feed_mm_per_min": 100.0}),
            ("/v1/reset", None),
            ("/v1/jobs", {"plants": ["A01"]}),
            ("/v1/jobs/x/cancel", None),
        ):
            r = await m.post(path, json=body)
            assert r.status_code == 401 and error_code(r) == "unauthorized", path
            r = await m.post(path, json=body, headers={"Authorization": "Bearer wrong"})
            assert r.status_code == 401, path
        for path in ("/v1/state", "/v1/bed", "/v1/outbox", "/healthz", "/metrics", "/openapi.json"):
            assert (await m.get(path)).status_code == 200, path
        assert (await m.get("/v1/outbox")).json()["enabled"] is False  # no Zenoh here: no outbox
        assert (await s.sim.post("/v1/reset", json={})).status_code == 401
        # The e-stop needs no token (nor does a wrong one stop it), and is latched until a reset,
        # which does need the token.
        r = await m.post("/v1/estop", json={"reason": "drill"}, headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 200 and r.json()["estopped"] and r.json()["total_ms"] < 100
        r = await m.post("/v1/estop", json={"reason": "drill"})
        assert r.status_code == 200 and r.json()["estopped"] and r.json()["total_ms"] < 100
        assert {d["device"]: d["ok"] for d in r.json()["devices"]} == {"gantry": True, "gripper": True}
        # A body nobody can read is still an e-stop (never a 422 that leaves the machine moving).
        r = await m.post("/v1/estop", content=b"{not json", headers={"Content-Type": "application/json"})
        assert r.status_code == 200 and r.json()["reason"] == "operator e-stop (unreadable request body)"
        r = await m.post("/v1/estop", json={"reason": "drill"})
        r = await m.post("/v1/jobs", json={"plants": ["A01"]}, headers=AUTH)
        assert r.status_code == 409 and error_code(r) == "estopped"
        assert (await m.get("/v1/state")).json()["latch"]["reason"] == "drill"
        assert (await m.post("/v1/reset")).status_code == 401
        assert (await m.get("/v1/state")).json()["estopped"] is True
        assert (await m.post("/v1/reset", headers=AUTH)).json()["estopped"] is False
        schema = (await m.get("/openapi.json")).json()
        for model in ("JobCreate", "JobAccepted", "JobRecord", "CycleRecord", "MotionStatus", "JogRequest", "Bed"):
            assert model in schema["components"]["schemas"], model


async def test_job_lifecycle_and_idempotency(tmp_path: Path) -> None:
    def plans(twin: SimTwin, _: str) -> PlanSource:
        return FixedPlans({"A02": world_plan(twin, "A02", "held")[0], "A03": no_target})

    async with stack(tmp_path, plans) as s:
        m = s.motion
        bed = (await m.get("/v1/bed")).json()
        assert [p["plant_id"] for p in bed["plants"]][:4] == ["A01", "A02", "A03", "A04"]
        r = await m.post("/v1/jobs", json={"plants": ["A02", "Z99"]}, headers=AUTH)
        assert r.status_code == 422 and error_code(r) == "unknown_plant"
        r = await m.post("/v1/jobs", json={"plants": []}, headers=AUTH)
        assert r.status_code == 422
        key = {**AUTH, "Idempotency-Key": "abc-1"}
        r = await m.post("/v1/jobs", json={"plants": ["A02", "A03"]}, headers=key)
        assert r.status_code == 202 and r.json()["status"] == "queued"
        job_id = r.json()["job_id"]
        r2 = await m.post("/v1/jobs", json={"plants": ["A02", "A03"]}, headers=key)
        assert r2.status_code == 202 and r2.json()["job_id"] == job_id
        r3 = await m.post("/v1/jobs", json={"plants": ["A03"]}, headers=key)
        assert r3.status_code == 409 and error_code(r3) == "idempotency_conflict"
        assert (await m.get("/v1/jobs/nope")).status_code == 404
        job = await wait_job(m, job_id)
        assert job["status"] == "done"
        assert [(c["plant_id"], c["outcome"]) for c in job["cycles"]] == [("A02", "sampled"), ("A03", "no_target")]
        for c in job["cycles"]:
            assert {"plant_id", "outcome", "reason", "plan_id", "grasp_point_gantry_m", "duration_s"} <= set(c)
        assert (await m.post(f"/v1/jobs/{job_id}/cancel", headers=AUTH)).json()["status"] == "done"
        world = (await s.sim.get("/v1/world")).json()
        assert [a["outcome"] for a in world["attempts"]] == ["held"]
        assert world["attempts"][0]["plant_id"] == "A02"
        metrics = (await m.get("/metrics")).text
        assert 'leafgrasp_cycles_total{outcome="sampled"} 1.0' in metrics
        assert "leafgrasp_cycle_duration_seconds_count 2.0" in metrics


async def _read_events(
    client: httpx.AsyncClient, headers: dict[str, str], until: str, timeout_s: float = 30.0
) -> list[tuple[int, str, dict[str, Any]]]:
    """Read SSE events until one of type job with status `until` (or the deadline)."""
    events: list[tuple[int, str, dict[str, Any]]] = []
    current: dict[str, str] = {}
    async with asyncio.timeout(timeout_s), client.stream("GET", "/v1/events", headers=headers) as response:
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/event-stream")
        async for line in response.aiter_lines():
            if line.startswith(":") or line.startswith("retry:"):
                continue
            if line:
                field, _, value = line.partition(": ")
                current[field] = value
                continue
            if "data" in current:
                data = json.loads(current["data"])
                events.append((int(current["id"]), current["event"], data))
                if current["event"] == "job" and data.get("status") == until:
                    return events
            current = {}
    return events


async def test_events_resume_with_last_event_id(tmp_path: Path) -> None:
    async with stack(tmp_path, lambda twin, url: FixedPlans({"A01": no_target, "A02": no_target})) as s:
        m = s.motion
        r = await m.post("/v1/jobs", json={"plants": ["A01", "A02"]}, headers=AUTH)
        job_id = r.json()["job_id"]
        # From the start of the ring (id 0 means "everything after 0"); the job is still running
        # when the stream opens, so its last events arrive live.
        events = await _read_events(m, {"Last-Event-ID": "0"}, until="done")
        ids = [e[0] for e in events]
        assert ids == sorted(ids) and len(set(ids)) == len(ids)
        kinds = [(e[1], e[2].get("status") or e[2].get("outcome")) for e in events if e[1] in ("job", "cycle")]
        assert kinds == [
            ("job", "queued"),
            ("job", "running"),
            ("cycle", "no_target"),
            ("cycle", "no_target"),
            ("job", "done"),
        ]
        first_cycle = next(e for e in events if e[1] == "cycle")
        # Reconnect after the first cycle event: the rest is replayed from the ring, in order.
        replay = await _read_events(m, {"Last-Event-ID": str(first_cycle[0])}, until="done")
        assert [e[0] for e in replay] == [i for i in ids if i > first_cycle[0]]
        assert replay[0][1] == "cycle" and replay[0][2]["plant_id"] == "A02" and replay[0][2]["job_id"] == job_id
        # An id from another life of the service: a gap event first, then everything kept.
        gap = await _read_events(m, {"Last-Event-ID": "999999"}, until="done")
        assert gap[0][1] == "gap" and gap[0][2]["reason"].startswith("unknown event id")
        r = await m.get("/v1/events", headers={"Last-Event-ID": "abc"})
        assert r.status_code == 422


async def test_lease_expiry_over_http_fails_the_job_and_holds(tmp_path: Path) -> None:
    async with stack(tmp_path, lambda twin, url: HangingPlans(), lease_period_s=0.5) as s:
        r = await s.motion.post("/v1/jobs", json={"plants": ["A01"]}, headers=AUTH)
        job = await wait_job(s.motion, r.json()["job_id"], 15.0)
        assert job["status"] == "failed" and "lease expired" in job["reason"]
        state = (await s.motion.get("/v1/state")).json()
        assert state["estopped"] and state["latch"]["kind"] == "lease_expired"
        assert s.twin.gantry.state == MachineState.HOLD
        assert (await s.motion.post("/v1/reset", headers=AUTH)).status_code == 200


async def test_sim_service_endpoints_and_the_http_plan_source(tmp_path: Path) -> None:
    async with stack(tmp_path) as s:
        sim = s.sim
        devices = (await sim.get("/v1/devices")).json()
        assert Path(devices["gantry"]).is_symlink() and devices["gantry_pty"].startswith("/dev/pts/")
        assert devices["gripper"] == str(tmp_path / "sim" / "gripper")
        bed = (await sim.get("/v1/bed")).json()
        assert len(bed["plants"]) == 8 and bed["bed_seed"] == 0
    # One real cycle end to end: the sim camera over HTTP → perception → planner with the default
    # model → grasp → the world decides.
    async with stack(tmp_path, lambda twin, url: LocalPlanSource(SimStereoCamera(SimCameraConfig(url=url)))) as s:
        r = await s.motion.post("/v1/jobs", json={"plants": ["A01"]}, headers=AUTH)
        job = await wait_job(s.motion, r.json()["job_id"], 60.0)
        assert job["status"] == "done", job
        (cycle,) = job["cycles"]
        assert cycle["outcome"] in ("sampled", "empty", "no_target") and cycle["plan_id"]
        frame = await s.sim.get("/v1/camera/stereo", params={"truth": "true"})
        assert frame.status_code == 200 and frame.headers["content-type"] == "application/octet-stream"
        info, arrays = decode(frame.content, StereoFrameInfo)
        assert info.plant_id == "A01" and arrays["left_bgr"].shape == (540, 720, 3)
        assert info.camera_pose is not None and info.camera_pose.roll_deg == pytest.approx(180.0)
        assert np.count_nonzero(arrays["labels"]) > 0
        world = (await s.sim.get("/v1/world")).json()
        assert world["plant_in_view"] == "A01" and world["gantry"]["homed"]
        if cycle["outcome"] != "no_target":
            assert world["attempts"][-1]["plant_id"] == "A01"
        r = await s.sim.post("/v1/reset", json={"bed_seed": 5}, headers=AUTH)
        assert r.status_code == 200 and r.json()["bed_seed"] == 5
        assert (await s.sim.get("/v1/world")).json()["attempts"] == []


async def _next_state(states: AsyncSubscriber, predicate: Callable[[MotionState], bool]) -> MotionState:
    """The first state published on Zenoh that satisfies `predicate` (10 s at most)."""
    async with asyncio.timeout(10.0):
        while True:
            state, _ = decode((await states.recv()).payload.to_bytes(), MotionState)
            if predicate(state):
                return state


async def test_motion_is_on_zenoh_whatever_its_plan_source(
    tmp_path: Path, zenoh_router: str, zenoh_session: Callable[[], Any]
) -> None:
    """With Zenoh configured and an in-process plan source, motion still declares itself alive,
    publishes its state, delivers every outcome to grasp's queryable (retrying a refusal) and
    latches on an e-stop request over Zenoh (refusing one it cannot decode)."""
    peer = zenoh_session()
    stored: list[GraspOutcome] = []
    refusals = 0

    async def grasp_stand_in(query: QueryRequest) -> bytes:
        nonlocal refusals
        if refusals == 0:
            refusals += 1
            raise DependencyUnavailable("sample log not open yet")
        assert query.payload is not None
        outcome, _ = decode(query.payload, GraspOutcome)
        stored.append(outcome)
        return b"stored"

    stand_in = declare_queryable(peer, key_for("g1", Topic.GRASP_OUTCOME), grasp_stand_in)
    states = AsyncSubscriber(peer, key_for("g1", Topic.MOTION_STATE), maxsize=256)
    published = AsyncSubscriber(peer, key_for("g1", Topic.MOTION_OUTCOME), maxsize=16)
    source = FixedPlans({"A03": no_target})
    try:
        with SimTwin(sim_settings(tmp_path)) as twin:
            twin.world.warm()
            async with (
                motion_service(tmp_path, source, zenoh_connect=zenoh_router) as svc,
                Discovery(peer, alive_pattern("g1", "motion")) as discovery,
            ):
                assert svc.zenoh is not None and svc.plan_source is source
                await discovery.wait_for(alive_key("g1", "motion"), timeout_s=10.0)
                state = await _next_state(states, lambda s: s.connected)
                assert state.gantry_id == "g1" and not state.estopped

                job, _ = await svc.jobs.submit(["A03"])
                done = await svc.jobs.wait(job.job_id, 20.0)
                assert [c.outcome for c in done.cycles] == ["no_target"]
                await async_wait_for(lambda: stored, what="the outcome stored by grasp's stand-in")
                assert refusals == 1 and [o.cycle_id for o in stored] == [done.cycles[0].cycle_id]
                seen, _ = decode((await published.recv(timeout_s=10.0)).payload.to_bytes(), GraspOutcome)
                assert seen.outcome_id == stored[0].outcome_id and seen.outcome == "no_target"
                outbox = svc.zenoh.outbox
                await async_wait_for(lambda: outbox.counts() == {"pending": 0, "dead": 0, "unwritten": 0}, what="outbox delivered")

                peer.put(key_for("g1", Topic.MOTION_ESTOP), encode(EstopRequest(reason="drill over zenoh")))
                await async_wait_for(lambda: svc.latch is not None, what="the e-stop latch")
                assert svc.latch is not None and (svc.latch.source, svc.latch.reason) == ("zenoh", "drill over zenoh")
                await _next_state(states, lambda s: s.estopped)
                await svc.reset()
                # A payload that does not decode is refused (only well-formed requests from the
                # operators the router admits stop a gantry), and the follower goes on: the next
                # request, handled after it in order, is the one that latches.
                peer.put(key_for("g1", Topic.MOTION_ESTOP), b"\x00 not a message")
                peer.put(key_for("g1", Topic.MOTION_ESTOP), encode(EstopRequest(reason="again")))
                await async_wait_for(lambda: svc.latch is not None, what="the e-stop latch after a refused payload")
                assert svc.latch is not None and svc.latch.reason == "again"
    finally:
        published.close()
        states.close()
        stand_in.close()


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def test_python_m_services_sim_and_motion_start_from_the_environment(tmp_path: Path) -> None:
    """The launcher's way: two child processes configured only by LEAFGRASP_* variables."""
    import os
    import signal
    import subprocess
    import sys

    sim_port, motion_port = _free_port(), _free_port()
    env = {
        **os.environ,
        "LEAFGRASP_DATA_DIR": str(tmp_path),
        "LEAFGRASP_SIM_HTTP_PORT": str(sim_port),
        "LEAFGRASP_SIM_HOMING_DURATION_S": "0.05",
        "LEAFGRASP_MOTION_HTTP_PORT": str(motion_port),
        "LEAFGRASP_MOTION_PLAN_SOURCE": "none",
        "LEAFGRASP_MOTION_ZENOH_CONNECT": "",
        "LEAFGRASP_MOTION_GANTRY_BANNER_WAIT_S": "0.05",
        "LEAFGRASP_API_TOKEN": TOKEN,
    }
    root = Path(__file__).resolve().parents[2]
    procs = [
        subprocess.Popen([sys.executable, "-m", f"services.{name}"], cwd=root, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        for name in ("sim", "motion")
    ]
    try:
        with httpx.Client(timeout=5.0) as http:
            # Two services importing numpy, OpenCV and FastAPI beside a CPU hog: as long as the stack
            # supervisor gives a service to come up (`start_timeout_s`).
            deadline = time.monotonic() + 90.0
            for port in (sim_port, motion_port):
                while True:
                    with contextlib.suppress(httpx.TransportError):
                        if http.get(f"http://127.0.0.1:{port}/readyz").status_code == 200:
                            break
                    assert all(p.poll() is None for p in procs), [p.stderr.read() if p.stderr else "" for p in procs]
                    assert time.monotonic() < deadline, f"port {port} not ready"
                    time.sleep(0.05)
            devices = http.get(f"http://127.0.0.1:{sim_port}/v1/devices").json()
            assert devices["gantry"] == str(tmp_path / "sim" / "gantry")
            r = http.post(f"http://127.0.0.1:{motion_port}/v1/home", headers=AUTH)
            assert r.status_code == 200 and r.json()["homed"], r.text
            assert http.get(f"http://127.0.0.1:{sim_port}/v1/world").json()["gantry"]["homed"]
    finally:
        stop_processes(procs)
        for p in procs:
            if p.stderr is not None:
                p.stderr.close()
    # uvicorn re-raises SIGTERM after its graceful shutdown, so -15 is a clean exit here.
    assert all(p.returncode in (0, -signal.SIGTERM) for p in procs), [p.returncode for p in procs]
    assert not (tmp_path / "sim" / "gantry").exists()  # the sim shut down cleanly and removed its links
