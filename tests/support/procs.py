"""Stopping the real service processes a test started."""

from __future__ import annotations

import subprocess
from collections.abc import Sequence


def stop_processes(procs: Sequence[subprocess.Popen[bytes] | subprocess.Popen[str]], grace_s: float = 15.0) -> None:
    """SIGTERM every process still running, last started first; SIGKILL whichever outlives `grace_s`."""
    for p in reversed(procs):
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
