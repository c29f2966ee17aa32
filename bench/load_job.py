"""One `leafgrasp up` and a 4-plant job over HTTP (the load runs of BENCHMARKS.md "Reliability — load").

    python -m bench.load_job RUNROOT [A03,B02,A01]   # prints one JSON line: readiness, the job, its cycles

Starts the stack as a user would, waits for perception, grasp and motion to be ready, submits
``POST /v1/jobs`` for the bed's first four plants (or the plants given, in that order), polls it to its end, reads perception's frame
budget, and stops the stack with Ctrl-C's signal. Run it beside a CPU hog (`bench/load_runs.sh`).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

__all__ = ["main"]

_READY_S, _JOB_S = 240.0, 900.0


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    root = Path(args[0] if args else "runs/load")
    leafgrasp = Path(sys.executable).with_name("leafgrasp")
    with open(f"{root}.log", "w") as log:
        up = subprocess.Popen([str(leafgrasp), "up", "--root", str(root)], stdout=log, stderr=subprocess.STDOUT)
    started = time.monotonic()
    result: dict[str, Any] = {"run": str(root)}
    try:
        with httpx.Client(timeout=30.0) as client:
            while True:
                try:
                    if all(client.get(f"http://127.0.0.1:{p}/readyz").status_code == 200 for p in (8101, 8102, 8103)):
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() - started > _READY_S:
                    result["status"] = "not ready"
                    return 1
                time.sleep(0.5)
            result["ready_s"] = round(time.monotonic() - started, 1)
            bed = client.get("http://127.0.0.1:8103/v1/bed").json()["plants"]
            plants = args[1].split(",") if len(args) > 1 else [p["plant_id"] for p in bed[:4]]
            job = client.post("http://127.0.0.1:8103/v1/jobs", json={"plants": plants}).json()
            submitted = time.monotonic()
            while job["status"] not in ("done", "failed", "cancelled") and time.monotonic() - submitted < _JOB_S:
                time.sleep(1.0)
                job = client.get(f"http://127.0.0.1:8103/v1/jobs/{job['job_id']}").json()
            result.update(status=job["status"], reason=job.get("reason"), job_s=round(time.monotonic() - submitted, 1),
                          cycles=[(c["plant_id"], c["outcome"], (c.get("reason") or "")[:80], c.get("duration_s"))
                                  for c in job["cycles"]])
            result["frame_budget"] = client.get("http://127.0.0.1:8101/v1/camera").json().get("frame_budget")
        return 0 if result["status"] == "done" else 1
    finally:
        up.send_signal(signal.SIGINT)
        try:
            up.wait(60)
        except subprocess.TimeoutExpired:
            up.kill()
            up.wait()
        print(json.dumps(result), flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
