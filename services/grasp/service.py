"""The grasp service's core: LeafScenes in, GraspPlans out, samples to the trainer, models in.

Wires the planner, the model slot and the sample log to Zenoh (the HTTP edge is `app.py`):

- plans every LeafScene on ``…/perception/scene`` and answers ``…/grasp/plan_request``
  (PlanRequest → the plan of that cycle's latest scene, waiting up to `plan_request_wait_s`
  for the scene); a scene is planned once per (config revision, model), so a request for a scene
  that was just planned from the subscription gets that same plan (one plan id per cycle);
  every plan is published on ``…/grasp/plan``;
- logs every plan's candidates in the sample log, joins ``…/motion/outcome``, serves
  ``…/grasp/samples`` (``after=<cursor>;limit=<n>[;include=all]``) and takes
  ``…/grasp/samples/ack``;
- takes model releases from ``leafgrasp/site/models/graspcnn`` (and ``…/latest`` at start-up),
  verified and swapped by the model slot in its own worker thread; publishes ModelStatus on
  ``…/grasp/model``.

Planning, SQLite and model loading each run on their own single worker thread, so the event loop
and the Zenoh threads never wait for them, and each kind of work keeps its order.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sqlite3
import time
import uuid
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from typing import Any, Literal

import numpy as np
import zenoh
from prometheus_client import CollectorRegistry

from services.grasp.candidates import valid_depth_fractions
from services.grasp.cnn import GraspCNN
from services.grasp.config import GraspConfig, updated_config
from services.grasp.exploration import ExplorationConfig, Explorer
from services.grasp.metrics import GraspMetrics
from services.grasp.model_slot import ModelInfo, ModelSlot, ReleaseRejected
from services.grasp.planner import GraspPlanner, PlanResult
from services.grasp.sample_log import LoggedCandidate, SampleLog, SampleLogStats
from services.grasp.schemas import ConfigUpdate, ConfigView
from services.grasp.settings import GraspSettings
from shared.budget import LearnedBudget
from shared.errors import BadInput, DependencyUnavailable, LeafGraspError, ModelError, NotFound
from shared.messages import GraspOutcome, ModelStatus, PlanRequest, SampleAck, SampleBatch
from shared.model_manifest import utc_now
from shared.plan import GraspPlan
from shared.scene import LeafScene, SceneInfo
from shared.scene_wire import decode_scene
from shared.tasks import BackgroundTasks
from shared.wire import decode, encode
from shared.zenoh_io.keys import SiteTopic, Topic, site_key
from shared.zenoh_io.node import ZenohNode
from shared.zenoh_io.query import QueryRequest, get

__all__ = [
    "GraspService",
]

log = logging.getLogger(__name__)

SERVICE_NAME = "grasp"
_RECENT_SCENES = 4  # full-resolution scenes are ~15 MB each
_RECENT_PLANS = 512
_PLAN_CACHE = 32
_DEFAULT_SAMPLE_LIMIT = 100
_PROBE_PERIOD_S = 1.0  # how often an unwritable sample log is probed (readiness back within it)


class GraspService:
    """One gantry's grasp service; `start` and `stop` run on the event loop that serves it."""

    def __init__(self, settings: GraspSettings, registry: CollectorRegistry) -> None:
        self.settings = settings
        # Until a wait was measured, 5 x the floor: a first scene trailed its capture reply by more
        # than 2 s beside a CPU hog (and the retry that costs is a whole new capture).
        self.scene_wait = LearnedBudget("scene arrival", floor_s=settings.plan_request_wait_s,
                                        initial_s=5 * settings.plan_request_wait_s, headroom=3.0, ceiling_s=30.0)
        self.gantry_id = settings.gantry_id
        self.metrics = GraspMetrics(registry)
        self.slot = ModelSlot(
            public_key_path=settings.public_key, num_threads=settings.threads, workdir=settings.model_workdir,
            state_dir=settings.model_state_dir,
        )
        self.sample_log: SampleLog | None = None
        exploration = ExplorationConfig(policy=settings.explore_policy, epsilon=settings.explore_epsilon,
                                        top_k=settings.explore_top_k, budget_share=settings.explore_budget_share,
                                        budget_window=settings.explore_budget_window)
        config = GraspConfig(mode=settings.mode, exploration=exploration)
        # One explorer for the service's life: its budget counts this gantry's plans, not one plan's.
        self._explorer = Explorer(exploration)
        self._config_state: tuple[GraspConfig, int, datetime] = (config, 1, utc_now())
        self.node = ZenohNode(
            service=SERVICE_NAME, gantry_id=self.gantry_id, endpoint=settings.zenoh_connect, declare=self._declare, log=log,
            http_url=settings.advertised_http_url(),
            credentials=settings.zenoh_auth(),
        )
        self._tasks = BackgroundTasks(log)  # plans and pruning; the node owns the subscriptions' tasks
        self._log_tasks: set[asyncio.Task[Any]] = set()
        self._plan_pool = ThreadPoolExecutor(1, thread_name_prefix="grasp-plan")
        self._log_pool = ThreadPoolExecutor(1, thread_name_prefix="grasp-samples")
        self._model_pool = ThreadPoolExecutor(1, thread_name_prefix="grasp-model")
        self._plans: OrderedDict[str, GraspPlan] = OrderedDict()
        self._latest_plan: GraspPlan | None = None
        self._scenes: OrderedDict[str, LeafScene] = OrderedDict()
        self._scene_arrived: asyncio.Condition | None = None
        self._plan_tasks: OrderedDict[tuple[str, int, str | None], asyncio.Task[GraspPlan]] = OrderedDict()
        self._served_version: str | None = None
        self._stopping = False

    # ---------------------------------------------------------------------------------------
    # Lifecycle

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._scene_arrived = asyncio.Condition()
        s = self.settings
        self.sample_log = await loop.run_in_executor(
            self._log_pool,
            lambda: SampleLog(
                s.sample_db_path,
                self.gantry_id,
                retention_s=s.sample_retention_s,
                pending_retention_s=s.pending_retention_s,
            ),
        )
        try:
            await loop.run_in_executor(self._model_pool, self.slot.load_directory, s.model_dir)
        except ModelError as exc:
            # Not fatal: geometric planning works, and a release may still arrive; readyz says so.
            log.error("model folder %s not served: %s", s.model_dir, exc.message)
        # The release served before a restart, and the highest sequence seen, win over the folder.
        await loop.run_in_executor(self._model_pool, self.slot.restore)
        self._model_changed()
        self.node.start()
        self._tasks.spawn(self._prune_forever(), "grasp sample-log prune")
        self._tasks.spawn(self._probe_while_unwritable(), "grasp sample-log probe")

    async def stop(self) -> None:
        self._stopping = True
        # No new scenes, queries or releases from here on; then plans already made are written to
        # the sample log before it closes.
        await self.node.stop()
        if self._log_tasks:
            await asyncio.wait(list(self._log_tasks), timeout=10.0)
        await self._tasks.cancel_all()
        if self._log_tasks:  # a plan that finished while the others were cancelled
            await asyncio.wait(list(self._log_tasks), timeout=10.0)
        for pool in (self._plan_pool, self._model_pool, self._log_pool):
            pool.shutdown(wait=True)
        if self.sample_log is not None:
            self.sample_log.close()

    def _log_done(self, task: asyncio.Task[Any]) -> None:
        self._log_tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("writing a plan to the sample log failed", exc_info=task.exception())

    def readiness(self) -> dict[str, bool]:
        return {
            "zenoh": self.node.ready and not self._stopping,
            "model": self.slot.current is not None,
            "sample_log_writable": self.sample_log is None or self.sample_log.writable,
        }

    @property
    def zenoh_ready(self) -> bool:
        return self.node.ready

    async def _declare(self, node: ZenohNode) -> None:
        node.subscribe(node.key(Topic.PERCEPTION_SCENE), self._on_scene, maxsize=2, name="grasp scenes")
        node.subscribe(node.key(Topic.MOTION_OUTCOME), self._on_outcome, maxsize=1024, name="grasp outcomes")
        node.subscribe(site_key(SiteTopic.MODELS_GRASPCNN), self._on_release, maxsize=4, name="grasp releases")
        node.subscribe(node.key(Topic.GRASP_SAMPLES_ACK), self._on_ack, maxsize=64, name="grasp sample acks")
        node.serve(node.key(Topic.GRASP_PLAN_REQUEST), self._on_plan_request)
        node.serve(node.key(Topic.GRASP_SAMPLES), self._on_samples_query)
        # Motion delivers every outcome here and retries until this answers: puts alone are lost
        # while the router is down, and a lost outcome is a lost label.
        node.serve(node.key(Topic.GRASP_OUTCOME), self._on_outcome_delivery)
        self._publish_model_status()
        if self.settings.fetch_latest_release:
            # In its own task: the liveliness token (declared when this returns) must not wait
            # for a trainer that may not answer.
            node.spawn(self._fetch_latest_release(), "grasp latest release")

    # ---------------------------------------------------------------------------------------
    # Scenes and plans

    async def _on_scene(self, payload: bytes) -> None:
        try:
            scene = decode_scene(payload)
        except BadInput:
            self.metrics.scenes_rejected.inc()
            raise
        self.metrics.scenes.inc()
        await self._remember_scene(scene)
        await self.plan_scene(scene)

    async def _remember_scene(self, scene: LeafScene) -> None:
        sid = scene.info.scene_id
        self._scenes[sid] = scene
        self._scenes.move_to_end(sid)
        while len(self._scenes) > _RECENT_SCENES:
            self._scenes.popitem(last=False)
        assert self._scene_arrived is not None
        async with self._scene_arrived:
            self._scene_arrived.notify_all()

    async def scene(self, scene_id: str, timeout_s: float) -> LeafScene:
        """Scene `scene_id`, waiting up to `timeout_s` for it to arrive (a plan request can overtake
        the scene it names: the capture reply and the published scene travel separately); NotFound after."""
        assert self._scene_arrived is not None
        try:
            async with asyncio.timeout(timeout_s), self._scene_arrived:
                await self._scene_arrived.wait_for(lambda: scene_id in self._scenes)
        except TimeoutError:
            raise NotFound(f"scene {scene_id!r} did not arrive within {timeout_s:g} s") from None
        return self._scenes[scene_id]

    @property
    def config(self) -> GraspConfig:
        return self._config_state[0]

    def config_view(self) -> ConfigView:
        config, rev, at = self._config_state
        return ConfigView(
            mode=config.mode,
            cnn_cap=config.cnn_cap,
            leaf_weights=config.leaf_weights,
            grasp_weights=config.grasp_weights,
            without=sorted(config.without),
            revision=rev,
            updated_at=at,
        )

    def update_config(self, update: ConfigUpdate) -> ConfigView:
        """Apply a PUT /v1/config; BadInput (422) naming the field when the result is invalid."""
        config, rev, _ = self._config_state
        changes = update.model_dump(exclude_unset=True, exclude_none=True)
        new = updated_config(config, changes)
        # One tuple assignment: a plan reads either the old or the new settings, never a mix.
        self._config_state = (new, rev + 1, utc_now())
        log.info("planner config revision %d: %s", rev + 1, changes)
        return self.config_view()

    async def plan_scene(self, scene: LeafScene) -> GraspPlan:
        """Plan `scene` with the current config and model (once per scene, config and model)."""
        config, rev, _ = self._config_state
        loaded = self.slot.current
        key = (scene.info.scene_id, rev, loaded.version if loaded is not None else None)
        task = self._plan_tasks.get(key)
        if task is None:
            task = self._tasks.spawn(
                self._plan(scene, config, loaded.cnn if loaded is not None else None), f"plan {scene.info.scene_id}"
            )
            self._plan_tasks[key] = task
            while len(self._plan_tasks) > _PLAN_CACHE:
                self._plan_tasks.popitem(last=False)
        # Shielded: a querier that gives up must not cancel a plan others wait for.
        return await asyncio.shield(task)

    def _plan_sync(
        self, scene: LeafScene, config: GraspConfig, cnn: GraspCNN | None
    ) -> tuple[PlanResult, np.ndarray, float]:
        t0 = time.perf_counter()
        result = GraspPlanner(config, cnn, self._explorer).plan(scene)
        elapsed = time.perf_counter() - t0
        fractions = valid_depth_fractions(scene, result.pixels, config.patch_footprint_m)
        return result, fractions, elapsed

    async def _plan(self, scene: LeafScene, config: GraspConfig, cnn: GraspCNN | None) -> GraspPlan:
        loop = asyncio.get_running_loop()
        info = scene.info
        result: PlanResult | None = None
        fractions = np.zeros(0, np.float32)
        try:
            done, fractions, elapsed = await loop.run_in_executor(
                self._plan_pool, self._plan_sync, scene, config, cnn
            )
            result, plan = done, done.plan
            self.metrics.plan_duration.observe(elapsed)
        except LeafGraspError as exc:
            plan = self._error_plan(info, config, cnn, exc.message)
        except Exception as exc:
            log.exception("planning scene %s failed", info.scene_id)
            plan = self._error_plan(info, config, cnn, f"internal error: {type(exc).__name__}")
        self.metrics.plans.labels(plan.status).inc()
        log_task = asyncio.create_task(self._log_plan(plan, result, fractions), name=f"log plan {plan.plan_id}")
        self._log_tasks.add(log_task)
        log_task.add_done_callback(self._log_done)
        if plan.status == "ok" and self.sample_log is not None:
            # A plan is served only once its candidates are in the sample log: a grasp motion
            # executes from a plan that was never recorded (a full disk) can never be labelled.
            # Refused, the cycle is retried or recorded `fault` at motion, and nothing moves.
            try:
                await asyncio.shield(log_task)
            except (sqlite3.Error, OSError) as exc:
                self.metrics.plans_unrecorded.inc()
                raise DependencyUnavailable(
                    f"plan {plan.plan_id} not served: the sample log cannot record its candidates ({exc}); "
                    "a grasp from it could never be labelled"
                ) from exc
        self._remember_plan(plan)
        self._publish(Topic.GRASP_PLAN, encode(plan))
        log.info(
            "cycle %s scene %s: plan %s %s leaf %s (%s)",
            plan.cycle_id,
            plan.scene,
            plan.plan_id,
            plan.status,
            plan.leaf_id,
            plan.reason or plan.error or plan.decided_by,
        )
        return plan

    @staticmethod
    def _error_plan(info: SceneInfo, config: GraspConfig, cnn: GraspCNN | None, message: str) -> GraspPlan:
        return GraspPlan(
            scene=info.scene_id,
            plan_id=uuid.uuid4().hex[:16],
            cycle_id=info.cycle_id,
            plant_id=info.plant_id,
            status="error",
            error=message,
            mode=config.mode,
            model_version=cnn.version if cnn is not None else None,
        )

    def _remember_plan(self, plan: GraspPlan) -> None:
        self._latest_plan = plan
        self._plans[plan.plan_id] = plan
        while len(self._plans) > _RECENT_PLANS:
            self._plans.popitem(last=False)

    async def _log_plan(self, plan: GraspPlan, result: PlanResult | None, fractions: np.ndarray) -> None:
        sample_log = self.sample_log
        if sample_log is None:
            return
        patches = np.zeros((0, 9, 32, 32), np.float32)
        cands: list[LoggedCandidate] = []
        chosen = None
        if result is not None and result.patches.shape[0] == len(plan.candidates) == len(fractions):
            patches = result.patches
            chosen = result.chosen_index
            probs = result.action_probs
            cands = [
                LoggedCandidate(i, c.geometric, c.cnn, float(fractions[i]), c.validated, probs.get(i, 0.0))
                for i, c in enumerate(plan.candidates)
            ]
        loop = asyncio.get_running_loop()
        n = await loop.run_in_executor(self._log_pool, sample_log.record_plan, plan, patches, cands, chosen)
        self.metrics.samples_logged.inc(n)

    def latest_plan(self) -> GraspPlan:
        if self._latest_plan is None:
            raise NotFound("no plan has been made yet")
        return self._latest_plan

    async def get_plan(self, plan_id: str) -> GraspPlan:
        plan = self._plans.get(plan_id)
        if plan is None and self.sample_log is not None:
            loop = asyncio.get_running_loop()
            plan = await loop.run_in_executor(self._log_pool, self.sample_log.plan, plan_id)
        if plan is None:
            raise NotFound(f"no plan {plan_id!r}")
        return plan

    async def _on_plan_request(self, query: QueryRequest) -> bytes:
        if query.payload is None:
            raise BadInput("a plan request needs a PlanRequest payload")
        request, _ = decode(query.payload, PlanRequest)
        # How long a plan request waits for its scene is learned from how late scenes were: on a
        # busy machine the published scene can trail the capture reply by more than a fixed wait.
        t0 = time.monotonic()
        try:
            scene = await self.scene(request.scene_id, self.scene_wait.timeout_s)
        finally:
            self.scene_wait.observe(time.monotonic() - t0)
        plan = await self.plan_scene(scene)
        return encode(plan)

    # ---------------------------------------------------------------------------------------
    # Samples and outcomes

    async def _on_outcome(self, payload: bytes) -> None:
        outcome, _ = decode(payload, GraspOutcome)
        if outcome.gantry_id != self.gantry_id:
            return
        self.metrics.outcomes.labels(outcome.outcome).inc()
        assert self.sample_log is not None
        loop = asyncio.get_running_loop()
        try:
            labelled = await loop.run_in_executor(self._log_pool, self.sample_log.record_outcome, outcome)
        except sqlite3.Error as exc:
            # Not stored: motion's outbox keeps the outcome and retries (a 503 is never dead-lettered).
            raise DependencyUnavailable(f"the sample log cannot write ({exc}); outcome not stored") from exc
        log.info("cycle %s: outcome %s of plan %s (%d labelled)", outcome.cycle_id, outcome.outcome,
                 outcome.plan_id, labelled)

    async def _on_outcome_delivery(self, query: QueryRequest) -> bytes:
        if query.payload is None:
            raise BadInput("an outcome delivery needs a GraspOutcome payload")
        await self._on_outcome(query.payload)  # idempotent: a repeat of a stored outcome changes nothing
        return b"stored"

    async def _on_ack(self, payload: bytes) -> None:
        ack, _ = decode(payload, SampleAck)
        if ack.gantry_id != self.gantry_id:
            return
        assert self.sample_log is not None
        loop = asyncio.get_running_loop()
        acked = await loop.run_in_executor(self._log_pool, self.sample_log.acknowledge, ack.up_to_cursor)
        log.info("trainer acknowledged samples up to cursor %d", acked)
        await loop.run_in_executor(self._log_pool, self.sample_log.prune)

    @staticmethod
    def _int_param(params: dict[str, str], name: str, default: int, low: int) -> int:
        raw = params.get(name)
        if raw is None or raw == "":
            return default
        try:
            value = int(raw)
        except ValueError:
            raise BadInput(f"parameter {name} must be an integer, got {raw[:40]!r}") from None
        if value < low:
            raise BadInput(f"parameter {name} must be at least {low}, got {value}")
        return value

    async def samples_batch(self, after: int, limit: int, include: Literal["labelled", "all"]) -> bytes:
        assert self.sample_log is not None
        limit = min(limit, self.settings.samples_max_limit)
        loop = asyncio.get_running_loop()
        records, patches, next_cursor, more = await loop.run_in_executor(
            self._log_pool, lambda: self.sample_log.batch(after, limit, labelled_only=include == "labelled")  # type: ignore[union-attr]
        )
        batch = SampleBatch(gantry_id=self.gantry_id, samples=records, next_cursor=next_cursor, more=more)
        return encode(batch, arrays={"patches": patches})

    async def _on_samples_query(self, query: QueryRequest) -> bytes:
        params = query.parameters
        after = self._int_param(params, "after", 0, 0)
        limit = self._int_param(params, "limit", _DEFAULT_SAMPLE_LIMIT, 1)
        include = params.get("include", "labelled") or "labelled"
        if include not in ("labelled", "all"):
            raise BadInput(f"parameter include must be 'labelled' or 'all', got {include[:40]!r}")
        return await self.samples_batch(after, limit, include)  # type: ignore[arg-type]

    async def sample_stats(self) -> SampleLogStats:
        assert self.sample_log is not None
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._log_pool, self.sample_log.stats)

    async def _probe_while_unwritable(self) -> None:
        """Readiness comes back by itself once the disk takes writes again (not only at the next
        plan or outcome): while the log is unwritable, probe it every second."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(_PROBE_PERIOD_S)
            sample_log = self.sample_log
            if sample_log is not None and not sample_log.writable:
                try:
                    await loop.run_in_executor(self._log_pool, sample_log.probe)
                except Exception:
                    log.exception("probing the sample log failed")

    async def _prune_forever(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            if self.sample_log is not None:
                try:
                    await loop.run_in_executor(self._log_pool, self.sample_log.prune)
                except Exception:
                    log.exception("pruning the sample log failed")
            await asyncio.sleep(self.settings.prune_interval_s)

    # ---------------------------------------------------------------------------------------
    # Models

    async def _on_release(self, payload: bytes) -> None:
        await self.offer_release(payload)

    async def offer_release(self, payload: bytes) -> ModelInfo:
        """Verify and serve a release (wire bytes); a rejection is recorded, not raised."""
        loop = asyncio.get_running_loop()
        before = self.slot.version
        try:
            await loop.run_in_executor(self._model_pool, self.slot.offer_payload, payload)
        except ReleaseRejected as exc:
            self.metrics.releases.labels("rejected").inc()
            self.metrics.releases_rejected.labels(exc.reason).inc()
        else:
            self.metrics.releases.labels("accepted" if self.slot.version != before else "unchanged").inc()
        self._model_changed()
        return self.slot.info()

    async def _fetch_latest_release(self) -> None:
        try:
            replies = await get(
                await self.node.connected(), site_key(SiteTopic.MODELS_GRASPCNN_LATEST), timeout_s=self.settings.latest_release_timeout_s
            )
        except zenoh.ZError as exc:
            log.warning("asking for the latest model release failed: %s", exc)
            return
        oks = [r for r in replies if r.ok]
        if not oks:
            log.info("no latest model release answered; serving %s", self.slot.version)
        for reply in oks:
            await self.offer_release(reply.payload)

    async def rollback(self) -> ModelInfo:
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self._model_pool, self.slot.rollback)
        self._model_changed()
        return self.slot.info()

    def model_info(self) -> ModelInfo:
        return self.slot.info()

    def _model_changed(self) -> None:
        version = self.slot.version
        if version != self._served_version:
            if self._served_version is not None:
                with contextlib.suppress(KeyError):
                    self.metrics.model_info.remove(self._served_version)
            if version is not None:
                self.metrics.model_info.labels(version).set(1)
            self._served_version = version
        self._publish_model_status()

    def _publish_model_status(self) -> None:
        rej = self.slot.last_rejection
        status = ModelStatus(
            gantry_id=self.gantry_id,
            version=self.slot.version,
            since=self.slot.since or utc_now(),
            previous_version=self.slot.previous_version,
            last_rejected=rej.version if rej else None,
            last_rejection_reason=f"{rej.reason}: {rej.message}" if rej else None,
        )
        self._publish(Topic.GRASP_MODEL, encode(status))

    def _publish(self, topic: str, payload: bytes) -> None:
        try:
            self.node.put(self.node.key(topic), payload)
        except zenoh.ZError as exc:
            log.warning("publishing on %s failed: %s", topic, exc)
