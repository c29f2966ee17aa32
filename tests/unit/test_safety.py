"""Safety paths of the motion service over the emulators' real ptys: the e-stop with a device
gone, the e-stop during homing, reconnecting for ever, the plan envelope, full disks."""

from __future__ import annotations

import asyncio
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import serial

from services.motion.dynamixel_gripper import DynamixelGripper, DynamixelGripperConfig
from services.motion.estop import emergency_stop
from services.motion.grbl_driver import GrblConfig, GrblDriver
from services.motion.job_store import JobStore
from services.motion.outbox import OutcomeOutbox
from services.motion.records import JobRecord
from services.sim.app import SimTwin
from services.sim.grbl_emulator import GrblEmulator, GrblEmulatorConfig
from services.sim.xm430_emulator import XM430Emulator
from shared.errors import DeviceError, DeviceNotConnected, UnsafeCommand
from shared.machine.bed import BedPlant
from shared.machine.envelope import PlantEnvelope
from shared.messages import GraspOutcome
from shared.protocols.grbl import FEED_HOLD, SOFT_RESET, MachineState
from tests.support.wait import async_wait_for, wait_for
from tests.unit.test_motion_jobs import FixedPlans, grasp_plan_at, motion_service, world_plan

pytestmark = pytest.mark.anyio


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture
def twin(tmp_path: Path) -> Iterator[SimTwin]:
    from tests.unit.test_motion_jobs import sim_settings

    with SimTwin(sim_settings(tmp_path)) as sim:
        sim.world.warm()
        yield sim


# ---- the e-stop with the gripper's port gone -------------------------------------------------


def test_a_lost_gripper_port_fails_the_torque_off_fast_and_disconnects() -> None:
    """pyserial raises termios.error (not an OSError) on a pty whose other side is gone: the
    e-stop reports it, never raises it, and the gripper turns disconnected for the watch."""
    servo = XM430Emulator(initial_position_ticks=2900).start()
    gripper = DynamixelGripper(DynamixelGripperConfig(port=servo.port))
    try:
        gripper.connect()
        servo.unplug()
        report = emergency_stop(None, gripper)
        assert not report.ok and report.total_s < 0.1
        assert report.errors[0].startswith("gripper: Dynamixel bus") and "failed" in report.errors[0]
        assert not gripper.is_connected
        with pytest.raises(DeviceNotConnected):
            gripper.check_link()
    finally:
        gripper.close()
        servo.stop()


async def test_estop_with_the_gripper_unplugged_latches_stops_the_gantry_and_fails_the_jobs(
    twin: SimTwin, tmp_path: Path
) -> None:
    from tests.unit.test_motion_jobs import HangingPlans

    async with motion_service(tmp_path, HangingPlans()) as svc:
        await svc.home()
        running, _ = await svc.jobs.submit(["A01"])
        queued, _ = await svc.jobs.submit(["A02"])
        await async_wait_for(lambda: svc.jobs.job_running, what="the job running")
        twin.servo.unplug()
        result = await svc.estop("drill, gripper cable out")
        assert result.estopped and svc.latch is not None and svc.state().estopped
        by_device = {d.device: d for d in result.devices}
        assert by_device["gantry"].ok and by_device["gantry"].action == "feed hold + jog cancel"
        assert not by_device["gripper"].ok and by_device["gripper"].error
        assert any(e.startswith("gripper:") for e in result.errors)
        assert result.total_ms < 100
        await async_wait_for(lambda: FEED_HOLD[0] in twin.gantry.snapshot_stats().realtime_at, what="feed hold")
        assert (await svc.jobs.wait(running.job_id, 10.0)).status == "failed"
        assert (await svc.jobs.wait(queued.job_id, 10.0)).status == "failed"
        # The device watch notices the lost port; readiness says so while it is away.
        await async_wait_for(lambda: not svc.readiness()["gripper_serial"], what="gripper shown away")
        # A second e-stop while it is away is as good as the first.
        again = await svc.estop("again")
        assert again.estopped and {d.device for d in again.devices} == {"gantry", "gripper"}
        # Plugged back in: reconnected by itself, torque still off (the e-stop latch holds).
        twin.servo.replug()
        await async_wait_for(lambda: svc.readiness()["gripper_serial"], 15.0, what="gripper reconnected")
        assert twin.servo.read_field("torque_enable") == 0
        assert svc.state().estopped
        await svc.reset()
        assert twin.servo.read_field("torque_enable") == 1 and not svc.state().estopped


# ---- the e-stop during homing --------------------------------------------------------------


def test_the_emulator_answers_a_reset_during_homing_as_grbl_does() -> None:
    """grbl: a soft reset during the homing cycle is ALARM:6 (homing fail: reset during active
    homing), then the banner and the unlock message; the machine stays in Alarm until $H or $X."""
    emu = GrblEmulator(GrblEmulatorConfig(homing_duration_s=5.0)).start()
    ser = serial.Serial(emu.port, 115200, timeout=0.05)
    try:
        buffer = bytearray()
        ser.reset_input_buffer()
        ser.write(b"$H\n")
        wait_for(lambda: emu.state == MachineState.HOME, what="homing")
        ser.write(b"!")  # grbl ignores a feed hold while homing
        ser.write(b"?")
        wait_for(lambda: b"<Home" in _drain(ser, buffer), what="still homing after a feed hold")
        ser.write(SOFT_RESET)
        wait_for(lambda: b"to unlock]" in _drain(ser, buffer), what="banner and unlock message")
        text = bytes(buffer).decode()
        assert text.index("ALARM:6") < text.index("GrblHAL") < text.index("'$H'|'$X' to unlock")
        assert emu.state == MachineState.ALARM and not emu.homed
        ser.write(b"G0 X10\n")
        wait_for(lambda: b"error:9" in _drain(ser, buffer), what="motion refused in alarm")
        ser.write(b"$X\n")
        wait_for(lambda: emu.state == MachineState.IDLE, what="unlocked")
        assert not emu.homed
    finally:
        ser.close()
        emu.stop()


def _drain(ser: serial.Serial, into: bytearray) -> bytes:
    into += ser.read(ser.in_waiting or 1)
    return bytes(into)


async def test_estop_during_homing_soft_resets_and_requires_homing_again(twin: SimTwin, tmp_path: Path) -> None:
    twin.gantry.config.homing_duration_s = 5.0
    async with motion_service(tmp_path, None) as svc:
        homing = asyncio.create_task(svc.home())
        await async_wait_for(lambda: twin.gantry.state == MachineState.HOME, what="homing")
        result = await svc.estop("drill during homing")
        assert result.estopped and svc.state().estopped
        assert {d.device: d.action for d in result.devices}["gantry"] == "soft reset (homing)"
        assert result.total_ms < 100
        with pytest.raises(DeviceError):
            await homing
        # The controller really stopped homing: alarm, unhomed, the homing time never ran out.
        await async_wait_for(lambda: twin.gantry.state == MachineState.ALARM, what="alarm after reset")
        assert not twin.gantry.homed and 6 in twin.gantry.snapshot_stats().alarms_sent
        assert not svc.state().homed
        twin.gantry.config.homing_duration_s = 0.05
        await svc.reset()
        with pytest.raises(UnsafeCommand, match="not homed"):
            await svc.jog({"X": 100.0}, relative=False, feed_mm_per_min=3000.0)
        await svc.home()
        assert svc.state().homed and twin.gantry.homed


# ---- reconnecting for ever -----------------------------------------------------------------


def test_the_gantry_driver_reconnects_after_many_failed_attempts() -> None:
    emu = GrblEmulator(GrblEmulatorConfig(homing_duration_s=0.05)).start()
    drv = GrblDriver(
        GrblConfig(port=emu.port, banner_wait_s=0.05, reconnect_backoff_initial_s=0.01, reconnect_backoff_max_s=0.02)
    )
    try:
        drv.connect()
        emu.unplug()
        wait_for(lambda: drv.reconnect_attempt > 30, 10.0, what="many reconnect attempts (the old limit was 8)")
        assert not drv.is_connected and drv.reconnecting
        emu.replug()
        wait_for(lambda: drv.is_connected, 10.0, what="reconnected")
        assert not drv.reconnecting and not drv.status().homed
        drv.home()
        assert drv.status().homed
    finally:
        drv.close()
        emu.stop()


async def test_readiness_shows_the_gantry_away_until_it_is_back(twin: SimTwin, tmp_path: Path) -> None:
    async with motion_service(
        tmp_path, None, gantry_reconnect_backoff_initial_s=0.01, gantry_reconnect_backoff_max_s=0.05
    ) as svc:
        assert svc.readiness()["gantry_serial"]
        twin.gantry.unplug()
        await async_wait_for(lambda: not svc.readiness()["gantry_serial"], what="gantry shown away")
        await async_wait_for(lambda: svc.gantry.reconnecting and svc.gantry.reconnect_attempt > 20, 10.0,  # type: ignore[attr-defined]
                             what="still trying")
        twin.gantry.replug()
        await async_wait_for(lambda: svc.readiness()["gantry_serial"], 10.0, what="gantry back")


# ---- the plan envelope ---------------------------------------------------------------------


def test_the_envelope_is_a_cylinder_on_the_pot() -> None:
    plant = BedPlant(plant_id="A01", x_m=0.4, y_m=0.3, z_m=0.1)
    env = PlantEnvelope(xy_radius_m=0.2, min_height_above_pot_m=0.0, max_height_above_pot_m=0.4)
    assert env.violations(plant, (0.55, 0.3, 0.2)) == []
    assert "from plant A01's pot centre" in env.violations(plant, (0.61, 0.3, 0.2))[0]
    assert "at least 0 mm" in env.violations(plant, (0.4, 0.3, 0.09))[0]
    assert "at most 400 mm" in env.violations(plant, (0.4, 0.3, 0.51))[0]
    assert env.violations(plant, (float("nan"), 0.3, 0.2))
    with pytest.raises(ValueError):
        PlantEnvelope(min_height_above_pot_m=0.5, max_height_above_pot_m=0.1)


async def test_a_plan_outside_its_plants_envelope_or_for_another_cycle_is_refused(
    twin: SimTwin, tmp_path: Path
) -> None:
    held, _ = world_plan(twin, "A01", "held")
    a01 = twin.greenhouse.plant("A01")
    # Reachable, inside the workspace, but 0.45 m from the plant: halfway to its neighbour.
    beside = grasp_plan_at(a01.origin_m + np.array([0.45, 0.0, 0.15]), np.array([1.0, 0.0, 0.0]))

    def other_cycle(cycle_id: str, plant_id: str, pose: object) -> object:
        plan = held(cycle_id, plant_id, pose)  # type: ignore[arg-type]
        return plan.model_copy(update={"cycle_id": None})

    source = FixedPlans({"A01": beside, "A02": other_cycle})  # type: ignore[dict-item]
    async with motion_service(tmp_path, source) as svc:
        job, _ = await svc.jobs.submit(["A01"])
        done = await svc.jobs.wait(job.job_id, 60.0)
        assert done.status == "done" and done.cycles[0].outcome == "fault"
        assert done.cycles[0].reason.startswith("plan refused: grasp point outside the plant's envelope")
        assert "450 mm from plant A01's pot centre" in done.cycles[0].reason
        assert twin.world.attempts() == []  # the gripper never closed anywhere
        job, _ = await svc.jobs.submit(["A02"])
        failed = await svc.jobs.wait(job.job_id, 60.0)
        assert failed.status == "failed" and "plan refused: it is for cycle None" in (failed.reason or "")


# ---- full disks ----------------------------------------------------------------------------


def _fill(db: sqlite3.Connection) -> None:
    """The disk is full: SQLite may not grow the file by one more page."""
    pages = db.execute("PRAGMA page_count").fetchone()[0]
    db.execute(f"PRAGMA max_page_count = {pages}")


def _free(db: sqlite3.Connection) -> None:
    db.execute("PRAGMA max_page_count = 1073741823")


def _outcome(i: int) -> GraspOutcome:
    from datetime import UTC, datetime

    return GraspOutcome(outcome_id=f"o{i}", plan_id=f"p{i}", cycle_id=f"c{i}", gantry_id="g1", outcome="held",
                        reason="x" * 3000, at=datetime.now(UTC))


async def test_a_full_disk_keeps_outcomes_in_memory_until_they_can_be_written(tmp_path: Path) -> None:
    path = tmp_path / "outbox.sqlite3"
    db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    db.execute("PRAGMA journal_mode=WAL")
    outbox = OutcomeOutbox(path, db=db)
    await outbox.emit(_outcome(0))
    _fill(db)
    for i in range(1, 6):
        await outbox.emit(_outcome(i))
    assert not outbox.writable and "full" in (outbox.last_write_error or "")
    counts = outbox.counts()
    assert counts == {"pending": 6, "dead": 0, "unwritten": counts["unwritten"]} and counts["unwritten"] >= 4
    assert [oid for oid, _ in outbox.pending()] == [f"o{i}" for i in range(6)]  # deliverable meanwhile
    assert not outbox.flush()
    _free(db)
    assert outbox.flush() and outbox.writable
    assert outbox.counts() == {"pending": 6, "dead": 0, "unwritten": 0}
    await outbox.aclose()
    reopened = OutcomeOutbox(path)
    assert [oid for oid, _ in reopened.pending()] == [f"o{i}" for i in range(6)]  # on disk, in order
    reopened.confirm("o0")
    assert reopened.refused("o1", "bad_input: no") is False
    assert [reopened.refused("o1", "bad_input: no") for _ in range(4)] == [False, False, False, True]
    assert [oid for oid, _ in reopened.pending()] == [f"o{i}" for i in range(2, 6)]
    assert reopened.counts() == {"pending": 4, "dead": 1, "unwritten": 0}
    assert [d.outcome_id for d in reopened.dead_letters()] == ["o1"]
    assert reopened._db.execute("SELECT COUNT(*) FROM outbox WHERE outcome_id = 'o0'").fetchone()[0] == 0
    await reopened.aclose()


async def test_the_outbox_stays_unwritable_until_the_disk_takes_a_write_again(tmp_path: Path) -> None:
    path = tmp_path / "outbox.sqlite3"
    db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    outbox = OutcomeOutbox(path, db=db)
    await outbox.emit(_outcome(0))
    _fill(db)
    await outbox.emit(_outcome(1))
    await outbox.emit(_outcome(2))
    assert outbox.counts()["unwritten"] >= 1 and not outbox.writable
    outbox.confirm("o1")  # delivered from memory meanwhile: nothing is left to write
    outbox.confirm("o2")
    assert outbox.counts() == {"pending": 1, "dead": 0, "unwritten": 0}
    assert not outbox.flush() and not outbox.writable  # but a probe write says the disk is still full
    _free(db)
    assert outbox.flush() and outbox.writable
    tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert tables == {"outbox"}  # the probe was rolled back, table and all
    await outbox.aclose()


def test_a_full_disk_keeps_job_updates_in_memory_until_they_can_be_written(tmp_path: Path) -> None:
    from datetime import UTC, datetime

    path = tmp_path / "jobs.sqlite"
    db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    store = JobStore(path, db=db)
    job = JobRecord(job_id="j1", status="queued", plants=["A01"], created_at=datetime.now(UTC))
    store.insert(job)
    _fill(db)
    job.status, job.reason = "failed", "r" * 20000  # grows the row past the free pages
    store.update(job)
    assert not store.writable
    assert store.get("j1") is not None and store.get("j1").status == "failed"  # type: ignore[union-attr]
    assert [j.status for j in store.recent()] == ["failed"]
    _free(db)
    assert store.flush() and store.writable
    store.close()
    assert JobStore(path).get("j1").status == "failed"  # type: ignore[union-attr]


@pytest.mark.slow  # 3 × 40 e-stops through the real HTTP service
async def test_estop_p99_with_the_gripper_unplugged_and_during_homing(tmp_path: Path) -> None:
    from bench.estop_safety_bench import run_benchmark

    report = await run_benchmark(40, tmp_path)
    by_scenario = {r["scenario"]: r for r in report["results"]}
    assert set(by_scenario) == {"during homing", "gripper unplugged, gantry moving", "during homing, gripper unplugged"}
    for r in report["results"]:
        assert r["device"]["n"] == 40 and r["device"]["p99_ms"] <= 100.0, r
        # The HTTP reply is not the safety path (the device latch above is): over 40 calls the "p99"
        # is the slowest one, and on this shared machine one reply in a few hundred takes 170–370 ms
        # (BENCHMARKS.md, bench.estop_safety_bench: 200 trials, call p99 43–66 ms, max 51–235 ms).
        assert r["call"]["median_ms"] <= 50.0 and r["call"]["max_ms"] <= 1000.0, r
    assert by_scenario["during homing"]["alarm_and_unhomed"] == 40
    assert by_scenario["during homing, gripper unplugged"]["alarm_and_unhomed"] == 40
    assert by_scenario["gripper unplugged, gantry moving"]["gripper_reported_failed"] == 40
    ready = report["readiness_with_gripper_unplugged"]
    assert ready["status_code"] == 503 and ready["checks"]["gripper_serial"] is False


# ---- the sim's cable-pull drill (the e2e fault matrix's serial unplug) ------------------------


async def test_the_sims_unplug_drill_pulls_the_cable_and_plugs_it_back_in(twin: SimTwin) -> None:
    """`POST /v1/devices/{device}/unplug`: the port's path goes at once (a client's reads fail),
    a fresh pty is behind the same path after `duration_s`; a second pull moves the replug time."""
    import os

    import httpx

    from services.sim.app import create_app
    from shared.http import running_server

    async with running_server(create_app(twin.settings, twin=twin)) as url, httpx.AsyncClient(base_url=url) as client:
        reply = await client.post("/v1/devices/gripper/unplug", json={"duration_s": 0.3})
        assert reply.status_code == 200 and reply.json() == {"device": "gripper", "unplugged": True, "replug_in_s": 0.3}
        assert not twin.servo.plugged and not os.path.exists(twin.servo.port)
        await async_wait_for(lambda: twin.servo.plugged and os.path.exists(twin.servo.port), 5.0, what="gripper back")
        assert (await client.post("/v1/devices/gantry/unplug", json={"duration_s": 30})).status_code == 200
        assert (await client.post("/v1/devices/gantry/unplug", json={"duration_s": 0.2})).status_code == 200
        await async_wait_for(lambda: twin.gantry.plugged, 5.0, what="the gantry back after the second, shorter pull")
        assert (await client.post("/v1/devices/needle/unplug", json={"duration_s": 1})).status_code == 422
        assert (await client.post("/v1/devices/gantry/unplug", json={"duration_s": 0})).status_code == 422
