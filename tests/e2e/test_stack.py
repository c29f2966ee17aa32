"""The whole site as `leafgrasp up` runs it: router, two gantries (sim, perception, grasp, motion) and one
trainer as real processes, talking over a real Zenoh router and HTTP.

One scenario, because bringing the stack up is the expensive part: both gantries run sampling
jobs while the router is killed and restarted; every job ends `done` or `failed` with a reason;
every held/empty outcome reaches its grasp service's sample log (counted) and the trainer pulls
those samples from both gantries; the trainer's champion release reaches both grasp services.
"""

from __future__ import annotations

import asyncio
import functools
import os
import signal
from pathlib import Path

import httpx
import pytest

from services.site.stack import StackLayout, gantry_ports, stack_specs
from services.site.supervisor import Supervisor
from services.site.up import ensure_keys
from tests.support.ports import free_port_offset
from tests.support.wait import async_wait_for

pytestmark = [pytest.mark.timeout(600), pytest.mark.slow]


# The services answer over HTTP only once up (and not while a router restarts): a connection
# error is "not yet"; polls are slow because the whole stack shares two cores.
_wait = functools.partial(async_wait_for, interval_s=0.5, retry_on=(httpx.HTTPError,))




async def _scenario(root: Path) -> None:
    # Ports apart from a site that may run on the defaults here (and from the other e2e stacks).
    offset = free_port_offset(range(3000, 4000, 100), gantries=2)
    # Half-resolution rendering keeps two simulated cameras affordable on two shared cores.
    layout = StackLayout(root=root, gantries=2, port_offset=offset, extra_env={"LEAFGRASP_SIM_RENDER_SCALE": "0.5"})
    ensure_keys(layout)
    with open(root / "stack.log", "w") as log:
        await _run(layout, Supervisor(stack_specs(layout), stream=log))


async def _run(layout: StackLayout, supervisor: Supervisor) -> None:
    await supervisor.start()
    try:
        async with httpx.AsyncClient(timeout=20.0) as client:
            gantries = {gid: gantry_ports(i, layout.port_offset) for i, gid in ((1, "g1"), (2, "g2"))}
            trainer_port = layout.trainer_port
            for ports in gantries.values():
                for port in (ports.perception, ports.grasp, ports.motion):
                    async def ready(port: int = port) -> bool:
                        return (await client.get(f"http://127.0.0.1:{port}/readyz")).status_code == 200
                    await _wait(ready, 120, f"readyz on {port}")

            # The trainer's champion (the shipped model, version 1) is released to every gantry.
            models = (await client.get(f"http://127.0.0.1:{trainer_port}/v1/models")).json()
            champion = next(m["model_version"] for m in models["models"] if m["version"] == models["champion"])
            for gid, ports in gantries.items():
                async def serving(ports=ports) -> bool:  # noqa: ANN001
                    info = (await client.get(f"http://127.0.0.1:{ports.grasp}/v1/model")).json()
                    return info.get("version") == champion
                await _wait(serving, 60, f"{gid} serving {champion}")

            jobs = {}
            for gid, ports in gantries.items():
                bed = (await client.get(f"http://127.0.0.1:{ports.motion}/v1/bed")).json()["plants"]
                reply = await client.post(f"http://127.0.0.1:{ports.motion}/v1/jobs",
                                          json={"plants": [p["plant_id"] for p in bed[:2]]})
                assert reply.status_code == 202, reply.text
                jobs[gid] = reply.json()["job_id"]

            # Kill the router while both jobs run (both started: a condition, not a fixed time); the
            # supervisor restarts it.
            for gid, ports in gantries.items():
                async def running(ports=ports, job_id=jobs[gid]) -> bool:  # noqa: ANN001
                    job = (await client.get(f"http://127.0.0.1:{ports.motion}/v1/jobs/{job_id}")).json()
                    return bool(job["status"] != "queued")
                await _wait(running, 120, f"{gid} job to start")
            router_pid = supervisor.pid("router")
            assert router_pid is not None
            os.kill(router_pid, signal.SIGKILL)

            async def router_back() -> bool:
                pid = supervisor.pid("router")
                return pid is not None and pid != router_pid and supervisor.alive()["router"]
            await _wait(router_back, 30, "the router restarted")

            finished = {}
            for gid, ports in gantries.items():
                async def terminal(ports=ports, job_id=jobs[gid]) -> dict | None:  # noqa: ANN001
                    job = (await client.get(f"http://127.0.0.1:{ports.motion}/v1/jobs/{job_id}")).json()
                    return job if job["status"] in ("done", "failed", "cancelled") else None
                finished[gid] = await _wait(terminal, 300, f"{gid} job to end", interval_s=1.0)

            # After the outage a new job on each gantry must run normally.
            for gid, ports in gantries.items():
                reply = await client.post(f"http://127.0.0.1:{ports.motion}/v1/jobs", json={"plants": ["B01"]})
                assert reply.status_code == 202, reply.text
                job_id = reply.json()["job_id"]

                async def ended(ports=ports, job_id=job_id) -> dict | None:  # noqa: ANN001
                    job = (await client.get(f"http://127.0.0.1:{ports.motion}/v1/jobs/{job_id}")).json()
                    return job if job["status"] in ("done", "failed", "cancelled") else None
                after = await _wait(ended, 300, f"{gid} job after the outage", interval_s=1.0)
                assert after["status"] == "done", after
                finished[f"{gid}-after"] = after

            pulled_expected = 0
            per_gantry: dict[str, int] = {}
            for key, job in finished.items():
                gid = key.split("-")[0]
                # Resumed or failed loudly: never silently stuck, never failed without a reason.
                assert job["status"] in ("done", "failed"), job
                if job["status"] == "failed":
                    assert job.get("reason"), job
                per_gantry[gid] = per_gantry.get(gid, 0) + sum(
                    1 for c in job["cycles"] if c["outcome"] in ("sampled", "empty"))
            for gid, labelled in per_gantry.items():
                pulled_expected += labelled
                ports = gantries[gid]

                async def all_joined(ports=ports, labelled=labelled) -> bool:  # noqa: ANN001
                    stats = (await client.get(f"http://127.0.0.1:{ports.grasp}/v1/samples/stats")).json()
                    return stats["labelled_samples"] >= labelled
                await _wait(all_joined, 60, f"{gid}: every outcome joined to its sample")
                stats = (await client.get(f"http://127.0.0.1:{ports.grasp}/v1/samples/stats")).json()
                assert stats["labelled_samples"] == labelled, (gid, stats, finished)

            async def trainer_has_all() -> bool:
                view = (await client.get(f"http://127.0.0.1:{trainer_port}/v1/gantries")).json()
                by_id = {g["gantry_id"]: g for g in view["gantries"]}
                return set(by_id) >= {"g1", "g2"} and view["total_samples"] >= pulled_expected
            await _wait(trainer_has_all, 90, "the trainer to pull every labelled sample from both gantries")
            view = (await client.get(f"http://127.0.0.1:{trainer_port}/v1/gantries")).json()
            assert view["total_samples"] == pulled_expected, view
            assert pulled_expected > 0, finished  # something was actually sampled and counted
    finally:
        await supervisor.stop()
    assert not [c for c in supervisor.crashes if c[0] != "router"], supervisor.crashes


def test_two_gantries_one_trainer_router_restart(tmp_path: Path) -> None:
    asyncio.run(_scenario(tmp_path))
