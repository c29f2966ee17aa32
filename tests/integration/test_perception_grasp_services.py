"""Perception and grasp as real processes (``python -m services.…``) on a real Zenoh router.

One stack per module: a router, perception replaying two half-resolution scene folders, grasp
with a site public key, and a late-joiner release served on ``…/graspcnn/latest`` before grasp
starts. The tests talk to them as motion, the trainer and an operator would: Zenoh puts and
queries, HTTP with and without the bearer token, and property-based requests generated from
each service's own ``/openapi.json`` (which must never produce a 5xx).
"""

from __future__ import annotations

import asyncio
import collections
import functools
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time
import urllib.parse
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.grasp.app import create_app as create_grasp_app
from services.grasp.cnn import GraspCNN
from services.grasp.config import GraspConfig
from services.grasp.planner import GraspPlanner
from services.grasp.settings import DEFAULT_MODEL_DIR, GraspSettings
from services.perception.app import create_app as create_perception_app
from services.perception.outputs import scene_overlay
from services.perception.pipeline import Perception
from services.perception.settings import PerceptionSettings
from services.sim.scenes import GeneratedScene, write_scene_folder
from shared.errors import BadInput, NotFound
from shared.http import running_server
from shared.messages import (
    CaptureRequest,
    GraspOutcome,
    ModelRelease,
    ModelStatus,
    PlanRequest,
    SampleAck,
    SampleBatch,
    StereoFrameInfo,
)
from shared.model_manifest import MANIFEST_FILENAME, MODEL_FILENAME
from shared.plan import GraspPlan
from shared.scene import CameraPose, LeafScene, SceneInfo
from shared.scene_wire import decode_scene, encode_scene
from shared.signing import build_release, generate_keypair
from shared.threads import THREAD_ENV_VARS
from shared.wire import decode, encode
from shared.zenoh_io.keys import SiteTopic, Topic, key_for, site_key
from shared.zenoh_io.pubsub import AsyncSubscriber
from shared.zenoh_io.query import get_one
from shared.zenoh_io.session import client_config, open_session
from tests.integration.conftest import REPO_ROOT, RouterProcess, free_port

pytestmark = pytest.mark.anyio

GANTRY = "itest"
TOKEN = "integration-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DEFAULT_VERSION = json.loads((DEFAULT_MODEL_DIR / MANIFEST_FILENAME).read_text())["version"]
LATEST_VERSION = "graspcnn-latest-itest"


def key(topic: str) -> str:
    return key_for(GANTRY, topic)


class ServiceProcess:
    """A service started with ``python -m``; its output is kept for failure messages."""

    def __init__(self, module: str, env: dict[str, str], port: int) -> None:
        self.module, self.port = module, port
        self.url = f"http://127.0.0.1:{port}"
        self.output: collections.deque[str] = collections.deque(maxlen=2000)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module],
            cwd=REPO_ROOT,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **env},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self._drain = threading.Thread(target=self._read, name=f"{module} output", daemon=True)
        self._drain.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.output.append(line.rstrip())

    def tail(self) -> str:
        return "\n".join(list(self.output)[-60:])

    def wait_ready(self, deadline: float) -> None:
        with httpx.Client(base_url=self.url, timeout=1.0) as http:
            while True:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"{self.module} exited with {self.proc.returncode}:\n{self.tail()}")
                try:
                    if http.get("/readyz").status_code == 200:
                        return
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{self.module} not ready:\n{self.tail()}")
                time.sleep(0.05)

    def stop(self, log_dir: Path | None = None) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._drain.join(5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if log_dir is not None:  # kept beside the test's other files, for a failure's post-mortem
            (log_dir / f"{self.module}.log").write_text("\n".join(self.output) + "\n")


@dataclass
class Stack:
    router: RouterProcess
    perception: ServiceProcess
    grasp: ServiceProcess
    session: zenoh.Session
    scenes: list[LeafScene]
    scene_dir: Path
    private_key: Path
    work: Path


def make_release(folder: Path, version: str, private_key: Path, *, sequence: int) -> tuple[ModelRelease, bytes]:
    """The shipped model under another version, signed with the test site's key."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(DEFAULT_MODEL_DIR / MODEL_FILENAME, folder / MODEL_FILENAME)
    raw = json.loads((DEFAULT_MODEL_DIR / MANIFEST_FILENAME).read_text())
    raw.update(version=version, parent=DEFAULT_VERSION)
    (folder / MANIFEST_FILENAME).write_text(json.dumps(raw, indent=1))
    return build_release(folder, private_key, sequence=sequence)


def release_payload(release: ModelRelease, model: bytes) -> bytes:
    return encode(release, arrays={"model": np.frombuffer(model, np.uint8)})


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, small_scenes: list[GeneratedScene]) -> Iterator[Stack]:
    work = tmp_path_factory.mktemp("stack")
    scene_dir = work / "scenes"
    for g in small_scenes[:2]:
        write_scene_folder(g, scene_dir)
    private_key, public_key = generate_keypair(work / "keys")
    latest = release_payload(*make_release(work / "latest", LATEST_VERSION, private_key, sequence=1))

    router = RouterProcess(free_port())
    router.start()
    session = open_session(client_config(router.endpoint, connect_timeout_ms=10_000), attempts=2)

    def serve_latest(query: zenoh.Query) -> None:
        query.reply(site_key(SiteTopic.MODELS_GRASPCNN_LATEST), latest)

    # A late joiner's start-up query finds the current release here.
    latest_queryable = session.declare_queryable(site_key(SiteTopic.MODELS_GRASPCNN_LATEST), serve_latest)
    common = {
        "LEAFGRASP_GANTRY_ID": GANTRY,
        "LEAFGRASP_ZENOH_CONNECT": router.endpoint,
        "LEAFGRASP_API_TOKEN": TOKEN,
        "LEAFGRASP_THREADS": "1",
        "LEAFGRASP_DATA_DIR": str(work / "data"),
    }
    perception = ServiceProcess(
        "services.perception",
        {
            **common,
            "LEAFGRASP_PERCEPTION_HTTP_PORT": str(pport := free_port()),
            "LEAFGRASP_PERCEPTION_CAMERA": "files",
            "LEAFGRASP_PERCEPTION_SCENES_DIR": str(scene_dir),
        },
        pport,
    )
    grasp = ServiceProcess(
        "services.grasp",
        {
            **common,
            "LEAFGRASP_GRASP_HTTP_PORT": str(gport := free_port()),
            "LEAFGRASP_GRASP_PUBLIC_KEY": str(public_key),
            "LEAFGRASP_GRASP_PLAN_REQUEST_WAIT_S": "0.5",
        },
        gport,
    )
    try:
        # Scenes for publishing are perceived here while the services start.
        perceiver = Perception()
        scenes = [perceiver.perceive(g.pair.left_bgr, g.pair.right_bgr, g.calibration, scene_id=g.name)
                  for g in small_scenes]
        deadline = time.monotonic() + 90
        perception.wait_ready(deadline)
        grasp.wait_ready(deadline)
        yield Stack(router, perception, grasp, session, scenes, scene_dir, private_key, work)
    finally:
        for proc in (perception, grasp):
            proc.stop(work)
        latest_queryable.undeclare()  # type: ignore[no-untyped-call]
        session.close()  # type: ignore[no-untyped-call]
        router.kill()


# ------------------------------------------------------------------------------------------
# Helpers


def scene_payload(scene: LeafScene, scene_id: str, cycle_id: str | None = None) -> bytes:
    info = scene.info.model_copy(update={"scene_id": scene_id, "cycle_id": cycle_id})
    return encode_scene(replace(scene, info=info))


async def plan_for(sub: AsyncSubscriber, scene_id: str, timeout_s: float = 10.0) -> GraspPlan:
    """The next plan on `sub` for `scene_id` (plans of other scenes are skipped)."""
    deadline = time.monotonic() + timeout_s
    while True:
        sample = await sub.recv(timeout_s=max(0.01, deadline - time.monotonic()))
        plan, _ = decode(sample.payload.to_bytes(), GraspPlan)
        if plan.scene == scene_id:
            return plan


async def publish_until_planned(stack: Stack, sub: AsyncSubscriber, scene: LeafScene, timeout_s: float = 15.0) -> None:
    """Publish fresh scenes until grasp answers one: routes take a moment to reach a new publisher."""
    deadline = time.monotonic() + timeout_s
    while True:
        sid = f"probe-{uuid.uuid4().hex[:8]}"
        stack.session.put(key(Topic.PERCEPTION_SCENE), scene_payload(scene, sid))
        try:
            await plan_for(sub, sid, timeout_s=1.0)
            return
        except TimeoutError:
            if time.monotonic() > deadline:
                raise


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


def assert_error_shape(response: httpx.Response, status: int | None = None, code: str | None = None) -> dict[str, Any]:
    if status is not None:
        assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and isinstance(body["error"]["code"], str)
    assert isinstance(body["error"]["message"], str) and body["error"]["message"]
    if code is not None:
        assert body["error"]["code"] == code, body
    return body["error"]


# ------------------------------------------------------------------------------------------
# Zenoh: scenes become plans, captures, plan requests


async def test_published_scene_becomes_a_plan_and_latency(stack: Stack) -> None:
    # The same planning in this process (same scenes, same default model, one thread) runs
    # interleaved with the Zenoh round trips, so both see the same machine load.
    planner = GraspPlanner(GraspConfig(), GraspCNN(DEFAULT_MODEL_DIR, num_threads=1))
    over_zenoh: list[float] = []
    in_service: list[float] = []
    in_process: list[float] = []
    statuses = collections.Counter[str]()
    async with AsyncSubscriber(stack.session, key(Topic.GRASP_PLAN), maxsize=64) as sub:
        await publish_until_planned(stack, sub, stack.scenes[0])
        for i in range(40):
            scene = stack.scenes[i % len(stack.scenes)]
            sid = f"lat-{i}"
            payload = scene_payload(scene, sid, cycle_id=f"lat-cycle-{i}")
            t0 = time.perf_counter()
            stack.session.put(key(Topic.PERCEPTION_SCENE), payload)
            plan = await plan_for(sub, sid)
            over_zenoh.append(time.perf_counter() - t0)
            in_service.append(plan.timing_ms["grasp"] / 1000)
            statuses[plan.status] += 1
            # The release served since start-up is the shipped graph under another version.
            assert plan.cycle_id == f"lat-cycle-{i}" and plan.plan_id and plan.model_version == LATEST_VERSION
            t0 = time.perf_counter()
            local = planner.plan(scene)
            in_process.append(time.perf_counter() - t0)
            assert (local.plan.status, local.plan.leaf_id) == (plan.status, plan.leaf_id)

    def ms(values: list[float]) -> str:
        return f"p50 {statistics.median(values) * 1000:.1f} ms, p99 {percentile(values, 0.99) * 1000:.1f} ms"

    cal = stack.scenes[0].info.calibration
    print(
        f"\nscene published -> plan received over zenoh: {ms(over_zenoh)}; planning inside grasp: "
        f"{ms(in_service)}; same planning in this process: {ms(in_process)} "
        f"({len(over_zenoh)} scenes of {len(payload) / 1e6:.1f} MB, {cal.width}x{cal.height}; {dict(statuses)})"
    )
    assert statuses["ok"] >= 30
    assert percentile(over_zenoh, 0.99) < 2.0


async def test_capture_query_publishes_scene_frame_and_gets_planned(stack: Stack) -> None:
    s = stack.session
    cycle = f"cap-{uuid.uuid4().hex[:6]}"
    pose = CameraPose(x_m=0.45, y_m=0.3, z_m=0.55)
    async with (
        AsyncSubscriber(s, key(Topic.PERCEPTION_SCENE), maxsize=8) as scenes,
        AsyncSubscriber(s, key(Topic.PERCEPTION_FRAME), maxsize=8) as frames,
        AsyncSubscriber(s, key(Topic.GRASP_PLAN), maxsize=64) as plans,
    ):
        reply = await get_one(s, key(Topic.PERCEPTION_CAPTURE),
                              encode(CaptureRequest(cycle_id=cycle, plant_id="A01", camera_pose=pose)), timeout_s=20)
        info, arrays = decode(reply.payload, SceneInfo)
        assert info.cycle_id == cycle and info.plant_id == "A01" and info.camera_pose == pose
        # The reply is the header only: the maps go to grasp on the scene key.
        assert info.leaves and arrays == {}
        published = await until_sample(scenes, lambda b: decode(b, SceneInfo)[0].scene_id == info.scene_id)
        published_info, published_maps = decode(published, SceneInfo)
        assert published_info == info
        # The image stays in perception (overlay PNG): planning needs only the maps.
        assert set(published_maps) == {"depth_m", "labels", "stem_mask"}
        frame_bytes = await until_sample(frames, lambda b: decode(b, StereoFrameInfo)[0].cycle_id == cycle)
        frame, images = decode(frame_bytes, StereoFrameInfo)
        cal = frame.calibration
        assert images["left_bgr"].shape == images["right_bgr"].shape == (cal.height, cal.width, 3)
        assert frame.camera_pose == pose
        plan = await plan_for(plans, info.scene_id)
        assert plan.cycle_id == cycle and plan.plant_id == "A01"
        # A plan request naming the scene answers with that same plan (one plan per scene).
        ask = PlanRequest(scene_id=info.scene_id, cycle_id=cycle)
        answer = await get_one(s, key(Topic.GRASP_PLAN_REQUEST), encode(ask), timeout_s=10)
        assert decode(answer.payload, GraspPlan)[0].plan_id == plan.plan_id
    with pytest.raises(NotFound, match="did not arrive"):
        never = PlanRequest(scene_id="never", cycle_id="never")
        await get_one(s, key(Topic.GRASP_PLAN_REQUEST), encode(never), timeout_s=10)
    with pytest.raises(BadInput):
        await get_one(s, key(Topic.PERCEPTION_CAPTURE), b"junk", timeout_s=10)

    async with httpx.AsyncClient(base_url=stack.perception.url, timeout=10) as http:
        latest = (await http.get("/v1/scenes/latest")).json()
        assert latest["scene_id"] == info.scene_id and latest["cycle_id"] == cycle
        camera = (await http.get("/v1/camera")).json()
        assert camera["driver"] == "files" and camera["connected"] and camera["frames"] >= 1
        assert camera["calibration"]["width"] == info.calibration.width
        # Perception draws grasp's plan on the picture once it has seen the plan.
        scene = decode_scene(published)
        bare = scene_overlay(scene)

        async def picture() -> np.ndarray:
            r = await http.get("/v1/scenes/latest/image")
            assert r.status_code == 200 and r.headers["content-type"] == "image/png"
            img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
            assert img is not None
            return img

        deadline = time.monotonic() + 10
        while np.array_equal(img := await picture(), bare):
            assert time.monotonic() < deadline, "the plan was never drawn"
            await asyncio.sleep(0.05)
        assert img.shape == bare.shape


async def until_sample(sub: AsyncSubscriber, match: Callable[[bytes], bool], timeout_s: float = 10.0) -> bytes:
    deadline = time.monotonic() + timeout_s
    while True:
        sample = await sub.recv(timeout_s=max(0.01, deadline - time.monotonic()))
        data = sample.payload.to_bytes()
        if match(data):
            return data


# ------------------------------------------------------------------------------------------
# HTTP


def pair_files(folder: Path) -> dict[str, tuple[str, bytes, str]]:
    return {
        "left": ("left.png", (folder / "left.png").read_bytes(), "image/png"),
        "right": ("right.png", (folder / "right.png").read_bytes(), "image/png"),
    }


async def test_post_perceive_multipart(stack: Stack) -> None:
    folder = sorted(p for p in stack.scene_dir.iterdir() if p.is_dir())[0]
    calib = (folder / "calib.json").read_text()
    files = pair_files(folder)
    async with (
        httpx.AsyncClient(base_url=stack.perception.url, timeout=30) as http,
        AsyncSubscriber(stack.session, key(Topic.GRASP_PLAN), maxsize=64) as plans,
    ):
        r = await http.post("/v1/perceive", files=files, data={"calibration": calib}, headers=AUTH)
        assert r.status_code == 200, r.text
        info = SceneInfo.model_validate(r.json())
        assert info.leaves and info.timing_ms["total"] > 0 and info.calibration.width == json.loads(calib)["width"]

        assert_error_shape(await http.post("/v1/perceive", files=files, data={"calibration": calib}), 401)
        bad_image = {**files, "left": ("left.png", b"\x89PNG\r\n\x1a\nnot really", "image/png")}
        assert_error_shape(await http.post("/v1/perceive", files=bad_image, data={"calibration": calib},
                                           headers=AUTH), 422, "bad_image")
        no_fx = json.dumps({k: v for k, v in json.loads(calib).items() if k != "fx"})
        err = assert_error_shape(await http.post("/v1/perceive", files=files, data={"calibration": no_fx},
                                                 headers=AUTH), 422, "bad_calibration")
        assert "fx" in err["message"]
        assert_error_shape(await http.post("/v1/perceive", files=files, data={"calibration": "{nope"},
                                           headers=AUTH), 422, "bad_calibration")
        wrong_size = json.dumps({**json.loads(calib), "width": 100})
        assert_error_shape(await http.post("/v1/perceive", files=files, data={"calibration": wrong_size},
                                           headers=AUTH), 422, "size_mismatch")
        assert_error_shape(await http.post("/v1/perceive", data={"calibration": calib}, headers=AUTH), 422,
                           "validation_error")
        # publish=true: the uploaded scene goes on Zenoh and grasp plans it.
        r = await http.post("/v1/perceive", params={"publish": "true"}, files=files,
                            data={"calibration": calib, "cycle_id": "upload-1"}, headers=AUTH)
        assert r.status_code == 200, r.text
        plan = await plan_for(plans, r.json()["scene_id"])
        assert plan.cycle_id == "upload-1"


async def test_put_config_validation_and_next_plan_uses_it(stack: Stack) -> None:
    async with (
        httpx.AsyncClient(base_url=stack.grasp.url, timeout=10) as http,
        AsyncSubscriber(stack.session, key(Topic.GRASP_PLAN), maxsize=64) as plans,
    ):
        before = (await http.get("/v1/config")).json()
        for body, code in [
            ({"cnn_cap": 2.0}, "validation_error"),
            ({"mode": "magic"}, "validation_error"),
            ({"bogus": 1}, "validation_error"),
            ({"leaf_weights": {"clutter": -1}}, "validation_error"),
            ({"without": ["nonsense"]}, "invalid_config"),
            ({"grasp_weights": {"flatness": 0, "approach": 0, "edge": 0, "accessibility": 0}}, "invalid_config"),
        ]:
            assert_error_shape(await http.put("/v1/config", json=body, headers=AUTH), 422, code)
        assert_error_shape(await http.put("/v1/config", json={"mode": "geometric"}), 401)
        assert (await http.get("/v1/config")).json() == before  # nothing half-applied

        r = await http.put("/v1/config", json={"mode": "geometric", "leaf_weights": {"clutter": 0.5},
                                              "without": ["stem"]}, headers=AUTH)
        assert r.status_code == 200, r.text
        cfg = r.json()
        assert cfg["mode"] == "geometric" and cfg["revision"] == before["revision"] + 1
        assert cfg["leaf_weights"] == {**before["leaf_weights"], "clutter": 0.5} and cfg["without"] == ["stem"]
        await publish_until_planned(stack, plans, stack.scenes[1])
        sid = f"cfg-{uuid.uuid4().hex[:6]}"
        stack.session.put(key(Topic.PERCEPTION_SCENE), scene_payload(stack.scenes[1], sid))
        plan = await plan_for(plans, sid)
        assert plan.mode == "geometric" and plan.decided_by in ("geometric", None)
        r = await http.put("/v1/config", json={"mode": "hybrid", "leaf_weights": before["leaf_weights"],
                                              "without": []}, headers=AUTH)
        assert r.status_code == 200 and r.json()["mode"] == "hybrid" and r.json()["without"] == []
        got = (await http.get(f"/v1/plans/{plan.plan_id}")).json()
        assert got["plan_id"] == plan.plan_id and got["mode"] == "geometric"
        assert_error_shape(await http.get("/v1/plans/does-not-exist"), 404, "not_found")
        assert (await http.get("/v1/plans/latest")).status_code == 200


async def test_outcomes_label_samples_and_the_samples_queryable_pages(stack: Stack) -> None:
    s = stack.session
    made: list[GraspPlan] = []
    async with AsyncSubscriber(s, key(Topic.GRASP_PLAN), maxsize=64) as plans:
        await publish_until_planned(stack, plans, stack.scenes[0])
        for i in range(4):
            sid = f"smp-{uuid.uuid4().hex[:6]}"
            s.put(key(Topic.PERCEPTION_SCENE), scene_payload(stack.scenes[i % 3], sid, cycle_id=f"smp-cycle-{i}"))
            plan = await plan_for(plans, sid)
            assert plan.status == "ok"
            made.append(plan)
    kinds = ["held", "empty", "fault", "held"]
    async with httpx.AsyncClient(base_url=stack.grasp.url, timeout=10) as http:
        start = (await http.get("/v1/samples/stats")).json()
        for plan, kind in zip(made, kinds, strict=True):
            outcome = GraspOutcome(outcome_id=uuid.uuid4().hex, plan_id=plan.plan_id, cycle_id=plan.cycle_id or "",
                                   gantry_id=GANTRY, outcome=kind, at=datetime.now(UTC))  # type: ignore[arg-type]
            s.put(key(Topic.MOTION_OUTCOME), encode(outcome))

        async def stats() -> dict[str, Any]:
            return (await http.get("/v1/samples/stats")).json()

        deadline = time.monotonic() + 10
        while (now := await stats())["labelled_samples"] < start["labelled_samples"] + 3:
            assert time.monotonic() < deadline, now
            await asyncio.sleep(0.02)

        after, got, pages = start["max_cursor"], [], 0
        while True:
            reply = await get_one(s, key(Topic.GRASP_SAMPLES), timeout_s=10,
                                  parameters={"after": str(after), "limit": "2"})
            batch, arrays = decode(reply.payload, SampleBatch)
            patches = arrays["patches"]
            assert patches.shape == (len(batch.samples), 9, 32, 32) and patches.dtype == np.float32
            assert np.isfinite(patches).all()
            assert batch.gantry_id == GANTRY and all(r.label is not None for r in batch.samples)
            got += batch.samples
            pages += 1
            assert batch.next_cursor >= after
            after = batch.next_cursor
            if not batch.more:
                break
        assert pages == 2
        assert [(r.plan_id, r.label, r.outcome, r.chosen) for r in got] == [
            (made[0].plan_id, 1, "held", True), (made[1].plan_id, 0, "empty", True), (made[3].plan_id, 1, "held", True)
        ]
        assert all(r.sample_id == f"{GANTRY}/{r.plan_id}/{r.candidate_index}" for r in got)
        cursors = [r.cursor for r in got]
        assert cursors == sorted(cursors)
        everything = await get_one(s, key(Topic.GRASP_SAMPLES), timeout_s=10,
                                   parameters={"after": str(start["max_cursor"]), "limit": "1000", "include": "all"})
        all_batch, _ = decode(everything.payload, SampleBatch)
        assert len(all_batch.samples) > 3 and {r.label for r in all_batch.samples} >= {None, 0, 1}
        with pytest.raises(BadInput, match="after"):
            await get_one(s, key(Topic.GRASP_SAMPLES), timeout_s=10, parameters={"after": "abc"})
        with pytest.raises(BadInput, match="limit"):
            await get_one(s, key(Topic.GRASP_SAMPLES), timeout_s=10, parameters={"limit": "0"})
        s.put(key(Topic.GRASP_SAMPLES_ACK), encode(SampleAck(gantry_id=GANTRY, up_to_cursor=after)))
        deadline = time.monotonic() + 10
        while (await stats())["acked_cursor"] != after:
            assert time.monotonic() < deadline
            await asyncio.sleep(0.02)


async def test_model_releases_over_zenoh_rejection_and_rollback(stack: Stack) -> None:
    s = stack.session
    async with httpx.AsyncClient(base_url=stack.grasp.url, timeout=10) as http:
        model = (await http.get("/v1/model")).json()
        # The late-joiner query at start-up found the release served on …/latest.
        assert model["version"] == LATEST_VERSION and model["previous_version"] == DEFAULT_VERSION
        release, onnx_bytes = make_release(stack.work / "next", "graspcnn-next-itest", stack.private_key, sequence=2)
        async with AsyncSubscriber(s, key(Topic.GRASP_MODEL), maxsize=16) as statuses:
            s.put(site_key(SiteTopic.MODELS_GRASPCNN), release_payload(release, onnx_bytes))
            status = await until_status(statuses, lambda st_: st_.version == "graspcnn-next-itest")
            assert status.previous_version == LATEST_VERSION
            forged = release.model_copy(update={"version": "graspcnn-forged", "manifest_json":
                                                release.manifest_json.replace("graspcnn-next-itest", "graspcnn-forged")})
            s.put(site_key(SiteTopic.MODELS_GRASPCNN), release_payload(forged, onnx_bytes))
            status = await until_status(statuses, lambda st_: st_.last_rejected == "graspcnn-forged")
            assert status.version == "graspcnn-next-itest"
            assert status.last_rejection_reason is not None and status.last_rejection_reason.startswith("bad_signature")
            # The replay test over Zenoh: the older signed release (sequence 1) offered again.
            old, old_bytes = make_release(stack.work / "latest-again", LATEST_VERSION, stack.private_key, sequence=1)
            s.put(site_key(SiteTopic.MODELS_GRASPCNN), release_payload(old, old_bytes))
            status = await until_status(statuses, lambda st_: st_.last_rejected == LATEST_VERSION)
            assert status.version == "graspcnn-next-itest"
            assert status.last_rejection_reason is not None and status.last_rejection_reason.startswith("replayed")
        model = (await http.get("/v1/model")).json()
        assert model["version"] == "graspcnn-next-itest" and model["last_rejected"] == LATEST_VERSION
        assert (model["sequence"], model["highest_sequence"], model["replays_rejected"]) == (2, 2, 1)
        assert_error_shape(await http.post("/v1/model/rollback"), 401)
        r = await http.post("/v1/model/rollback", headers=AUTH)
        assert r.status_code == 200 and r.json()["version"] == LATEST_VERSION
        metrics = (await http.get("/metrics")).text
        assert f'leafgrasp_model_info{{version="{LATEST_VERSION}"}} 1.0' in metrics
        assert 'leafgrasp_model_releases_total{result="rejected"}' in metrics
        assert 'leafgrasp_model_releases_rejected_total{reason="replayed"} 1.0' in metrics
        assert 'leafgrasp_model_releases_rejected_total{reason="bad_signature"} 1.0' in metrics


async def until_status(sub: AsyncSubscriber, match: Callable[[ModelStatus], bool]) -> ModelStatus:
    data = await until_sample(sub, lambda b: match(decode(b, ModelStatus)[0]), timeout_s=15)
    return decode(data, ModelStatus)[0]


async def test_health_metrics_and_liveliness(stack: Stack) -> None:
    async with httpx.AsyncClient(timeout=10) as http:
        for svc, names in [
            (stack.perception, ["leafgrasp_perceive_duration_seconds_bucket", "leafgrasp_scenes_total"]),
            (stack.grasp, ["leafgrasp_plan_duration_seconds_bucket", 'leafgrasp_plans_total{status="ok"}',
                           "leafgrasp_model_info"]),
        ]:
            assert (await http.get(f"{svc.url}/healthz")).json() == {"status": "ok"}
            ready = (await http.get(f"{svc.url}/readyz")).json()
            assert ready["status"] == "ready"
            text = (await http.get(f"{svc.url}/metrics")).text
            for name in names:
                assert name in text, name
    replies = stack.session.liveliness().get(f"leafgrasp/{GANTRY}/alive/*", timeout=5)
    alive = sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)
    assert alive == [f"leafgrasp/{GANTRY}/alive/grasp", f"leafgrasp/{GANTRY}/alive/perception"]


async def test_services_started_before_the_router_connect_when_it_comes(
    tmp_path: Path, small_scenes: list[GeneratedScene]
) -> None:
    """In-process apps (uvicorn in a thread): alive at once, ready only once Zenoh is up."""
    # The apps apply their thread budget to this test process; put it back afterwards.
    saved_env = {var: os.environ.get(var) for var in THREAD_ENV_VARS}
    saved_cv_threads = cv2.getNumThreads()
    write_scene_folder(small_scenes[0], tmp_path / "scenes")
    router = RouterProcess(free_port())
    common: dict[str, Any] = {"gantry_id": "early", "zenoh_connect": router.endpoint, "data_dir": tmp_path}
    g_app = create_grasp_app(GraspSettings(**common, fetch_latest_release=False))
    p_app = create_perception_app(PerceptionSettings(**common, camera="files", scenes_dir=tmp_path / "scenes"))
    not_ready = {"zenoh": False, "model": True, "sample_log_writable": True}, {"zenoh": False, "camera": True}
    try:
        async with running_server(g_app) as g_url, running_server(p_app) as p_url, httpx.AsyncClient() as http:
            for url, checks in zip((g_url, p_url), not_ready, strict=True):
                assert (await http.get(f"{url}/healthz")).status_code == 200
                r = await until_response(http, f"{url}/readyz", functools.partial(_checks_are, checks))
                assert r.status_code == 503 and r.json()["status"] == "not_ready"
            router.start()
            for url in (g_url, p_url):
                await until_response(http, f"{url}/readyz", lambda r: r.status_code == 200, timeout_s=20)
    finally:
        router.kill()
        cv2.setNumThreads(saved_cv_threads)
        for var, value in saved_env.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


def _checks_are(checks: dict[str, bool], response: httpx.Response) -> bool:
    return bool(response.json()["checks"] == checks)


async def until_response(
    http: httpx.AsyncClient, url: str, ok: Callable[[httpx.Response], bool], timeout_s: float = 10.0
) -> httpx.Response:
    deadline = time.monotonic() + timeout_s
    while not ok(r := await http.get(url)):
        assert time.monotonic() < deadline, f"{url}: {r.status_code} {r.text}"
        await asyncio.sleep(0.02)
    return r


def test_bad_settings_exit_with_status_2() -> None:
    env = {**os.environ, "LEAFGRASP_PERCEPTION_CAMERA": "files"}
    env.pop("LEAFGRASP_PERCEPTION_SCENES_DIR", None)
    done = subprocess.run([sys.executable, "-m", "services.perception"], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "SCENES_DIR" in done.stderr


# ------------------------------------------------------------------------------------------
# Property-based requests from each service's own OpenAPI schema: never a 5xx.

JSON_JUNK = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4),
    max_leaves=12,
)
TEXT_JUNK = st.text(max_size=40) | st.sampled_from(["", "0", "-1", "1e309", "null", "../etc", "%00", "a" * 300])


def _tiny_png(w: int, h: int, channels: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng([w, h, seed])
    img = rng.integers(0, 255, (h, w, channels) if channels > 1 else (h, w), np.uint8)
    return cv2.imencode(".png", img)[1].tobytes()


IMAGE_JUNK = st.binary(max_size=256) | st.sampled_from(
    [_tiny_png(1, 1, 3), _tiny_png(64, 64, 3), _tiny_png(80, 64, 1), _tiny_png(70, 90, 3),
     b"\x89PNG\r\n\x1a\n" + b"\x00" * 20, b"\xff\xd8\xff\xe0" + b"\x00" * 30 + b"\xff\xd9"]
)
PLAUSIBLE_CALIB = st.builds(
    lambda size, fx, b, doffs: json.dumps({"width": size[0], "height": size[1], "fx": fx, "fy": fx,
                                           "cx": size[0] / 2 - 0.5, "cy": size[1] / 2 - 0.5, "baseline_m": b,
                                           "doffs_px": doffs}),
    st.sampled_from([(64, 64), (80, 64), (70, 90)]),
    st.floats(1.0, 2000.0),
    st.floats(0.001, 0.5),
    st.sampled_from([0.0, 0.0, 5.0, -30.0]),
)

def _coherent(size: tuple[int, int], channels: int, fx: float, baseline_m: float, doffs: float) -> dict[str, Any]:
    w, h = size
    calib = {"width": w, "height": h, "fx": fx, "fy": fx, "cx": w / 2 - 0.5, "cy": h / 2 - 0.5,
             "baseline_m": baseline_m, "doffs_px": doffs}
    return {"left": _tiny_png(w, h, channels), "right": _tiny_png(w, h, channels, seed=1),
            "calibration": json.dumps(calib)}


COHERENT_UPLOAD = st.builds(
    _coherent,
    st.sampled_from([(64, 64), (80, 64), (70, 90), (200, 150)]),
    st.sampled_from([1, 3]),
    st.floats(1.0, 3000.0),
    st.floats(0.001, 0.5),
    st.sampled_from([0.0, 5.0, -30.0]),
)
CALIB_JUNK = PLAUSIBLE_CALIB | PLAUSIBLE_CALIB | st.fixed_dictionaries(
    {"width": st.sampled_from([1, 64, 70, 80, 10**9]), "height": st.sampled_from([1, 64, 90, 10**9])},
    optional={
        "fx": st.floats(-1e12, 1e12), "fy": st.floats(0.001, 1e6), "cx": st.floats(-1e6, 1e6),
        "cy": st.floats(-1e6, 1e6), "baseline_m": st.floats(-1, 10), "doffs_px": st.floats(-1e6, 1e6),
        "rectified": st.booleans(), "K1": JSON_JUNK, "D1": JSON_JUNK, "K2": JSON_JUNK, "D2": JSON_JUNK,
        "R": JSON_JUNK, "T": JSON_JUNK,
    },
).map(json.dumps) | TEXT_JUNK


class SchemaStrategies:
    """Hypothesis strategies for the values an OpenAPI 3.1 document describes (plus junk)."""

    def __init__(self, doc: dict[str, Any]) -> None:
        self.doc = doc

    def resolve(self, schema: dict[str, Any]) -> dict[str, Any]:
        while "$ref" in schema:
            node: Any = self.doc
            for part in schema["$ref"].removeprefix("#/").split("/"):
                node = node[part]
            schema = node
        return schema

    def value(self, schema: dict[str, Any], depth: int = 0) -> st.SearchStrategy[Any]:
        schema = self.resolve(schema)
        if depth > 4:
            return st.none()
        if "const" in schema:
            return st.just(schema["const"])
        if "enum" in schema:
            return st.sampled_from(schema["enum"])
        for combo in ("anyOf", "oneOf"):
            if combo in schema:
                return st.one_of([self.value(s, depth + 1) for s in schema[combo]])
        if "allOf" in schema:
            return self.value(schema["allOf"][0], depth + 1)
        kind = schema.get("type")
        if isinstance(kind, list):
            return st.one_of([self.value({**schema, "type": k}, depth + 1) for k in kind])
        if kind == "object" or "properties" in schema:
            props = schema.get("properties", {})
            required = set(schema.get("required", []))
            return st.fixed_dictionaries(
                {k: self.value(v, depth + 1) for k, v in props.items() if k in required},
                optional={k: self.value(v, depth + 1) for k, v in props.items() if k not in required},
            )
        if kind == "array":
            items = schema.get("items", {})
            return st.lists(self.value(items, depth + 1), min_size=schema.get("minItems", 0),
                            max_size=min(schema.get("maxItems", 4), 4))
        if kind == "string":
            if schema.get("format") == "binary":
                return IMAGE_JUNK
            if schema.get("format") == "date-time":
                return st.datetimes(timezones=st.just(UTC)).map(datetime.isoformat)
            return st.text(min_size=schema.get("minLength", 0), max_size=min(schema.get("maxLength", 30), 30))
        if kind == "integer":
            return st.integers(schema.get("minimum"), schema.get("maximum"))
        if kind == "number":
            lo, hi = schema.get("minimum", schema.get("exclusiveMinimum")), schema.get("maximum")
            return st.floats(lo, hi, allow_nan=False, allow_infinity=False)
        if kind == "boolean":
            return st.booleans()
        if kind == "null":
            return st.none()
        return JSON_JUNK

    def requests(self) -> st.SearchStrategy[dict[str, Any]]:
        ops = []
        for path, item in self.doc["paths"].items():
            for method, op in item.items():
                ops.append(self.request(path, method, op))
        return st.one_of(ops)

    def request(self, path: str, method: str, op: dict[str, Any]) -> st.SearchStrategy[dict[str, Any]]:
        path_params = {p["name"]: self.value(p.get("schema", {})) | TEXT_JUNK
                       for p in op.get("parameters", []) if p["in"] == "path"}
        query = {p["name"]: (self.value(p.get("schema", {})) | TEXT_JUNK).map(str)
                 for p in op.get("parameters", []) if p["in"] == "query"}
        body: st.SearchStrategy[Any] = st.none()
        content = op.get("requestBody", {}).get("content", {})
        kind = None
        if "application/json" in content:
            kind = "json"
            body = self.value(content["application/json"]["schema"]) | JSON_JUNK
        elif "multipart/form-data" in content:
            kind = "multipart"
            schema = self.resolve(content["multipart/form-data"]["schema"])
            fields: dict[str, st.SearchStrategy[Any]] = {}
            for name, prop in schema.get("properties", {}).items():
                prop = self.resolve(prop)
                fields[name] = IMAGE_JUNK if prop.get("format") == "binary" else (
                    CALIB_JUNK if name == "calibration" else TEXT_JUNK)
            body = st.fixed_dictionaries(fields) | st.fixed_dictionaries({}, optional=fields)
            if {"left", "right", "calibration"} <= set(fields):
                # A well-formed pair with a calibration of its size: the pipeline itself runs.
                body = body | COHERENT_UPLOAD
        return st.fixed_dictionaries({
            "method": st.just(method.upper()),
            "template": st.just(path),
            "path": st.fixed_dictionaries(path_params).map(functools.partial(_fill, path)),
            "query": st.fixed_dictionaries({}, optional=query),
            "kind": st.just(kind),
            "body": body,
            "auth": st.sampled_from([AUTH, AUTH, AUTH, {}, {"Authorization": "Bearer wrong"},
                                     {"Authorization": "Basic x"}]),
        })


def _fill(path: str, values: dict[str, Any]) -> str:
    for name, value in values.items():
        path = path.replace("{" + name + "}", urllib.parse.quote(str(value), safe="") or "x")
    return path


def fuzz(base_url: str, service: ServiceProcess) -> None:
    seen: collections.Counter[tuple[str, str, int]] = collections.Counter()
    with httpx.Client(base_url=base_url, timeout=30) as http:
        doc = http.get("/openapi.json").json()
        strategies = SchemaStrategies(doc)
        templates = {(m.upper(), p) for p, item in doc["paths"].items() for m in item}

        @settings(max_examples=200, deadline=None, derandomize=True,
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
        @given(strategies.requests())
        def check(req: dict[str, Any]) -> None:
            kwargs: dict[str, Any] = {"params": req["query"], "headers": req["auth"]}
            if req["kind"] == "json":
                kwargs["content"] = json.dumps(req["body"])
                kwargs["headers"] = {**req["auth"], "Content-Type": "application/json"}
            elif req["kind"] == "multipart":
                fields = req["body"]
                files = {k: (k, v, "application/octet-stream") for k, v in fields.items() if isinstance(v, bytes)}
                data = {k: v for k, v in fields.items() if not isinstance(v, bytes)}
                kwargs["files"] = files or None
                kwargs["data"] = data or None
            response = http.request(req["method"], req["path"], **kwargs)
            seen[(req["method"], req["template"], response.status_code)] += 1
            assert response.status_code < 500, (
                f"{req['method']} {req['path']} -> {response.status_code} {response.text[:300]}\n{service.tail()}"
            )
            if response.status_code >= 400:
                assert_error_shape(response)

        check()
    by_op = collections.Counter((m, t) for (m, t, _), n in seen.items() for _ in range(n))
    print(f"\n{service.module}: " + "; ".join(
        f"{m} {t}: " + ",".join(f"{c}x{n}" for (m2, t2, c), n in sorted(seen.items()) if (m2, t2) == (m, t))
        for m, t in sorted(by_op)))
    # Every operation was exercised, and not only with requests refused before the handler.
    assert set(by_op) == templates
    assert any(code == 200 for (_, _, code) in seen)


def test_perception_api_against_its_openapi(stack: Stack) -> None:
    fuzz(stack.perception.url, stack.perception)
    assert stack.perception.proc.poll() is None


def test_grasp_api_against_its_openapi(stack: Stack) -> None:
    fuzz(stack.grasp.url, stack.grasp)
    assert stack.grasp.proc.poll() is None
