"""Two motion services that start at the same instant under one gantry id: exactly one runs.

The old check (ask whether a motion service is alive, then declare one's own token) let both
through when both asked before either had declared. `claim_gantry` stakes its claim before it
looks; these tests start claimants together on a real router and count winners, and show that
the same harness does catch the naive check (so a return of the race would fail them).
"""

from __future__ import annotations

import asyncio
import functools
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.motion.gantry_claim import DuplicateGantry, GantryClaim, claim_gantry, new_rank
from shared.zenoh_io.keys import alive_key, claim_pattern
from tests.integration.conftest import REPO_ROOT, RouterProcess, free_port
from tests.support.procs import stop_processes
from tests.support.wait import async_wait_for, wait_for

pytestmark = pytest.mark.timeout(240)

G = "g1"


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


async def _naive_claim(session: zenoh.Session, gantry_id: str) -> zenoh.LivelinessToken:
    """The check this replaced: look, then declare."""
    key = alive_key(gantry_id, "motion")
    replies = await asyncio.to_thread(lambda: list(session.liveliness().get(key, timeout=1.0)))
    if any(r.ok is not None for r in replies):
        raise DuplicateGantry("already alive")
    return session.liveliness().declare_token(key)


async def _race(sessions: list[zenoh.Session], naive: bool) -> int:
    """Every session claims g1 at once; the number of winners (their claims withdrawn after)."""

    async def one(session: zenoh.Session) -> GantryClaim | zenoh.LivelinessToken | None:
        try:
            return await (_naive_claim(session, G) if naive else claim_gantry(session, G, new_rank()))
        except DuplicateGantry:
            return None

    results = await asyncio.gather(*(one(s) for s in sessions))
    won = [r for r in results if r is not None]
    for r in won:
        if isinstance(r, GantryClaim):
            r.release()
        else:
            r.undeclare()  # type: ignore[no-untyped-call]
    # Withdrawn at the router before the next round (its claimants query through other sessions).
    for pattern in (claim_pattern(G, "motion"), alive_key(G, "motion")):
        await async_wait_for(functools.partial(_none_under, sessions[0], pattern), 5.0, f"nothing left under {pattern}")
    return len(won)


def _none_under(session: zenoh.Session, pattern: str) -> bool:
    return not _tokens(session, pattern)


def _tokens(session: zenoh.Session, pattern: str) -> list[str]:
    return sorted({str(r.ok.key_expr) for r in session.liveliness().get(pattern, timeout=1.0) if r.ok is not None})


@pytest.mark.anyio
async def test_claims_staked_at_the_same_instant_leave_exactly_one_winner(
    zenoh_session: Callable[[], zenoh.Session],
) -> None:
    sessions = [zenoh_session() for _ in range(5)]
    for n in (2, 2, 3, 5):  # rounds, each with a fresh set of claimants
        winners = await _race(sessions[:n], naive=False)
        assert winners == 1, f"{n} claimants at once: {winners} winners"
    # The harness catches the race: the naive look-then-declare lets more than one through.
    naive = [await _race(sessions[:n], naive=True) for n in (2, 3, 5)]
    print(f"claim_gantry: 1 winner in every round; naive look-then-declare: {naive} winners of 2, 3, 5")
    assert max(naive) > 1, f"the naive check was never raced here ({naive} winners): this test proves nothing"


def _sockets_to(pid: int, port: int) -> int:
    """Established TCP connections of process `pid` to `port` on this host (from /proc)."""
    inodes = set()
    try:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return 0
    count = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                cols = line.split()
                if cols[3] == "01" and int(cols[2].rsplit(":", 1)[1], 16) == port and cols[9] in inodes:
                    count += 1
    return count


def test_two_motion_processes_started_together_leave_one_running(tmp_path: Path) -> None:
    """Two `python -m services.motion` under g1, released onto the router at the same instant: the
    router is stopped (SIGSTOP) while both start, so that each one's connection waits in the
    router's accept queue; once both wait, the router resumes and both sessions open, query and
    declare within milliseconds of each other. One exits 2, the other keeps running and holds the
    only claim."""
    router = RouterProcess(free_port())
    router.start()
    port = int(router.endpoint.rsplit(":", 1)[1])
    assert router.proc is not None
    procs: list[subprocess.Popen[bytes]] = []
    logs = [tmp_path / f"motion{n}.log" for n in (1, 2)]
    try:
        os.kill(router.proc.pid, signal.SIGSTOP)
        for n, log in zip((1, 2), logs, strict=True):
            env = {**os.environ, "LEAFGRASP_GANTRY_ID": G, "LEAFGRASP_ZENOH_CONNECT": router.endpoint,
                   "LEAFGRASP_DATA_DIR": str(tmp_path / f"motion{n}"), "LEAFGRASP_MOTION_PLAN_SOURCE": "none",
                   "LEAFGRASP_MOTION_HTTP_PORT": str(free_port())}
            with open(log, "wb") as sink:  # a file, not a pipe: nobody reads the survivor's log meanwhile
                procs.append(subprocess.Popen([sys.executable, "-m", "services.motion"], cwd=REPO_ROOT, env=env,
                                              stdout=subprocess.DEVNULL, stderr=sink))
        # Both importing, then connecting (each attempt lasts 1 s, 0.2-2 s apart): wait for a moment
        # when both have a connection queued at the stopped router.
        wait_for(lambda: all(_sockets_to(p.pid, port) for p in procs) or any(p.poll() is not None for p in procs),
                 120.0, "both motion processes waiting at the router", interval_s=0.005)
        assert all(p.poll() is None for p in procs), "a motion process exited before the router resumed"
        os.kill(router.proc.pid, signal.SIGCONT)
        released = time.monotonic()
        wait_for(lambda: any(p.poll() is not None for p in procs), 60.0, "one motion process to exit")
        exited = [p for p in procs if p.poll() is not None]
        assert len(exited) == 1, "both motion processes exited"
        loser = exited[0]
        err = logs[procs.index(loser)].read_text()
        assert loser.returncode == 2, err[-2000:]
        print(f"loser exited 2 after {time.monotonic() - released:.2f} s:",
              next((ln[ln.index("another"):] for ln in err.splitlines() if "another motion service" in ln), "?"))
        survivor = next(p for p in procs if p is not loser)
        observer = zenoh.open(_observer_config(router.endpoint))
        try:
            wait_for(lambda: _tokens(observer, alive_key(G, "motion")), 30.0, "the survivor alive on zenoh")
            claims = _tokens(observer, claim_pattern(G, "motion"))
            assert len(claims) == 1, claims
            assert survivor.poll() is None, "the survivor exited"
        finally:
            observer.close()  # type: ignore[no-untyped-call]
    finally:
        if router.proc is not None and router.proc.poll() is None:
            os.kill(router.proc.pid, signal.SIGCONT)
        stop_processes(procs)
        router.kill()


def _observer_config(endpoint: str) -> Any:
    from shared.zenoh_io.session import client_config

    return client_config(endpoint, connect_timeout_ms=5000)
