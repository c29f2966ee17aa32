"""The gantry driver's bounded queue: travel after the host dies, and what it costs in move time.

    python -m bench.gantry_queue_bench [--trials 3]

(a) A driver in a child process homes the grblHAL emulator (on a real pty), starts X 0 → 2900 mm
at 15000 mm/min with wait=False and is SIGKILLed at X ≈ 600 mm (no stop byte, no close): the
travel until the controller is idle, with the bound on (the defaults) and off
(``max_queued_travel_mm = max_segment_mm = 1e9``: one line to the target, the driver before the
bound). (b) A job-like travel path (Z up 200 mm, a 1253 mm diagonal, Z down 200 mm at 15000
mm/min) timed with the bound on and off, alternating, driver and emulator in this process.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

from services.motion.grbl_driver import GrblConfig, GrblDriver
from services.sim.grbl_emulator import GrblEmulator, GrblEmulatorConfig
from shared.protocols.grbl import MachineState

_CHILD = """
import sys
from services.motion.grbl_driver import GrblConfig, GrblDriver
kw = {} if sys.argv[2] == "bounded" else {"max_queued_travel_mm": 1e9, "max_segment_mm": 1e9}
d = GrblDriver(GrblConfig(port=sys.argv[1], banner_wait_s=0.05, **kw))
d.connect()
d.home()
d.move_to({"X": 2900.0}, feed_mm_per_min=15000, wait=False)
print("moving", flush=True)
sys.stdin.read()
"""
_UNBOUNDED = {"max_queued_travel_mm": 1e9, "max_segment_mm": 1e9}


def _until(predicate: object, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():  # type: ignore[operator]
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met")
        time.sleep(0.002)


def travel_after_kill(mode: str) -> tuple[float, float]:
    root = Path(__file__).resolve().parents[1]
    emu = GrblEmulator(GrblEmulatorConfig(homing_duration_s=0.05)).start()
    try:
        with subprocess.Popen(
            [sys.executable, "-c", _CHILD, emu.port, mode],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONPATH": str(root)},
        ) as child:
            assert child.stdout is not None and child.stdout.readline().strip() == "moving"
            _until(lambda: emu.position()["X"] > 600.0, 10)
            at_kill = emu.position()["X"]
            os.kill(child.pid, signal.SIGKILL)
            child.wait()
        _until(lambda: emu.state == MachineState.IDLE, 20)
        return at_kill, emu.position()["X"] - at_kill
    finally:
        emu.stop()


def path_times(trials: int) -> dict[str, list[float]]:
    emu = GrblEmulator(GrblEmulatorConfig(homing_duration_s=0.05)).start()
    times: dict[str, list[float]] = {"bounded": [], "unbounded": []}
    try:
        for _ in range(trials):
            for mode, times_s in times.items():
                extra = {} if mode == "bounded" else _UNBOUNDED
                driver = GrblDriver(GrblConfig.model_validate({"port": emu.port, "banner_wait_s": 0.05, **extra}))
                driver.connect()
                try:
                    driver.home()
                    driver.move_path([{"X": 100.0, "Y": 100.0, "Z": 300.0}], feed_mm_per_min=20000)
                    driver.wait_idle()
                    t0 = time.monotonic()
                    path = [{"Z": 500.0}, {"X": 1200.0, "Y": 700.0}, {"Z": 300.0}]
                    driver.move_path(path, feed_mm_per_min=15000)
                    driver.wait_idle()
                    times_s.append(time.monotonic() - t0)
                finally:
                    driver.close()
    finally:
        emu.stop()
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=3)
    args = parser.parse_args()
    print(f"bound: {GrblConfig(port='-').max_queued_travel_mm:g} mm queued, {GrblConfig(port='-').max_segment_mm:g} mm segments")
    for mode in ("unbounded", "bounded"):
        for _ in range(args.trials):
            at_kill, travelled = travel_after_kill(mode)
            print(f"kill, {mode}: {travelled:.1f} mm after the kill (killed at X = {at_kill:.0f} mm)")
    nominal = (200 + math.dist((100, 100), (1200, 700)) + 200) / (15000 / 60)
    for mode, times_s in path_times(args.trials).items():
        print(f"travel path, {mode}: median {statistics.median(times_s):.3f} s (min {min(times_s):.3f}, "
              f"max {max(times_s):.3f}; nominal {nominal:.3f} s; n = {len(times_s)})")


if __name__ == "__main__":
    main()
