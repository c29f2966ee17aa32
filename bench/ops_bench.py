"""`python -m bench.ops_bench`: the ops service's ``GET /v1/gantries`` latency with N gantries running.

Starts the site as `leafgrasp up --gantries N` does (on a free block of ports, half-resolution
cameras), waits until the ops service has found every gantry by liveliness, starts a sampling job
on each through the ops API, and times sequential ``GET /v1/gantries`` calls (one reused HTTP
client, as a dashboard has) while those jobs run. Writes bench/results/ops.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from services.site.stack import StackLayout, gantry_ports, stack_specs
from services.site.supervisor import Supervisor
from services.site.up import ensure_keys

__all__ = ["main"]

RESULTS = Path(__file__).with_name("results") / "ops.json"


def _free_offset(gantries: int) -> int:
    for offset in range(500, 3000, 100):
        ports = [7447 + offset, 8100 + offset, 8104 + offset]
        for i in range(1, gantries + 1):
            p = gantry_ports(i, offset)
            ports += [p.perception, p.grasp, p.motion, p.sim]
        try:
            for port in ports:
                with socket.socket() as sock:
                    sock.bind(("127.0.0.1", port))
        except OSError:
            continue
        return offset
    raise RuntimeError("no free block of ports")


def _quantile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


async def run(gantries: int, requests: int, plants: int) -> dict[str, Any]:
    offset = _free_offset(gantries)
    with tempfile.TemporaryDirectory(prefix="ops_bench_") as tmp:
        root = Path(tmp)
        layout = StackLayout(root=root, gantries=gantries, port_offset=offset,
                             extra_env={"LEAFGRASP_SIM_RENDER_SCALE": "0.5"})
        ensure_keys(layout)
        with open(root / "stack.log", "w") as log:
            supervisor = Supervisor(stack_specs(layout), stream=log)
            t0 = time.monotonic()
            await supervisor.start()
            try:
                return await _measure(layout, gantries, requests, plants, time.monotonic() - t0)
            finally:
                await supervisor.stop()


async def _measure(layout: StackLayout, gantries: int, requests: int, plants: int, startup_s: float) -> dict[str, Any]:
    ops = f"http://127.0.0.1:{layout.ops_port}"
    wanted = {f"g{i}" for i in range(1, gantries + 1)}
    async with httpx.AsyncClient(base_url=ops, timeout=30.0) as client:
        deadline = time.monotonic() + 300
        while True:
            try:
                body = (await client.get("/v1/gantries")).json()
                ready = {g["gantry_id"] for g in body["gantries"] if g["reachable"] and g["connected"]}
                if ready >= wanted:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"ops found only {sorted(ready)} of {sorted(wanted)}")
            await asyncio.sleep(0.5)
        jobs = {}
        for gid in sorted(wanted):
            bed = (await client.get(f"/v1/gantries/{gid}/bed")).json()["plants"]
            reply = await client.post(f"/v1/gantries/{gid}/jobs", json={"plants": [p["plant_id"] for p in bed[:plants]]})
            reply.raise_for_status()
            jobs[gid] = reply.json()["job_id"]
        latencies_ms: list[float] = []
        running_seen = 0
        for _ in range(requests):
            t = time.perf_counter()
            reply = await client.get("/v1/gantries")
            latencies_ms.append((time.perf_counter() - t) * 1000)
            body = reply.json()
            assert reply.status_code == 200 and {g["gantry_id"] for g in body["gantries"]} >= wanted, body
            running_seen += sum(1 for g in body["gantries"] if g["job_status"] == "running")
        cycles = sum(g["cycles_counted"] for g in body["gantries"])
    return {
        "gantries": gantries,
        "requests": requests,
        "startup_s": round(startup_s, 1),
        "p50_ms": round(statistics.median(latencies_ms), 2),
        "p95_ms": round(_quantile(latencies_ms, 0.95), 2),
        "p99_ms": round(_quantile(latencies_ms, 0.99), 2),
        "max_ms": round(max(latencies_ms), 2),
        "mean_running_jobs_seen": round(running_seen / requests, 2),
        "cycles_seen_by_ops_at_end": cycles,
        "jobs": jobs,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--gantries", type=int, default=4)
    parser.add_argument("--requests", type=int, default=2000)
    parser.add_argument("--plants", type=int, default=4, help="plants per job started on each gantry")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    result = asyncio.run(run(args.gantries, args.requests, args.plants))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
