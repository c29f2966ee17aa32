"""The system benchmark: the stack as `leafgrasp up` runs it.

Measures (a) the Zenoh path overhead — a LeafScene published on `…/perception/scene` until the
GraspPlan arrives on `…/grasp/plan`, against planning the same scene in one process — and
(b) sampling cycles per minute of one simulated gantry, and of two sharing one trainer.

    python -m bench.stack_bench --out bench/results/stack.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from services.site.stack import StackLayout, gantry_ports, stack_specs
from services.site.supervisor import Supervisor
from services.site.up import ensure_keys

__all__ = ["main"]


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


async def _ready(client: httpx.AsyncClient, ports: list[int]) -> None:
    for port in ports:
        for _ in range(240):
            try:
                if (await client.get(f"http://127.0.0.1:{port}/readyz")).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            await asyncio.sleep(0.5)


async def _zenoh_overhead(n: int, gap_s: float, credentials: Path) -> dict[str, Any]:
    """Publish perceived scenes to the running g1 grasp service; time until its plan arrives."""
    from services.grasp.commands import load_planner
    from services.perception.pipeline import Perception
    from services.sim.scenes import generate_scene
    from shared.plan import GraspPlan
    from shared.scene_wire import encode_scene
    from shared.threads import apply_thread_budget
    from shared.wire import decode
    from shared.zenoh_io.access import load_credentials
    from shared.zenoh_io.keys import Topic, key_for
    from shared.zenoh_io.pubsub import AsyncSubscriber
    from shared.zenoh_io.session import client_config, open_session_async

    apply_thread_budget(1)  # the grasp service's own budget (LEAFGRASP_THREADS=1): compare like with like
    perception = Perception()
    scenes = []
    for seed in range(60000, 60000 + n):
        g = generate_scene(seed)
        scenes.append(perception.perceive(g.pair.left_bgr, g.pair.right_bgr, g.calibration, scene_id=f"zb{seed}"))
    planner = load_planner("hybrid", [], None)
    local = []
    for scene in scenes:
        t0 = time.perf_counter()
        planner.plan(scene)
        local.append((time.perf_counter() - t0) * 1000)
    totals = [s.info.timing_ms["total"] for s in scenes]
    # The locked-down router admits this bench as gantry 1's perception (it stands in for it:
    # publishes scenes, follows plans), with the credentials the stack generated.
    session = await open_session_async(client_config("tcp/127.0.0.1:7447", credentials=load_credentials(credentials)))
    plans = AsyncSubscriber(session, key_for("g1", Topic.GRASP_PLAN), maxsize=64)
    over_zenoh: list[float] = []
    in_service: list[float] = []  # the service's own planning time (timing_ms.grasp of its plan)
    try:
        for scene in scenes:
            payload = encode_scene(scene)
            # Scenes come one per sampling cycle (seconds apart): back to back, each one would also
            # wait for the previous plan's sample logging, which no real cycle does.
            await asyncio.sleep(gap_s)
            t0 = time.perf_counter()
            session.put(key_for("g1", Topic.PERCEPTION_SCENE), payload)
            while True:
                sample = await plans.recv(timeout_s=30.0)
                plan, _ = decode(bytes(sample.payload.to_bytes()), GraspPlan)
                if plan.scene == scene.info.scene_id:
                    break
            over_zenoh.append((time.perf_counter() - t0) * 1000)
            in_service.append(plan.timing_ms.get("grasp", float("nan")))
    finally:
        plans.close()
        session.close()
    added = [z - loc for z, loc in zip(over_zenoh, local, strict=True)]
    return {
        "scenes": n, "gap_s": gap_s, "scene_mb": round(len(encode_scene(scenes[0])) / 1e6, 2),
        "in_process_plan_ms": {"p50": _pct(local, 50), "p99": _pct(local, 99)},
        "zenoh_scene_to_plan_ms": {"p50": _pct(over_zenoh, 50), "p99": _pct(over_zenoh, 99)},
        "added_ms": {"p50": _pct(added, 50), "p99": _pct(added, 99)},
        "service_plan_ms": {"p50": _pct(in_service, 50), "p99": _pct(in_service, 99)},
        "perception_total_ms_p50": _pct(totals, 50),
        "added_share_of_pair_to_plan_p50": _pct(added, 50) / (_pct(totals, 50) + _pct(local, 50)),
    }


async def _cycles_per_minute(gantries: int, plants: int, root: Path, zenoh_n: int,
                            zenoh_gap_s: float = 0.3) -> dict[str, Any]:
    root.mkdir(parents=True, exist_ok=True)
    layout = StackLayout(root=root, gantries=gantries)
    ensure_keys(layout)
    with open(root / "stack.log", "w") as log:
        supervisor = Supervisor(stack_specs(layout), stream=log)
        await supervisor.start()
        try:
            async with httpx.AsyncClient(timeout=30.0) as client:
                ports = [gantry_ports(i) for i in range(1, gantries + 1)]
                await _ready(client, [p for gp in ports for p in (gp.perception, gp.grasp, gp.motion)])
                t0 = time.perf_counter()
                jobs = []
                for gp in ports:
                    bed = (await client.get(f"http://127.0.0.1:{gp.motion}/v1/bed")).json()["plants"]
                    reply = await client.post(f"http://127.0.0.1:{gp.motion}/v1/jobs",
                                              json={"plants": [p["plant_id"] for p in bed[:plants]]})
                    jobs.append((gp, reply.json()["job_id"]))
                results = []
                for gp, job_id in jobs:
                    while True:
                        job = (await client.get(f"http://127.0.0.1:{gp.motion}/v1/jobs/{job_id}")).json()
                        if job["status"] in ("done", "failed", "cancelled"):
                            results.append(job)
                            break
                        await asyncio.sleep(0.5)
                wall_s = time.perf_counter() - t0
                # After the job: flooding grasp with scenes must not disturb the cycles measured.
                zenoh = (await _zenoh_overhead(zenoh_n, zenoh_gap_s, layout.zenoh_credentials("perception", "g1"))
                         if zenoh_n else None)
        finally:
            await supervisor.stop()
    cycles = [c for job in results for c in job["cycles"]]
    outcomes: dict[str, int] = {}
    for c in cycles:
        outcomes[c["outcome"]] = outcomes.get(c["outcome"], 0) + 1
    return {"gantries": gantries, "plants_per_gantry": plants, "wall_s": round(wall_s, 1),
            "cycles": len(cycles), "cycles_per_minute": round(len(cycles) / wall_s * 60.0, 2),
            "median_cycle_s": round(statistics.median(c["duration_s"] for c in cycles), 2) if cycles else None,
            "job_status": [j["status"] for j in results], "outcomes": outcomes, "zenoh": zenoh}


def render(report: dict[str, Any]) -> str:
    z = report["one"]["zenoh"]
    lines = [
        "## System benchmark (the stack as `leafgrasp up` runs it)", "",
        f"{report['machine']}", "",
        f"### Zenoh path overhead ({z['scenes']} full-resolution scenes of {z['scene_mb']} MB, {z['gap_s']:g} s "
        "apart, hybrid planner)", "",
        "| path | p50 ms | p99 ms |", "|---|---:|---:|",
        f"| planning in one process | {z['in_process_plan_ms']['p50']:.1f} | {z['in_process_plan_ms']['p99']:.1f} |",
        f"| scene published → plan received over Zenoh | {z['zenoh_scene_to_plan_ms']['p50']:.1f} | "
        f"{z['zenoh_scene_to_plan_ms']['p99']:.1f} |",
        f"| added by the Zenoh path | {z['added_ms']['p50']:.1f} | {z['added_ms']['p99']:.1f} |",
        f"| planning inside the grasp service (its own `timing_ms.grasp`) | "
        f"{z['service_plan_ms']['p50']:.1f} | {z['service_plan_ms']['p99']:.1f} |", "",
        f"Added p50 is {100 * z['added_share_of_pair_to_plan_p50']:.1f} % of the decoded-pair → plan time "
        f"(perception p50 {z['perception_total_ms_p50']:.1f} ms + planning); goal ≤ 5 %.", "",
        "### Sampling cycles per minute", "",
        "| gantries | plants each | cycles | wall s | cycles/min (all gantries) | median cycle s | jobs | outcomes |",
        "|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for key in ("one", "two"):
        r = report[key]
        lines.append(f"| {r['gantries']} | {r['plants_per_gantry']} | {r['cycles']} | {r['wall_s']} | "
                     f"{r['cycles_per_minute']} | {r['median_cycle_s']} | {', '.join(r['job_status'])} | "
                     f"{', '.join(f'{k} {v}' for k, v in sorted(r['outcomes'].items()))} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.stack_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--plants", type=int, default=4)
    parser.add_argument("--zenoh-scenes", type=int, default=20)
    parser.add_argument("--zenoh-gap-s", type=float, default=0.3, help="pause between published scenes")
    parser.add_argument("--out", type=Path, default=Path("bench/results/stack.json"))
    parser.add_argument("--root", type=Path, help="runtime folder (kept, with each stack's log)")
    args = parser.parse_args(argv)
    root = args.root or Path(tempfile.mkdtemp(prefix="leafgrasp-stack-bench-"))
    one = asyncio.run(_cycles_per_minute(1, args.plants, root / "one", args.zenoh_scenes, args.zenoh_gap_s))
    two = asyncio.run(_cycles_per_minute(2, args.plants, root / "two", 0))
    print(f"stack logs: {root}/one/stack.log {root}/two/stack.log", file=sys.stderr)
    report = {"machine": f"{platform.platform()}, {platform.python_version()}, 2 shared CPU cores, no GPU",
              "one": one, "two": two}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(render(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
