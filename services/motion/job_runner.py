"""The job runner: performs one sampling job's cycles on the devices (records in `records.py`).

Per plant: home if needed → camera to the plant's imaging pose → ask the `PlanSource` → plan to
gantry targets (kinematics) with limit checks → pre-grasp → vertical descent → close → needle if
a leaf is held → open → retract, then one `CycleRecord` and one `GraspOutcome`.

What stops what: a cycle that ends in a known, safe state (no target, target out of reach,
gripper neither held nor empty, and a capture or plan that still fails after its retries) is a
``fault`` cycle and the job goes on; anything that leaves the machine in doubt (gantry alarm,
reset or lost link, gripper port lost, the heartbeat lease, e-stop) ends the job as ``failed``
with the reason.

Planning is the cycle's one step that waits on other processes, so its failures are transient
more often than not (a camera frame late under load, a query that timed out, a perception or
planner error on one frame): the camera stands still at the imaging pose, and the runner asks
again, up to ``plan_attempts`` tries with doubling backoff, each within the plan source's measured
budget (`PlanSource.budget_s`), before it records the plant as a ``fault`` with the last reason.
When no planner answered any try (a dependency away, not a slow or failed step) for two plants in
a row, the dependency is lost and the job ends ``failed``.

Lease: the runner renews the heartbeat lease when the plan source answers and while its own
device steps make progress, never while it waits for a plan, so a plan source that goes quiet
lets the lease expire (feed hold, reported by the service); while it waits, the lease period is
the source's budget when that is longer (`HeartbeatLease.stretched`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Literal, TypeVar

import numpy as np

from services.motion.errors import GripperFault, MotionHeld
from services.motion.gantry import GantryController
from services.motion.gripper import Gripper, GripResult
from services.motion.lease import HeartbeatLease
from services.motion.needle import Needle
from services.motion.plan_source import PlanSource
from services.motion.records import CycleOutcome, CycleRecord, JobRecord
from shared.errors import BadInput, DependencyUnavailable, DeviceNotConnected, LeafGraspError, UnsafeCommand
from shared.machine import kinematics as kin
from shared.machine.bed import BedPlant
from shared.machine.envelope import PlantEnvelope
from shared.machine.limits import MachinePose, WorkspaceLimits
from shared.plan import GraspPlan
from shared.scene import CameraPose

__all__ = [
    "RunnerConfig",
    "DeviceGate",
    "JobAborted",
    "CycleTracker",
    "JobRunner",
    "imaging_pose",
    "camera_pose_message",
]

log = logging.getLogger(__name__)

# How much longer than a plan try's budget the lease waits before it calls the planner side silent.
_LEASE_SLACK, _LEASE_SLACK_MIN_S = 0.1, 2.0

T = TypeVar("T")

@dataclass(frozen=True)
class RunnerConfig:
    calibration: kin.MotionCalibration
    bed: Mapping[str, BedPlant]
    limits: WorkspaceLimits = field(default_factory=WorkspaceLimits)
    gantry_id: str = "g1"
    imaging_height_m: float = kin.DEFAULT_IMAGING_HEIGHT_M
    approach_height_m: float = 0.08
    grasp_depth_m: float = 0.006
    travel_feed_mm_per_min: float = 15000.0
    approach_feed_mm_per_min: float = 6000.0
    descent_feed_mm_per_min: float = 2000.0
    retract_feed_mm_per_min: float = 4000.0
    needle_depth_mm: float = 3.0
    needle_dwell_s: float = 0.3
    max_held_shortfall_ticks: int = 200
    home_timeout_s: float = 120.0
    move_timeout_s: float = 120.0
    envelope: PlantEnvelope = field(default_factory=PlantEnvelope)
    plan_attempts: int = 3  # tries per cycle for a failed capture or plan
    retry_backoff_s: float = 0.5  # before the second try; doubled before each later one


class JobAborted(LeafGraspError):
    """The job cannot go on; its reason is the job's."""

    code = "job_aborted"


class DeviceGate:
    """Checked in the worker thread right before every device call the runner makes: once
    closed (e-stop, lease expiry) nothing queued behind the stop reaches a device."""

    def __init__(self) -> None:
        self._closed = threading.Event()
        self.reason = ""

    def close(self, reason: str) -> None:
        self.reason = reason
        self._closed.set()

    def open(self) -> None:
        self._closed.clear()
        self.reason = ""

    @property
    def is_closed(self) -> bool:
        return self._closed.is_set()

    def check(self) -> None:
        if self._closed.is_set():
            raise MotionHeld(f"motion stopped: {self.reason}")


def imaging_pose(cal: kin.MotionCalibration, plant: BedPlant, height_m: float) -> MachinePose:
    """The machine pose that puts the camera `height_m` above the plant's soil centre (yaw 0)."""
    return kin.imaging_pose(cal, plant.x_m, plant.y_m, plant.z_m, height_m)


def camera_pose_message(cal: kin.MotionCalibration, machine: MachinePose) -> CameraPose:
    """The camera's gantry-frame pose at `machine` as the message type (R = Rz·Ry·Rx)."""
    pose = kin.camera_pose_in_gantry(cal, machine)
    r = pose[:3, :3]
    pitch = math.asin(max(-1.0, min(1.0, -float(r[2, 0]))))
    if abs(r[2, 0]) < 1.0 - 1e-9:
        roll, yaw = math.atan2(r[2, 1], r[2, 2]), math.atan2(r[1, 0], r[0, 0])
    else:
        roll, yaw = 0.0, math.atan2(-r[0, 1], r[1, 1])
    t = pose[:3, 3]
    return CameraPose(
        x_m=float(t[0]),
        y_m=float(t[1]),
        z_m=float(t[2]),
        roll_deg=math.degrees(roll),
        pitch_deg=math.degrees(pitch),
        yaw_deg=math.degrees(yaw),
    )


@dataclass
class CycleTracker:
    """The cycle in progress, readable by the job queue when it aborts the job mid-cycle."""

    plant_id: str
    cycle_id: str
    started_at: datetime
    started: float
    plan_id: str | None = None
    point_gantry_m: tuple[float, float, float] | None = None
    steps_s: dict[str, float] = field(default_factory=dict)
    unavailable: bool = False  # no plan because no planner answered any try (a dependency away)

    def record(self, outcome: CycleOutcome, reason: str, **extra: object) -> CycleRecord:
        return CycleRecord(
            plant_id=self.plant_id,
            outcome=outcome,
            reason=reason,
            plan_id=self.plan_id,
            grasp_point_gantry_m=self.point_gantry_m,
            duration_s=round(time.monotonic() - self.started, 4),
            cycle_id=self.cycle_id,
            started_at=self.started_at,
            steps_s=dict(self.steps_s),
            **extra,  # type: ignore[arg-type]
        )


class _PlanFailed(Exception):
    """One planning try failed in a way a later try may not (a timeout, a dependency away)."""

    def __init__(self, reason: str, *, unavailable: bool) -> None:
        super().__init__(reason)
        self.reason = reason
        self.unavailable = unavailable  # nobody answered at all (DependencyUnavailable, not connected)


class _CycleFault(Exception):
    """This plant's cycle ends as a fault; the machine is safe and the job goes on."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class JobRunner:
    """Runs one job's cycles on the devices; the job queue supervises it (lease, e-stop, cancel).

    Device calls are the drivers' blocking ones, each run in a worker thread behind the gate."""

    def __init__(
        self,
        config: RunnerConfig,
        gantry: GantryController,
        gripper: Gripper,
        needle: Needle,
        plan_source: PlanSource | None,
        gate: DeviceGate,
    ) -> None:
        self.config = config
        self.gantry = gantry
        self.gripper = gripper
        self.needle = needle
        self.plan_source = plan_source
        self.gate = gate
        self.current: CycleTracker | None = None

    # ---- device calls: gated, in worker threads, renewing the lease while they progress ----

    async def _device(self, lease: HeartbeatLease, fn: Callable[[], T]) -> T:
        def gated() -> T:
            self.gate.check()
            return fn()

        renewer = asyncio.create_task(self._renew_while(lease), name="job-lease-renewer")
        try:
            return await asyncio.to_thread(gated)
        finally:
            renewer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await renewer

    async def _renew_while(self, lease: HeartbeatLease) -> None:
        # The runner is alive and a device step is in progress (the gantry reports fresh
        # status): that is progress, so keep the lease. Waiting for a plan renews nothing.
        period = max(0.01, lease.period_s / 4)
        while True:
            await asyncio.sleep(period)
            if lease.expired:
                return
            status = self.gantry.status()
            if status.connected and status.age_s < lease.period_s:
                with contextlib.suppress(LeafGraspError):
                    lease.renew()

    # ---- the job ---------------------------------------------------------------------------

    async def run(
        self,
        job: JobRecord,
        lease: HeartbeatLease,
        on_cycle: Callable[[CycleRecord], Awaitable[None]],
        cancel: asyncio.Event,
    ) -> Literal["done", "cancelled"]:
        """Every remaining plant of `job` gets a cycle (appended via `on_cycle`); raises
        `JobAborted` when the job cannot go on."""
        cfg = self.config
        gantry, gripper = self.gantry, self.gripper
        done_plants = len(job.cycles)
        try:
            if not gantry.status().homed:
                log.info("job %s: homing", job.job_id)
                await self._device(lease, lambda: gantry.home(timeout_s=cfg.home_timeout_s))
            await self._device(lease, gripper.open_fingers)
        except LeafGraspError as exc:
            raise JobAborted(f"could not prepare the machine: {exc.message}") from exc
        lease.renew()
        unavailable_before: str | None = None
        for index, plant_id in enumerate(job.plants[done_plants:], start=done_plants):
            if cancel.is_set():
                return "cancelled"
            cycle_id = f"{job.job_id}-{index + 1:03d}"
            tracker = self.current = CycleTracker(plant_id, cycle_id, datetime.now(UTC), time.monotonic())
            record = await self._cycle(job, plant_id, lease, cancel)
            self.current = None
            if record is None:
                return "cancelled"
            await on_cycle(record)
            # One plant without an answer is a fault; a second in a row is a lost dependency.
            if tracker.unavailable and unavailable_before is not None:
                raise JobAborted(f"lost dependency: no planner answered for {unavailable_before} and {plant_id}: "
                                 f"{record.reason}")
            unavailable_before = plant_id if tracker.unavailable else None
        with contextlib.suppress(LeafGraspError):
            await self._park(lease)
        return "done"

    async def _park(self, lease: HeartbeatLease) -> None:
        """Clear of the plants: up to the imaging height where the job ended."""
        status = self.gantry.status()
        z = self._travel_z(status.position)
        if status.position.get("Z", z) < z - 1e-6:
            await self._device(
                lease,
                lambda: self.gantry.move_to(
                    {"Z": z}, feed_mm_per_min=self.config.retract_feed_mm_per_min, timeout_s=self.config.move_timeout_s
                ),
            )

    def _travel_z(self, position: Mapping[str, float]) -> float:
        heights = [imaging_pose(self.config.calibration, p, self.config.imaging_height_m).z_mm for p in self.config.bed.values()]
        return max([position.get("Z", 0.0), *heights]) if heights else position.get("Z", 0.0)

    async def _cycle(
        self, job: JobRecord, plant_id: str, lease: HeartbeatLease, cancel: asyncio.Event
    ) -> CycleRecord | None:
        cfg = self.config
        tracker = self.current
        assert tracker is not None
        plant = cfg.bed[plant_id]
        gantry = self.gantry
        step_started = time.monotonic()

        def step(name: str) -> None:
            nonlocal step_started
            now = time.monotonic()
            tracker.steps_s[name] = round(now - step_started, 4)
            step_started = now

        # 1. camera to the imaging pose (up, across, down)
        imaging = imaging_pose(cfg.calibration, plant, cfg.imaging_height_m)
        problems = cfg.limits.violations(imaging.axes())
        if problems:
            return tracker.record("fault", "imaging pose outside workspace limits: " + "; ".join(problems))
        log.info("cycle %s plant %s: travel to imaging pose", tracker.cycle_id, plant_id)
        position = gantry.status().position
        travel_z = max(self._travel_z(position), imaging.z_mm)
        path: list[MachinePose | Mapping[str, float]] = [
            {"Z": travel_z},
            MachinePose(imaging.x_mm, imaging.y_mm, travel_z),
            imaging,
        ]
        await self._gantry_path(lease, path, cfg.travel_feed_mm_per_min)
        step("travel")

        # 2. plan at this pose
        camera_pose = camera_pose_message(cfg.calibration, imaging)
        log.info("cycle %s plant %s: asking for a plan", tracker.cycle_id, plant_id)
        planned = await self._plan_with_retries(tracker, plant_id, camera_pose, lease, cancel)
        if planned is None:
            return None
        step("plan")
        if isinstance(planned, str):
            return tracker.record("fault", planned)
        plan = planned
        tracker.plan_id = plan.plan_id or None
        if plan.status == "no_target":
            return tracker.record("no_target", plan.reason or "planner found no graspable leaf", leaf_id=plan.leaf_id)
        assert plan.grasp is not None

        # 3. plan → gantry targets, limits
        grasp = plan.grasp
        cam = kin.camera_pose_in_gantry(cfg.calibration, imaging)
        point_g = kin.transform_point(cam, grasp.point_m)
        tracker.point_gantry_m = (float(point_g[0]), float(point_g[1]), float(point_g[2]))
        # Aim the fingertips `grasp_depth_m` below the surface point (gantry −Z) so the leaf
        # sits inside the finger slot; expressed as a camera-frame offset for grasp_targets.
        lowered = np.asarray(grasp.point_m) + cam[:3, :3].T @ np.array([0.0, 0.0, -cfg.grasp_depth_m])
        try:
            targets = kin.grasp_targets(
                cfg.calibration,
                lowered,
                cam,
                grasp.leaf_axis_rad,
                approach_height_m=cfg.approach_height_m,
                limits=cfg.limits,
            )
        except (UnsafeCommand, BadInput) as exc:
            return tracker.record("fault", f"grasp unreachable: {exc.message}", leaf_id=plan.leaf_id)
        outside = cfg.envelope.violations(plant, tracker.point_gantry_m)
        if outside:
            # Refused, never clamped: a point outside its plant's envelope is a plan of something else.
            log.error("cycle %s plant %s: plan %s refused: %s", tracker.cycle_id, plant_id, plan.plan_id,
                      "; ".join(outside))
            return tracker.record(
                "fault", "plan refused: grasp point outside the plant's envelope: " + "; ".join(outside),
                leaf_id=plan.leaf_id,
            )
        step("targets")

        # 4. pre-grasp → descent → close → needle → open → retract
        grasp_started = time.monotonic()
        log.info(
            "cycle %s plant %s: grasp at %s m, yaw %.1f°",
            tracker.cycle_id, plant_id, [round(v, 4) for v in tracker.point_gantry_m], targets.yaw_deg,
        )
        pre = targets.pre_grasp
        await self._gantry_path(
            lease, [MachinePose(pre.x_mm, pre.y_mm, imaging.z_mm, pre.a_deg), pre], cfg.approach_feed_mm_per_min
        )
        step("pre_grasp")
        await self._gantry_path(lease, [targets.grasp], cfg.descent_feed_mm_per_min)
        step("descent")
        extra: dict[str, object] = {"yaw_deg": round(targets.yaw_deg, 3), "leaf_id": plan.leaf_id}
        outcome: CycleOutcome
        try:
            grip: GripResult = await self._device(lease, self.gripper.close_fingers)
        except GripperFault as exc:
            step("close")
            await self._recover(lease, pre)
            return tracker.record("fault", f"gripper: {exc.message}", **extra)
        except LeafGraspError as exc:
            raise JobAborted(f"gripper failed while closing: {exc.message}") from exc
        step("close")
        extra.update(
            gripper_position_ticks=grip.position_ticks,
            gripper_current_ma=round(grip.current_ma, 2),
            gripper_shortfall_ticks=grip.shortfall_ticks,
        )
        if grip.held and grip.shortfall_ticks > cfg.max_held_shortfall_ticks:
            outcome = "empty"
            reason = (
                f"fingers stalled {grip.shortfall_ticks} ticks short of closed (a leaf stops within "
                f"{cfg.max_held_shortfall_ticks}): thicker than a leaf, a stem in the slot? needle not fired"
            )
        elif grip.held:
            try:
                await self._device(
                    lease, lambda: self.needle.sample(cfg.needle_depth_mm, cfg.needle_dwell_s)
                )
            except (UnsafeCommand, BadInput) as exc:
                step("needle")
                await self._recover(lease, pre)
                return tracker.record("fault", f"needle refused: {exc.message}", **extra)
            except LeafGraspError as exc:
                raise JobAborted(f"needle failed: {exc.message}") from exc
            step("needle")
            outcome = "sampled"
            reason = (
                f"leaf held ({grip.shortfall_ticks} ticks short of closed at {grip.current_ma:.0f} mA); "
                f"needle {cfg.needle_depth_mm:g} mm, dwell {cfg.needle_dwell_s:g} s"
            )
        else:
            outcome = "empty"
            reason = "fingers closed fully: no leaf between them"
        await self._recover(lease, pre)
        extra["grasp_cycle_s"] = round(time.monotonic() - grasp_started, 4)
        return tracker.record(outcome, reason, **extra)

    async def _recover(self, lease: HeartbeatLease, pre: MachinePose) -> None:
        """Open the fingers and retract vertically to the pre-grasp pose."""
        tracker = self.current
        t0 = time.monotonic()
        try:
            await self._device(lease, self.gripper.open_fingers)
        except LeafGraspError as exc:
            raise JobAborted(f"gripper did not open: {exc.message}") from exc
        t1 = time.monotonic()
        await self._gantry_path(lease, [pre], self.config.retract_feed_mm_per_min)
        if tracker is not None:
            tracker.steps_s["open"] = round(t1 - t0, 4)
            tracker.steps_s["retract"] = round(time.monotonic() - t1, 4)

    async def _gantry_path(
        self, lease: HeartbeatLease, path: Sequence[MachinePose | Mapping[str, float]], feed: float
    ) -> None:
        gantry = self.gantry
        timeout = self.config.move_timeout_s

        def go() -> None:
            gantry.move_path(path, feed_mm_per_min=feed, timeout_s=timeout)
            self.gate.check()
            gantry.wait_idle(timeout_s=timeout)

        try:
            await self._device(lease, go)
        except LeafGraspError as exc:
            raise JobAborted(f"gantry: {exc.message}") from exc

    async def _plan_with_retries(
        self, tracker: CycleTracker, plant_id: str, camera_pose: CameraPose, lease: HeartbeatLease,
        cancel: asyncio.Event,
    ) -> GraspPlan | str | None:
        """A usable plan (ok with a grasp, or no_target); else the reason the cycle is a fault after
        its tries; None when the job was cancelled meanwhile."""
        if self.plan_source is None:
            raise JobAborted("no plan source configured (lost dependency)")
        cfg = self.config
        attempts = max(1, cfg.plan_attempts)
        failures: list[str] = []
        unavailable = True
        for attempt in range(1, attempts + 1):
            budget_s = self.plan_source.budget_s()
            t0 = time.monotonic()
            log.info("cycle %s plant %s: asking for a plan (try %d of %d, budget %s)", tracker.cycle_id, plant_id,
                     attempt, attempts, "the lease period" if budget_s is None else f"{budget_s:.3g} s")
            try:
                # The source ends its try at its own budget, measured from its own start: the lease
                # must outlast that (a source that overruns it is silent and still trips the
                # lease), not race it — the fault matrix saw the lease expire 0.000 s late, as the
                # source gave up at the same instant, and the cycle's `fault` became a failed job.
                stretch_s = None if budget_s is None else budget_s + max(_LEASE_SLACK_MIN_S, _LEASE_SLACK * budget_s)
                with lease.stretched(stretch_s):
                    plan = await self._ask_plan(tracker.cycle_id, plant_id, camera_pose, cancel)
            except _PlanFailed as exc:
                reason = exc.reason
                unavailable = unavailable and exc.unavailable
            else:
                if plan is None:
                    return None
                lease.renew()  # the planner side answered
                if plan.status == "no_target" or (plan.status != "error" and plan.grasp is not None):
                    return plan
                reason = f"planner error: {plan.error or plan.reason or 'no grasp in an ok plan'}"
                unavailable = False
            lease.renew()  # it answered, with a failure: not silent
            failures.append(reason)
            tracker.steps_s[f"plan_try_{attempt}"] = round(time.monotonic() - t0, 4)
            if attempt == attempts:
                break
            backoff_s = cfg.retry_backoff_s * 2 ** (attempt - 1)
            log.warning("cycle %s plant %s: try %d failed (%s); again in %.2g s", tracker.cycle_id, plant_id,
                        attempt, reason, backoff_s)
            with lease.stretched(lease.period_s + backoff_s), contextlib.suppress(TimeoutError):
                async with asyncio.timeout(backoff_s):  # the runner itself is alive: the lease holds
                    await cancel.wait()
            if cancel.is_set():
                return None
        log.error("cycle %s plant %s: no plan after %d tries: %s", tracker.cycle_id, plant_id, attempts, failures[-1])
        tracker.unavailable = unavailable
        return f"no plan after {attempts} tries: {failures[-1]}" + (
            f" (earlier: {'; '.join(failures[:-1])})" if len(failures) > 1 else "")

    async def _ask_plan(
        self, cycle_id: str, plant_id: str, camera_pose: CameraPose, cancel: asyncio.Event
    ) -> GraspPlan | None:
        assert self.plan_source is not None
        planning = asyncio.create_task(
            self.plan_source.plan(cycle_id=cycle_id, plant_id=plant_id, camera_pose=camera_pose),
            name=f"plan-{cycle_id}",
        )
        cancelled = asyncio.create_task(cancel.wait(), name=f"cancel-watch-{cycle_id}")
        try:
            await asyncio.wait({planning, cancelled}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            cancelled.cancel()
            if not planning.done():
                planning.cancel()
        if not planning.done() or planning.cancelled():
            return None
        exc = planning.exception()
        if isinstance(exc, LeafGraspError):  # a failed step (timeout, dependency away): retried
            unavailable = isinstance(exc, DependencyUnavailable | DeviceNotConnected)
            raise _PlanFailed(f"plan source failed: {exc.message}", unavailable=unavailable) from exc
        if exc is not None:  # not a failure the source knows: a bug, not something a retry fixes
            raise JobAborted(f"plan source failed: {type(exc).__name__}: {exc}") from exc
        plan = planning.result()
        if not isinstance(plan, GraspPlan):
            raise JobAborted(f"plan source returned {type(plan).__name__}, not a GraspPlan")
        if plan.plant_id != plant_id or plan.cycle_id != cycle_id:
            # A plan must say which cycle and plant it is for: one that does not (or names
            # another) could be a stale or misrouted answer, and is refused.
            raise JobAborted(
                f"plan refused: it is for cycle {plan.cycle_id} / plant {plan.plant_id}, "
                f"asked for {cycle_id} / {plant_id}"
            )
        return plan

