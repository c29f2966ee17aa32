"""The sim camera's capture latency in a job, from a stack's log (`leafgrasp up` / `leafgrasp demo`).

    python -m bench.sim_capture_latency LOG [LOG ...] [--out bench/results/sim_capture.json]

Reads the sim's ``sim camera: <plant> pair in <s> s`` lines (one per capture: the wall time from
the request to the pair, a render or the read-ahead's pair) and reports, per log and over all of
them, each plant's first capture (what a job waits for when the camera reaches a plant) and every
capture, in ms.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
from pathlib import Path

__all__ = ["main", "captures"]

_LINE = re.compile(r"sim camera: (\S+) pair in ([0-9.]+) s")


def captures(log: Path) -> list[tuple[str, float]]:
    """(plant id, ms) per capture, in order."""
    return [(m.group(1), float(m.group(2)) * 1000.0) for m in _LINE.finditer(log.read_text(errors="replace"))]


def _summary(values: list[float]) -> dict[str, float | int]:
    if not values:
        return {"n": 0}
    return {"n": len(values), "median_ms": round(statistics.median(values), 1), "max_ms": round(max(values), 1),
            "over_500_ms": sum(v > 500.0 for v in values)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("logs", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    firsts_all: list[float] = []
    every_all: list[float] = []
    per_log = {}
    for log in args.logs:
        seen: set[str] = set()
        firsts = []
        rows = captures(log)
        for plant, ms in rows:
            if plant not in seen:
                seen.add(plant)
                firsts.append(ms)
        firsts_all += firsts
        every_all += [ms for _, ms in rows]
        per_log[str(log)] = {"first_per_plant_ms": [round(v, 1) for v in firsts], "captures": len(rows)}
    result = {"logs": per_log, "first_capture_per_plant": _summary(firsts_all), "every_capture": _summary(every_all)}
    print(json.dumps(result, indent=2))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0 if firsts_all else 1


if __name__ == "__main__":
    raise SystemExit(main())
