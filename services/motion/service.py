"""The motion controller of one gantry: drivers, heartbeat lease, e-stop latch, job queue, events.

One `MotionService` per process, built in the app's lifespan (or directly by tests and tools).
Everything that touches a device runs in a worker thread; the e-stop has a thread of its own so
that it never queues behind a slow device call. The e-stop and an expired lease latch the
service: no job, jog or homing until `reset()`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from typing import Literal

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from pydantic import BaseModel, Field

from services.motion import devices
from services.motion.aio import AsyncGantry, AsyncGripper, AsyncNeedle
from services.motion.config import MotionSettings
from services.motion.errors import DynamixelStatusError, GripperFault
from services.motion.estop import EstopReport, emergency_stop
from services.motion.events import EventHub
from services.motion.gantry import GantryController, GantryEvent
from services.motion.gripper import Gripper
from services.motion.job_store import JobStore, request_hash
from services.motion.jobs import (
    CycleRecord,
    DeviceGate,
    JobRecord,
    JobRunner,
    RunnerConfig,
    outcome_message,
)
from services.motion.lease import HeartbeatLease, LeaseExpiry, hold_motion_on_expiry
from services.motion.needle import Needle
from services.motion.outcome_sink import FanoutOutcomeSink, JsonlOutcomeSink, MemoryOutcomeSink, OutcomeSink
from services.motion.plan_source import PlanSource
from shared.errors import (
    BadInput,
    Conflict,
    DeviceError,
    DeviceNotConnected,
    LeafGraspError,
    NotFound,
    UnsafeCommand,
)
from shared.http import new_registry
from shared.machine.bed import Bed
from shared.messages import MotionState

__all__ = ["Latch", "EstopResult", "JogResult", "MotionStatus", "MotionMetrics", "MotionService"]

log = logging.getLogger(__name__)

AXES = "XYZABCU"


class Latch(BaseModel):
    """Why motion is stopped until `POST /v1/reset`."""

    kind: Literal["estop", "lease_expired"]
    reason: str
    source: str
    at: datetime


class EstopResult(BaseModel):
    estopped: bool = True
    reason: str
    gantry_ms: float | None = Field(None, description="until feed hold + jog cancel were written")
    gripper_ms: float | None = Field(None, description="until torque off was written and answered")
    total_ms: float
    errors: list[str] = Field(default_factory=list)
    job_id: str | None = Field(None, description="the job this e-stop failed, if one was running")


class JogResult(BaseModel):
    command_id: str
    target_mm: dict[str, float]


class MotionStatus(BaseModel):
    """``GET /v1/state``."""

    gantry_id: str
    connected: bool
    homed: bool
    state: str
    substate: int | None = None
    position_mm: dict[str, float] = Field(default_factory=dict)
    status_age_s: float | None = None
    alarm_code: int | None = None
    estopped: bool
    latch: Latch | None = None
    gripper_connected: bool
    job_id: str | None = None
    queued_jobs: int = 0
    plan_source: str | None = None
    at: datetime

    def to_message(self) -> MotionState:
        return MotionState(
            gantry_id=self.gantry_id,
            connected=self.connected,
            homed=self.homed,
            state=self.state,
            position_mm=self.position_mm,
            status_age_s=self.status_age_s,
            estopped=self.estopped,
            job_id=self.job_id,
            at=self.at,
        )


class MotionMetrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.cycles = Counter(
            "leafgrasp_cycles_total", "Sampling cycles by outcome", ["outcome"], registry=registry
        )
        self.cycle_duration = Histogram(
            "leafgrasp_cycle_duration_seconds",
            "Whole cycle: travel, plan, grasp, retract",
            buckets=(1, 2, 5, 10, 20, 30, 60, 120, 300),
            registry=registry,
        )
        self.grasp_duration = Histogram(
            "leafgrasp_grasp_duration_seconds",
            "Pre-grasp to retract",
            buckets=(0.5, 1, 2, 5, 10, 20, 60),
            registry=registry,
        )
        self.estops = Counter("leafgrasp_estop_total", "Software e-stops", ["source"], registry=registry)
        self.estop_latency = Histogram(
            "leafgrasp_estop_latency_seconds",
            "Feed hold + jog cancel + torque off, written",
            buckets=(0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25),
            registry=registry,
        )
        self.lease_expiries = Counter("leafgrasp_lease_expiries_total", "Heartbeat lease expiries", registry=registry)
        self.jobs = Counter("leafgrasp_jobs_total", "Finished jobs by status", ["status"], registry=registry)
        self.job_running = Gauge("leafgrasp_job_running", "1 while a job runs", registry=registry)


def _build_gantry(settings: MotionSettings) -> GantryController:
    return devices.make_gantry(
        settings.gantry_driver,
        {
            "port": settings.resolved_gantry_port(),
            "baudrate": settings.gantry_baudrate,
            "limits": settings.limits(),
            "max_feed_mm_per_min": settings.max_feed_mm_per_min,
            "banner_wait_s": settings.gantry_banner_wait_s,
            "command_timeout_s": settings.gantry_command_timeout_s,
            "homing_timeout_s": settings.home_timeout_s,
        },
    )


def _build_gripper(settings: MotionSettings) -> Gripper:
    return devices.make_gripper(
        settings.gripper_driver,
        {
            "port": settings.resolved_gripper_port(),
            "baudrate": settings.gripper_baudrate,
            "dxl_id": settings.gripper_id,
            "open_position_ticks": settings.gripper_open_ticks,
            "closed_position_ticks": settings.gripper_closed_ticks,
            "goal_current_ma": settings.gripper_goal_current_ma,
            "reply_timeout_s": settings.gripper_reply_timeout_s,
        },
    )


class MotionService:
    """Build, `await start()`, use, `await stop()`; devices are built from `settings` unless given."""

    def __init__(
        self,
        settings: MotionSettings,
        *,
        plan_source: PlanSource | None = None,
        gantry: GantryController | None = None,
        gripper: Gripper | None = None,
        needle: Needle | None = None,
        sink: OutcomeSink | None = None,
        registry: CollectorRegistry | None = None,
    ) -> None:
        self.settings = settings
        self.calibration = settings.calibration()
        self.bed: Bed = settings.bed()
        self.limits = settings.limits()
        self.gantry = gantry or _build_gantry(settings)
        self.gripper = gripper or _build_gripper(settings)
        self.needle = needle or devices.make_needle(settings.needle_driver, self.gantry)
        self.aio_gantry = AsyncGantry(self.gantry)
        self.aio_gripper = AsyncGripper(self.gripper)
        self.aio_needle = AsyncNeedle(self.needle)
        self.plan_source = plan_source
        self.memory_sink = MemoryOutcomeSink()
        self.sink = sink or FanoutOutcomeSink(
            [self.memory_sink, JsonlOutcomeSink(settings.motion_dir() / "outcomes.jsonl")]
        )
        self.events = EventHub(settings.events_ring)
        self.registry = registry if registry is not None else new_registry()
        self.metrics = MotionMetrics(self.registry)
        self.gate = DeviceGate()
        self.latch: Latch | None = None
        self.store: JobStore | None = None
        self._runner_config = RunnerConfig(
            calibration=self.calibration,
            bed=self.bed.by_id(),
            limits=self.limits,
            gantry_id=settings.gantry_id,
            imaging_height_m=settings.imaging_height_m,
            approach_height_m=settings.approach_height_m,
            grasp_depth_m=settings.grasp_depth_m,
            travel_feed_mm_per_min=settings.travel_feed_mm_per_min,
            approach_feed_mm_per_min=settings.approach_feed_mm_per_min,
            descent_feed_mm_per_min=settings.descent_feed_mm_per_min,
            retract_feed_mm_per_min=settings.retract_feed_mm_per_min,
            needle_depth_mm=settings.needle_depth_mm,
            needle_dwell_s=settings.needle_dwell_s,
            max_held_shortfall_ticks=settings.max_held_shortfall_ticks,
            home_timeout_s=settings.home_timeout_s,
        )
        self._queue: asyncio.Queue[str | None] = asyncio.Queue()
        self._queued: list[str] = []
        self._cancel: dict[str, asyncio.Event] = {}
        self._job_id: str | None = None
        self._job_task: asyncio.Task[Literal["done", "cancelled"]] | None = None
        self._abort_reason: str | None = None
        self._submit_lock = asyncio.Lock()
        self._manual_lock = asyncio.Lock()
        self._estop_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="motion-estop")
        self._tasks: list[asyncio.Task[None]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._started = False
        self._stopping = False

    # ---- lifecycle -------------------------------------------------------------------------

    async def start(self, *, wait_connected_s: float | None = None) -> None:
        """Open the store, start connecting the devices (in the background: the sim may start
        later) and the job worker. `wait_connected_s`: also wait that long for the devices."""
        self._loop = asyncio.get_running_loop()
        self.events.bind_loop(self._loop)
        self.store = await asyncio.to_thread(JobStore, self.settings.motion_dir() / "jobs.sqlite")
        stale = await asyncio.to_thread(
            self.store.fail_unfinished, "the motion service restarted while this job was queued or running"
        )
        if stale:
            log.warning("failed %d job(s) left unfinished by a previous process: %s", len(stale), ", ".join(stale))
        self.gantry.add_listener(self._on_gantry_event)
        self._tasks = [
            asyncio.create_task(self._connect_devices(), name="motion-connect"),
            asyncio.create_task(self._worker(), name="motion-jobs"),
        ]
        if self.settings.state_event_period_s > 0:
            self._tasks.append(asyncio.create_task(self._state_ticker(), name="motion-state-events"))
        self._started = True
        if self.plan_source is not None:
            await self.plan_source.attach(self)
        if wait_connected_s is not None:
            deadline = time.monotonic() + wait_connected_s
            while not (self.gantry.is_connected and self.gripper.is_connected):
                if time.monotonic() > deadline:
                    await self.stop()
                    raise DeviceNotConnected(
                        f"devices not connected within {wait_connected_s:g} s "
                        f"(gantry {self.gantry.is_connected}, gripper {self.gripper.is_connected})"
                    )
                await asyncio.sleep(0.02)

    async def stop(self) -> None:
        if not self._started:
            return
        self._started = False
        self._stopping = True
        self._abort_job("the motion service is shutting down")
        await self._fail_queued("the motion service shut down before the job started")
        await self._queue.put(None)
        worker = next((t for t in self._tasks if t.get_name() == "motion-jobs"), None)
        if worker is not None:
            try:
                await asyncio.wait_for(asyncio.shield(worker), 15.0)
            except TimeoutError:
                log.error("job worker did not stop within 15 s; cancelling it")
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks = []
        with contextlib.suppress(ValueError):
            self.gantry.remove_listener(self._on_gantry_event)
        await asyncio.to_thread(self._close_devices)
        self.events.close()
        await self.sink.aclose()
        if self.plan_source is not None:
            await self.plan_source.aclose()
        if self.store is not None:
            await asyncio.to_thread(self.store.close)
        self._estop_pool.shutdown(wait=False)

    def _close_devices(self) -> None:
        for dev in (self.gripper, self.gantry):
            try:
                dev.close()
            except Exception:
                log.exception("closing %s failed", type(dev).__name__)

    async def _connect_devices(self) -> None:
        delay = self.settings.connect_retry_s
        attempt = 0
        while not (self.gantry.is_connected and self.gripper.is_connected):
            attempt += 1
            for name, dev in (("gantry", self.gantry), ("gripper", self.gripper)):
                if dev.is_connected:
                    continue
                try:
                    await asyncio.to_thread(dev.connect)
                    log.info("%s connected", name)
                    self.events.publish("state", {"kind": f"{name}_connected", "detail": ""})
                except LeafGraspError as exc:
                    level = logging.WARNING if attempt <= self.settings.connect_attempts else logging.DEBUG
                    log.log(level, "%s not connected (attempt %d): %s", name, attempt, exc.message)
            if self.gantry.is_connected and self.gripper.is_connected:
                return
            await asyncio.sleep(delay)
            delay = min(delay * 2, 5.0)

    async def _state_ticker(self) -> None:
        while True:
            await asyncio.sleep(self.settings.state_event_period_s)
            self.events.publish("state", {"kind": "tick", **self.state().model_dump(mode="json")})

    def _on_gantry_event(self, event: GantryEvent) -> None:
        # Runs on the driver's reader thread; the hub hops onto the loop.
        self.events.publish("state", {"kind": f"gantry_{event.kind}", "detail": event.detail})

    def readiness(self) -> dict[str, bool]:
        return {
            "gantry_serial": self.gantry.is_connected,
            "gripper_serial": self.gripper.is_connected,
            "job_store": self.store is not None,
        }

    # ---- state -----------------------------------------------------------------------------

    @property
    def loop(self) -> asyncio.AbstractEventLoop | None:
        """The event loop the service runs on (set by `start`), for callers on other threads."""
        return self._loop

    @property
    def job_running(self) -> bool:
        return self._job_task is not None and not self._job_task.done()

    def state(self) -> MotionStatus:
        st = self.gantry.status()
        age = st.age_s if st.age_s != float("inf") else None
        return MotionStatus(
            gantry_id=self.settings.gantry_id,
            connected=st.connected,
            homed=st.homed,
            state=st.state.value if st.state is not None else ("unknown" if st.connected else "disconnected"),
            substate=st.substate,
            position_mm={k: round(v, 4) for k, v in st.position.items()},
            status_age_s=None if age is None else round(age, 3),
            alarm_code=st.alarm_code,
            estopped=self.latch is not None,
            latch=self.latch,
            gripper_connected=self.gripper.is_connected,
            job_id=self._job_id if self.job_running else None,
            queued_jobs=len(self._queued),
            plan_source=None if self.plan_source is None else self.plan_source.name,
            at=datetime.now(UTC),
        )

    def _require_unlatched(self) -> None:
        if self.latch is not None:
            raise Conflict(
                f"motion is stopped ({self.latch.kind}: {self.latch.reason}); POST /v1/reset first", code="estopped"
            )

    def _require_manual(self, what: str) -> None:
        self._require_unlatched()
        if self.job_running:
            raise Conflict(f"a job is running ({self._job_id}); no {what} until it ends", code="job_running")
        if not self.gantry.is_connected:
            raise DeviceNotConnected("gantry not connected")

    # ---- manual commands -------------------------------------------------------------------

    async def home(self) -> MotionStatus:
        self._require_manual("homing")
        async with self._manual_lock:
            self._require_manual("homing")
            ack = await self.aio_gantry.home(timeout_s=self.settings.home_timeout_s)
        self.events.publish("state", {"kind": "homed", "command_id": ack.command_id})
        return self.state()

    async def jog(self, axes: dict[str, float], *, relative: bool, feed_mm_per_min: float) -> JogResult:
        if not axes:
            raise BadInput("a jog needs at least one axis", code="bad_jog")
        bad = [a for a in axes if a not in AXES]
        if bad:
            raise BadInput(f"unknown axis {''.join(bad)}; axes are {AXES}", code="bad_jog")
        if feed_mm_per_min > self.settings.jog_max_feed_mm_per_min:
            raise BadInput(
                f"jog feed {feed_mm_per_min:g} mm/min above the limit {self.settings.jog_max_feed_mm_per_min:g}",
                code="bad_jog",
            )
        self._require_manual("jog")
        status = self.gantry.status()
        if not status.homed:
            raise UnsafeCommand("the gantry is not homed; POST /v1/home before jogging", code="not_homed")
        if relative:
            # Offsets need the position now, not the last poll's: wait for a fresh Idle report.
            try:
                status = await asyncio.to_thread(self.gantry.wait_idle, timeout_s=2.0)
            except DeviceError as exc:
                raise Conflict(f"the gantry is busy ({exc.message}); relative jogs start from rest", code="busy") from exc
            missing = [a for a in axes if a not in status.position]
            if missing:
                raise UnsafeCommand(f"no current position for axis {''.join(missing)}", code="no_position")
            target = {a: status.position[a] + v for a, v in axes.items()}
        else:
            target = dict(axes)
        problems = self.limits.violations(target)
        if problems:
            raise UnsafeCommand("jog target outside workspace limits: " + "; ".join(problems), code="outside_limits")
        gate, gantry = self.gate, self.gantry

        def go() -> str:
            gate.check()
            return gantry.jog(target, feed_mm_per_min=feed_mm_per_min).command_id

        async with self._manual_lock:
            command_id = await asyncio.to_thread(go)
        return JogResult(command_id=command_id, target_mm=target)

    # ---- e-stop, lease, reset ----------------------------------------------------------------

    async def estop(self, reason: str, *, source: str = "api") -> EstopResult:
        """Feed hold + jog cancel + gripper torque off, latched until `reset()`; fails the job."""
        self.gate.close(f"e-stop: {reason}")
        loop = asyncio.get_running_loop()
        report: EstopReport = await loop.run_in_executor(
            self._estop_pool, emergency_stop, self.gantry, self.gripper
        )
        job_id = self._job_id if self.job_running else None
        if self.latch is None or self.latch.kind != "estop":
            self.latch = Latch(kind="estop", reason=reason, source=source, at=datetime.now(UTC))
        self.metrics.estops.labels(source=source).inc()
        self.metrics.estop_latency.observe(report.total_s)
        self._abort_job(f"e-stop ({source}): {reason}")
        await self._fail_queued(f"e-stop ({source}) before the job started: {reason}")
        result = EstopResult(
            reason=reason,
            gantry_ms=None if report.gantry_s is None else report.gantry_s * 1000,
            gripper_ms=None if report.gripper_s is None else report.gripper_s * 1000,
            total_ms=report.total_s * 1000,
            errors=list(report.errors),
            job_id=job_id,
        )
        self.events.publish("estop", {"kind": "estop", "source": source, **result.model_dump(mode="json")})
        return result

    def _lease_expired_threadsafe(self, info: LeaseExpiry) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._lease_expired, info)

    def _lease_expired(self, info: LeaseExpiry) -> None:
        reason = (
            f"heartbeat lease expired: the planner side was quiet for more than {info.period_s:g} s "
            f"({info.late_by_s:.2f} s late); motion held"
        )
        if info.hold_errors:
            reason += " (hold errors: " + "; ".join(info.hold_errors) + ")"
        log.error("%s", reason)
        if self.latch is None:
            self.latch = Latch(kind="lease_expired", reason=reason, source="lease", at=datetime.now(UTC))
        self.metrics.lease_expiries.inc()
        self._abort_job(reason)
        self.events.publish("estop", {"kind": "lease_expired", "reason": reason, "job_id": self._job_id})

    def _make_lease(self, job_id: str) -> HeartbeatLease:
        hold = hold_motion_on_expiry(self.gantry, self._lease_expired_threadsafe)
        gate = self.gate

        def on_expire(info: LeaseExpiry) -> None:
            # On the lease thread: shut the gate first so nothing new reaches a device.
            gate.close("heartbeat lease expired")
            hold(info)

        return HeartbeatLease(self.settings.lease_period_s, on_expire, name=f"job-{job_id[:8]}")

    async def reset(self) -> MotionStatus:
        """Clear the e-stop / lease latch: soft reset the controller (drops the held motion;
        homing is needed again) and re-enable gripper torque."""
        if self.job_running:
            if self.latch is None:
                raise Conflict(f"a job is running ({self._job_id}); cancel it or e-stop first", code="job_running")
            assert self._job_task is not None
            await asyncio.wait({self._job_task}, timeout=10.0)
        errors: list[str] = []
        async with self._manual_lock:
            if self.gantry.is_connected:
                try:
                    await self.aio_gantry.soft_reset()
                except DeviceError as exc:
                    errors.append(f"gantry: {exc.message}")
            else:
                errors.append("gantry: not connected")
            if self.gripper.is_connected:
                try:
                    await asyncio.to_thread(self.gripper.enable_torque)
                except (GripperFault, DynamixelStatusError):
                    try:
                        await asyncio.to_thread(self.gripper.clear_fault)
                    except DeviceError as exc:
                        errors.append(f"gripper: {exc.message}")
                except DeviceError as exc:
                    errors.append(f"gripper: {exc.message}")
            else:
                errors.append("gripper: not connected")
        if errors:
            raise DeviceError("reset incomplete, motion stays stopped: " + "; ".join(errors), code="reset_failed")
        previous = self.latch
        self.latch = None
        self.gate.open()
        self.events.publish(
            "state", {"kind": "reset", "cleared": None if previous is None else previous.model_dump(mode="json")}
        )
        return self.state()

    # ---- jobs ------------------------------------------------------------------------------

    def _store(self) -> JobStore:
        if self.store is None:
            raise DeviceNotConnected("job store not open (service not started)", code="not_started")
        return self.store

    async def submit(self, plants: list[str], *, idempotency_key: str | None = None) -> tuple[JobRecord, bool]:
        """Queue a job; returns (job, created). The same key with the same body returns the
        first job; with another body it is a conflict."""
        store = self._store()
        body_hash = request_hash({"plants": plants})
        async with self._submit_lock:
            if idempotency_key is not None:
                found = await asyncio.to_thread(store.by_idempotency_key, idempotency_key)
                if found is not None:
                    job, stored_hash = found
                    if stored_hash != body_hash:
                        raise Conflict(
                            "this Idempotency-Key was used with a different request body", code="idempotency_conflict"
                        )
                    return job, False
            known = self._runner_config.bed
            unknown = [p for p in plants if p not in known]
            if unknown:
                raise BadInput(
                    f"unknown plant id(s) {', '.join(unknown)}; the bed has {', '.join(known)}", code="unknown_plant"
                )
            if not plants:
                raise BadInput("a job needs at least one plant", code="unknown_plant")
            self._require_unlatched()
            if not (self.gantry.is_connected and self.gripper.is_connected):
                raise DeviceNotConnected("gantry or gripper not connected; the job could not run")
            job = JobRecord(
                job_id=uuid.uuid4().hex, status="queued", plants=list(plants), created_at=datetime.now(UTC)
            )
            await asyncio.to_thread(store.insert, job, idempotency_key=idempotency_key, body_hash=body_hash)
            self._queued.append(job.job_id)
            self._cancel[job.job_id] = asyncio.Event()
        await self._queue.put(job.job_id)
        log.info("job %s queued: %s", job.job_id, ", ".join(plants))
        self.events.publish("job", {"job_id": job.job_id, "status": job.status, "plants": job.plants})
        return job, True

    async def get_job(self, job_id: str) -> JobRecord:
        job = await asyncio.to_thread(self._store().get, job_id)
        if job is None:
            raise NotFound(f"no job {job_id!r}", code="job_not_found")
        return job

    async def list_jobs(self, limit: int = 50) -> list[JobRecord]:
        return await asyncio.to_thread(self._store().recent, limit)

    async def cancel_job(self, job_id: str) -> JobRecord:
        """Queued: cancelled at once. Running: stops at the next safe point (before the next
        plant, or while waiting for a plan); a grasp in progress finishes with its retract."""
        job = await self.get_job(job_id)
        if job.finished:
            return job
        if job.status == "queued" and job_id in self._queued:
            self._queued.remove(job_id)
            job.status, job.reason, job.finished_at = "cancelled", "cancelled before it started", datetime.now(UTC)
            await asyncio.to_thread(self._store().update, job)
            self.metrics.jobs.labels(status="cancelled").inc()
            self.events.publish("job", {"job_id": job_id, "status": job.status, "reason": job.reason})
            return job
        self._cancel.setdefault(job_id, asyncio.Event()).set()
        log.info("job %s: cancel requested", job_id)
        return job

    async def wait_job(self, job_id: str, timeout_s: float) -> JobRecord:
        """Poll until the job has finished (tests, tools)."""
        deadline = time.monotonic() + timeout_s
        while True:
            job = await self.get_job(job_id)
            if job.finished:
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job.status} after {timeout_s:g} s")
            await asyncio.sleep(0.05)

    def _abort_job(self, reason: str) -> None:
        if self.job_running and self._job_task is not None:
            if self._abort_reason is None:
                self._abort_reason = reason
            self._job_task.cancel()

    async def _fail_queued(self, reason: str) -> None:
        if self.store is None:
            return
        store = self.store
        for job_id in list(self._queued):
            job = await asyncio.to_thread(store.get, job_id)
            self._queued.remove(job_id)
            if job is None or job.finished:
                continue
            job.status, job.reason, job.finished_at = "failed", reason, datetime.now(UTC)
            await asyncio.to_thread(store.update, job)
            self.metrics.jobs.labels(status="failed").inc()
            self.events.publish("job", {"job_id": job_id, "status": "failed", "reason": reason})

    async def _worker(self) -> None:
        while True:
            job_id = await self._queue.get()
            if job_id is None or self._stopping:
                return
            if job_id not in self._queued:
                continue  # cancelled or failed while queued
            self._queued.remove(job_id)
            job = await asyncio.to_thread(self._store().get, job_id)
            if job is None or job.status != "queued":
                continue
            try:
                await self._run_job(job)
            except Exception:
                log.exception("job %s: supervisor failed", job_id)

    async def _run_job(self, job: JobRecord) -> None:
        store = self._store()
        if self.latch is not None:
            job.status, job.reason, job.finished_at = "failed", f"motion stopped: {self.latch.reason}", datetime.now(UTC)
            await asyncio.to_thread(store.update, job)
            self.metrics.jobs.labels(status="failed").inc()
            self.events.publish("job", {"job_id": job.job_id, "status": job.status, "reason": job.reason})
            return
        job.status, job.started_at = "running", datetime.now(UTC)
        await asyncio.to_thread(store.update, job)
        self.events.publish("job", {"job_id": job.job_id, "status": "running"})
        log.info("job %s running: %d plant(s)", job.job_id, len(job.plants))
        cancel = self._cancel.setdefault(job.job_id, asyncio.Event())
        lease = self._make_lease(job.job_id)
        runner = JobRunner(
            self._runner_config, self.aio_gantry, self.aio_gripper, self.aio_needle, self.plan_source, self.gate
        )

        async def on_cycle(cycle: CycleRecord) -> None:
            await self._record_cycle(job, cycle)

        self._job_id, self._abort_reason = job.job_id, None
        self.metrics.job_running.set(1)
        task = asyncio.create_task(runner.run(job, lease, on_cycle, cancel), name=f"job-{job.job_id}")
        self._job_task = task
        lease.start()
        try:
            await asyncio.wait({task})
        finally:
            lease.release()
            self.metrics.job_running.set(0)
        status: Literal["done", "failed", "cancelled"]
        reason: str | None = None
        if task.cancelled():
            status, reason = "failed", self._abort_reason or "job task cancelled"
        elif (exc := task.exception()) is not None:
            status = "failed"
            if self.latch is not None:
                reason = self.latch.reason
            elif isinstance(exc, LeafGraspError):
                reason = exc.message
            else:
                log.error("job %s: internal error", job.job_id, exc_info=exc)
                reason = f"internal error: {type(exc).__name__}: {exc}"
        else:
            status = task.result()
            reason = "cancelled by request" if status == "cancelled" else None
        if status == "failed" and runner.current is not None:
            # The cycle in progress ends as a fault, with the job's reason: no silent loss.
            await self._record_cycle(job, runner.current.record("fault", f"job stopped mid-cycle: {reason}"))
            runner.current = None
        job.status, job.reason, job.finished_at = status, reason, datetime.now(UTC)
        await asyncio.to_thread(store.update, job)
        self.metrics.jobs.labels(status=status).inc()
        self._cancel.pop(job.job_id, None)
        self._job_task = None
        log.info("job %s %s%s", job.job_id, status, f": {reason}" if reason else "")
        self.events.publish("job", {"job_id": job.job_id, "status": status, "reason": reason, "cycles": len(job.cycles)})

    async def _record_cycle(self, job: JobRecord, cycle: CycleRecord) -> None:
        job.cycles.append(cycle)
        await asyncio.to_thread(self._store().update, job)
        self.metrics.cycles.labels(outcome=cycle.outcome).inc()
        self.metrics.cycle_duration.observe(cycle.duration_s)
        if cycle.grasp_cycle_s is not None:
            self.metrics.grasp_duration.observe(cycle.grasp_cycle_s)
        log.info(
            "cycle %s plant %s: %s (%s) in %.2f s", cycle.cycle_id, cycle.plant_id, cycle.outcome, cycle.reason, cycle.duration_s
        )
        self.events.publish("cycle", {"job_id": job.job_id, **cycle.model_dump(mode="json")})
        await self.sink.emit(outcome_message(self.settings.gantry_id, cycle))

