"""shared.zenoh_io against a real router process: pub/sub, queries, liveliness, router restart."""

from __future__ import annotations

import asyncio
import logging
import statistics
import threading
import time
from collections.abc import Awaitable, Callable
from typing import ClassVar, TypeVar

import numpy as np
import pytest
import zenoh
from pydantic import BaseModel

from shared.errors import DependencyUnavailable, LeafGraspError, UnsafeCommand
from shared.router import run_router
from shared.wire import decode, encode
from shared.zenoh_io.keys import (
    SiteTopic,
    Topic,
    alive_key,
    alive_pattern,
    key_for,
    parse_alive_key,
    site_key,
)
from shared.zenoh_io.liveliness import Discovery, alive_keys, declare_alive
from shared.zenoh_io.pubsub import AsyncSubscriber
from shared.zenoh_io.query import QueryReply, QueryRequest, declare_queryable, get, get_one
from shared.zenoh_io.session import client_config, open_session
from tests.integration.conftest import RouterProcess, free_port
from tests.support.wait import async_wait_for

pytestmark = pytest.mark.anyio

OpenSession = Callable[[], zenoh.Session]
T = TypeVar("T")


class Ping(BaseModel):
    SCHEMA: ClassVar[str] = "leafgrasp.test_ping/1"

    seq: int
    note: str = ""


async def probe(pub: zenoh.Session, key: str, sub: AsyncSubscriber, timeout_s: float = 10.0) -> zenoh.Sample:
    """Put on `key` until `sub` receives one: declarations take a moment to reach the publisher."""
    deadline = time.monotonic() + timeout_s
    while True:
        pub.put(key, b"probe")
        try:
            return await sub.recv(timeout_s=0.05)
        except TimeoutError:
            if time.monotonic() > deadline:
                raise


async def first_ok(call: Callable[[], Awaitable[T]], timeout_s: float = 10.0) -> T:
    """Retry `call` while nobody answers yet (DependencyUnavailable), until `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return await call()
        except DependencyUnavailable:
            if time.monotonic() > deadline:
                raise


def test_keys() -> None:
    assert key_for("g1", Topic.PERCEPTION_SCENE) == "leafgrasp/g1/perception/scene"
    assert key_for("g1", Topic.MOTION_ESTOP) == "leafgrasp/g1/motion/estop"
    assert site_key(SiteTopic.MODELS_GRASPCNN_LATEST) == "leafgrasp/site/models/graspcnn/latest"
    assert alive_key("g2", "grasp") == "leafgrasp/g2/alive/grasp"
    assert alive_pattern() == "leafgrasp/*/alive/*"
    assert alive_pattern("g2") == "leafgrasp/g2/alive/*"
    assert parse_alive_key("leafgrasp/g2/alive/grasp") == ("g2", "grasp")
    for bad in [
        ("site", "grasp/plan"),
        ("g/1", "grasp/plan"),
        ("g1", "grasp/*"),
        ("g1", "/plan"),
        ("g1", ""),
    ]:
        with pytest.raises(ValueError):
            key_for(*bad)
    with pytest.raises(ValueError):
        parse_alive_key("leafgrasp/g1/grasp/plan")


async def test_put_reaches_async_subscriber_and_latency(zenoh_session: OpenSession) -> None:
    pub, subscriber_session = zenoh_session(), zenoh_session()
    key = key_for("g1", Topic.PERCEPTION_SCENE)
    async with AsyncSubscriber(subscriber_session, key) as sub:
        await probe(pub, key, sub)
        while sub.qsize():
            await sub.recv()
        depth = np.random.default_rng(1).random((120, 160)).astype(np.float32)
        pub.put(key, encode(Ping(seq=1, note="scene"), {"depth_m": depth}))
        while True:  # stray probes still in flight are skipped
            sample = await sub.recv(timeout_s=5)
            if sample.payload.to_bytes() != b"probe":
                break
        assert str(sample.key_expr) == key
        msg, arrays = decode(sample.payload.to_bytes(), Ping)
        assert msg == Ping(seq=1, note="scene")
        np.testing.assert_array_equal(arrays["depth_m"], depth)

        # put -> sample handed to the asyncio consumer
        loop_lat = []
        for _ in range(100):
            t0 = time.perf_counter()
            pub.put(key, b"x" * 100)
            await sub.recv(timeout_s=5)
            loop_lat.append(time.perf_counter() - t0)

    # put -> zenoh callback (the raw hop, no loop)
    got = threading.Event()
    stamps: list[float] = []

    def on_sample(_sample: zenoh.Sample) -> None:
        stamps.append(time.perf_counter())
        got.set()

    raw = subscriber_session.declare_subscriber(key_for("g1", "test/raw"), on_sample)
    try:
        deadline = time.monotonic() + 10
        while not got.is_set():
            pub.put(key_for("g1", "test/raw"), b"probe")
            await asyncio.to_thread(got.wait, 0.05)
            assert time.monotonic() < deadline, "raw subscriber never got a sample"
        cb_lat = []
        for _ in range(100):
            got.clear()
            t0 = time.perf_counter()
            pub.put(key_for("g1", "test/raw"), b"x" * 100)
            assert await asyncio.to_thread(got.wait, 5)
            cb_lat.append(stamps[-1] - t0)
    finally:
        raw.undeclare()  # type: ignore[no-untyped-call]
    print(
        f"\nzenoh 100 B put->callback median {statistics.median(cb_lat) * 1e3:.3f} ms; "
        f"put->AsyncSubscriber.recv median {statistics.median(loop_lat) * 1e3:.3f} ms "
        f"(p90 {sorted(loop_lat)[89] * 1e3:.3f} ms)"
    )


async def test_slow_consumer_drops_oldest(zenoh_session: OpenSession) -> None:
    pub, subscriber_session = zenoh_session(), zenoh_session()
    data_key, probe_key = key_for("g1", "test/data"), key_for("g1", "test/probe")
    # Declared in this order, so a probe that arrives proves the data subscription is known too.
    async with (
        AsyncSubscriber(subscriber_session, data_key, maxsize=2) as sub,
        AsyncSubscriber(subscriber_session, probe_key) as probe_sub,
    ):
        await probe(pub, probe_key, probe_sub)
        for i in range(10):
            pub.put(data_key, f"m{i}".encode())
        await async_wait_for(lambda: sub.received == 10, 10, "10 samples handed over", interval_s=0.01)
        assert sub.dropped == 8
        assert sub.qsize() == 2
        assert [(await sub.recv()).payload.to_bytes() for _ in range(2)] == [b"m8", b"m9"]
    with pytest.raises(DependencyUnavailable):
        await sub.recv()


async def test_closed_subscriber_ends_iteration(zenoh_session: OpenSession) -> None:
    sub = AsyncSubscriber(zenoh_session(), key_for("g1", "test/none"))
    seen: list[zenoh.Sample] = []

    consuming = asyncio.Event()

    async def consume() -> None:
        consuming.set()  # no await between this and the iteration's wait: it waits when we wake
        async for sample in sub:
            seen.append(sample)

    task = asyncio.create_task(consume(), name="consume")
    await consuming.wait()
    sub.close()
    await asyncio.wait_for(task, 5)
    assert seen == []


async def test_queryable_async_handler_answers_get(zenoh_session: OpenSession) -> None:
    server, caller = zenoh_session(), zenoh_session()
    key = key_for("g1", Topic.GRASP_SAMPLES)
    started: list[float] = []

    async def handler(req: QueryRequest) -> bytes | None:
        started.append(time.monotonic())
        await asyncio.sleep(0.3)  # work that outlives the zenoh callback: the query is held
        fail = req.parameters.get("fail")
        if fail == "unsafe":
            raise UnsafeCommand("descent below the bed")
        if fail == "bug":
            raise RuntimeError("handler bug")
        if fail == "silent":
            return None
        after = int(req.parameters.get("after", "0"))
        return encode(Ping(seq=after + 1, note=(req.payload or b"").decode()))

    async with declare_queryable(server, key, handler) as queryable:

        async def ask() -> QueryReply:
            return await get_one(caller, key, b"hello", parameters={"after": "3", "limit": "5"}, timeout_s=5)

        reply = await first_ok(ask)  # the queryable's declaration takes a moment to spread
        assert reply.ok and reply.key_expr == key
        msg, _ = decode(reply.payload, Ping)
        assert msg == Ping(seq=4, note="hello")

        # Handlers run concurrently on the loop: three 0.3 s queries take ~0.3 s, not 0.9 s.
        started.clear()
        t0 = time.monotonic()
        replies = await asyncio.gather(*(get(caller, key, timeout_s=5) for _ in range(3)))
        assert all(len(r) == 1 and r[0].ok for r in replies)
        assert max(started) - min(started) < 0.25, "handlers were not started concurrently"
        assert time.monotonic() - t0 < 0.85

        with pytest.raises(UnsafeCommand, match="descent below the bed"):
            await get_one(caller, key, parameters={"fail": "unsafe"}, timeout_s=5)
        with pytest.raises(LeafGraspError) as info:
            await get_one(caller, key, parameters={"fail": "bug"}, timeout_s=5)
        assert info.value.code == "internal_error" and "handler bug" not in info.value.message
        t0 = time.monotonic()
        with pytest.raises(DependencyUnavailable, match="no reply"):
            await get_one(caller, key, parameters={"fail": "silent"}, timeout_s=5)
        assert time.monotonic() - t0 < 3, "a query without reply must still be finalised at once"
        assert queryable.served == 4  # the first ask and the three concurrent ones


async def test_liveliness_discovery(zenoh_session: OpenSession) -> None:
    watcher, service, other = zenoh_session(), zenoh_session(), zenoh_session()
    grasp_key, motion_key = alive_key("g1", "grasp"), alive_key("g1", "motion")
    async with Discovery(watcher, alive_pattern("g1")) as discovery:
        token = declare_alive(service, "g1", "grasp")
        # Tokens live as long as their Python objects (or their session): keep references.
        others = [declare_alive(other, "g1", "motion"), declare_alive(other, "g2", "grasp")]
        await discovery.wait_for(grasp_key, timeout_s=10)
        await discovery.wait_for(motion_key, timeout_s=10)
        # Asked from a session without a liveliness subscriber (see alive_keys' docstring).
        assert await alive_keys(service, alive_pattern("g1")) == [grasp_key, motion_key]
        assert alive_key("g2", "grasp") in await alive_keys(service)

        token.undeclare()  # type: ignore[no-untyped-call]
        await discovery.wait_for(grasp_key, present=False, timeout_s=10)
        other.close()  # type: ignore[no-untyped-call]  # a session that ends takes its tokens along
        await discovery.wait_for(motion_key, present=False, timeout_s=10)
        assert discovery.alive == frozenset()
        del others


async def test_router_restart_subscriber_resumes(
    zenoh_router_proc: RouterProcess, zenoh_session: OpenSession
) -> None:
    pub, subscriber_session = zenoh_session(), zenoh_session()
    key = key_for("g1", Topic.MOTION_STATE)

    async def answer(req: QueryRequest) -> bytes:
        return b"pong"

    async with (
        AsyncSubscriber(subscriber_session, key) as sub,
        declare_queryable(subscriber_session, key_for("g1", "test/ping"), answer),
        Discovery(pub, alive_pattern("g1")) as discovery,
    ):
        token = declare_alive(subscriber_session, "g1", "motion")
        await probe(pub, key, sub)
        await discovery.wait_for(alive_key("g1", "motion"), timeout_s=10)

        zenoh_router_proc.kill()
        await discovery.wait_for(alive_key("g1", "motion"), present=False, timeout_s=15)
        t0 = time.monotonic()
        await asyncio.to_thread(zenoh_router_proc.start)
        sample = await probe(pub, key, sub, timeout_s=20)
        resumed_s = time.monotonic() - t0
        assert sample.payload.to_bytes() == b"probe"
        # Queryables and tokens are re-declared by the reconnecting session as well.
        await discovery.wait_for(alive_key("g1", "motion"), timeout_s=15)
        reply = await first_ok(lambda: get_one(pub, key_for("g1", "test/ping"), timeout_s=2), timeout_s=15)
        assert reply.payload == b"pong"
        token.undeclare()  # type: ignore[no-untyped-call]
    print(f"\nzenoh: subscriber resumed {resumed_s:.2f} s after the router restarted")


def test_open_session_gives_up_after_bounded_retries(caplog: pytest.LogCaptureFixture) -> None:
    dead = client_config(f"tcp/127.0.0.1:{free_port()}", connect_timeout_ms=200)
    with caplog.at_level(logging.WARNING, logger="shared.zenoh_io.session"), pytest.raises(DependencyUnavailable):
        open_session(dead, attempts=2, retry_delay_s=0.05)
    assert "attempt 1/2" in caplog.text


async def test_run_router_in_a_thread_until_stopped() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    thread = threading.Thread(target=run_router, args=(endpoint, stop), name="router", daemon=True)
    thread.start()
    try:
        session = await asyncio.to_thread(open_session, client_config(endpoint, connect_timeout_ms=10_000))
        assert session.info.routers_zid()
        session.close()  # type: ignore[no-untyped-call]
    finally:
        stop.set()
        await asyncio.to_thread(thread.join, 10)
    assert not thread.is_alive()


def test_router_process_exits_cleanly_on_sigterm(zenoh_router_proc: RouterProcess) -> None:
    zenoh_router_proc.stop(timeout_s=10)
    assert zenoh_router_proc.proc is not None and zenoh_router_proc.proc.returncode == 0
    assert any("router on" in line and "closed" in line for line in zenoh_router_proc.output)


def test_second_router_on_a_taken_port_fails_loudly(zenoh_router: str) -> None:
    import subprocess
    import sys

    from tests.integration.conftest import REPO_ROOT

    done = subprocess.run(
        [sys.executable, "-c", f"from shared.router import run_router; run_router({zenoh_router!r})"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode != 0
    assert "DependencyUnavailable" in done.stderr
