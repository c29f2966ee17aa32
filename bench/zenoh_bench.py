"""Zenoh transport alone: a payload through a real router to another process and a tiny reply back.

Separates what the wire costs from what a service does with a message: the stack benchmark's
"added by the Zenoh path" is this plus queueing, decoding and publishing inside the services.

    python -m bench.zenoh_bench [--sizes-mb 10.9 4.9 1.0 0.1] [--n 25] [--no-shared-memory]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Sequence

import numpy as np
import zenoh

from shared.zenoh_io.session import client_config

__all__ = ["main"]

_DATA, _ACK = "leafgrasp/bench/zenoh/data", "leafgrasp/bench/zenoh/ack"


def _config(endpoint: str, shared_memory: bool) -> zenoh.Config:
    cfg = client_config(endpoint)
    cfg.insert_json5("transport/shared_memory/enabled", "true" if shared_memory else "false")
    return cfg


def _echo(endpoint: str, seconds: float, shared_memory: bool) -> None:
    """The other process: copy each payload out (as a service does) and answer with its length."""
    session = zenoh.open(_config(endpoint, shared_memory))

    def on_sample(sample: zenoh.Sample) -> None:
        session.put(_ACK, str(len(sample.payload.to_bytes())))

    session.declare_subscriber(_DATA, on_sample)
    time.sleep(seconds)
    session.close()


def _round_trips_ms(endpoint: str, sizes_mb: Sequence[float], n: int,
                    shared_memory: bool) -> dict[float, list[float]]:
    session = zenoh.open(_config(endpoint, shared_memory))
    acked = threading.Event()
    session.declare_subscriber(_ACK, lambda _sample: acked.set())
    publisher = session.declare_publisher(_DATA)
    time.sleep(1.0)  # let the echo process's subscription reach the router
    out: dict[float, list[float]] = {}
    rng = np.random.default_rng(0)
    for mb in sizes_mb:
        payload = rng.integers(0, 255, int(mb * 1e6), dtype=np.uint8).tobytes()
        times = []
        for _ in range(n + 5):  # the first 5 warm the path up
            acked.clear()
            t0 = time.perf_counter()
            publisher.put(payload)
            if not acked.wait(10.0):
                raise TimeoutError(f"no reply to a {mb} MB payload within 10 s")
            times.append((time.perf_counter() - t0) * 1000)
        out[mb] = times[5:]
    session.close()
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.zenoh_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--sizes-mb", type=float, nargs="+", default=[10.9, 4.9, 1.0, 0.1])
    parser.add_argument("--n", type=int, default=25)
    parser.add_argument("--endpoint", default="tcp/127.0.0.1:7469")
    parser.add_argument("--no-shared-memory", action="store_true", help="both clients copy over the socket")
    parser.add_argument("--echo-s", type=float, help=argparse.SUPPRESS)  # internal: run as the echo process
    args = parser.parse_args(argv)
    if args.echo_s is not None:
        _echo(args.endpoint, args.echo_s, not args.no_shared_memory)
        return 0
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [os.getcwd(), os.environ.get("PYTHONPATH")]))}
    router = subprocess.Popen([sys.executable, "-m", "shared.router", "--listen", args.endpoint], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    echo = None
    try:
        time.sleep(1.5)
        if router.poll() is not None:
            print(f"zenoh_bench: error: the router could not listen on {args.endpoint} (port in use? "
                  "pass --endpoint)", file=sys.stderr)
            return 2
        echo = subprocess.Popen([sys.executable, "-m", "bench.zenoh_bench", "--endpoint", args.endpoint,
                                 "--echo-s", str(30 + 2 * args.n),
                                 *(["--no-shared-memory"] if args.no_shared_memory else [])], env=env)
        time.sleep(1.5)
        results = _round_trips_ms(args.endpoint, args.sizes_mb, args.n, not args.no_shared_memory)
    finally:
        for proc in (echo, router):
            if proc is not None:
                proc.terminate()
                proc.wait(timeout=10)
    print("| payload MB | round trip p50 ms | p90 ms |\n|---:|---:|---:|")
    for mb, times in results.items():
        print(f"| {mb:g} | {statistics.median(times):.2f} | {float(np.percentile(times, 90)):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
