"""The motion controller of one gantry: drivers, heartbeat lease, e-stop latch, manual commands.

One `MotionService` per process, built by the app (or directly by tests and tools). Everything
that touches a device runs in a worker thread; the e-stop has a thread of its own so that it
never queues behind a slow device call. The e-stop and an expired lease latch the service: no
job, jog or homing until `reset()`. Sampling jobs go through `service.jobs` (`job_queue.py`);
with Zenoh configured the service is also on Zenoh (`zenoh_node.py`), whatever its plan source.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import sqlite3
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime

from prometheus_client import CollectorRegistry

from services.motion import devices
from services.motion.config import MotionSettings
from services.motion.errors import DynamixelStatusError, GripperFault
from services.motion.estop import EstopReport, emergency_stop
from services.motion.gantry import GantryController, GantryEvent
from services.motion.gripper import Gripper
from services.motion.job_queue import JobQueue
from services.motion.job_runner import DeviceGate, RunnerConfig
from services.motion.lease import HeartbeatLease, LeaseExpiry, hold_motion_on_expiry
from services.motion.metrics import MotionMetrics
from services.motion.needle import Needle
from services.motion.outbox import OutcomeOutbox
from services.motion.outcome_sink import FanoutOutcomeSink, JsonlOutcomeSink, MemoryOutcomeSink, OutcomeSink
from services.motion.plan_source import PlanSource
from services.motion.schemas import (
    AXES,
    DeadLetterInfo,
    EstopDeviceResult,
    EstopResult,
    JogResult,
    Latch,
    MotionStatus,
    OutboxStatus,
)
from services.motion.zenoh_node import MotionNode
from services.motion.zenoh_plan_source import ZenohPlanSource
from shared.errors import (
    BadInput,
    Conflict,
    DeviceError,
    DeviceNotConnected,
    LeafGraspError,
    UnsafeCommand,
)
from shared.http import new_registry
from shared.machine.bed import Bed
from shared.machine.envelope import PlantEnvelope
from shared.sse import EventHub

__all__ = ["MotionService"]

log = logging.getLogger(__name__)


def _outbox_count(outbox: OutcomeOutbox, state: str) -> float:
    try:
        return float(outbox.counts()[state])
    except sqlite3.Error:  # closed at shutdown
        return float("nan")


class MotionService:
    """Build, `await start()`, use, `await stop()`; devices are built from `settings` unless given.

    `plan_source`: the jobs' planner when the caller has one (tests, the in-process site layer);
    otherwise the settings' choice (``zenoh``: the perception and grasp services).
    """

    def __init__(
        self,
        settings: MotionSettings,
        *,
        plan_source: PlanSource | None = None,
        gantry: GantryController | None = None,
        gripper: Gripper | None = None,
        needle: Needle | None = None,
        registry: CollectorRegistry | None = None,
    ) -> None:
        self.settings = settings
        self.calibration = settings.calibration()
        self.bed: Bed = settings.bed()
        self.limits = settings.limits()
        self.gantry = gantry or devices.make_gantry(settings)
        self.gripper = gripper or devices.make_gripper(settings)
        self.needle = needle or devices.make_needle(settings, self.gantry)
        self.memory_sink = MemoryOutcomeSink()
        sinks: list[OutcomeSink] = [self.memory_sink, JsonlOutcomeSink(settings.motion_dir() / "outcomes.jsonl")]
        self.zenoh: MotionNode | None = None
        self.outbox: OutcomeOutbox | None = None
        if settings.uses_zenoh:
            self.outbox = OutcomeOutbox(settings.motion_dir() / "outbox.sqlite3")
            sinks.append(self.outbox)
            self.zenoh = MotionNode(settings, self, self.outbox)
        if plan_source is None and settings.plan_source == "zenoh" and self.zenoh is not None:
            plan_source = ZenohPlanSource(self.zenoh.node, settings)
        self.plan_source = plan_source
        self.sink = FanoutOutcomeSink(sinks)
        self.events = EventHub(settings.events_ring)
        self.registry = registry if registry is not None else new_registry()
        self.metrics = MotionMetrics(self.registry)
        if self.outbox is not None:
            outbox = self.outbox
            for state in ("pending", "dead", "unwritten"):
                # Read at scrape time (a COUNT over a small table, microseconds).
                self.metrics.outbox_outcomes.labels(state=state).set_function(
                    functools.partial(_outbox_count, outbox, state)
                )
        self.gate = DeviceGate()
        self.latch: Latch | None = None
        self.jobs = JobQueue(
            store_path=settings.motion_dir() / "jobs.sqlite",
            runner_config=RunnerConfig(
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
                envelope=PlantEnvelope(
                    xy_radius_m=settings.envelope_xy_radius_m,
                    min_height_above_pot_m=settings.envelope_min_height_m,
                    max_height_above_pot_m=settings.envelope_max_height_m,
                ),
                plan_attempts=settings.plan_attempts,
                retry_backoff_s=settings.retry_backoff_s,
            ),
            gantry=self.gantry,
            gripper=self.gripper,
            needle=self.needle,
            plan_source=plan_source,
            gate=self.gate,
            sink=self.sink,
            events=self.events,
            metrics=self.metrics,
            admit=self._admit_job,
            latch_reason=self._latch_reason,
            make_lease=self._make_lease,
        )
        self._manual_lock = asyncio.Lock()
        self._estop_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="motion-estop")
        self._tasks: list[asyncio.Task[None]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._started = False
        # Set when the service must not go on (another motion service holds this gantry id):
        # the process's exit status, and what stops the process (the entry point sets it).
        self.exit_status: int | None = None
        self.refusal: str | None = None
        self.on_fatal: Callable[[], None] | None = None

    # ---- lifecycle -------------------------------------------------------------------------

    async def start(self, *, wait_connected_s: float | None = None) -> None:
        """Open the job store and start the job worker, connecting the devices (in the
        background: the sim may start later) and, when configured, Zenoh (the router may too).
        `wait_connected_s`: also wait that long for the devices."""
        self._loop = asyncio.get_running_loop()
        self.events.bind_loop(self._loop)
        await self.jobs.open()
        self.gantry.add_listener(self._on_gantry_event)
        self._tasks = [asyncio.create_task(self._connect_devices(), name="motion-connect")]
        self._tasks.append(asyncio.create_task(self._flush_stores(), name="motion-store-flush"))
        if self.settings.state_event_period_s > 0:
            self._tasks.append(asyncio.create_task(self._state_ticker(), name="motion-state-events"))
        if self.zenoh is not None:
            self.zenoh.start()
        self._started = True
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
        """Jobs first (the running one fails, its last cycle recorded), then Zenoh (e-stops over
        it are followed until then), the devices, and the sinks (the outbox keeps what Zenoh
        did not deliver for the next start)."""
        if not self._started:
            return
        self._started = False
        await self.jobs.close()
        if self.zenoh is not None:
            await self.zenoh.stop()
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
        self._estop_pool.shutdown(wait=False)

    def _close_devices(self) -> None:
        for dev in (self.gripper, self.gantry):
            try:
                dev.close()
            except Exception:
                log.exception("closing %s failed", type(dev).__name__)

    async def _connect_devices(self) -> None:
        """Keep both devices connected for the service's lifetime: connect each with capped
        exponential backoff whenever it is away (never giving up: a cable can come back at any
        time), and check the gripper's link between commands (a pulled cable is otherwise only
        noticed by the next command). The gantry driver reopens a lost port itself; it is left
        alone while it does. Readiness shows each device as false while it is away."""
        names = ("gantry", "gripper")
        devices_by_name: dict[str, GantryController | Gripper] = {"gantry": self.gantry, "gripper": self.gripper}
        delay_s = dict.fromkeys(names, self.settings.connect_retry_s)
        next_try = dict.fromkeys(names, 0.0)
        attempts = dict.fromkeys(names, 0)
        was_connected = dict.fromkeys(names, False)
        next_link_check = 0.0
        while True:
            now = time.monotonic()
            for name in names:
                dev = devices_by_name[name]
                if dev.is_connected:
                    delay_s[name], attempts[name] = self.settings.connect_retry_s, 0
                    was_connected[name] = True
                    continue
                if was_connected[name]:
                    was_connected[name] = False
                    log.error("%s disconnected; reconnecting with backoff", name)
                    self.events.publish("state", {"kind": f"{name}_disconnected", "detail": ""})
                if name == "gantry" and self.gantry.reconnecting:
                    continue
                if now < next_try[name]:
                    continue
                attempts[name] += 1
                try:
                    await asyncio.to_thread(dev.connect)
                    log.info("%s connected", name)
                    was_connected[name] = True
                    self.events.publish("state", {"kind": f"{name}_connected", "detail": ""})
                except LeafGraspError as exc:
                    level = logging.WARNING if attempts[name] <= self.settings.connect_attempts else logging.DEBUG
                    log.log(level, "%s not connected (attempt %d): %s", name, attempts[name], exc.message)
                    next_try[name] = time.monotonic() + delay_s[name]
                    delay_s[name] = min(delay_s[name] * 2, self.settings.connect_retry_max_s)
                except Exception:  # a driver bug must not end the watch: log it, back off
                    log.exception("%s connect failed unexpectedly", name)
                    next_try[name] = time.monotonic() + delay_s[name]
                    delay_s[name] = min(delay_s[name] * 2, self.settings.connect_retry_max_s)
            # Between jobs only: a running job's own gripper commands notice a lost port, and
            # the check would hold the bus that an e-stop's torque off needs.
            if self.gripper.is_connected and not self.jobs.job_running and now >= next_link_check:
                next_link_check = now + self.settings.gripper_link_check_s
                try:
                    await asyncio.to_thread(self.gripper.check_link)
                except DeviceNotConnected as exc:
                    log.error("gripper link lost: %s", exc.message)
                except LeafGraspError as exc:  # a slow answer on a loaded machine: still connected
                    log.debug("gripper link check: %s", exc.message)
            await asyncio.sleep(self.settings.device_watch_period_s)

    async def _flush_stores(self) -> None:
        """While a store's disk refuses writes, try again every second (what waits in memory is
        written as soon as it can be; readiness is false until then)."""
        while True:
            await asyncio.sleep(1.0)
            store, outbox = self.jobs.store, self.outbox
            try:
                if store is not None and not store.writable:
                    await asyncio.to_thread(store.flush)
                if outbox is not None and not outbox.writable and await asyncio.to_thread(outbox.flush):
                    outbox.wakeup.set()
            except Exception:  # never let the retry loop die; the next second tries again
                log.exception("store flush failed")

    async def _state_ticker(self) -> None:
        while True:
            await asyncio.sleep(self.settings.state_event_period_s)
            self.events.publish("state", {"kind": "tick", **self.state().model_dump(mode="json")})

    def _on_gantry_event(self, event: GantryEvent) -> None:
        # Runs on the driver's reader thread; the hub hops onto the loop.
        self.events.publish("state", {"kind": f"gantry_{event.kind}", "detail": event.detail})

    def readiness(self) -> dict[str, bool]:
        checks = {
            "gantry_serial": self.gantry.is_connected,
            "gripper_serial": self.gripper.is_connected,
            "job_store": self.jobs.store is not None,
            "job_store_writable": self.jobs.store is not None and self.jobs.store.writable,
            "gantry_id_unique": self.refusal is None,
        }
        if self.outbox is not None:
            checks["outbox_writable"] = self.outbox.writable
        return checks

    async def outbox_status(self) -> OutboxStatus:
        outbox = self.outbox
        if outbox is None or self.zenoh is None:
            return OutboxStatus(enabled=False)
        counts, dead = await asyncio.to_thread(lambda: (outbox.counts(), outbox.dead_letters()))
        return OutboxStatus(
            enabled=True,
            writable=outbox.writable,
            last_write_error=outbox.last_write_error,
            pending=counts["pending"],
            dead=counts["dead"],
            unwritten=counts["unwritten"],
            delivered_since_start=self.zenoh.delivered,
            dead_letters=[
                DeadLetterInfo(
                    outcome_id=d.outcome_id,
                    refusals=d.refusals,
                    last_error=d.last_error,
                    dead_at=None if d.dead_at is None else datetime.fromtimestamp(d.dead_at, UTC),
                )
                for d in dead
            ],
        )

    def refuse_start(self, message: str) -> None:
        """Another motion service is alive under this gantry id: latch (nothing moves), mark
        the process to exit with status 2 and ask it to stop."""
        self.refusal = message
        self.exit_status = 2
        if self.latch is None:
            self.latch = Latch(kind="estop", reason=message, source="startup", at=datetime.now(UTC))
        self.gate.close(message)
        if self.on_fatal is not None:
            self.on_fatal()

    # ---- state -----------------------------------------------------------------------------

    @property
    def loop(self) -> asyncio.AbstractEventLoop | None:
        """The event loop the service runs on (set by `start`), for callers on other threads."""
        return self._loop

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
            job_id=self.jobs.running_job_id,
            queued_jobs=self.jobs.queued_count,
            plan_source=None if self.plan_source is None else self.plan_source.name,
            at=datetime.now(UTC),
        )

    def _require_unlatched(self) -> None:
        if self.latch is not None:
            raise Conflict(
                f"motion is stopped ({self.latch.kind}: {self.latch.reason}); POST /v1/reset first", code="estopped"
            )

    def _latch_reason(self) -> str | None:
        return None if self.latch is None else self.latch.reason

    def _admit_job(self) -> None:
        self._require_unlatched()
        if not (self.gantry.is_connected and self.gripper.is_connected):
            raise DeviceNotConnected("gantry or gripper not connected; the job could not run")

    def _require_manual(self, what: str) -> None:
        self._require_unlatched()
        if self.jobs.job_running:
            raise Conflict(f"a job is running ({self.jobs.running_job_id}); no {what} until it ends", code="job_running")
        if not self.gantry.is_connected:
            raise DeviceNotConnected("gantry not connected")

    # ---- manual commands -------------------------------------------------------------------

    async def home(self) -> MotionStatus:
        self._require_manual("homing")
        async with self._manual_lock:
            self._require_manual("homing")
            ack = await asyncio.to_thread(self.gantry.home, timeout_s=self.settings.home_timeout_s)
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
        """Latch first, then stop every device (feed hold + jog cancel, a soft reset while homing,
        gripper torque off) and fail the running and queued jobs. Nothing a device raises stops
        the rest or unlatches: each device's result is reported. Latched until `reset()`."""
        # The latch and the gate come before anything that can fail or wait: whatever happens
        # below, no job, jog or homing starts again until reset.
        started = time.perf_counter()
        self.gate.close(f"e-stop: {reason}")
        if self.latch is None or self.latch.kind != "estop":
            self.latch = Latch(kind="estop", reason=reason, source=source, at=datetime.now(UTC))
        job_id = self.jobs.running_job_id
        errors: list[str] = []
        devices: list[EstopDeviceResult] = []
        try:
            loop = asyncio.get_running_loop()
            report: EstopReport = await loop.run_in_executor(
                self._estop_pool, emergency_stop, self.gantry, self.gripper
            )
            errors.extend(report.errors)
            devices = [
                EstopDeviceResult(
                    device=d.device, ok=d.ok, action=d.action, elapsed_ms=d.elapsed_s * 1000, error=d.error
                )
                for d in report.devices
            ]
        except Exception as exc:  # emergency_stop never raises; the executor itself might
            log.exception("e-stop: device stop could not run")
            errors.append(f"devices: {type(exc).__name__}: {exc}")
        total_s = time.perf_counter() - started
        try:
            self.metrics.estops.labels(source=source).inc()
            self.metrics.estop_latency.observe(total_s)
            self.jobs.abort(f"e-stop ({source}): {reason}")
            await self.jobs.fail_queued(f"e-stop ({source}) before the job started: {reason}")
        except Exception as exc:  # the latch holds; the jobs that could not be failed are reported
            log.exception("e-stop: failing the jobs failed")
            errors.append(f"jobs: {type(exc).__name__}: {exc}")
        by_name = {d.device: d for d in devices}
        result = EstopResult(
            reason=reason,
            gantry_ms=by_name["gantry"].elapsed_ms if "gantry" in by_name else None,
            gripper_ms=by_name["gripper"].elapsed_ms if "gripper" in by_name else None,
            total_ms=total_s * 1000,
            devices=devices,
            errors=errors,
            job_id=job_id,
        )
        self.events.publish("estop", {"kind": "estop", "source": source, **result.model_dump(mode="json")})
        if self.zenoh is not None:
            try:
                self.zenoh.publish_estop_result(result, source)
            except Exception:  # the report is for listeners; the stop itself is done
                log.exception("e-stop: publishing its result on Zenoh failed")
        return result

    def _lease_expired_threadsafe(self, info: LeaseExpiry) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._lease_expired, info)

    def _lease_expired(self, info: LeaseExpiry) -> None:
        reason = (
            f"heartbeat lease expired: the planner side was quiet for more than {info.period_s:g} s "
            f"({info.late_by_s:.2f} s late); motion held ({info.hold_action})"
        )
        if info.hold_errors:
            reason += " (hold errors: " + "; ".join(info.hold_errors) + ")"
        log.error("%s", reason)
        if self.latch is None:
            self.latch = Latch(kind="lease_expired", reason=reason, source="lease", at=datetime.now(UTC))
        self.metrics.lease_expiries.inc()
        job_id = self.jobs.running_job_id
        self.jobs.abort(reason)
        self.events.publish("estop", {"kind": "lease_expired", "reason": reason, "job_id": job_id})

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
        if self.jobs.job_running:
            if self.latch is None:
                raise Conflict(
                    f"a job is running ({self.jobs.running_job_id}); cancel it or e-stop first", code="job_running"
                )
            await self.jobs.wait_running(10.0)
        errors: list[str] = []
        async with self._manual_lock:
            if self.gantry.is_connected:
                try:
                    await asyncio.to_thread(self.gantry.soft_reset)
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
