"""The trainer service against a real Zenoh router and two fake gantries (in-test sessions).

The fake gantries serve `…/grasp/samples` pages with a liveliness token, as the grasp service
does; the trainer (uvicorn in a thread) discovers both, pulls with persisted cursors,
de-duplicates a re-sent page, acknowledges, rides out a router restart, retrains when enough
samples arrived and on request, and publishes signed releases that a subscriber verifies with
nothing but `cryptography`. Deploy, rollback and property-based requests against the service's
own OpenAPI schema (never a 5xx) close it.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import re
import time
import urllib.parse
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import zenoh
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.trainer.app import create_app
from services.trainer.puller import ack_key
from services.trainer.service import LATEST_KEY, RELEASE_KEY
from services.trainer.settings import DEFAULT_MODEL_DIR, TrainerSettings
from shared.http import running_server
from shared.messages import ModelRelease, SampleAck, SampleBatch, SampleRecord
from shared.model_manifest import ModelManifest, load_manifest
from shared.patch_spec import PATCH_CHANNELS, SCORE_MAPS_VERSION
from shared.signing import PUBLIC_KEY_PEM_FILENAME
from shared.wire import decode, encode
from shared.zenoh_io.keys import Topic, key_for
from shared.zenoh_io.liveliness import declare_alive
from shared.zenoh_io.pubsub import AsyncSubscriber
from shared.zenoh_io.query import QueryRequest, declare_queryable, get_one
from tests.integration.conftest import RouterProcess
from tests.support.wait import async_wait_for

pytestmark = pytest.mark.anyio

TOKEN = "trainer-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
MASK = PATCH_CHANNELS.index("mask")


def make_samples(
    gantry: str, first_cursor: int, n: int, scenes: int, seed: int
) -> tuple[list[SampleRecord], np.ndarray]:
    """Learnable, filter-proof patches: a leaf mask, positives brighter in the score channels."""
    rng = np.random.default_rng(seed)
    labels = (rng.random(n) < 0.4).astype(int)
    p = rng.uniform(0.0, 0.6, (n, 9, 32, 32)).astype(np.float32)
    p[:, 0] = rng.uniform(-1, 1, (n, 32, 32))
    p[:, MASK] = 0.0
    p[:, MASK, 6:26, 6:26] = 1.0
    p[labels == 1, 5:] += 0.3
    p[:, 2:] = np.clip(p[:, 2:], 0, 1)
    records = []
    for i in range(n):
        cursor = first_cursor + i
        records.append(
            SampleRecord(
                sample_id=f"{gantry}/plan{cursor}/0",
                cursor=cursor,
                gantry_id=gantry,
                plan_id=f"plan{cursor}",
                scene_id=f"{gantry}-scene{cursor % scenes}",
                candidate_index=0,
                chosen=True,
                geometric=float(p[i, -1].mean()),
                outcome="held" if labels[i] else "empty",
                label=int(labels[i]),
                created_at=datetime.now(UTC),
                maps_version=SCORE_MAPS_VERSION,
            )
        )
    return records, p


class FakeGantry:
    """A grasp service's sample side: liveliness token, paged samples queryable, ack listener."""

    def __init__(
        self, session: zenoh.Session, gantry_id: str, n: int, seed: int, *, resend: bool = False
    ) -> None:
        self.session = session
        self.gantry_id = gantry_id
        self.records, self.patches = make_samples(gantry_id, 1, n, scenes=8, seed=seed)
        self.queries: list[tuple[int, int]] = []
        self.acked = 0
        self.resend_next = resend  # the second page repeats the first, as after a lost ack
        self._last_after: int | None = None
        self._token: zenoh.LivelinessToken | None = None

    async def __aenter__(self) -> FakeGantry:
        self.queryable = declare_queryable(
            self.session, key_for(self.gantry_id, Topic.GRASP_SAMPLES), self.answer
        )
        self.acks = AsyncSubscriber(self.session, ack_key(self.gantry_id))
        self._ack_task = asyncio.create_task(self._follow_acks(), name=f"acks {self.gantry_id}")
        self.go_alive()
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.go_away()
        self.queryable.close()
        self.acks.close()
        self._ack_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._ack_task

    def go_alive(self) -> None:
        self._token = declare_alive(self.session, self.gantry_id, "grasp")

    def go_away(self) -> None:
        if self._token is not None:
            self._token.undeclare()  # type: ignore[no-untyped-call]
            self._token = None

    def add(self, n: int, seed: int) -> None:
        last = self.records[-1].cursor
        records, patches = make_samples(self.gantry_id, last + 1, n, scenes=8, seed=seed)
        self.records += records
        self.patches = np.concatenate([self.patches, patches])

    @property
    def last_cursor(self) -> int:
        return self.records[-1].cursor

    async def _follow_acks(self) -> None:
        async for sample in self.acks:
            ack, _ = decode(sample.payload.to_bytes(), SampleAck)
            assert ack.gantry_id == self.gantry_id
            self.acked = max(self.acked, ack.up_to_cursor)

    async def answer(self, request: QueryRequest) -> bytes:
        after = int(request.parameters.get("after", "0"))
        limit = int(request.parameters.get("limit", "64"))
        self.queries.append((after, limit))
        low = after
        if self.resend_next and self._last_after is not None:
            low = self._last_after  # the previous page again, as after a lost ack
            self.resend_next = False
        self._last_after = after
        idx = [i for i, r in enumerate(self.records) if low < r.cursor <= after + limit]
        next_cursor = self.records[idx[-1]].cursor if idx else after
        batch = SampleBatch(
            gantry_id=self.gantry_id,
            samples=[self.records[i] for i in idx],
            next_cursor=next_cursor,
            more=next_cursor < self.last_cursor,
        )
        return encode(
            batch, arrays={"patches": np.ascontiguousarray(self.patches[idx]).reshape(len(idx), 9, 32, 32)}
        )


class Releases:
    """Every ModelRelease published on the release key, verified as a gantry would."""

    def __init__(self, session: zenoh.Session, public_key_path: Callable[[], Path]) -> None:
        self.sub = AsyncSubscriber(session, RELEASE_KEY)
        self.public_key_path = public_key_path
        self.seen: list[tuple[ModelRelease, ModelManifest]] = []

    async def next(self, timeout_s: float) -> tuple[ModelRelease, ModelManifest]:
        sample = await self.sub.recv(timeout_s=timeout_s)
        release, manifest = verify_release(sample.payload.to_bytes(), self.public_key_path())
        self.seen.append((release, manifest))
        return release, manifest

    async def wait_for(self, model_version: str, timeout_s: float) -> tuple[ModelRelease, ModelManifest]:
        deadline = time.monotonic() + timeout_s
        while True:
            release, manifest = await self.next(max(0.1, deadline - time.monotonic()))
            if release.version == model_version:
                return release, manifest


def verify_release(payload: bytes, public_key_path: Path) -> tuple[ModelRelease, ModelManifest]:
    """What a gantry checks, using only cryptography: the signature over the envelope (version,
    sequence, manifest hash, weights hash, key id), then sha256."""
    release, arrays = decode(payload, ModelRelease)
    public = serialization.load_pem_public_key(public_key_path.read_bytes())
    assert isinstance(public, Ed25519PublicKey)
    envelope = json.dumps({"schema": "leafgrasp.release_envelope/1", "version": release.version,
                           "sequence": release.sequence, "key_id": release.key_id,
                           "manifest_sha256": hashlib.sha256(release.manifest_json.encode()).hexdigest(),
                           "weights_sha256": release.weights_sha256}, sort_keys=True, separators=(",", ":"))
    public.verify(bytes.fromhex(release.signature_hex), envelope.encode("utf-8"))
    assert release.weights_sha256 == hashlib.sha256(arrays["model"].tobytes()).hexdigest()
    manifest = ModelManifest.model_validate_json(release.manifest_json)
    model = arrays["model"]
    assert model.dtype == np.uint8 and model.ndim == 1
    assert hashlib.sha256(model.tobytes()).hexdigest() == manifest.sha256
    assert manifest.version == release.version
    return release, manifest


def trainer_settings(tmp_path: Path, router: str) -> TrainerSettings:
    return TrainerSettings(
        data_dir=tmp_path / "trainer",
        zenoh_connect=router,
        api_token=TOKEN,
        environment="development",
        retrain_every_n=60,
        pull_interval_s=0.2,
        pull_page_size=16,
        pull_timeout_s=2.0,
        pull_backoff_max_s=1.0,
        # Tiny recipe: outcome samples only, one plant in the release gate's frozen physics set,
        # a few epochs; the gate's tolerance lets any candidate through (the gate itself is
        # unit-tested: tests/unit/test_learning.py). The fake gantries log no propensities, so
        # the off-policy half has no plans to replay (said in the decision's reasons).
        teacher_scenes=0,
        physics_gate_plants=1,
        gate_frozen_tolerance=1,
        train_max_epochs=3,
        train_patience=3,
        train_augment_copies=0,
    )


async def wait_job(http: httpx.AsyncClient, job_id: str, timeout_s: float) -> tuple[dict[str, Any], set[str]]:
    """Poll a job to its end; returns the final record and every phase seen on the way."""
    phases: set[str] = set()
    final: dict[str, Any] = {}

    async def done() -> bool:
        nonlocal final
        r = await http.get(f"/v1/jobs/{job_id}")
        assert r.status_code == 200, r.text
        final = r.json()
        phases.add(final["phase"])
        assert 0 <= final["epoch"] <= final["total_epochs"]
        return final["state"] not in ("queued", "running")

    await async_wait_for(done, timeout_s, f"job {job_id} finished", interval_s=0.05)
    return final, phases


@pytest.mark.parametrize("store", ["files", "database"])
async def test_trainer_end_to_end(
    tmp_path: Path,
    zenoh_router_proc: RouterProcess,
    zenoh_session: Callable[[], zenoh.Session],
    store: str,
) -> None:
    # "database": the registry in the site dataset's SQLite file (what PostgreSQL does across hosts,
    # tests/integration/test_trainer_failover.py).
    settings_ = trainer_settings(tmp_path, zenoh_router_proc.endpoint).model_copy(update={"registry_store": store})
    observer = zenoh_session()
    releases = Releases(observer, lambda: settings_.private_key_file.parent / PUBLIC_KEY_PEM_FILENAME)
    async with (
        FakeGantry(zenoh_session(), "g1", 40, seed=1, resend=True) as g1,
        FakeGantry(zenoh_session(), "g2", 30, seed=2) as g2,
        running_server(create_app(settings_), timeout_s=30) as base_url,
        httpx.AsyncClient(base_url=base_url, timeout=10) as http,
    ):
        t_start = time.monotonic()

        # --- the champion (published once at start: best effort) is answered to late joiners
        latest = await get_one(observer, LATEST_KEY, timeout_s=5)
        first, first_manifest = verify_release(latest.payload, releases.public_key_path())
        shipped = load_manifest(DEFAULT_MODEL_DIR / "manifest.json")
        assert first_manifest.version == shipped.version  # the shipped default is version 1

        # --- discovery, paged pulls with cursors, de-duplication, acks
        async def pulled_all() -> bool:
            r = await http.get("/v1/gantries")
            assert r.status_code == 200, r.text
            view = r.json()
            cursors = {g["gantry_id"]: g["cursor"] for g in view["gantries"]}
            return cursors == {"g1": 40, "g2": 30} and g1.acked == 40 and g2.acked == 30

        await async_wait_for(pulled_all, 15, "both gantries pulled and acknowledged", interval_s=0.05)
        t_pulled = time.monotonic()
        view = (await http.get("/v1/gantries")).json()
        by_id = {g["gantry_id"]: g for g in view["gantries"]}
        assert by_id["g1"]["samples_stored"] == 40 and by_id["g2"]["samples_stored"] == 30
        assert by_id["g1"]["duplicates"] == 16  # the re-sent page, stored once
        assert all(g["alive"] and g["samples_per_s"] > 0 for g in by_id.values())
        afters = [a for a, _ in g1.queries]
        assert afters[:3] == [0, 16, 32] and all(limit == 16 for _, limit in g1.queries)
        print(f"\npulled 70 samples from 2 gantries in {t_pulled - t_start:.2f} s after start")

        # --- enough new samples (70 >= 60) started a job by itself: it trains, gates, releases
        async def auto_job() -> bool:
            return bool((await http.get("/v1/jobs")).json()["jobs"])

        await async_wait_for(auto_job, 10, "a training job triggered by new samples", interval_s=0.05)
        (job,) = (await http.get("/v1/jobs")).json()["jobs"]
        assert job["trigger"] == "samples" and job["total_epochs"] == 3
        final, phases = await wait_job(http, job["job_id"], 60)
        assert final["state"] == "succeeded", final
        assert {"training", "done"} <= phases
        assert final["version"] == 2 and final["parent_version"] == 1
        assert final["metrics"]["epochs_run"] == final["epoch"] >= 1
        # The job snapshots the dataset when it starts: pages stored meanwhile count for the next.
        assert 60 <= final["data"]["outcome_samples"] <= 70 and final["data"]["holdout_samples"] > 0
        assert final["gate"]["passed"] and final["gate"]["champion_version"] == 1
        assert final["gate"]["frozen_n"] == 1 and final["gate"]["holdout_plans"] == 0
        # The registry recorded the decision with its numbers (whichever store holds it).
        (passed,) = [d for d in (await http.get("/v1/decisions")).json()["decisions"] if d["kind"] == "pass"]
        assert passed["version"] == 2 and passed["frozen_n"] == 1 and passed["champion_version"] == 1
        release2, manifest2 = await releases.wait_for("graspcnn-2", timeout_s=10)
        assert manifest2.parent == first_manifest.version
        assert manifest2.data_snapshot.outcome_count > 0
        latest = await get_one(observer, LATEST_KEY, timeout_s=5)
        assert decode(latest.payload, ModelRelease)[0].version == "graspcnn-2"
        print(f"enough samples -> release graspcnn-2 published: {time.monotonic() - t_pulled:.2f} s")

        # --- a gantry going away and coming back; the router restarting in between
        g2.go_away()

        async def g2_alive(expected: bool) -> bool:
            view = (await http.get("/v1/gantries")).json()
            return {g["gantry_id"]: g["alive"] for g in view["gantries"]}.get("g2") is expected

        await async_wait_for(lambda: g2_alive(False), 10, "g2 seen gone", interval_s=0.05)
        g2.go_alive()
        # A (re)appearing gantry gets the champion again (it may have missed a release).
        await releases.wait_for("graspcnn-2", timeout_s=10)
        zenoh_router_proc.restart()
        g2.add(5, seed=3)
        g1.add(3, seed=4)

        async def caught_up() -> bool:
            view = (await http.get("/v1/gantries")).json()
            cursors = {g["gantry_id"]: g["cursor"] for g in view["gantries"]}
            return cursors == {"g1": 43, "g2": 35} and g2.acked == 35

        await async_wait_for(caught_up, 30, "pulling resumed after the router restart", interval_s=0.05)

        # --- a requested job; one job at a time
        r = await http.post("/v1/train", json={"note": "operator asked"}, headers=AUTH)
        assert r.status_code == 202, r.text
        manual = r.json()
        assert manual["trigger"] == "manual" and manual["note"] == "operator asked"
        busy = await http.post("/v1/train", headers=AUTH)
        assert busy.status_code == 409 and busy.json()["error"]["code"] == "conflict"
        assert (await http.post("/v1/train")).status_code == 401
        final, _ = await wait_job(http, manual["job_id"], 60)
        assert final["state"] == "succeeded" and final["version"] == 3, final
        await releases.wait_for("graspcnn-3", timeout_s=10)

        # --- registry view, deploy and rollback
        models = (await http.get("/v1/models")).json()
        assert [m["version"] for m in models["models"]] == [1, 2, 3]
        assert (models["champion"], models["challenger"], models["champion_history"]) == (3, None, [1, 2, 3])
        assert models["models"][2]["parent"] == "graspcnn-2"
        assert models["models"][2]["evaluation"]["gate"]["passed"] is True
        assert models["models"][0]["evaluation"] is None

        r = await http.post("/v1/models/1/deploy", headers=AUTH)
        assert r.status_code == 200, r.text
        assert r.json()["model_version"] == first.version and r.json()["champion"] == 1
        await releases.wait_for(first.version, timeout_s=10)
        latest = await get_one(observer, LATEST_KEY, timeout_s=5)
        assert decode(latest.payload, ModelRelease)[0].version == first.version
        assert (await http.post("/v1/models/99/deploy", headers=AUTH)).status_code == 404
        assert (await http.post("/v1/models/1/deploy")).status_code == 401
        r = await http.post("/v1/models/rollback", headers=AUTH)
        assert r.status_code == 200 and r.json()["version"] == 3
        await releases.wait_for("graspcnn-3", timeout_s=10)
        models = (await http.get("/v1/models")).json()
        assert models["champion"] == 3 and models["champion_history"] == [1, 2, 3]
        # Every champion change on record with its reason and release sequence.
        assert models["store"] == store
        changes = [(c["action"], c["version"], c["reason"]) for c in models["champion_changes"]]
        assert changes == [("promote", 1, "seeded with the shipped default model"),
                           ("promote", 2, "passed the evaluation gate"), ("promote", 3, "passed the evaluation gate"),
                           ("promote", 1, "deployed through the API"), ("rollback", 3, "rolled back through the API")]
        sequences = [c["sequence"] for c in models["champion_changes"][1:]]
        assert sequences == sorted(sequences) and len(set(sequences)) == 4
        decisions = (await http.get("/v1/decisions")).json()["decisions"]
        assert [(d["kind"], d["version"]) for d in decisions] == [("pass", 2), ("pass", 3)]

        # --- metrics and health
        text = (await http.get("/metrics")).text
        assert 'leafgrasp_samples_pulled_total{gantry="g1"} 43.0' in text
        assert 'leafgrasp_samples_pulled_total{gantry="g2"} 35.0' in text
        assert 'leafgrasp_model_info{registry_version="3",version="graspcnn-3"} 1.0' in text
        assert "leafgrasp_train_duration_seconds_count 2.0" in text
        # start, job, g2 back, (router restart: all back), job, deploy, rollback
        releases_total = float(re.findall(r"^leafgrasp_releases_total (\S+)$", text, re.MULTILINE)[0])
        assert releases_total >= 6
        assert (await http.get("/readyz")).status_code == 200

        # --- property-based requests against the service's own schema: never a 5xx
        spec = (await http.get("/openapi.json")).json()
        await asyncio.to_thread(fuzz_api, base_url, spec)
        assert (await http.get("/healthz")).status_code == 200
    releases.sub.close()


# --------------------------------------------------------------------------------------------
# Property-based requests from /openapi.json


def _path_value(schema: dict[str, Any]) -> st.SearchStrategy[str]:
    text = st.text(alphabet=st.characters(exclude_categories=["Cs"]), max_size=40)
    if schema.get("type") == "integer":
        lo, hi = schema.get("minimum"), schema.get("maximum")
        in_range = st.integers(min_value=lo, max_value=hi if hi is not None else None)
        return st.one_of(in_range.map(str), st.integers().map(str), text)
    return text


_JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=10,
)


@st.composite
def api_requests(draw: st.DrawFn, spec: dict[str, Any]) -> tuple[str, str, dict[str, str], Any]:
    operations = [
        (method.upper(), path, op)
        for path, item in sorted(spec["paths"].items())
        for method, op in sorted(item.items())
    ]
    method, path, op = draw(st.sampled_from(operations))
    url = path
    for param in op.get("parameters", []):
        if param.get("in") == "path":
            value = draw(_path_value(param.get("schema", {})))
            url = url.replace("{" + param["name"] + "}", urllib.parse.quote(value, safe="") or "%20")
    headers: dict[str, str] = {}
    # The valid token is never sent to /v1/train here: a real training job per example would
    # only burn the two cores (that route is exercised above).
    auth_choices = ["none", "wrong", "basic"] + ([] if path == "/v1/train" else ["valid"])
    auth = draw(st.sampled_from(auth_choices))
    if auth == "valid":
        headers["Authorization"] = f"Bearer {TOKEN}"
    elif auth == "wrong":
        headers["Authorization"] = "Bearer " + draw(
            st.text(alphabet="abcdef0123456789", min_size=1, max_size=30)
        )
    elif auth == "basic":
        headers["Authorization"] = "Basic dXNlcjpwdw=="
    body: Any = None
    if "requestBody" in op or method == "POST":
        body = draw(
            st.one_of(
                st.none(), _JSON, st.fixed_dictionaries({"note": st.one_of(st.none(), st.text(max_size=600))})
            )
        )
    return method, url, headers, body


def fuzz_api(base_url: str, spec: dict[str, Any]) -> None:
    with httpx.Client(base_url=base_url, timeout=10) as client:

        @settings(
            max_examples=60,
            deadline=None,
            database=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
        )
        @given(api_requests(spec))
        def check(request: tuple[str, str, dict[str, str], Any]) -> None:
            method, url, headers, body = request
            kwargs: dict[str, Any] = {"headers": headers}
            if body is not None:
                kwargs["json"] = body
            response = client.request(method, url, **kwargs)
            assert response.status_code < 500, (method, url, body, response.status_code, response.text)
            if response.status_code >= 400:
                assert "error" in response.json(), response.text

        check()
