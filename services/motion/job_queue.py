"""The motion service's job queue: jobs accepted, persisted, run one at a time and supervised.

One worker task takes queued jobs in order and runs each with a `JobRunner` under a heartbeat
lease; the queue records every cycle (store, metrics, events, outcome sinks) and decides how a
job ends. The service owns the machine's safety: it admits jobs (`admit` raises while it is
latched or a device is missing), provides the lease, and aborts the running job on an e-stop or
an expired lease through `abort`. The queue imports nothing of the service.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal

from services.motion.gantry import GantryController
from services.motion.gripper import Gripper
from services.motion.job_runner import DeviceGate, JobRunner, RunnerConfig
from services.motion.job_store import JobStore, request_hash
from services.motion.lease import HeartbeatLease
from services.motion.metrics import MotionMetrics
from services.motion.needle import Needle
from services.motion.outcome_sink import OutcomeSink
from services.motion.plan_source import PlanSource
from services.motion.records import CycleRecord, JobRecord, outcome_message
from shared.errors import BadInput, Conflict, DeviceNotConnected, LeafGraspError, NotFound
from shared.sse import EventHub

__all__ = ["JobQueue"]

log = logging.getLogger(__name__)

# A bed has tens of plants and one job runs at a time: more waiting than this is a client loop.
MAX_QUEUED_JOBS = 64

_WORKER_STOP_S = 15.0


class JobQueue:
    """`await open()`, then submit / cancel / inspect jobs; `await close()` fails what is left.

    `admit()` raises when no job may be queued now; `latch_reason()` is why motion is stopped
    (None when it is not); `make_lease(job_id)` builds the lease a running job holds.
    """

    def __init__(
        self,
        *,
        store_path: Path,
        runner_config: RunnerConfig,
        gantry: GantryController,
        gripper: Gripper,
        needle: Needle,
        plan_source: PlanSource | None,
        gate: DeviceGate,
        sink: OutcomeSink,
        events: EventHub,
        metrics: MotionMetrics,
        admit: Callable[[], None],
        latch_reason: Callable[[], str | None],
        make_lease: Callable[[str], HeartbeatLease],
    ) -> None:
        self.store_path = store_path
        self.runner_config = runner_config
        self.gantry, self.gripper, self.needle = gantry, gripper, needle
        self.plan_source = plan_source
        self.gate = gate
        self.sink = sink
        self.events = events
        self.metrics = metrics
        self._admit = admit
        self._latch_reason = latch_reason
        self._make_lease = make_lease
        self.store: JobStore | None = None
        # Bounded like everything fed by the network: `submit` refuses beyond MAX_QUEUED_JOBS,
        # and the one extra slot is the stop sentinel.
        self._queue: asyncio.Queue[str | None] = asyncio.Queue(MAX_QUEUED_JOBS + 1)
        self._queued: list[str] = []
        self._cancel: dict[str, asyncio.Event] = {}
        self._job_id: str | None = None
        self._job_task: asyncio.Task[Literal["done", "cancelled"]] | None = None
        self._abort_reason: str | None = None
        self._submit_lock = asyncio.Lock()
        self._worker: asyncio.Task[None] | None = None
        self._stopping = False

    # ---- lifecycle ---------------------------------------------------------------------------

    async def open(self) -> None:
        """Open the store, fail what a previous process left unfinished, start the worker."""
        self.store = await asyncio.to_thread(JobStore, self.store_path)
        stale = await asyncio.to_thread(
            self.store.fail_unfinished, "the motion service restarted while this job was queued or running"
        )
        if stale:
            log.warning("failed %d job(s) left unfinished by a previous process: %s", len(stale), ", ".join(stale))
        self._worker = asyncio.create_task(self._work(), name="motion-jobs")

    async def close(self) -> None:
        """Abort the running job, fail the queued ones, let the worker finish (15 s), close the store."""
        self._stopping = True
        self.abort("the motion service is shutting down")
        await self.fail_queued("the motion service shut down before the job started")
        self._enqueue(None)  # the stop sentinel: never waits, stale ids make room
        if self._worker is not None:
            try:
                await asyncio.wait_for(asyncio.shield(self._worker), _WORKER_STOP_S)
            except TimeoutError:
                log.error("job worker did not stop within %g s; cancelling it", _WORKER_STOP_S)
            self._worker.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._worker
            self._worker = None
        if self.store is not None:
            await asyncio.to_thread(self.store.close)

    # ---- state -------------------------------------------------------------------------------

    @property
    def job_running(self) -> bool:
        return self._job_task is not None and not self._job_task.done()

    @property
    def running_job_id(self) -> str | None:
        return self._job_id if self.job_running else None

    @property
    def queued_count(self) -> int:
        return len(self._queued)

    async def wait_running(self, timeout_s: float) -> None:
        """Until the running job (if any) has ended, at most `timeout_s`."""
        if self._job_task is not None and not self._job_task.done():
            await asyncio.wait({self._job_task}, timeout=timeout_s)

    def _store(self) -> JobStore:
        if self.store is None:
            raise DeviceNotConnected("job store not open (service not started)", code="not_started")
        return self.store

    # ---- requests ----------------------------------------------------------------------------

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
            known = self.runner_config.bed
            unknown = [p for p in plants if p not in known]
            if unknown:
                raise BadInput(
                    f"unknown plant id(s) {', '.join(unknown)}; the bed has {', '.join(known)}", code="unknown_plant"
                )
            if not plants:
                raise BadInput("a job needs at least one plant", code="unknown_plant")
            self._admit()
            if len(self._queued) >= MAX_QUEUED_JOBS:
                raise Conflict(
                    f"{len(self._queued)} jobs are already queued (at most {MAX_QUEUED_JOBS}); "
                    "wait for some to finish or cancel them",
                    code="job_queue_full",
                )
            job = JobRecord(
                job_id=uuid.uuid4().hex, status="queued", plants=list(plants), created_at=datetime.now(UTC)
            )
            await asyncio.to_thread(store.insert, job, idempotency_key=idempotency_key, body_hash=body_hash)
            self._queued.append(job.job_id)
            self._cancel[job.job_id] = asyncio.Event()
        self._enqueue(job.job_id)
        log.info("job %s queued: %s", job.job_id, ", ".join(plants))
        self.events.publish("job", {"job_id": job.job_id, "status": job.status, "plants": job.plants})
        return job, True

    def _enqueue(self, job_id: str | None) -> None:
        try:
            self._queue.put_nowait(job_id)
        except asyncio.QueueFull:
            # Only ids of jobs cancelled while queued (the worker skips them) can fill it beyond
            # the queued count: drop those, keep the order of the rest.
            waiting = []
            while not self._queue.empty():
                waiting.append(self._queue.get_nowait())
            for item in waiting:
                if item is None or item in self._queued:
                    self._queue.put_nowait(item)
            self._queue.put_nowait(job_id)

    async def get(self, job_id: str) -> JobRecord:
        job = await asyncio.to_thread(self._store().get, job_id)
        if job is None:
            raise NotFound(f"no job {job_id!r}", code="job_not_found")
        return job

    async def recent(self, limit: int = 50) -> list[JobRecord]:
        return await asyncio.to_thread(self._store().recent, limit)

    async def cancel(self, job_id: str) -> JobRecord:
        """Queued: cancelled at once. Running: stops at the next safe point (before the next
        plant, or while waiting for a plan); a grasp in progress finishes with its retract."""
        job = await self.get(job_id)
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

    async def wait(self, job_id: str, timeout_s: float) -> JobRecord:
        """Poll until the job has finished (tests, tools)."""
        deadline = time.monotonic() + timeout_s
        while True:
            job = await self.get(job_id)
            if job.finished:
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job.status} after {timeout_s:g} s")
            await asyncio.sleep(0.05)

    # ---- stops (from the service: e-stop, lease expiry, shutdown) ------------------------------

    def abort(self, reason: str) -> None:
        """Cancel the running job's task; the job fails with the first reason given."""
        if self.job_running and self._job_task is not None:
            if self._abort_reason is None:
                self._abort_reason = reason
            self._job_task.cancel()

    async def fail_queued(self, reason: str) -> None:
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

    # ---- the worker --------------------------------------------------------------------------

    async def _work(self) -> None:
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
                await self._run(job)
            except Exception:
                log.exception("job %s: supervisor failed", job_id)

    async def _run(self, job: JobRecord) -> None:
        store = self._store()
        latched = self._latch_reason()
        if latched is not None:
            job.status, job.reason, job.finished_at = "failed", f"motion stopped: {latched}", datetime.now(UTC)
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
        runner = JobRunner(self.runner_config, self.gantry, self.gripper, self.needle, self.plan_source, self.gate)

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
            latched = self._latch_reason()
            if latched is not None:
                reason = latched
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
        # The outcome (a training label) goes to its sinks first: the outbox keeps it even when
        # the disk refuses the write; the job store then keeps the record in memory if need be.
        await self.sink.emit(outcome_message(self.runner_config.gantry_id, cycle))
        await asyncio.to_thread(self._store().update, job)
        self.metrics.cycles.labels(outcome=cycle.outcome).inc()
        self.metrics.cycle_duration.observe(cycle.duration_s)
        if cycle.grasp_cycle_s is not None:
            self.metrics.grasp_duration.observe(cycle.grasp_cycle_s)
        log.info(
            "cycle %s plant %s: %s (%s) in %.2f s", cycle.cycle_id, cycle.plant_id, cycle.outcome, cycle.reason, cycle.duration_s
        )
        self.events.publish("cycle", {"job_id": job.job_id, **cycle.model_dump(mode="json")})
