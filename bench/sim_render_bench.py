"""Sim camera benchmark: milliseconds per rendered stereo pair, as the sim service renders them.

    python -m bench.sim_render_bench [--plants 4] [--height 0.5] [--scale 1.0] [--hog] [--out bench/results/sim_render.json]

For each of the bed's first plants, at the imaging pose a job takes (camera `--height` above the
soil): a cold render (the plant's first view), a warm one (another pose at the same height: the
plant's render cache is warm, as for a retry or a neighbour's read-ahead) and a repeat of that
pose. Wall time and the process's CPU time are both reported: on a shared machine the CPU time is
what an idle machine's wall time would be, roughly (one thread, as the service runs). `--hog` runs one
busy-loop process beside it for the whole run, as the load tests do. `--scale` renders at that share
of the calibration's size, as the sim's opt-in ``LEAFGRASP_SIM_RENDER_SCALE`` does.

Run it against another checkout's code with ``PYTHONPATH=<checkout>`` (it only calls
`Greenhouse.render`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

from services.sim.greenhouse import Greenhouse, GreenhouseConfig
from services.sim.scenes import DEFAULT_CALIBRATION
from shared.machine import kinematics as kin
from shared.machine.limits import MachinePose
from shared.threads import apply_thread_budget

__all__ = ["main", "run_benchmark"]


def _timed(call: object) -> tuple[float, float]:
    wall0, cpu0 = time.perf_counter(), time.process_time()
    call()  # type: ignore[operator]
    return time.perf_counter() - wall0, time.process_time() - cpu0


def run_benchmark(plants: int, height_m: float, difficulty: str = "mixed", scale: float = 1.0) -> dict[str, object]:
    apply_thread_budget(1)  # the sim service's budget (LEAFGRASP_THREADS=1 under `leafgrasp up`)
    calibration = DEFAULT_CALIBRATION if scale == 1.0 else DEFAULT_CALIBRATION.scaled(scale)
    greenhouse = Greenhouse(GreenhouseConfig(difficulty=difficulty, calibration=calibration))
    cal = greenhouse.motion_calibration
    rows: dict[str, list[tuple[float, float]]] = {"cold": [], "warm": [], "repeat": []}
    for plant in greenhouse.bed()[:plants]:
        pose = kin.imaging_pose(cal, plant.x_m, plant.y_m, plant.z_m, height_m)
        moved = MachinePose(pose.x_mm + 7.0, pose.y_mm - 5.0, pose.z_mm)
        rows["cold"].append(_timed(lambda pose=pose: greenhouse.render(pose)))
        rows["warm"].append(_timed(lambda moved=moved: greenhouse.render(moved)))
        rows["repeat"].append(_timed(lambda moved=moved: greenhouse.render(moved)))
    calib = greenhouse.calibration

    def summary(values: list[tuple[float, float]]) -> dict[str, float]:
        wall = [w * 1000 for w, _ in values]
        cpu = [c * 1000 for _, c in values]
        return {"wall_median_ms": round(statistics.median(wall), 1), "wall_max_ms": round(max(wall), 1),
                "cpu_median_ms": round(statistics.median(cpu), 1), "cpu_max_ms": round(max(cpu), 1)}

    return {
        "resolution": f"{calib.width}x{calib.height}",
        "plants": plants,
        "height_m": height_m,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}",
        **{k: summary(v) for k, v in rows.items()},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--plants", type=int, default=4)
    parser.add_argument("--height", type=float, default=kin.DEFAULT_IMAGING_HEIGHT_M, help="camera above the soil (m); motion's imaging_height_m")
    parser.add_argument("--scale", type=float, default=1.0, help="render at this share of the calibration's size")
    parser.add_argument("--hog", action="store_true", help="run one busy-loop process beside the benchmark")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if args.hog else None
    try:
        result = run_benchmark(args.plants, args.height, scale=args.scale)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    result["hog"] = bool(args.hog)
    print(json.dumps(result, indent=2))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
