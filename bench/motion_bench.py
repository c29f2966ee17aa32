"""Motion benchmark: e-stop latency, grasp cycle time and a sampling job on the simulated bed.

    python -m bench.motion_bench [--trials 50] [--plants A01,...] [--difficulty hard] [--out bench/results/motion.json]

Everything runs against the real pieces: the sim twin's grblHAL and XM430 emulators on ptys
(reached by the motion service through the twin's stable links), the motion service under
uvicorn (`shared.http.running_server`), and for the job the in-process plan source with the
real perception pipeline, the real planner and the default GraspPointCNN model.

(a) e-stop latency while the gantry moves and the fingers close, from ``POST /v1/estop`` and
from ``MotionService.estop()`` called on the service's loop: the time from the call until the
feed hold reached the controller and torque off reached the servo (both stamped by the
emulators), and the call's own duration.
(b) cycle time pre-grasp → retract at the configured feeds, on ground-truth leaf-interior targets
(every cycle holds a leaf and fires the needle).
(c) ``POST /v1/jobs`` over the plants of the bed, planned by the real planner; each outcome as the
motion service reports it, joined with the world's own judgement of that close.

Prints markdown and writes the same numbers as JSON.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from services.motion.app import create_app
from services.motion.config import MotionSettings
from services.motion.gantry import GantryController
from services.motion.gripper import Gripper
from services.motion.plan_source import PlanSource
from services.motion.service import MotionService
from services.sim.app import SimTwin
from services.sim.config import SimSettings
from services.sim.outcome import find_target
from services.site.local_plan_source import LocalPlanSource, TwinStereoCamera
from shared.errors import DeviceError
from shared.http import running_server
from shared.machine import kinematics as kin
from shared.plan import Grasp, GraspPlan, GraspScores
from shared.protocols.grbl import FEED_HOLD, MachineState
from shared.scene import CameraPose

__all__ = ["main", "run_benchmark", "markdown_report"]

log = logging.getLogger("bench.motion")

TOKEN = "bench-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "motion.json"


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.ceil(q * len(ordered)) - 1)] if ordered else float("nan")


def summary_ms(values_s: list[float]) -> dict[str, float]:
    ms = [v * 1000 for v in values_s]
    return {
        "median_ms": round(statistics.median(ms), 3),
        "p99_ms": round(percentile(ms, 0.99), 3),
        "max_ms": round(max(ms), 3),
        "n": len(ms),
    }


def wait_for(predicate: Callable[[], object], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.001)


# ---- (b): ground-truth plans ---------------------------------------------------------------


class GroundTruthPlans(PlanSource):
    """Plans at leaf-interior points taken from the world's true geometry (the HELD case)."""

    name = "ground-truth"

    def __init__(self, twin: SimTwin) -> None:
        self.twin = twin

    async def plan(self, *, cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
        plant = self.twin.greenhouse.plant(plant_id)
        target = find_target(plant, self.twin.world.surfaces_for(plant), "held")
        point_g = np.asarray(target.surface_point_local_m) + plant.origin_m
        closing = np.asarray(target.closing_dir_local)
        cam = kin.as_pose_matrix(camera_pose)  # type: ignore[arg-type]
        rot, t = cam[:3, :3], cam[:3, 3]
        p_cam = rot.T @ (point_g - t)
        d_cam = rot.T @ np.array([-closing[1], closing[0], 0.0])
        return GraspPlan(
            scene=cycle_id,
            plan_id=uuid.uuid4().hex[:16],
            cycle_id=cycle_id,
            plant_id=plant_id,
            status="ok",
            leaf_id=target.decision.leaf_id,
            decided_by="ground_truth",
            grasp=Grasp(
                pixel=(0.0, 0.0),
                point_m=(float(p_cam[0]), float(p_cam[1]), float(p_cam[2])),
                approach=(0.0, 0.0, 1.0),
                score=1.0,
                scores=GraspScores(geometric=1.0),
                leaf_axis_rad=math.atan2(float(d_cam[1]), float(d_cam[0])),
            ),
        )


class SwitchablePlans(PlanSource):
    """Delegates to whichever source the bench sets (one motion service for all parts)."""

    name = "bench"

    def __init__(self, source: PlanSource) -> None:
        self.source = source

    async def plan(self, *, cycle_id: str, plant_id: str, camera_pose: CameraPose) -> GraspPlan:
        return await self.source.plan(cycle_id=cycle_id, plant_id=plant_id, camera_pose=camera_pose)


# ---- (a): e-stop trials --------------------------------------------------------------------


def _close_quietly(gripper: Gripper) -> None:
    with contextlib.suppress(DeviceError):  # cut short by the e-stop, as intended
        gripper.close_fingers(timeout_s=3.0)


def _prepare_trial(http: httpx.Client, twin: SimTwin, gantry: GantryController, gripper: Gripper, x_mm: float) -> threading.Thread:
    """Reset, home, open; then a long move and a close in progress."""
    for path in ("/v1/reset", "/v1/home"):
        r = http.post(path, headers=AUTH)
        r.raise_for_status()
    gripper.open_fingers()
    gantry.move_to({"X": x_mm}, feed_mm_per_min=6000.0, wait=False)
    closer = threading.Thread(target=_close_quietly, args=(gripper,), name="bench-close", daemon=True)
    closer.start()
    wait_for(lambda: twin.servo.read_field("moving") == 1, 3.0, "fingers closing")
    wait_for(lambda: twin.gantry.state == MachineState.RUN, 3.0, "gantry moving")
    return closer


def estop_trials(
    http: httpx.Client, twin: SimTwin, svc: MotionService, trials: int, via: str
) -> dict[str, Any]:
    gantry, gripper = svc.gantry, svc.gripper
    loop = svc.loop
    assert loop is not None
    device_s: list[float] = []
    hold_s: list[float] = []
    torque_s: list[float] = []
    call_s: list[float] = []
    for i in range(trials):
        closer = _prepare_trial(http, twin, gantry, gripper, 2900.0 if i % 2 == 0 else 100.0)
        holds_before = len(twin.gantry.snapshot_stats().realtime_at.get(FEED_HOLD[0], []))
        offs_before = len(twin.servo.torque_off_at)
        started = time.monotonic()
        if via == "http":
            r = http.post("/v1/estop", json={"reason": f"bench trial {i}"}, headers=AUTH)
            r.raise_for_status()
            errors = r.json()["errors"]
        else:
            fut = asyncio.run_coroutine_threadsafe(svc.estop(f"bench trial {i}", source="bench"), loop)
            errors = fut.result(5.0).errors
        call_s.append(time.monotonic() - started)
        if errors:
            raise RuntimeError(f"e-stop trial {i} reported errors: {errors}")
        wait_for(lambda n=offs_before: len(twin.servo.torque_off_at) > n, 2.0, "torque off at the servo")  # type: ignore[misc]
        wait_for(
            lambda n=holds_before: len(twin.gantry.snapshot_stats().realtime_at.get(FEED_HOLD[0], [])) > n,  # type: ignore[misc]
            2.0,
            "feed hold at the controller",
        )
        hold_at = twin.gantry.snapshot_stats().realtime_at[FEED_HOLD[0]][holds_before]
        torque_at = twin.servo.torque_off_at[offs_before]
        hold_s.append(hold_at - started)
        torque_s.append(torque_at - started)
        device_s.append(max(hold_at, torque_at) - started)
        closer.join(timeout=3.0)
        wait_for(lambda: twin.gantry.state == MachineState.HOLD, 2.0, "gantry held")
    http.post("/v1/reset", headers=AUTH).raise_for_status()
    return {
        "via": via,
        "trials": trials,
        "devices": summary_ms(device_s),
        "feed_hold": summary_ms(hold_s),
        "torque_off": summary_ms(torque_s),
        "call": summary_ms(call_s),
    }


# ---- (b), (c): jobs ------------------------------------------------------------------------


def run_job(http: httpx.Client, plants: list[str], timeout_s: float) -> tuple[dict[str, Any], float]:
    started = time.monotonic()
    r = http.post("/v1/jobs", json={"plants": plants}, headers={**AUTH, "Idempotency-Key": uuid.uuid4().hex})
    if r.status_code != 202:
        raise RuntimeError(f"POST /v1/jobs answered {r.status_code}: {r.text}")
    job_id = r.json()["job_id"]
    deadline = started + timeout_s
    while True:
        job: dict[str, Any] = http.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in ("done", "failed", "cancelled"):
            return job, time.monotonic() - started
        if time.monotonic() > deadline:
            raise TimeoutError(f"job {job_id} still {job['status']} after {timeout_s:g} s")
        time.sleep(0.1)


def _attempt_for(cycle: dict[str, Any], attempts: list[Any]) -> Any | None:
    start = datetime.fromisoformat(cycle["started_at"])
    end = start.timestamp() + cycle["duration_s"] + 0.5
    for a in attempts:
        if a.plant_id == cycle["plant_id"] and start.timestamp() <= a.at.timestamp() <= end:
            return a
    return None


def join_world(job: dict[str, Any], twin: SimTwin) -> list[dict[str, Any]]:
    attempts = twin.world.attempts()
    rows = []
    for c in job["cycles"]:
        a = _attempt_for(c, attempts)
        rows.append(
            {
                "plant_id": c["plant_id"],
                "outcome": c["outcome"],
                "reason": c["reason"],
                "world": None if a is None else {"outcome": a.outcome, "reason": a.reason, "leaf_id": a.leaf_id},
                "plan_id": c["plan_id"],
                "grasp_point_gantry_m": c["grasp_point_gantry_m"],
                "duration_s": c["duration_s"],
                "grasp_cycle_s": c.get("grasp_cycle_s"),
                "plan_s": c["steps_s"].get("plan"),
                "steps_s": c["steps_s"],
            }
        )
    return rows


GRASP_STEPS = ("pre_grasp", "descent", "close", "needle", "open", "retract")


async def run_benchmark(
    trials: int,
    cycle_plants: list[str],
    job_plants: list[str],
    data_dir: Path,
    *,
    difficulty: str = "hard",
    bed_seed: int = 0,
) -> dict[str, Any]:
    sim_settings = SimSettings(
        data_dir=data_dir, homing_duration_s=0.1, difficulty=difficulty, bed_seed=bed_seed  # type: ignore[arg-type]
    )
    twin = SimTwin(sim_settings).start()
    try:
        await asyncio.to_thread(twin.world.warm)
        settings = MotionSettings(data_dir=data_dir, api_token=TOKEN, plan_source="none", zenoh_connect="",
                                  gantry_banner_wait_s=0.2)
        real_source = LocalPlanSource(TwinStereoCamera(twin), threads=max(1, min(2, os.cpu_count() or 1)))
        plans = SwitchablePlans(GroundTruthPlans(twin))
        svc = MotionService(settings, plan_source=plans)
        app = create_app(settings, service=svc, wait_connected_s=20.0)
        async with running_server(app, timeout_s=30.0) as url:
            with httpx.Client(base_url=url, timeout=60.0) as http:
                log.info("(a) e-stop latency, %d trials per path", trials)
                estop_http = await asyncio.to_thread(estop_trials, http, twin, svc, trials, "http")
                estop_method = await asyncio.to_thread(estop_trials, http, twin, svc, trials, "method")
                log.info("(b) cycle time on ground-truth targets: %s", ", ".join(cycle_plants))
                http.post("/v1/home", headers=AUTH).raise_for_status()
                gt_job, gt_wall = await asyncio.to_thread(run_job, http, cycle_plants, 600.0)
                gt_rows = join_world(gt_job, twin)
                log.info("(c) sampling job with the real planner: %s", ", ".join(job_plants))
                plans.source = real_source
                attempts_before = len(twin.world.attempts())
                job, job_wall = await asyncio.to_thread(run_job, http, job_plants, 1200.0)
                rows = join_world(job, twin)
                metrics = http.get("/metrics").text
                world_attempts = len(twin.world.attempts()) - attempts_before
        await real_source.aclose()
    finally:
        twin.stop()
    grasp_cycles = [r["grasp_cycle_s"] for r in gt_rows if r["grasp_cycle_s"] is not None]
    steps = {k: statistics.median([r["steps_s"][k] for r in gt_rows if k in r["steps_s"]]) for k in GRASP_STEPS
             if any(k in r["steps_s"] for r in gt_rows)}
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["outcome"]] = counts.get(r["outcome"], 0) + 1
    return {
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "python": sys.version.split()[0], "cpus": os.cpu_count()},
        "config": {
            "feeds_mm_per_min": {
                "travel": settings.travel_feed_mm_per_min,
                "approach": settings.approach_feed_mm_per_min,
                "descent": settings.descent_feed_mm_per_min,
                "retract": settings.retract_feed_mm_per_min,
            },
            "approach_height_m": settings.approach_height_m,
            "grasp_depth_m": settings.grasp_depth_m,
            "needle": {"depth_mm": settings.needle_depth_mm, "dwell_s": settings.needle_dwell_s},
            "imaging_height_m": settings.imaging_height_m,
            "lease_period_s": settings.lease_period_s,
            "bed_seed": sim_settings.bed_seed,
            "difficulty": sim_settings.difficulty,
            "render": f"{twin.greenhouse.calibration.width}x{twin.greenhouse.calibration.height}",
            "sim_homing_s": sim_settings.homing_duration_s,
        },
        "estop": {"http": estop_http, "method": estop_method},
        "cycle_time": {
            "plants": cycle_plants,
            "job_status": gt_job["status"],
            "outcomes": [r["outcome"] for r in gt_rows],
            "grasp_cycle_s": {
                "median": round(statistics.median(grasp_cycles), 3) if grasp_cycles else None,
                "min": round(min(grasp_cycles), 3) if grasp_cycles else None,
                "max": round(max(grasp_cycles), 3) if grasp_cycles else None,
            },
            "steps_median_s": {k: round(v, 3) for k, v in steps.items()},
            "rows": gt_rows,
            "wall_s": round(gt_wall, 2),
        },
        "job": {
            "job_id": job["job_id"],
            "status": job["status"],
            "reason": job["reason"],
            "plants": job_plants,
            "wall_s": round(job_wall, 2),
            "outcomes": counts,
            "world_attempts": world_attempts,
            "rows": rows,
            "metrics_cycles": [line for line in metrics.splitlines() if line.startswith("leafgrasp_cycles_total{")],
        },
    }


def _fmt(v: float | None, digits: int = 2) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def markdown_report(r: dict[str, Any]) -> str:
    cfg = r["config"]
    feeds = cfg["feeds_mm_per_min"]
    out = [
        "# Motion benchmark",
        "",
        f"{r['created_at']} · {r['machine']['platform']} · Python {r['machine']['python']} · "
        f"{r['machine']['cpus']} CPUs · sim bed seed {cfg['bed_seed']} ({cfg['difficulty']}), camera {cfg['render']}",
        "",
        "## (a) E-stop latency (gantry moving at 6000 mm/min, fingers closing)",
        "",
        "Time from the call until the byte reached the device, as the emulators stamp it; 'devices' is "
        "the later of feed hold and torque off. 'Call' is the e-stop call's own duration.",
        "",
        "| path | trials | devices median | devices p99 | feed hold p99 | torque off p99 | call median | call p99 |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for key, label in (("http", "HTTP `POST /v1/estop`"), ("method", "`MotionService.estop()` (no Zenoh)")):
        e = r["estop"][key]
        out.append(
            f"| {label} | {e['trials']} | {e['devices']['median_ms']:.2f} ms | {e['devices']['p99_ms']:.2f} ms | "
            f"{e['feed_hold']['p99_ms']:.2f} ms | {e['torque_off']['p99_ms']:.2f} ms | "
            f"{e['call']['median_ms']:.2f} ms | {e['call']['p99_ms']:.2f} ms |"
        )
    ct = r["cycle_time"]
    out += [
        "",
        "## (b) Grasp cycle time, pre-grasp → retract, at the configured feeds",
        "",
        f"Feeds (mm/min): travel {feeds['travel']:g}, approach {feeds['approach']:g}, descent {feeds['descent']:g}, "
        f"retract {feeds['retract']:g}; approach height {cfg['approach_height_m'] * 1000:g} mm, grasp depth "
        f"{cfg['grasp_depth_m'] * 1000:g} mm, needle {cfg['needle']['depth_mm']:g} mm / dwell {cfg['needle']['dwell_s']:g} s. "
        f"Ground-truth leaf-interior targets on {', '.join(ct['plants'])} (job {ct['job_status']}; "
        f"outcomes: {', '.join(ct['outcomes'])}).",
        "",
        "| plant | outcome | " + " | ".join(GRASP_STEPS) + " | pre-grasp → retract |",
        "|---|---|" + "---:|" * (len(GRASP_STEPS) + 1),
    ]
    for row in ct["rows"]:
        cells = [_fmt(row["steps_s"].get(k)) for k in GRASP_STEPS]
        out.append(f"| {row['plant_id']} | {row['outcome']} | " + " | ".join(cells) + f" | {_fmt(row['grasp_cycle_s'])} s |")
    g = ct["grasp_cycle_s"]
    out += [
        "",
        f"Median pre-grasp → retract: **{_fmt(g['median'])} s** (min {_fmt(g['min'])}, max {_fmt(g['max'])}); "
        "step medians: " + ", ".join(f"{k} {v:.2f} s" for k, v in ct["steps_median_s"].items()) + ".",
    ]
    job = r["job"]
    counts = ", ".join(f"{k} {v}" for k, v in sorted(job["outcomes"].items()))
    out += [
        "",
        f"## (c) Sampling job via `POST /v1/jobs` over {len(job['plants'])} plants (real perception, planner, default model)",
        "",
        f"Job `{job['job_id']}`: **{job['status']}**{' (' + job['reason'] + ')' if job['reason'] else ''} in "
        f"{job['wall_s']:.1f} s; outcomes: {counts}; the world judged {job['world_attempts']} finger closes.",
        "",
        "| plant | outcome | motion's reason | the world's decision | plan s | cycle s |",
        "|---|---|---|---|---:|---:|",
    ]
    for row in job["rows"]:
        world = row["world"]
        decided = "— (no close)" if world is None else f"{world['outcome']}: {world['reason']}"
        reason = row["reason"].replace("|", "/")
        out.append(
            f"| {row['plant_id']} | {row['outcome']} | {reason} | {decided.replace('|', '/')} | "
            f"{_fmt(row['plan_s'])} | {_fmt(row['duration_s'])} |"
        )
    out += ["", "Metrics after the run: " + "; ".join(f"`{m}`" for m in job["metrics_cycles"])]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=50, help="e-stop trials per path (>= 50 for the report)")
    parser.add_argument("--cycle-plants", default="A01,A02,B01,B02", help="plants for the cycle-time run")
    parser.add_argument("--plants", default="A01,A02,A03,A04,B01,B02,B03,B04", help="plants of the sampling job")
    parser.add_argument(
        "--difficulty",
        default="hard",
        choices=["easy", "medium", "hard", "mixed"],
        help="plants of the simulated bed (default hard: dense canopies where perception sometimes errs)",
    )
    parser.add_argument("--bed-seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--data-dir", type=Path, help="where the services keep their data (default: a temp dir)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname).1s %(name)s: %(message)s")
    log.setLevel(logging.INFO)
    # Every e-stop trial logs its stop at WARNING by design; a hundred of them are noise here.
    for name in ("services.motion.estop", "services.motion.dynamixel_gripper", "services.motion.grbl_driver"):
        logging.getLogger(name).setLevel(logging.ERROR)
    with contextlib.ExitStack() as stack:
        data_dir = args.data_dir or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="leafgrasp-bench-")))
        result = asyncio.run(
            run_benchmark(
                args.trials,
                args.cycle_plants.split(","),
                args.plants.split(","),
                data_dir,
                difficulty=args.difficulty,
                bed_seed=args.bed_seed,
            )
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1, default=str) + "\n")
    print(markdown_report(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
