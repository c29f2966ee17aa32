"""The trainer service: wires the site dataset, puller, jobs, registry and releases to Zenoh.

Releases: the manifest JSON exactly as stored in the registry, signed with the site's Ed25519 key,
published as `ModelRelease` with the ONNX bytes as wire array ``model`` (uint8) on
`leafgrasp/site/models/graspcnn`; the queryable `leafgrasp/site/models/graspcnn/latest` answers
the current champion's release for late joiners (a put made while the router is down is lost;
the queryable is how a gantry catches up). The HTTP layer (`app.py`) calls the methods here.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import socket
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zenoh
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from pydantic import BaseModel, Field

from services.trainer.jobs import JobManager, JobRecord
from services.trainer.leadership import Leadership, LeadershipState
from services.trainer.puller import PullerConfig, SamplePuller
from services.trainer.registry import ChampionChange, Registry
from services.trainer.registry_db import DatabaseRegistry, DatabaseReleaseSequence, open_registry
from services.trainer.settings import TrainerSettings
from services.trainer.site_dataset import SiteDataset, StoreResult
from shared.errors import Conflict, DependencyUnavailable, ModelError, NotFound
from shared.files import write_json_atomic
from shared.messages import ModelRelease
from shared.model_manifest import DataSnapshot, ModelManifest, TrainReport, sha256_bytes
from shared.signing import ReleaseSigner
from shared.wire import encode
from shared.zenoh_io.keys import SiteTopic, site_key
from shared.zenoh_io.node import ZenohNode
from shared.zenoh_io.query import AsyncQueryable, QueryRequest

__all__ = [
    "LATEST_KEY",
    "RELEASE_KEY",
    "DecisionsPublic",
    "GantriesPublic",
    "GantryPublic",
    "ModelPublic",
    "ModelsPublic",
    "ReleasePublic",
    "ReleaseSequence",
    "TrainerMetrics",
    "TrainerService",
    "encode_release",
]

log = logging.getLogger(__name__)

RELEASE_KEY = site_key(SiteTopic.MODELS_GRASPCNN)
LATEST_KEY = site_key(SiteTopic.MODELS_GRASPCNN_LATEST)
# After a gantry appears, wait this long for the others (a router restart brings them all back).
_REPUBLISH_DELAY_S = 0.5


# --------------------------------------------------------------------------------------------
# Public (HTTP) shapes


class GantryPublic(BaseModel):
    gantry_id: str
    alive: bool
    discovered_at: datetime | None = None
    last_pull_at: datetime | None = None
    cursor: int = Field(description="persisted: samples up to here are in the site dataset")
    acked_cursor: int | None = Field(None, description="last cursor acknowledged in this process")
    samples_stored: int = Field(description="labelled samples of this gantry in the site dataset")
    duplicates: int = Field(description="re-sent samples ignored (all time)")
    unlabelled: int = Field(description="samples without a label skipped (all time)")
    samples_pulled_session: int = Field(description="new samples pulled since the trainer started")
    samples_per_s: float | None = Field(None, description="pull throughput while pages were flowing")
    last_error: str | None = None
    consecutive_failures: int = 0
    model_version: str | None = Field(None, description="model the gantry's grasp service reports serving")
    model_since: datetime | None = None


class GantriesPublic(BaseModel):
    gantries: list[GantryPublic]
    total_samples: int
    new_samples_since_last_train: int
    retrain_every_n: int


class ModelPublic(BaseModel):
    version: int
    model_version: str
    sha256: str
    created_at: datetime
    parent: str | None
    aliases: list[str]
    metrics: TrainReport
    data_snapshot: DataSnapshot
    evaluation: dict[str, Any] | None = None


class ModelsPublic(BaseModel):
    models: list[ModelPublic]
    champion: int | None
    challenger: int | None
    champion_history: list[int]
    champion_changes: list[ChampionChange] = Field(
        default_factory=list, description="every promote (release) and rollback, oldest first, with time and reason")
    store: Literal["files", "database"] = Field("files", description="where the registry lives")


class DecisionsPublic(BaseModel):
    decisions: list[dict[str, Any]] = Field(description="the gate's and releases' decisions, oldest first (append-only)")


class LeadershipPublic(BaseModel):
    role: Literal["leader", "standby"] = Field(description="only the leader pulls, trains and releases")
    holder: str = Field(description="this trainer: host:pid:port")
    term: int | None = Field(None, description="its leadership term (one row per takeover), while leading")
    since: datetime | None = None
    backend: str = Field(description="sqlite (one trainer, always leader) or postgresql (advisory lock)")


class ReleasePublic(BaseModel):
    version: int
    model_version: str
    sha256: str
    key_id: str
    released_at: datetime
    champion: int
    sequence: int = Field(description="the release's sequence: gantries serve only higher ones than they hold")


class TrainerMetrics:
    """The service's Prometheus series (one registry per app)."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self.samples_pulled = Counter(
            "leafgrasp_samples_pulled_total",
            "Labelled samples stored from a gantry",
            ["gantry"],
            registry=registry,
        )
        self.sample_duplicates = Counter(
            "leafgrasp_sample_duplicates_total", "Re-sent samples ignored", ["gantry"], registry=registry
        )
        self.train_duration = Histogram(
            "leafgrasp_train_duration_seconds",
            "Wall time of a training job, data to gate decision (and release)",
            buckets=(5, 15, 30, 60, 120, 300, 600, 1200, 2400, 3600),
            registry=registry,
        )
        self.model_info = Gauge(
            "leafgrasp_model_info",
            "The champion model (value 1)",
            ["version", "registry_version"],
            registry=registry,
        )
        self.releases = Counter("leafgrasp_releases_total", "Model releases published", registry=registry)
        self.jobs = Counter(
            "leafgrasp_train_jobs_total", "Finished training jobs", ["state"], registry=registry
        )


@dataclass(frozen=True)
class _Release:
    version: int
    manifest: ModelManifest
    payload: bytes
    released_at: datetime
    key_id: str
    sequence: int


def encode_release(
    manifest_json: str,
    model_bytes: bytes,
    signer: ReleaseSigner,
    released_at: datetime | None = None,
    *,
    sequence: int,
) -> tuple[ModelRelease, bytes]:
    """The signed `ModelRelease` of a registry version at `sequence` and its wire bytes (array ``model``)."""
    manifest = ModelManifest.model_validate_json(manifest_json)
    if sha256_bytes(model_bytes) != manifest.sha256:
        raise ModelError(f"{manifest.version}: model bytes do not match the manifest's sha256")
    release = signer.sign_release(manifest_json, model_bytes, sequence=sequence,
                                  released_at=released_at or datetime.now(UTC))
    return release, encode(release, arrays={"model": np.frombuffer(model_bytes, dtype=np.uint8)})


class ReleaseSequence:
    """The site's release counter, persisted (atomic file) before a release carrying it leaves.

    Every release, a rollback included, takes the next number; gantries serve only numbers above
    the highest they have seen. The next number is also at least the wall clock in milliseconds,
    so that a trainer whose data folder was lost (counter reset) still releases above what the
    gantries hold instead of being refused by all of them.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.last = 0
        if path.exists():
            try:
                self.last = int(json.loads(path.read_text())["sequence"])
            except (ValueError, KeyError, TypeError) as exc:
                raise ModelError(f"{path}: release sequence file is unreadable ({exc}); refusing to guess") from exc

    def next(self) -> int:
        value = max(self.last + 1, time.time_ns() // 1_000_000)
        write_json_atomic(self.path, {"sequence": value}, sync_dir=True)
        self.last = value
        return value


class TrainerService:
    """Owns the trainer's stores, Zenoh node and background work; start/stop in the loop."""

    def __init__(self, settings: TrainerSettings, metrics: TrainerMetrics) -> None:
        self.settings = settings
        self.metrics = metrics
        self.node = ZenohNode(service="trainer", gantry_id=None, endpoint=settings.zenoh_connect,
                              declare=self._declare, log=log,
                              http_url=settings.advertised_http_url(), credentials=settings.zenoh_auth())
        self.store: SiteDataset | None = None
        self.registry: Registry | None = None
        self.signer: ReleaseSigner | None = None
        self.sequence: ReleaseSequence | DatabaseReleaseSequence | None = None
        self.puller: SamplePuller | None = None
        self.jobs: JobManager | None = None
        self._current: _Release | None = None
        self._release_lock = threading.Lock()
        self._republish: asyncio.Task[None] | None = None
        self.leadership: Leadership | None = None
        self._lead_task: asyncio.Task[None] | None = None
        self._latest: AsyncQueryable | None = None
        self._zenoh_up = asyncio.Event()
        self.started = False

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        """Open the stores and the signing key, start connecting; a start that fails half-way
        undoes what it opened (the app's lifespan never reaches `stop` then)."""
        try:
            await self._start()
        except BaseException:
            await self.stop()
            raise

    async def _start(self) -> None:
        s = self.settings
        s.data_dir.mkdir(parents=True, exist_ok=True)
        self.store = await asyncio.to_thread(SiteDataset, s.dataset_sqlalchemy_url)
        holder = f"{socket.gethostname()}:{os.getpid()}:{s.http_port}"
        # In the database, every trainer on it sees every version, alias and decision: a standby
        # on another host releases what the leader registered (the weights are in the rows).
        self.registry = await asyncio.to_thread(
            open_registry, s.registry_path, self.store.engine if s.registry_in_database else None, actor=holder)
        await asyncio.to_thread(self.registry.seed, s.default_model_dir)
        self.signer = await asyncio.to_thread(
            ReleaseSigner.from_file, s.private_key_file, create=s.may_generate_key
        )
        log.info("release signing key %s (%s)", self.signer.key_id, s.private_key_file)
        local_sequence = await asyncio.to_thread(ReleaseSequence, s.data_dir / "release_sequence.json")
        if isinstance(self.registry, DatabaseRegistry):
            # Shared by the site's trainers; never below what this one released from files before.
            self.sequence = await asyncio.to_thread(DatabaseReleaseSequence, self.registry, local_sequence.last)
        else:
            self.sequence = local_sequence
        champion = self.registry.resolve("champion")
        self._current = await asyncio.to_thread(self._build_release, champion)
        self._set_model_info(self._current)
        self.jobs = JobManager(
            s, self.store, self.registry, self._release_new, on_finished=self._job_finished
        )
        self.leadership = Leadership(self.store.engine, holder, retry_s=s.leader_retry_s)
        self.node.start()
        self.started = True
        log.info("trainer started: champion version %d (%s)", champion, self._current.manifest.version)
        self._lead_task = asyncio.create_task(self.leadership.run(self._lead, self._stand_by), name="leadership")

    async def _declare(self, node: ZenohNode) -> None:
        """Once the router answers: lead if this trainer holds the leadership already."""
        self._zenoh_up.set()

    async def _lead(self) -> None:
        """This trainer now leads (a standby taking over, or the only one): pull, train, release.

        The champion is read again: a leader that died may have released a newer one into the
        shared registry, and that release is published once more (none lost with its leader).
        It is signed again with the next release sequence: the one built at start may be older
        than what the previous leader released since, and the gantries would refuse it as replayed."""
        assert self.registry is not None and self.jobs is not None
        await self._zenoh_up.wait()
        champion = await asyncio.to_thread(self.registry.resolve, "champion")
        self._current = await asyncio.to_thread(self._rebuild_current, champion)
        await self._begin_serving(self.node)
        # Samples that arrived before a restart (or a takeover) may already be enough.
        self.jobs.maybe_trigger()

    async def _stand_by(self) -> None:
        """The lock's session broke: stop pulling and releasing until leading again."""
        if self.puller is not None:
            await self.puller.close()
            self.puller = None
        if self._latest is not None:
            self._latest.close()
            self._latest = None

    async def _begin_serving(self, node: ZenohNode) -> None:
        """Serve the latest release, pull from every gantry, publish."""
        s = self.settings
        assert self.store is not None and node.session is not None and self._current is not None
        self._latest = node.serve(LATEST_KEY, self._answer_latest)
        self.puller = SamplePuller(
            node.session,
            self.store,
            PullerConfig(
                page_size=s.pull_page_size,
                interval_s=s.pull_interval_s,
                timeout_s=s.pull_timeout_s,
                backoff_max_s=s.pull_backoff_max_s,
            ),
            on_stored=self._stored,
            on_appeared=self._gantry_appeared if s.republish_on_discovery else None,
        )
        await self.puller.start()
        if s.publish_on_start:
            await asyncio.to_thread(self._put, self._current)

    async def stop(self) -> None:
        self.started = False
        if self._lead_task is not None:
            self._lead_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._lead_task
        if self._republish is not None:
            self._republish.cancel()
        if self.puller is not None:
            await self.puller.close()
        if self.jobs is not None:
            await self.jobs.close()
        await self.node.stop()
        if self.store is not None:
            self.store.close()

    def readiness(self) -> dict[str, bool]:
        zenoh_ok = False
        session = self.node.session
        if session is not None:
            try:
                zenoh_ok = bool(session.info.routers_zid())
            except zenoh.ZError:
                zenoh_ok = False
        return {
            "started": self.started,
            "zenoh": zenoh_ok,
            "registry": self._current is not None,
            "signing_key": self.signer is not None,
            # A full disk under the site dataset: pulls fail (and are retried) until it takes writes.
            "dataset_writable": self.store is not None and self.store.writable,
        }

    # ------------------------------------------------------------------ callbacks

    def _stored(self, gantry_id: str, result: StoreResult) -> None:
        if result.inserted:
            self.metrics.samples_pulled.labels(gantry=gantry_id).inc(result.inserted)
        if result.duplicates:
            self.metrics.sample_duplicates.labels(gantry=gantry_id).inc(result.duplicates)
        if self.jobs is not None:
            self.jobs.samples_stored(result.inserted)

    def _gantry_appeared(self, gantry_id: str) -> None:
        """A grasp service (re)appeared: a gantry started, or everyone reconnected after a router
        restart, and a release put meanwhile was lost. Re-publish the champion once the burst of
        appearances is over (serving the same version again is a no-op on the gantry)."""
        if self._republish is None or self._republish.done():
            self._republish = asyncio.create_task(self._republish_soon(), name="republish champion")

    async def _republish_soon(self) -> None:
        await asyncio.sleep(_REPUBLISH_DELAY_S)
        if not self.started:
            return
        try:
            await asyncio.to_thread(self._republish_current)
        except DependencyUnavailable as exc:
            log.warning("re-publishing the champion failed: %s", exc.message)

    def _republish_current(self) -> None:
        # Under the release lock: a release in progress finishes first (it is the champion then).
        with self._release_lock:
            if self._current is not None:
                self._put(self._current)

    def _job_finished(self, job: JobRecord) -> None:
        self.metrics.jobs.labels(state=job.state).inc()
        if job.duration_s is not None and job.metrics is not None:
            self.metrics.train_duration.observe(job.duration_s)
        if self.jobs is not None:
            self.jobs.maybe_trigger()

    # ------------------------------------------------------------------ releases

    def _need(self) -> tuple[Registry, ReleaseSigner]:
        if self.registry is None or self.signer is None:
            raise DependencyUnavailable("the trainer is not started")
        return self.registry, self.signer

    def _build_release(self, version: int) -> _Release:
        registry, signer = self._need()
        if self.sequence is None:
            raise DependencyUnavailable("the trainer is not started")
        now = datetime.now(UTC)
        release, payload = encode_release(
            registry.manifest_json(version), registry.model_bytes(version), signer, now,
            sequence=self.sequence.next(),
        )
        return _Release(version, release.manifest(), payload, now, signer.key_id, release.sequence)

    def _rebuild_current(self, version: int) -> _Release:
        with self._release_lock:
            release = self._build_release(version)
            self._current = release
            self._set_model_info(release)
            return release

    def _put(self, release: _Release) -> None:
        try:
            if not self.node.put(RELEASE_KEY, release.payload):
                raise DependencyUnavailable("not connected to zenoh yet")
        except zenoh.ZError as exc:
            raise DependencyUnavailable(
                f"publishing release {release.manifest.version} failed: {exc}"
            ) from exc
        self.metrics.releases.inc()
        log.info(
            "released %s (sequence %d, registry version %d, %d bytes, key %s)",
            release.manifest.version,
            release.sequence,
            release.version,
            len(release.payload),
            release.key_id,
        )

    def _publish(self, version: int, reason: str) -> _Release:
        """Sign, publish, then move the alias; serialised so that `latest` never goes backwards."""
        registry, _ = self._need()
        with self._release_lock:
            release = self._build_release(version)
            self._put(release)
            registry.promote(version, reason=reason, sequence=release.sequence)
            self._current = release
            self._set_model_info(release)
            return release

    def _set_model_info(self, release: _Release) -> None:
        self.metrics.model_info.clear()
        self.metrics.model_info.labels(
            version=release.manifest.version, registry_version=str(release.version)
        ).set(1)

    def _release_new(self, version: int) -> datetime:
        """For jobs (worker thread): a new version (challenger) is released, then made champion."""
        return self._publish(version, "passed the evaluation gate").released_at

    def _public(self, release: _Release) -> ReleasePublic:
        return ReleasePublic(
            version=release.version,
            model_version=release.manifest.version,
            sha256=release.manifest.sha256,
            key_id=release.key_id,
            released_at=release.released_at,
            champion=release.version,
            sequence=release.sequence,
        )

    def _require_leader(self, what: str) -> None:
        """Conflict on a standby: two trainers releasing at once would race each other's sequence
        and champion (the registry would stay consistent, the gantries' view would flap)."""
        lead = self.leadership
        if lead is not None and lead.exclusive and not lead.leading.is_set():
            raise Conflict(f"this trainer ({lead.holder}) stands by; {what} on the leading trainer "
                           "(GET /v1/leadership says which)")

    async def deploy(self, version: int) -> ReleasePublic:
        """Make `version` champion and release it (NotFound for an unknown version)."""
        self._require_leader("deploy")
        registry, _ = self._need()
        await asyncio.to_thread(registry.resolve, version)  # NotFound before anything is signed
        release = await asyncio.to_thread(self._publish, version, "deployed through the API")
        log.info("deployed version %d", version)
        return self._public(release)

    async def rollback(self) -> ReleasePublic:
        """Champion ← the previous champion, released (Conflict when there is none)."""
        self._require_leader("roll back")
        registry, _ = self._need()

        def run() -> _Release:
            with self._release_lock:
                history = registry.aliases().champion_history
                if len(history) < 2:
                    registry.rollback()  # raises the Conflict with its message
                previous = history[-2]
                release = self._build_release(previous)
                self._put(release)
                registry.rollback(reason="rolled back through the API", sequence=release.sequence)
                self._current = release
                self._set_model_info(release)
                return release

        release = await asyncio.to_thread(run)
        log.info("rolled back to version %d", release.version)
        return self._public(release)

    async def _answer_latest(self, request: QueryRequest) -> bytes:
        current = self._current
        if current is None:
            raise NotFound("no champion model yet")
        return current.payload

    # ------------------------------------------------------------------ views

    def leadership_state(self) -> LeadershipPublic:
        if self.leadership is None:
            raise DependencyUnavailable("the trainer is not started")
        st: LeadershipState = self.leadership.state
        return LeadershipPublic(role=st.role, holder=st.holder, term=st.term, since=st.since, backend=st.backend)

    async def models(self) -> ModelsPublic:
        registry, _ = self._need()
        versions = await asyncio.to_thread(registry.list)
        aliases = await asyncio.to_thread(registry.aliases)
        changes = await asyncio.to_thread(registry.champion_changes)
        return ModelsPublic(
            models=[
                ModelPublic(
                    version=v.version,
                    model_version=v.manifest.version,
                    sha256=v.manifest.sha256,
                    created_at=v.manifest.created_at,
                    parent=v.manifest.parent,
                    aliases=v.aliases,
                    metrics=v.manifest.metrics,
                    data_snapshot=v.manifest.data_snapshot,
                    evaluation=v.evaluation,
                )
                for v in versions
            ],
            champion=aliases.champion,
            challenger=aliases.challenger,
            champion_history=aliases.champion_history,
            champion_changes=changes,
            store="database" if isinstance(registry, DatabaseRegistry) else "files",
        )

    async def decisions(self) -> DecisionsPublic:
        registry, _ = self._need()
        return DecisionsPublic(decisions=await asyncio.to_thread(registry.decisions))

    async def gantries(self) -> GantriesPublic:
        if self.store is None or self.puller is None or self.jobs is None:
            raise DependencyUnavailable("the trainer is not started")
        cursors = {c.gantry_id: c for c in await asyncio.to_thread(self.store.cursors)}
        states = {st.gantry_id: st for st in self.puller.states()}
        counts = {g: await asyncio.to_thread(self.store.count, g) for g in sorted(set(cursors) | set(states))}
        out = []
        for g in sorted(set(cursors) | set(states)):
            c = cursors.get(g)
            st = states.get(g)
            status = st.model_status if st else None
            out.append(
                GantryPublic(
                    gantry_id=g,
                    alive=bool(st and st.alive),
                    discovered_at=st.discovered_at if st else None,
                    last_pull_at=(
                        st.last_pull_at if st and st.last_pull_at else (c.last_pull_at if c else None)
                    ),
                    cursor=c.cursor if c else 0,
                    acked_cursor=st.acked_cursor if st else None,
                    samples_stored=counts[g],
                    duplicates=c.duplicates if c else 0,
                    unlabelled=c.unlabelled if c else 0,
                    samples_pulled_session=st.samples_pulled if st else 0,
                    samples_per_s=st.samples_per_s if st else None,
                    last_error=st.last_error if st else None,
                    consecutive_failures=st.consecutive_failures if st else 0,
                    model_version=status.version if status else None,
                    model_since=status.since if status else None,
                )
            )
        return GantriesPublic(
            gantries=out,
            total_samples=sum(counts.values()),
            new_samples_since_last_train=self.jobs.new_samples,
            retrain_every_n=self.settings.retrain_every_n,
        )

    def submit_train(self, note: str | None = None) -> JobRecord:
        if self.jobs is None:
            raise DependencyUnavailable("the trainer is not started")
        self._require_leader("train")
        return self.jobs.submit("manual", note=note)

    def job(self, job_id: str) -> JobRecord:
        if self.jobs is None:
            raise DependencyUnavailable("the trainer is not started")
        return self.jobs.get(job_id)

    def job_list(self) -> list[JobRecord]:
        if self.jobs is None:
            raise DependencyUnavailable("the trainer is not started")
        return self.jobs.list()
