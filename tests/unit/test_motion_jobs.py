"""The job runner and motion service over real ptys: the grblHAL and XM430 emulators of a sim twin,
outcomes decided by the plants' true geometry, and a stub PlanSource with fixed plans."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
import uuid
from collections.abc import AsyncIterator, Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from services.motion.config import MotionSettings
from services.motion.job_store import JobStore
from services.motion.plan_source import PlanSource
from services.motion.records import JobRecord
from services.motion.service import MotionService
from services.sim.app import SimTwin
from services.sim.config import SimSettings
from services.sim.outcome import find_target, tool_pose_local
from shared.errors import BadInput, Conflict, DependencyUnavailable, DeviceTimeout
from shared.machine import kinematics as kin
from shared.plan import Grasp, GraspPlan, GraspScores
from shared.protocols.grbl import FEED_HOLD, STATUS_QUERY, MachineState
from shared.scene import CameraPose
from tests.support.wait import async_wait_for

pytestmark = pytest.mark.anyio

PlanFn = Callable[[str, str, CameraPose], GraspPlan]

# Fast machine for tests: 2 m/s moves, quick servo, no needle dwell.
FAST: dict[str, object] = dict(
    gantry_banner_wait_s=0.05,
    gripper_reply_timeout_s=0.25,  # a loaded shared machine can stall the servo emulator's thread
    max_feed_mm_per_min=120000.0,
    travel_feed_mm_per_min=120000.0,
    approach_feed_mm_per_min=120000.0,
    descent_feed_mm_per_min=60000.0,
    retract_feed_mm_per_min=120000.0,
    needle_dwell_s=0.0,
    lease_period_s=5.0,
    plan_source="none",
    zenoh_connect="",
)


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


def sim_settings(data_dir: Path) -> SimSettings:
    return SimSettings(
        data_dir=data_dir,
        homing_duration_s=0.05,
        gantry_max_rate_mm_per_min=120000.0,
        gripper_speed_ticks_per_s=20000.0,
        render_scale=0.5,
        read_ahead=False,  # a worker process per twin; tested on its own (test_sim_render_cache.py)
    )


@pytest.fixture
def twin(tmp_path: Path) -> Iterator[SimTwin]:
    with SimTwin(sim_settings(tmp_path)) as sim:
        sim.world.warm()
        yield sim


@contextlib.asynccontextmanager
async def motion_service(
    data_dir: Path, plan_source: PlanSource | None, **overrides: object
) -> AsyncIterator[MotionService]:
    settings = MotionSettings(data_dir=data_dir, **{**FAST, **overrides})  # type: ignore[arg-type]
    svc = MotionService(settings, plan_source=plan_source)
    await svc.start(wait_connected_s=10.0)
    try:
        yield svc
    finally:
        await svc.stop()


# ---- stub plan sources -------------------------------------------------------------------


class FixedPlans(PlanSource):
    """A fake that answers each plant with a fixed plan (built at the camera pose it is given)."""

    name = "fixed"

    def __init__(self, plans: dict[str, PlanFn]) -> None:
        self.plans = plans
        self.calls: list[tuple[str, str, CameraPose]] = []
        self.asked = asyncio.Event()

    async def plan(self, *, cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
        self.calls.append((cycle_id, plant_id, camera_pose))
        self.asked.set()
        return self.plans[plant_id](cycle_id, plant_id, camera_pose)


class HangingPlans(FixedPlans):
    """A plan source that goes quiet: it never answers."""

    def __init__(self) -> None:
        super().__init__({})

    async def plan(self, *, cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
        self.calls.append((cycle_id, plant_id, camera_pose))
        self.asked.set()
        await asyncio.Event().wait()
        raise AssertionError("unreachable")


def grasp_plan_at(point_g: np.ndarray, closing_dir_g: np.ndarray) -> PlanFn:
    """A plan whose grasp point is `point_g` (gantry frame) with the midrib ⟂ `closing_dir_g`,
    expressed in the camera frame of whatever pose the runner images from."""

    def make(cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
        cam = kin.as_pose_matrix(camera_pose)
        rot, t = cam[:3, :3], cam[:3, 3]
        p_cam = rot.T @ (np.asarray(point_g) - t)
        midrib_g = np.array([-closing_dir_g[1], closing_dir_g[0], 0.0])
        d_cam = rot.T @ midrib_g
        return GraspPlan(
            scene=cycle_id,
            plan_id=uuid.uuid4().hex[:16],
            cycle_id=cycle_id,
            plant_id=plant_id,
            status="ok",
            leaf_id=1,
            grasp=Grasp(
                pixel=(0.0, 0.0),
                point_m=(float(p_cam[0]), float(p_cam[1]), float(p_cam[2])),
                approach=(0.0, 0.0, 1.0),
                score=0.9,
                scores=GraspScores(geometric=0.9),
                leaf_axis_rad=math.atan2(float(d_cam[1]), float(d_cam[0])),
            ),
        )

    return make


def world_plan(twin: SimTwin, plant_id: str, kind: str) -> tuple[PlanFn, np.ndarray]:
    """A plan at a ground-truth target of the twin's world ('held', 'air', 'edge' or 'stem')."""
    plant = twin.greenhouse.plant(plant_id)
    target = find_target(plant, twin.world.surfaces_for(plant), kind)  # type: ignore[arg-type]
    surface, closing = np.asarray(target.surface_point_local_m), np.asarray(target.closing_dir_local)
    assert target.tool_pose_local()[:3, 3] == pytest.approx(tool_pose_local(surface, closing, 0.006)[:3, 3])
    point_g = surface + plant.origin_m
    return grasp_plan_at(point_g, closing), point_g


def no_target(cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
    return GraspPlan(scene=cycle_id, plan_id="nt-" + cycle_id, cycle_id=cycle_id, plant_id=plant_id,
                     status="no_target", reason="no leaf of at least 4 cm² with enough depth")


def unreachable(cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
    plan = grasp_plan_at(np.array([camera_pose.x_m, camera_pose.y_m, -0.8]), np.array([1.0, 0.0, 0.0]))
    return plan(cycle_id, plant_id, camera_pose)


# ---- tests ---------------------------------------------------------------------------------


@pytest.mark.slow  # five whole grasp cycles in the simulated world
async def test_job_outcomes_are_decided_by_the_world(twin: SimTwin, tmp_path: Path) -> None:
    held, held_point = world_plan(twin, "A01", "held")
    air, _ = world_plan(twin, "A02", "air")
    stem, _ = world_plan(twin, "B01", "stem")
    source = FixedPlans({"A01": held, "A02": air, "A03": no_target, "A04": unreachable, "B01": stem})
    async with motion_service(tmp_path, source) as svc:
        job, created = await svc.jobs.submit(["A01", "A02", "A03", "A04", "B01"])
        assert created and job.status == "queued"
        done = await svc.jobs.wait(job.job_id, 60.0)
        outcomes = svc.memory_sink.outcomes
        state = svc.state()
    assert done.status == "done", done.reason
    assert [c.outcome for c in done.cycles] == ["sampled", "empty", "no_target", "fault", "empty"]
    sampled, empty_air, nt, fault, empty_stem = done.cycles
    assert sampled.grasp_point_gantry_m == pytest.approx(tuple(held_point), abs=1e-6)
    assert sampled.gripper_shortfall_ticks is not None and 25 < sampled.gripper_shortfall_ticks <= 200
    assert sampled.grasp_cycle_s is not None and {"pre_grasp", "descent", "close", "needle", "open", "retract"} <= set(
        sampled.steps_s
    )
    assert empty_air.reason == "fingers closed fully: no leaf between them"
    assert nt.reason.startswith("no leaf") and nt.plan_id == "nt-" + nt.cycle_id
    assert fault.reason.startswith("grasp unreachable") and "outside workspace limits" in fault.reason
    assert "thicker than a leaf" in empty_stem.reason
    # The world saw three closes, one per physical grasp, and judged them from geometry.
    attempts = twin.world.attempts()
    assert [(a.plant_id, a.outcome) for a in attempts] == [("A01", "held"), ("A02", "empty"), ("B01", "stem")]
    # One GraspOutcome per cycle, in memory and in the JSONL log.
    assert [o.outcome for o in outcomes] == ["held", "empty", "no_target", "fault", "empty"]
    assert [o.cycle_id for o in outcomes] == [c.cycle_id for c in done.cycles]
    lines = (tmp_path / "motion" / "outcomes.jsonl").read_text().splitlines()
    assert [json.loads(line)["outcome"] for line in lines] == ["held", "empty", "no_target", "fault", "empty"]
    # Each plant was planned from its own imaging pose: camera 0.5 m above the soil, looking down.
    for (_, plant_id, pose), cycle in zip(source.calls, done.cycles, strict=True):
        plant = twin.greenhouse.plant(plant_id)
        assert (pose.x_m, pose.y_m, pose.z_m) == pytest.approx((plant.x_m, plant.y_m, plant.z_m + 0.5), abs=1e-9)
        assert cycle.plant_id == plant_id
    # Parked clear of the plants, needle retracted, nothing latched.
    assert state.position_mm["U"] == pytest.approx(0.0) and state.position_mm["Z"] >= 449.0
    assert not state.estopped


async def test_plan_source_that_goes_quiet_lets_the_lease_expire(twin: SimTwin, tmp_path: Path) -> None:
    source = HangingPlans()
    async with motion_service(tmp_path, source, lease_period_s=0.6) as svc:
        job, _ = await svc.jobs.submit(["A02", "A03"])
        await asyncio.wait_for(source.asked.wait(), 10.0)
        asked_at = time.monotonic()
        failed = await svc.jobs.wait(job.job_id, 10.0)
        assert time.monotonic() - asked_at < 3.0
        assert failed.status == "failed"
        assert failed.reason is not None and "lease expired" in failed.reason
        # The interrupted cycle is on record, as a fault with the reason.
        assert [c.outcome for c in failed.cycles] == ["fault"]
        assert "lease expired" in failed.cycles[0].reason
        assert [o.outcome for o in svc.memory_sink.outcomes] == ["fault"]
        # The gantry got a feed hold and stays held; the service is latched.
        assert FEED_HOLD[0] in twin.gantry.snapshot_stats().realtime_at
        assert twin.gantry.state == MachineState.HOLD
        assert svc.latch is not None and svc.latch.kind == "lease_expired"
        with pytest.raises(Conflict) as refused:
            await svc.jobs.submit(["A01"])
        assert refused.value.code == "estopped"
        state = await svc.reset()
        assert not state.estopped and not state.homed  # a reset drops the held motion and homing
        await async_wait_for(lambda: twin.gantry.state != MachineState.HOLD, what="gantry out of hold")


async def test_estop_mid_job_holds_the_gantry_and_drops_torque_fast(twin: SimTwin, tmp_path: Path) -> None:
    held, _ = world_plan(twin, "A04", "held")
    source = FixedPlans({"A04": held, "A01": held})
    # A slow travel so that the e-stop lands while the gantry moves.
    async with motion_service(tmp_path, source, travel_feed_mm_per_min=6000.0) as svc:
        job, _ = await svc.jobs.submit(["A04"])
        queued, _ = await svc.jobs.submit(["A01"])
        # The job's own travel: the emulator may still be in RUN from before the job took over.
        await async_wait_for(
            lambda: svc.jobs.job_running and twin.gantry.state == MachineState.RUN, what="the job's gantry travelling"
        )
        holds_before = len(twin.gantry.snapshot_stats().realtime_at.get(FEED_HOLD[0], []))
        offs_before = len(twin.servo.torque_off_at)
        called = time.monotonic()
        result = await svc.estop("test e-stop")
        assert result.errors == [] and result.job_id == job.job_id
        await async_wait_for(lambda: len(twin.servo.torque_off_at) > offs_before, 1.0, "torque off at the servo")
        stats = twin.gantry.snapshot_stats()
        hold_at = stats.realtime_at[FEED_HOLD[0]][holds_before]
        assert hold_at - called < 0.100
        assert twin.servo.torque_off_at[offs_before] - called < 0.100
        failed = await svc.jobs.wait(job.job_id, 10.0)
        assert failed.status == "failed" and failed.reason is not None and "e-stop" in failed.reason
        assert [c.outcome for c in failed.cycles] == ["fault"]
        behind = await svc.jobs.get(queued.job_id)
        assert behind.status == "failed" and "e-stop" in (behind.reason or "")
        await async_wait_for(lambda: twin.gantry.state == MachineState.HOLD, 2.0, "gantry held")
        position, held_at = twin.gantry.position(), time.monotonic()

        def reports_while_held() -> int:  # the driver's status polls the emulator answered since
            return sum(t > held_at for t in twin.gantry.snapshot_stats().realtime_at.get(STATUS_QUERY[0], []))

        await async_wait_for(lambda: reports_while_held() >= 2, 5.0, "two status reports while held")
        assert twin.gantry.position() == position  # it stays where it stopped
        assert twin.servo.read_field("torque_enable") == 0
        assert svc.state().estopped
        with pytest.raises(Conflict):
            await svc.jog({"X": 10.0}, relative=True, feed_mm_per_min=1000.0)
        await svc.reset()
        assert twin.servo.read_field("torque_enable") == 1


async def test_unknown_plant_idempotency_cancel_and_restart(twin: SimTwin, tmp_path: Path) -> None:
    source = FixedPlans({"A03": no_target})
    async with motion_service(tmp_path, source) as svc:
        with pytest.raises(BadInput) as unknown:
            await svc.jobs.submit(["A01", "Z99"])
        assert unknown.value.code == "unknown_plant" and "Z99" in unknown.value.message
        job, created = await svc.jobs.submit(["A03"], idempotency_key="key-1")
        again, created_again = await svc.jobs.submit(["A03"], idempotency_key="key-1")
        assert created and not created_again and again.job_id == job.job_id
        with pytest.raises(Conflict) as clash:
            await svc.jobs.submit(["A03", "A03"], idempotency_key="key-1")
        assert clash.value.code == "idempotency_conflict"
        done = await svc.jobs.wait(job.job_id, 20.0)
        assert done.status == "done" and [c.outcome for c in done.cycles] == ["no_target"]
    # A restarted service still knows the job and the key.
    async with motion_service(tmp_path, source) as svc:
        assert (await svc.jobs.get(job.job_id)).status == "done"
        replay, created = await svc.jobs.submit(["A03"], idempotency_key="key-1")
        assert replay.job_id == job.job_id and not created


async def test_cancel_a_queued_job_and_a_running_one(twin: SimTwin, tmp_path: Path) -> None:
    source = HangingPlans()
    async with motion_service(tmp_path, source) as svc:
        running, _ = await svc.jobs.submit(["A01", "A02"])
        await asyncio.wait_for(source.asked.wait(), 10.0)
        queued, _ = await svc.jobs.submit(["A01"])
        assert (await svc.jobs.cancel(queued.job_id)).status == "cancelled"  # at once
        await svc.jobs.cancel(running.job_id)
        cancelled = await svc.jobs.wait(running.job_id, 5.0)
        assert cancelled.status == "cancelled" and cancelled.cycles == []
        assert cancelled.reason == "cancelled by request"
        # A cancel is not an e-stop: nothing latched, the gantry not held.
        assert svc.latch is None and twin.gantry.state != MachineState.HOLD
        assert (await svc.jobs.cancel(queued.job_id)).status == "cancelled"  # idempotent
        assert len(source.calls) == 1


def test_jobs_left_unfinished_by_a_crash_are_failed_at_start(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite")

    running = JobRecord(job_id="j1", status="running", plants=["A01"], created_at=datetime.now(UTC))
    finished = JobRecord(job_id="j2", status="done", plants=["A01"], created_at=datetime.now(UTC))
    store.insert(running, idempotency_key="k", body_hash="h")
    store.insert(finished)
    assert store.fail_unfinished("restarted") == ["j1"]
    store.close()
    again = JobStore(tmp_path / "jobs.sqlite")
    j1 = again.get("j1")
    assert j1 is not None and j1.status == "failed" and j1.reason == "restarted"
    assert again.by_idempotency_key("k") is not None and again.get("j2") is not None
    assert again.get("nope") is None
    with pytest.raises(Conflict):
        again.insert(running, idempotency_key="k")
    again.close()


class FlakyPlans(FixedPlans):
    """Fails as a loaded machine does: `failures[plant]` tries fail (a camera timeout raised, or an
    error plan) before the plant's fixed plan comes back."""

    def __init__(self, plans: dict[str, PlanFn], failures: dict[str, list[str]]) -> None:
        super().__init__(plans)
        self.failures = {k: list(v) for k, v in failures.items()}

    def budget_s(self) -> float:
        return 2.0

    async def plan(self, *, cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
        self.calls.append((cycle_id, plant_id, camera_pose))
        pending = self.failures.get(plant_id, [])
        if pending:
            kind = pending.pop(0)
            if kind == "timeout":
                raise DeviceTimeout("sim camera sent no frame within 2 s")
            return GraspPlan(scene=cycle_id, cycle_id=cycle_id, plant_id=plant_id, status="error",
                             error="perception failed: no valid disparity")
        return self.plans[plant_id](cycle_id, plant_id, camera_pose)


async def test_transient_planning_failures_are_retried_and_a_plant_that_still_fails_is_a_fault(
    twin: SimTwin, tmp_path: Path
) -> None:
    source = FlakyPlans(
        {"A01": no_target, "A02": no_target, "A03": no_target},
        {"A01": ["timeout", "error"], "A02": ["timeout", "error", "timeout", "error"]},
    )
    # A lease shorter than the source's budget and than the backoff: neither a try nor the wait
    # between tries may trip it while the runner is alive.
    async with motion_service(tmp_path, source, plan_attempts=3, retry_backoff_s=0.4, lease_period_s=0.6) as svc:
        job, _ = await svc.jobs.submit(["A01", "A02", "A03"])
        done = await svc.jobs.wait(job.job_id, 30.0)
    assert done.status == "done", done.reason
    assert [c.outcome for c in done.cycles] == ["no_target", "fault", "no_target"]
    assert [p for _, p, _ in source.calls] == ["A01"] * 3 + ["A02"] * 3 + ["A03"]
    retried, failed, _ = done.cycles
    assert {"plan_try_1", "plan_try_2"} <= set(retried.steps_s) and "plan_try_3" not in retried.steps_s
    assert retried.steps_s["plan"] >= 0.4 + 0.8  # the doubling backoff between the tries (the second > the lease)
    assert failed.reason.startswith("no plan after 3 tries: plan source failed: sim camera sent no frame")
    assert "perception failed: no valid disparity" in failed.reason
    assert [o.outcome for o in svc.memory_sink.outcomes] == ["no_target", "fault", "no_target"]
    assert not svc.state().estopped


async def test_no_planner_answering_for_two_plants_in_a_row_is_a_lost_dependency(twin: SimTwin, tmp_path: Path) -> None:
    class Unreachable(FixedPlans):
        async def plan(self, *, cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
            self.calls.append((cycle_id, plant_id, camera_pose))
            raise DependencyUnavailable("no reply to g1/perception/capture within 15 s")

    source = Unreachable({})
    async with motion_service(tmp_path, source, plan_attempts=2, retry_backoff_s=0.05) as svc:
        job, _ = await svc.jobs.submit(["A01", "A02", "A03"])
        failed = await svc.jobs.wait(job.job_id, 30.0)
    assert failed.status == "failed" and failed.reason is not None
    assert failed.reason.startswith("lost dependency: no planner answered for A01 and A02")
    assert [c.outcome for c in failed.cycles] == ["fault", "fault"]  # both on record, A03 never tried
    assert [p for _, p, _ in source.calls] == ["A01", "A01", "A02", "A02"]


async def test_the_job_queue_is_bounded_and_cancelled_jobs_leave_room(twin: SimTwin, tmp_path: Path) -> None:
    """At most MAX_QUEUED_JOBS wait; beyond that a submit is refused with a machine code, and
    jobs cancelled while queued never leave the (bounded) wake-up queue blocked."""
    from services.motion.job_queue import MAX_QUEUED_JOBS
    from shared.errors import Conflict

    source = HangingPlans()  # the first job runs and hangs: every later one waits in the queue
    async with motion_service(tmp_path, source) as svc:
        first, _ = await svc.jobs.submit(["A01"])
        await async_wait_for(lambda: source.calls, 10.0, "the first job to ask for a plan")
        waiting = [(await svc.jobs.submit(["A02"]))[0] for _ in range(MAX_QUEUED_JOBS)]
        with pytest.raises(Conflict) as err:
            await svc.jobs.submit(["A02"])
        assert err.value.code == "job_queue_full"
        for _round in range(2):  # cancel all, queue all again: stale ids must make room, not block
            for job in waiting:
                await svc.jobs.cancel(job.job_id)
            waiting = [(await asyncio.wait_for(svc.jobs.submit(["A02"]), 5.0))[0] for _ in range(MAX_QUEUED_JOBS)]
        assert svc.jobs._queue.qsize() <= MAX_QUEUED_JOBS + 1  # noqa: SLF001 - the bound itself
        await svc.jobs.cancel(first.job_id)
