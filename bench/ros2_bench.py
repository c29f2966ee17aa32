"""The ROS 2 bridge and MCAP benchmark (issue 14), on the stack as `leafgrasp up` runs it.

One run: the stack comes up once; sampling jobs over the same plants alternate without and with the
gantry's ROS 2 bridge process (off, on, off, on, …), so drift hits both sides alike, and the cycle
times are compared. While the bridge runs, a plain Zenoh subscriber on ``<domain>/**`` (not a
LeafGrasp component) checks every sample's key form, CDR header and attachment. Then one more job
runs with the bridge and `leafgrasp record`'s recorder on: its MCAP is read back (channels,
schemas, counts), replayed (same plans as live?), and a ROS 2 e-stop (std_msgs/Empty on the
documented topic) is sent and motion's latch checked.

    python -m bench.ros2_bench --plants 4 --rounds 2 --domain 42 --out runs/ros2
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import re
import socket
import statistics
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import httpx

from services.ros2_bridge import rmw
from services.ros2_bridge.record import Recording
from services.ros2_bridge.ros_types import Types, type_hash
from services.ros2_bridge.topics import GantryTopics
from services.site.replay import read_recording, replay_offline
from services.site.stack import StackLayout, gantry_ports, ros2_bridge_port, stack_specs
from services.site.supervisor import Supervisor
from services.site.up import ensure_keys

__all__ = ["main"]

_KEY = re.compile(r"^(?P<domain>\d+)/(?P<topic>.+)/(?P<type>\w+::msg::dds_::\w+_)/(?P<hash>RIHS01_[0-9a-f]{64})$")
_TERMINAL = {"done", "failed", "cancelled"}
# The trainer retrains whenever enough samples arrived, whatever the bridge does: not a cycle's cost.
_NOT_CYCLE = ("trainer",)


class PlainWatcher:
    """A plain Zenoh subscriber on ``<domain>/**``: what a ROS 2 machine's router would forward."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: Counter[str] = Counter()
        self.bad: list[str] = []
        self.attachment_sizes: Counter[int] = Counter()
        self.examples: dict[str, str] = {}

    def on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        head = bytes(sample.payload.to_bytes()[:4])
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else b""
        with self.lock:
            self.samples[key] += 1
            self.attachment_sizes[len(attachment)] += 1
            m = _KEY.match(key)
            if m is None or head != b"\x00\x01\x00\x00" or len(attachment) != rmw.ATTACHMENT_BYTES:
                self.bad.append(f"{key} head={head.hex()} attachment={len(attachment)}")
            elif m["topic"] not in self.examples:
                seq, stamp, gid = rmw.parse_attachment(attachment)
                self.examples[m["topic"]] = f"{key}  payload {head.hex(' ')}…  attachment seq={seq} gid={gid.hex()}"


async def _ready(client: httpx.AsyncClient, url: str, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if (await client.get(f"{url}/readyz")).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        await asyncio.sleep(0.25)
    raise TimeoutError(f"{url} not ready within {timeout_s:.0f} s")


async def _job(client: httpx.AsyncClient, motion: str, plants: list[str], label: str) -> dict[str, Any]:
    reply = await client.post(f"{motion}/v1/jobs", json={"plants": plants},
                              headers={"Idempotency-Key": f"ros2-bench-{label}-{time.time_ns()}"})
    reply.raise_for_status()
    job_id = reply.json()["job_id"]
    t0 = time.monotonic()
    while True:
        job = (await client.get(f"{motion}/v1/jobs/{job_id}")).json()
        if job["status"] in _TERMINAL:
            job["wall_s"] = time.monotonic() - t0
            return dict(job)
        await asyncio.sleep(0.25)


def _port_taken(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0


def _pid_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process `pid` so far, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _cpu_s(supervisor: Supervisor, *, leave_out: tuple[str, ...] = ()) -> float:
    """CPU seconds of the children of `supervisor` so far, but those named in `leave_out` (the bench
    reads its own children's counters)."""
    return sum(_pid_cpu_s(c.process.pid) for c in supervisor._children
               if c.process is not None and c.spec.name not in leave_out)


def _bridge_spec(layout: StackLayout) -> Any:
    return next(s for s in stack_specs(layout) if s.name == "g1-ros2_bridge")


async def run(args: argparse.Namespace) -> dict[str, Any]:
    from shared.zenoh_io.session import client_config, open_session

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    # A loaded machine renders the sim's pair slowly: give the camera time rather than fault cycles.
    # (A shared 2-core machine under other work: the camera, the planner side and the lease get room.)
    extra = {"LEAFGRASP_PERCEPTION_GRAB_TIMEOUT_S": str(args.grab_timeout_s),
             "LEAFGRASP_MOTION_LEASE_PERIOD_S": "60", "LEAFGRASP_MOTION_CAPTURE_TIMEOUT_S": "60",
             "LEAFGRASP_MOTION_PLAN_TIMEOUT_S": "60", "LEAFGRASP_MOTION_GRIPPER_REPLY_TIMEOUT_S": "0.5"}
    layout = StackLayout(root=(out / "stack").resolve(), extra_env=extra)
    bridged = StackLayout(root=layout.root, ros2_domain=args.domain, extra_env=extra)
    busy = [p for p in (7447, 8101, 8102, 8103, 8104, 8105, 8106) if _port_taken(p)]
    if busy:
        raise RuntimeError(f"ports {busy} are in use: another stack runs here; the benchmark needs the defaults")
    ensure_keys(layout)
    stack = Supervisor(stack_specs(layout))
    ports = gantry_ports(1)
    motion, bridge_url = f"http://127.0.0.1:{ports.motion}", f"http://127.0.0.1:{ros2_bridge_port(1)}"
    topics = GantryTopics("g1")
    result: dict[str, Any] = {"machine": platform.machine(), "python": platform.python_version(),
                              "plants": args.plants, "rounds": args.rounds, "domain": args.domain}
    watcher = PlainWatcher()
    try:
        await stack.start()
        session = open_session(client_config("tcp/127.0.0.1:7447", connect_timeout_ms=10_000), attempts=2)
        sub = session.declare_subscriber(f"{args.domain}/**", watcher.on_sample)
        async with httpx.AsyncClient(timeout=30.0) as client:
            for url in (motion, f"http://127.0.0.1:{ports.perception}", f"http://127.0.0.1:{ports.grasp}"):
                await _ready(client, url)
            plants = [p["plant_id"] for p in (await client.get(f"{motion}/v1/bed")).json()["plants"][: args.plants]]
            warm = await _job(client, motion, plants[:1], "warm")  # first-cycle costs (homing, model load) aside
            result["warm_up"] = warm["status"]
            cycles: dict[str, list[float]] = {"off": [], "on": []}
            jobs: dict[str, list[float]] = {"off": [], "on": []}
            for r in range(args.rounds):
                for side in ("off", "on"):
                    bridge = Supervisor([_bridge_spec(bridged)]) if side == "on" else None
                    if bridge is not None:
                        await bridge.start()
                        await _ready(client, bridge_url)
                        cpu0 = _cpu_s(bridge)
                    # Every process of the site plus this one (the plain subscriber), over the job:
                    # what the bridge costs the whole site, whatever else the machine is doing.
                    site0 = _cpu_s(stack, leave_out=_NOT_CYCLE) + _pid_cpu_s(os.getpid())
                    try:
                        job = await _job(client, motion, plants, f"{side}{r}")
                    finally:
                        if bridge is not None:
                            # The bridge's own CPU time over the job: load-independent, unlike wall time.
                            result.setdefault("bridge_cpu_s_per_job", []).append(_cpu_s(bridge) - cpu0)
                            status = (await client.get(f"{bridge_url}/v1/bridge")).json()
                            result.setdefault("bridge_status", []).append(
                                {t["topic"]: t["published"] for t in status["topics"]})
                            await bridge.stop()
                    site_cpu = _cpu_s(stack, leave_out=_NOT_CYCLE) + _pid_cpu_s(os.getpid()) - site0
                    if job["status"] == "done" and all(c["outcome"] != "fault" for c in job["cycles"]):
                        # Only whole jobs: a job stopped by a fault spends its CPU on fewer cycles.
                        result.setdefault("site_cpu_s_per_cycle", {"off": [], "on": []})[side].append(
                            site_cpu / len(job["cycles"]))
                    if job["status"] != "done":
                        result.setdefault("failed_jobs", []).append(f"{side}{r}: {job['status']} {job.get('reason')}")
                    # A fault is the machine's load, not the cycle's time: counted, not averaged.
                    done = [c for c in job["cycles"] if c["outcome"] != "fault"]
                    result.setdefault("faulted_cycles", Counter())[side] += len(job["cycles"]) - len(done)
                    cycles[side] += [c["duration_s"] for c in done]
                    jobs[side].append(job["wall_s"])
                    print(f"round {r} bridge {side}: " + ", ".join(
                        f"{c['plant_id']} {c['outcome']} {c['duration_s']:.2f} s" for c in job["cycles"]), flush=True)
            mean_off, mean_on = statistics.fmean(cycles["off"]), statistics.fmean(cycles["on"])
            result["cycles_s"] = cycles
            result["jobs_wall_s"] = jobs
            result["cycle_mean_s"] = {"off": mean_off, "on": mean_on}
            result["cycle_median_s"] = {"off": statistics.median(cycles["off"]), "on": statistics.median(cycles["on"])}
            result["bridge_overhead_pct"] = 100.0 * (mean_on - mean_off) / mean_off
            cpu = result.get("bridge_cpu_s_per_job", [])
            n_on = sum(len(j) for j in [cycles["on"]])
            result["bridge_cpu_s_per_cycle"] = sum(cpu) / max(1, n_on)
            result["bridge_cpu_pct_of_cycle"] = 100.0 * result["bridge_cpu_s_per_cycle"] / mean_on
            site = result["site_cpu_s_per_cycle"]
            extra_cpu = statistics.fmean(site["on"]) + result["bridge_cpu_s_per_cycle"] - statistics.fmean(site["off"])
            result["added_cpu_s_per_cycle"] = extra_cpu
            result["added_cpu_pct_of_cycle"] = 100.0 * extra_cpu / mean_off

            # The 4-plant demo, recorded (bridge on, as a site with ROS 2 users runs it).
            bridge = Supervisor([_bridge_spec(bridged)])
            await bridge.start()
            await _ready(client, bridge_url)
            mcap_path = out / "demo.mcap"
            recording = Recording("tcp/127.0.0.1:7447", mcap_path, gantry="g1")
            await recording.start()
            try:
                demo = await _job(client, motion, plants, "demo")
                # The last plan's wire copy may still be on its way to the file.
                deadline = time.monotonic() + 10
                while (recording.summary.counts[topics.plan_wire] < len(demo["cycles"])
                       and time.monotonic() < deadline):
                    await asyncio.sleep(0.1)
            finally:
                summary = await recording.stop()
            result["demo"] = {"status": demo["status"], "cycles": [
                {k: c.get(k) for k in ("plant_id", "outcome", "plan_id", "duration_s")} for c in demo["cycles"]]}
            result["mcap"] = {"path": str(mcap_path), "bytes": mcap_path.stat().st_size,
                              "summary": summary.lines(), "counts": dict(summary.counts), "types": summary.types}

            # A ROS 2 e-stop, put the way an rmw_zenoh publisher puts it, latches motion.
            estop_key = rmw.data_key(args.domain, topics.estop, Types.EMPTY, type_hash(Types.EMPTY))
            session.put(estop_key, b"\x00\x01\x00\x00\x00", attachment=rmw.attachment(1, time.time_ns(), bytes(16)))
            latched = False
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not latched:
                latched = bool((await client.get(f"{motion}/v1/state")).json().get("estopped"))
                await asyncio.sleep(0.05)
            result["ros2_estop_latched_motion"] = latched
            await bridge.stop()
        sub.undeclare()
        session.close()
    finally:
        await stack.stop()

    with watcher.lock:
        result["plain_subscriber"] = {"samples": sum(watcher.samples.values()), "keys": len(watcher.samples),
                                      "bad": watcher.bad[:20], "attachment_sizes": dict(watcher.attachment_sizes),
                                      "examples": watcher.examples}
    replayed = replay_offline(read_recording(out / "demo.mcap"))
    result["replay"] = [{"scene": r.scene_id, "plant_id": r.plant_id, "identical": r.identical,
                         "differences": r.differences} for r in replayed]
    return result


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plants", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--domain", type=int, default=42)
    parser.add_argument("--out", type=Path, default=Path("runs/ros2"))
    parser.add_argument("--grab-timeout-s", type=float, default=30.0)
    args = parser.parse_args(argv)
    result = asyncio.run(run(args))
    (args.out / "ros2_bench.json").write_text(json.dumps(result, indent=1))
    print(json.dumps({k: result.get(k) for k in ("cycle_mean_s", "cycle_median_s", "bridge_overhead_pct",
                                                 "bridge_cpu_s_per_cycle", "bridge_cpu_pct_of_cycle",
                                                 "site_cpu_s_per_cycle", "added_cpu_s_per_cycle",
                                                 "added_cpu_pct_of_cycle",
                                                 "faulted_cycles", "failed_jobs", "ros2_estop_latched_motion")},
                     indent=1))
    for line in result["mcap"]["summary"]:
        print(line)
    print("plain subscriber:", json.dumps(result["plain_subscriber"], indent=1))
    print("replay:", json.dumps(result["replay"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
