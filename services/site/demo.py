"""`leafgrasp demo`: bring the stack up, run a sampling job on simulated plants, print and draw the report.

Talks to the services only through their HTTP APIs (CONTRACTS.md), as the ops dashboard does.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np

from services.site.stack import StackLayout, gantry_ports, stack_specs
from services.site.supervisor import Supervisor
from services.site.up import ensure_keys

__all__ = ["run_demo"]

_TERMINAL = {"done", "failed", "cancelled"}
_OUTCOME_COLOURS = {"sampled": (60, 200, 60), "empty": (0, 165, 255), "no_target": (200, 200, 200),
                    "fault": (0, 0, 255)}


async def _job(client: httpx.AsyncClient, motion: str, plants: list[str], timeout_s: float,
               on_cycle: Any) -> dict[str, Any]:
    reply = await client.post(f"{motion}/v1/jobs", json={"plants": plants},
                              headers={"Idempotency-Key": f"demo-{int(time.time())}"})
    reply.raise_for_status()
    job_id = reply.json()["job_id"]
    print(f"job {job_id} submitted for plants {', '.join(plants)}", flush=True)
    deadline = time.monotonic() + timeout_s
    seen = 0
    while time.monotonic() < deadline:
        job = (await client.get(f"{motion}/v1/jobs/{job_id}")).json()
        cycles = job.get("cycles", [])
        for cycle in cycles[seen:]:
            print(f"  {cycle['plant_id']}: {cycle['outcome']:9s} {cycle.get('reason') or ''} "
                  f"({cycle.get('duration_s', 0):.1f} s)", flush=True)
            await on_cycle(cycle)
        seen = len(cycles)
        if job["status"] in _TERMINAL:
            return dict(job)
        await asyncio.sleep(0.5)
    raise TimeoutError(f"job {job_id} did not finish within {timeout_s:.0f} s")


def _bed_picture(bed: list[dict[str, Any]], cycles: list[dict[str, Any]], thumbs: dict[str, np.ndarray]) -> np.ndarray:
    """The bed from above (3 m × 1.5 m), each plant coloured by its outcome, with its scene beside."""
    scale = 300  # px per metre
    img = np.full((int(1.5 * scale) + 40, int(3.0 * scale) + 40, 3), 40, np.uint8)
    cv2.rectangle(img, (20, 20), (20 + int(3.0 * scale), 20 + int(1.5 * scale)), (90, 90, 90), 2)
    outcome = {c["plant_id"]: c for c in cycles}
    for plant in bed:
        x, y = 20 + int(plant["x_m"] * scale), 20 + int(plant["y_m"] * scale)
        cycle = outcome.get(plant["plant_id"])
        colour = _OUTCOME_COLOURS.get(cycle["outcome"], (255, 255, 255)) if cycle else (120, 120, 120)
        cv2.circle(img, (x, y), 22, colour, -1)
        cv2.putText(img, plant["plant_id"], (x - 20, y - 28), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1)
    rows = [img]
    if thumbs:
        width = img.shape[1]
        tiles = [cv2.resize(t, (width // max(1, len(thumbs)), int(t.shape[0] * (width // max(1, len(thumbs))) / t.shape[1])))
                 for t in thumbs.values()]
        strip = np.hstack(tiles)
        rows.append(np.pad(strip, ((0, 0), (0, width - strip.shape[1]), (0, 0))))
    return np.vstack(rows)


async def run_demo(root: Path, out_dir: Path, *, plants: int, timeout_s: float, ros2_domain: int | None = None) -> int:
    layout = StackLayout(root=root.resolve(), ros2_domain=ros2_domain)
    ensure_keys(layout)
    supervisor = Supervisor(stack_specs(layout))
    ports = gantry_ports(1)
    motion, perception = f"http://127.0.0.1:{ports.motion}", f"http://127.0.0.1:{ports.perception}"
    out_dir.mkdir(parents=True, exist_ok=True)
    thumbs: dict[str, np.ndarray] = {}
    try:
        await supervisor.start()
        async with httpx.AsyncClient(timeout=30.0) as client:
            for url in (motion, perception):
                for _ in range(120):
                    with contextlib.suppress(httpx.HTTPError):
                        if (await client.get(f"{url}/readyz")).status_code == 200:
                            break
                    await asyncio.sleep(0.5)
            bed = (await client.get(f"{motion}/v1/bed")).json()["plants"]
            chosen = [p["plant_id"] for p in bed[:plants]]

            async def on_cycle(cycle: dict[str, Any]) -> None:
                with contextlib.suppress(httpx.HTTPError):
                    image = await client.get(f"{perception}/v1/scenes/latest/image")
                    if image.status_code == 200:
                        arr = cv2.imdecode(np.frombuffer(image.content, np.uint8), cv2.IMREAD_COLOR)
                        if arr is not None:
                            thumbs[cycle["plant_id"]] = arr
                            cv2.imwrite(str(out_dir / f"cycle_{cycle['plant_id']}.png"), arr)

            job = await _job(client, motion, chosen, timeout_s, on_cycle)
        cycles = job.get("cycles", [])
        (out_dir / "job.json").write_text(json.dumps(job, indent=1))
        cv2.imwrite(str(out_dir / "report.png"), _bed_picture(bed, cycles, thumbs))
        counts: dict[str, int] = {}
        for cycle in cycles:
            counts[cycle["outcome"]] = counts.get(cycle["outcome"], 0) + 1
        print(f"job {job['job_id']}: {job['status']}; " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
        print(f"report: {out_dir / 'report.png'}  {out_dir / 'job.json'}")
        return 0 if job["status"] == "done" else 1
    finally:
        await supervisor.stop()
