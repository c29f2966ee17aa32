"""The stack as `leafgrasp up` runs it, locked down, on free ports (it can run beside another stack).

Starts router (credentials + access control), sim, perception, grasp, motion, the trainer and the
ops service with `stack_specs`, remapping only the ports; then checks what a stranger gets and that the site still
works: the trainer's release (signed envelope with a sequence) is served by grasp; a 2-plant job
ends done and every labelled sample reaches the trainer; the ops service (its own credentials)
sees g1's services, state and plan, finds the trainer, and its e-stop latches motion over Zenoh;
then a session without credentials and
one with a wrong password are refused, gantry 1's perception credentials cannot e-stop motion,
and the operator's can (the latch is reset afterwards). Exit status 0 when all of that holds.

    python -m bench.lockdown_bench --root /tmp/lockdown
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import re
import socket
import sys
import time
from pathlib import Path
from typing import Any

import httpx

from services.site.stack import OPS_PORT, ROUTER_PORT, TRAINER_PORT, StackLayout, gantry_ports, stack_specs
from services.site.supervisor import ChildSpec, Supervisor
from services.site.up import ensure_keys

__all__ = ["main"]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def _remapped(specs: list[ChildSpec]) -> tuple[list[ChildSpec], dict[int, int]]:
    g1 = gantry_ports(1)
    ports = {p: _free_port() for p in (ROUTER_PORT, TRAINER_PORT, OPS_PORT, g1.perception, g1.grasp, g1.motion, g1.sim)}
    pattern = re.compile(r"(?<![0-9])(" + "|".join(str(p) for p in ports) + r")(?![0-9])")

    def remap(text: str) -> str:
        return pattern.sub(lambda m: str(ports[int(m.group(1))]), text)

    out = [dataclasses.replace(s, argv=tuple(remap(a) for a in s.argv), env={k: remap(v) for k, v in s.env.items()},
                               health_url=remap(s.health_url) if s.health_url else None,
                               tcp_port=ports[s.tcp_port] if s.tcp_port else None) for s in specs]
    return out, ports


async def _poll(what: str, check: Any, timeout_s: float, interval_s: float = 0.5) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            value = await check()
            if value:
                return value
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not within {timeout_s:g} s")
        await asyncio.sleep(interval_s)


async def _strangers(layout: StackLayout, router: str, motion_url: str, http: httpx.AsyncClient) -> dict[str, Any]:
    from shared.errors import DependencyUnavailable
    from shared.messages import EstopRequest
    from shared.wire import encode
    from shared.zenoh_io.access import ZenohCredentials, load_credentials
    from shared.zenoh_io.keys import Topic, key_for
    from shared.zenoh_io.session import client_config, open_session

    result: dict[str, Any] = {}
    for name, creds in (("no credentials", None), ("wrong password", ZenohCredentials("motion@g1", "guess"))):
        t0 = time.perf_counter()
        try:
            session = await asyncio.to_thread(open_session, client_config(router, connect_timeout_ms=1500,
                                                                          credentials=creds), attempts=1)
            session.close()  # type: ignore[no-untyped-call]
            result[name] = "ADMITTED"
        except DependencyUnavailable:
            result[name] = f"refused ({time.perf_counter() - t0:.1f} s)"
    async def latched() -> bool:
        return bool((await http.get(motion_url + "/v1/state")).json().get("estopped"))

    for user, label in (("perception@g1", "perception's forged e-stop latched motion"),
                        ("operator", "the operator's e-stop latched motion")):
        service, _, gantry = user.partition("@")
        creds = load_credentials(layout.zenoh_credentials(service, gantry or None))
        session = await asyncio.to_thread(open_session, client_config(router, connect_timeout_ms=5000, credentials=creds))
        try:
            session.put(key_for("g1", Topic.MOTION_ESTOP), encode(EstopRequest(reason=f"e-stop from {user}")))
            # A delivered e-stop latches in milliseconds; 3 s without one is a refusal.
            try:
                await _poll(label, latched, 3.0, 0.05)
                result[label] = True
            except TimeoutError:
                result[label] = False
        finally:
            session.close()  # type: ignore[no-untyped-call]
    await http.post(motion_url + "/v1/reset")
    return result


async def run(root: Path) -> dict[str, Any]:
    layout = StackLayout(root=root, gantries=1, extra_env={"LEAFGRASP_SIM_RENDER_SCALE": "0.5"})
    ensure_keys(layout)
    specs, ports = _remapped(stack_specs(layout))
    g1 = gantry_ports(1)
    motion, grasp = f"http://127.0.0.1:{ports[g1.motion]}", f"http://127.0.0.1:{ports[g1.grasp]}"
    trainer, router = f"http://127.0.0.1:{ports[TRAINER_PORT]}", f"tcp/127.0.0.1:{ports[ROUTER_PORT]}"
    ops = f"http://127.0.0.1:{ports[OPS_PORT]}"
    report: dict[str, Any] = {}
    t0 = time.monotonic()
    with open(root / "stack.log", "w") as log:
        supervisor = Supervisor(specs, stream=log)
        await supervisor.start()
        try:
            async with httpx.AsyncClient(timeout=20.0) as http:
                for url in (motion, grasp):
                    await _poll(f"{url}/readyz", lambda u=url: _ok(http, u + "/readyz"), 120)
                report["up_s"] = round(time.monotonic() - t0, 1)
                info = await _poll("grasp serving the trainer's release", lambda: _release(http, grasp), 60)
                report["grasp_model"] = {k: info.get(k) for k in ("version", "source", "sequence", "highest_sequence")}
                bed = (await http.get(motion + "/v1/bed")).json()["plants"]
                job_id = (await http.post(motion + "/v1/jobs", json={"plants": [p["plant_id"] for p in bed[:2]]})).json()["job_id"]
                job = await _poll("the job to end", lambda: _ended(http, f"{motion}/v1/jobs/{job_id}"), 600, 1.0)
                report["job"] = {"status": job["status"], "outcomes": [c["outcome"] for c in job["cycles"]]}
                labelled = sum(1 for c in job["cycles"] if c["outcome"] in ("sampled", "empty"))

                async def pulled() -> int | None:
                    view = (await http.get(trainer + "/v1/gantries")).json()
                    return view["total_samples"] if view["total_samples"] >= labelled else None
                report["trainer_samples"] = await _poll("the trainer's pull", pulled, 90, 1.0) if labelled else 0
                report["labelled"] = labelled
                report["ops"] = await _ops_view(ops, motion, http)
                report["strangers"] = await _strangers(layout, router, motion, http)
        finally:
            await supervisor.stop()
    report["crashes"] = supervisor.crashes
    report["total_s"] = round(time.monotonic() - t0, 1)
    return report


async def _ops_view(ops: str, motion_url: str, http: httpx.AsyncClient) -> dict[str, Any]:
    """The ops service under its own credentials: it found g1 by liveliness and asked each service
    where its HTTP API is (``…/<service>/http``), follows motion's state and grasp's plans, found
    the trainer (``site/trainer/http``), and its e-stop goes over Zenoh (latch source ``zenoh``)."""
    async def g1() -> dict[str, Any] | None:
        gantries = (await http.get(ops + "/v1/gantries")).json()["gantries"]
        view: dict[str, Any] | None = next((g for g in gantries if g["gantry_id"] == "g1"), None)
        ready = (view is not None and view["reachable"] and view["state_age_s"] is not None
                 and view["last_plan"] is not None)
        return view if ready else None

    result: dict[str, Any] = {}
    try:
        view = await _poll("ops seeing g1 (services, state, plan)", g1, 30)
        result["g1"] = {"services": sorted(view["services"]), "reachable": view["reachable"],
                        "state_age_s": view["state_age_s"], "has_plan": view["last_plan"] is not None}
    except TimeoutError as exc:
        result["g1"] = f"MISSING: {exc}"
    try:
        result["trainer_reachable"] = bool(await _poll(
            "ops finding the trainer", lambda: _json_field(http, ops + "/v1/trainer", "reachable"), 30))
    except TimeoutError:
        result["trainer_reachable"] = False
    reply = (await http.post(ops + "/v1/gantries/g1/estop", json={"reason": "ops drill"})).json()
    latch = (await http.get(motion_url + "/v1/state")).json().get("latch") or {}
    result["estop"] = {"confirmed": reply["all_confirmed"], "latch_source": latch.get("source"),
                       "latch_reason": latch.get("reason")}
    await http.post(motion_url + "/v1/reset")
    return result


async def _json_field(http: httpx.AsyncClient, url: str, field: str) -> Any:
    return (await http.get(url)).json().get(field)


async def _ok(http: httpx.AsyncClient, url: str) -> bool:
    return (await http.get(url)).status_code == 200


async def _release(http: httpx.AsyncClient, grasp: str) -> dict[str, Any] | None:
    info: dict[str, Any] = (await http.get(grasp + "/v1/model")).json()
    return info if info.get("source") == "release" else None


async def _ended(http: httpx.AsyncClient, url: str) -> dict[str, Any] | None:
    job: dict[str, Any] = (await http.get(url)).json()
    return job if job["status"] in ("done", "failed", "cancelled") else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.lockdown_bench", description=__doc__)
    parser.add_argument("--root", type=Path, required=True, help="runtime folder (created)")
    args = parser.parse_args(argv)
    args.root.mkdir(parents=True, exist_ok=True)
    report = asyncio.run(run(args.root.resolve()))
    print(json.dumps(report, indent=2))
    ok = (report["job"]["status"] == "done" and report["trainer_samples"] == report["labelled"]
          and not report["crashes"]
          and all(str(report["strangers"][k]).startswith("refused") for k in ("no credentials", "wrong password"))
          and report["strangers"]["perception's forged e-stop latched motion"] is False
          and report["strangers"]["the operator's e-stop latched motion"] is True
          and isinstance(report["ops"]["g1"], dict)
          and report["ops"]["g1"]["services"] == ["grasp", "motion", "perception"]
          and report["ops"]["trainer_reachable"] is True
          and report["ops"]["estop"] == {"confirmed": True, "latch_source": "zenoh", "latch_reason": "ops drill"})
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
