"""E-stop latency where it used to fail: with the gripper's port gone and during homing.

    python -m bench.estop_safety_bench [--trials 200] [--out bench/results/estop_safety.json]

Real pieces only: the sim twin's grblHAL and XM430 emulators on ptys, the motion service under
uvicorn, ``POST /v1/estop`` without a token (as an operator's panel sends it). Three scenarios,
`trials` e-stops each:

(a) gripper unplugged (its pty closed), gantry moving at 6000 mm/min: the service latches,
    the gantry's feed hold goes out, the gripper's failure is reported;
(b) during homing (grbl ignores a feed hold in Home): the e-stop sends a soft reset (0x18);
    every trial must end with the controller in Alarm (ALARM:6) and unhomed;
(c) both at once: homing with the gripper unplugged.

Latency "device" is from the request until the stop byte reached the controller (feed hold in
(a), soft reset in (b) and (c); stamped by the emulator) and, in (b), until torque off reached
the servo; "call" is the HTTP round trip. Prints markdown and writes the numbers as JSON.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import platform
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx

from bench.motion_bench import AUTH, TOKEN, summary_ms, wait_for
from services.motion.app import create_app
from services.motion.config import MotionSettings
from services.motion.service import MotionService
from services.sim.app import SimTwin
from services.sim.config import SimSettings
from shared.errors import DeviceError
from shared.http import running_server
from shared.protocols.grbl import FEED_HOLD, SOFT_RESET, MachineState

__all__ = ["main", "run_benchmark", "markdown_report"]

log = logging.getLogger("bench.estop_safety")

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "estop_safety.json"


def _stamps(twin: SimTwin, byte: bytes) -> list[float]:
    return twin.gantry.snapshot_stats().realtime_at.get(byte[0], [])


def _estop(http: httpx.Client, reason: str) -> tuple[dict[str, Any], float]:
    started = time.monotonic()
    r = http.post("/v1/estop", json={"reason": reason})  # no token: the e-stop needs none
    call_s = time.monotonic() - started
    r.raise_for_status()
    body: dict[str, Any] = r.json()
    if not body["estopped"]:
        raise RuntimeError(f"e-stop not latched: {body}")
    return body, call_s


def unplugged_moving(http: httpx.Client, twin: SimTwin, svc: MotionService, trials: int) -> dict[str, Any]:
    """(a): the gripper's pty is closed for the whole run; the gantry moves at each e-stop."""
    gantry = svc.gantry
    twin.servo.unplug()
    device_s: list[float] = []
    call_s: list[float] = []
    gripper_errors = 0
    for i in range(trials):
        state = twin.gantry.state
        if state == MachineState.HOLD:
            gantry.resume()
        elif state == MachineState.IDLE:
            gantry.move_to({"X": 2900.0 if twin.gantry.position()["X"] < 1500 else 100.0},
                           feed_mm_per_min=6000.0, wait=False)
        wait_for(lambda: twin.gantry.state == MachineState.RUN, 3.0, "gantry moving")
        n = len(_stamps(twin, FEED_HOLD))
        started = time.monotonic()
        body, call = _estop(http, f"bench (a) {i}")
        call_s.append(call)
        wait_for(lambda n=n: len(_stamps(twin, FEED_HOLD)) > n, 2.0, "feed hold at the controller")  # type: ignore[misc]
        device_s.append(_stamps(twin, FEED_HOLD)[n] - started)
        devices = {d["device"]: d for d in body["devices"]}
        if not devices["gantry"]["ok"]:
            raise RuntimeError(f"trial {i}: the gantry's stop failed: {devices['gantry']}")
        gripper_errors += int(not devices["gripper"]["ok"])
        wait_for(lambda: twin.gantry.state == MachineState.HOLD, 2.0, "gantry held")
    return {"scenario": "gripper unplugged, gantry moving", "trials": trials, "device": summary_ms(device_s),
            "call": summary_ms(call_s), "gripper_reported_failed": gripper_errors}


def _homing_thread(start: Callable[[], object]) -> threading.Thread:
    def run() -> None:
        with contextlib.suppress(DeviceError, httpx.HTTPError):
            start()

    thread = threading.Thread(target=run, name="bench-homing", daemon=True)
    thread.start()
    return thread


def during_homing(
    http: httpx.Client, twin: SimTwin, svc: MotionService, trials: int, *, gripper_unplugged: bool, url: str
) -> dict[str, Any]:
    """(b) / (c): each trial starts a homing cycle, e-stops it, checks the controller is in Alarm
    and unhomed. With the gripper there, the service is reset and homing asked over HTTP; with it
    unplugged the service stays latched (reset needs the gripper), so homing goes to the driver."""
    twin.gantry.config.homing_duration_s = 30.0  # never ends by itself within a trial
    if gripper_unplugged and twin.servo.plugged:
        twin.servo.unplug()
    device_s: list[float] = []
    torque_s: list[float] = []
    call_s: list[float] = []
    alarm_unhomed = 0
    with httpx.Client(base_url=url, timeout=60.0) as homing_http:
        for i in range(trials):
            if gripper_unplugged:
                # Straight to the driver: the latched service refuses homing, and its reset needs
                # the gripper. A soft reset first leaves a held move (grbl takes $H from Idle or Alarm).
                def home() -> None:
                    svc.gantry.soft_reset()
                    svc.gantry.home(timeout_s=60.0)

                thread = _homing_thread(home)
            else:
                http.post("/v1/reset", headers=AUTH).raise_for_status()
                thread = _homing_thread(lambda: homing_http.post("/v1/home", headers=AUTH))
            wait_for(lambda: twin.gantry.state == MachineState.HOME, 5.0, "homing")
            n = len(_stamps(twin, SOFT_RESET))
            offs = len(twin.servo.torque_off_at)
            started = time.monotonic()
            body, call = _estop(http, f"bench homing {i}")
            call_s.append(call)
            wait_for(lambda n=n: len(_stamps(twin, SOFT_RESET)) > n, 2.0, "soft reset at the controller")  # type: ignore[misc]
            device_s.append(_stamps(twin, SOFT_RESET)[n] - started)
            if not gripper_unplugged:
                wait_for(lambda offs=offs: len(twin.servo.torque_off_at) > offs, 2.0, "torque off")  # type: ignore[misc]
                torque_s.append(twin.servo.torque_off_at[offs] - started)
            gantry = {d["device"]: d for d in body["devices"]}["gantry"]
            if gantry["action"] != "soft reset (homing)":
                raise RuntimeError(f"trial {i}: the e-stop did not escalate: {gantry}")
            wait_for(lambda: twin.gantry.state == MachineState.ALARM, 2.0, "alarm after the reset")
            alarm_unhomed += int(not twin.gantry.homed and not svc.gantry.status().homed)
            thread.join(10.0)
    result: dict[str, Any] = {
        "scenario": "during homing" + (", gripper unplugged" if gripper_unplugged else ""),
        "trials": trials,
        "device": summary_ms(device_s),
        "call": summary_ms(call_s),
        "alarm_and_unhomed": alarm_unhomed,
    }
    if torque_s:
        result["torque_off"] = summary_ms(torque_s)
    return result


async def run_benchmark(trials: int, data_dir: Path) -> dict[str, Any]:
    twin = SimTwin(SimSettings(data_dir=data_dir, homing_duration_s=0.1)).start()
    results: list[dict[str, Any]] = []
    try:
        settings = MotionSettings(data_dir=data_dir, api_token=TOKEN, plan_source="none", zenoh_connect="",
                                  gantry_banner_wait_s=0.2)
        svc = MotionService(settings)
        app = create_app(settings, service=svc, wait_connected_s=20.0)
        async with running_server(app, timeout_s=30.0) as url:
            with httpx.Client(base_url=url, timeout=60.0) as http:
                http.post("/v1/home", headers=AUTH).raise_for_status()
                log.info("(b) during homing, %d trials", trials)
                results.append(await asyncio.to_thread(
                    during_homing, http, twin, svc, trials, gripper_unplugged=False, url=url))
                http.post("/v1/reset", headers=AUTH).raise_for_status()
                twin.gantry.config.homing_duration_s = 0.1
                http.post("/v1/home", headers=AUTH).raise_for_status()
                log.info("(a) gripper unplugged, gantry moving, %d trials", trials)
                results.append(await asyncio.to_thread(unplugged_moving, http, twin, svc, trials))
                log.info("(c) during homing with the gripper unplugged, %d trials", trials)
                results.append(await asyncio.to_thread(
                    during_homing, http, twin, svc, trials, gripper_unplugged=True, url=url))
                ready = http.get("/readyz")
                readiness = {"status_code": ready.status_code, **ready.json()}
    finally:
        twin.stop()
    return {
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "python": sys.version.split()[0], "cpus": os.cpu_count(),
                    "load_avg_1m": round(os.getloadavg()[0], 2)},
        "command": f"python -m bench.estop_safety_bench --trials {trials}",
        "results": results,
        "readiness_with_gripper_unplugged": readiness,
    }


def markdown_report(report: dict[str, Any]) -> str:
    lines = [
        f"E-stop via `POST /v1/estop` (no token), {report['machine']['platform']}, "
        f"{report['machine']['cpus']} CPUs, load {report['machine']['load_avg_1m']}:",
        "",
        "| scenario | trials | device median | device p99 | device max | call median | call p99 | checks |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in report["results"]:
        d, c = r["device"], r["call"]
        if "alarm_and_unhomed" in r:
            checks = f"{r['alarm_and_unhomed']}/{r['trials']} ended in Alarm, unhomed"
        else:
            checks = f"{r['gripper_reported_failed']}/{r['trials']} reported the gripper failed, gantry held"
        lines.append(
            f"| {r['scenario']} | {r['trials']} | {d['median_ms']:.2f} ms | {d['p99_ms']:.2f} ms | {d['max_ms']:.2f} ms "
            f"| {c['median_ms']:.2f} ms | {c['p99_ms']:.2f} ms | {checks} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    log.setLevel(logging.INFO)
    with tempfile.TemporaryDirectory(prefix="leafgrasp-estop-bench-") as tmp:
        report = asyncio.run(run_benchmark(args.trials, Path(tmp)))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(markdown_report(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
