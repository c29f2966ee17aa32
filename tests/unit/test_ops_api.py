"""The ops service's HTTP edge on its own (uvicorn, no gantry yet): token rules, error bodies,
the page and its vendored scripts, and the merged event stream's resumption by Last-Event-ID.
The whole site behind it is tests/e2e/test_ops_dashboard.py."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import pytest

from services.ops.app import STATIC_DIR, create_app
from services.ops.config import OpsSettings
from services.ops.relay import parse_sse
from shared.http import running_server
from shared.zenoh_io.access import credentials_path, generate_credentials
from tests.support.wait import async_wait_for

pytestmark = pytest.mark.anyio

TOKEN = "ops-test-token-0123456789"


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture
async def ops(tmp_path: Path) -> AsyncIterator[tuple[httpx.AsyncClient, object]]:
    # No router at this endpoint: the node keeps trying in the background, the API answers.
    # Outside development a Zenoh session needs its credentials (the ops user's, as the stack writes them).
    generate_credentials(tmp_path / "zenoh", [])
    settings = OpsSettings(http_port=0, zenoh_connect="tcp/127.0.0.1:9", api_token=TOKEN, environment="test",
                           zenoh_credentials=credentials_path(tmp_path / "zenoh", "ops"))
    app = create_app(settings)
    async with running_server(app) as url, httpx.AsyncClient(base_url=url, timeout=10.0) as client:
        yield client, app.state.service


async def test_mutating_routes_need_the_token_but_estop_does_not(ops) -> None:  # noqa: ANN001
    client, _ = ops
    for path in ("/v1/gantries/g1/jobs", "/v1/gantries/g1/reset", "/v1/gantries/g1/jobs/j1/cancel"):
        reply = await client.post(path, json={"plants": ["A01"]})
        assert reply.status_code == 401, (path, reply.text)
        assert reply.json()["error"]["code"] == "unauthorized"
    wrong = await client.post("/v1/gantries/g1/jobs", json={"plants": ["A01"]},
                              headers={"Authorization": "Bearer not-the-token-at-all"})
    assert wrong.status_code == 401
    # With the token the request gets as far as the gantry, which is not alive.
    right = await client.post("/v1/gantries/g1/jobs", json={"plants": ["A01"]},
                              headers={"Authorization": f"Bearer {TOKEN}"})
    assert right.status_code == 404 and right.json()["error"]["code"] == "unknown_gantry"
    # Stopping never waits for a login.
    for path in ("/v1/estop", "/v1/gantries/g1/estop"):
        reply = await client.post(path)
        assert reply.status_code in (200, 404), (path, reply.text)
        assert reply.status_code != 401
    site = (await client.post("/v1/estop", json={"reason": "drill"})).json()
    assert site == {"results": [], "all_confirmed": False}  # nobody alive to stop: not "confirmed"


async def test_bad_input_is_a_4xx_with_a_code_and_a_sentence(ops) -> None:  # noqa: ANN001
    client, _ = ops
    auth = {"Authorization": f"Bearer {TOKEN}"}
    cases = [
        client.get("/v1/jobs", params={"cursor": "%%%not-a-cursor"}),
        client.get("/v1/jobs", params={"status": "sideways"}),
        client.get("/v1/jobs", params={"limit": 0}),
        client.get("/v1/gantries/not/a/gantry"),
        client.get("/v1/gantries/g1"),
        client.post("/v1/gantries/g1/jobs", json={"plants": []}, headers=auth),
        client.post("/v1/estop", json={"reason": "x" * 501}),
        client.get("/v1/events", headers={"Last-Event-ID": "yesterday"}),
    ]
    for reply in await asyncio.gather(*cases):
        assert 400 <= reply.status_code < 500, (reply.request.url, reply.text)
        error = reply.json()["error"]
        assert error["code"] and error["message"].strip(), reply.text


async def test_page_and_vendored_scripts_are_served(ops) -> None:  # noqa: ANN001
    client, _ = ops
    page = await client.get("/")
    assert page.status_code == 200 and 'sse-connect="/v1/events"' in page.text
    for src in ("/static/vendor/htmx.org-2.0.11/htmx.min.js", "/static/vendor/htmx-ext-sse-2.2.4/sse.js",
                "/static/app.js", "/static/app.css"):
        assert f'"{src}"' in page.text or src.endswith(".css"), src
        reply = await client.get(src)
        assert reply.status_code == 200 and len(reply.content) > 500, src
    for vendored in ("htmx.org-2.0.11", "htmx-ext-sse-2.2.4"):
        assert "Permission to use, copy, modify" in (STATIC_DIR / "vendor" / vendored / "LICENSE").read_text()
    spec = (await client.get("/openapi.json")).json()
    for path in ("/v1/gantries", "/v1/jobs", "/v1/gantries/{gantry_id}/jobs", "/v1/estop",
                 "/v1/gantries/{gantry_id}/estop", "/v1/gantries/{gantry_id}/picture", "/v1/trainer", "/v1/events"):
        assert path in spec["paths"], path
    assert not any(p.startswith("/ui/") for p in spec["paths"])  # page fragments are not the API


async def _read_events(
    client: httpx.AsyncClient, last_id: int | None, until_id: int, got: list[tuple[int, str]] | None = None
) -> list[tuple[int, str]]:
    """The events read (also appended to `got` as they come, for a caller that waits on them)."""
    headers = {} if last_id is None else {"Last-Event-ID": str(last_id)}
    got = [] if got is None else got
    async with client.stream("GET", "/v1/events", headers=headers) as reply:
        assert reply.status_code == 200 and reply.headers["content-type"].startswith("text/event-stream")
        async for event in parse_sse(reply.aiter_lines()):
            assert event.id is not None
            got.append((event.id, event.type))
            if event.id >= until_id:
                return got
    return got


async def test_the_merged_stream_resumes_after_the_last_event_id(ops) -> None:  # noqa: ANN001
    client, service = ops
    hub = service.view.events
    published = [hub.publish("cycle", {"gantry_id": "g1", "n": i}).id for i in range(5)]
    # A client that saw up to the second event gets exactly the rest, in order, then live ones.
    seen: list[tuple[int, str]] = []
    reader = asyncio.create_task(_read_events(client, published[1], published[-1] + 1, seen))
    # The replay read first: the next event is then published while the client is connected (live).
    await async_wait_for(lambda: len(seen) >= 3 or reader.done(), 10.0, "the replayed events read")
    late = hub.publish("job", {"gantry_id": "g2"}).id
    got = await asyncio.wait_for(reader, 10)
    assert [i for i, _ in got] == [*published[2:], late]
    assert got[-1][1] == "job"
    # An id from another life of the service (beyond the newest) gets a gap event first.
    beyond = await asyncio.wait_for(_read_events(client, late + 100, late), 10)
    assert beyond[0] == (0, "gap")


async def test_parse_sse_reads_what_motion_writes() -> None:
    async def lines() -> AsyncIterator[str]:
        for line in ["retry: 2000", "", ": keep-alive", "", "id: 7", "event: cycle",
                     'data: {"plant_id": "A01"}', "", "id: 8", "event: job", "data: {", 'data: "x": 1}', ""]:
            yield line

    events = [e async for e in parse_sse(lines())]
    assert [(e.id, e.type) for e in events] == [(7, "cycle"), (8, "job")]
    assert events[0].data == {"plant_id": "A01"} and events[1].data == {"x": 1}



async def test_the_ops_edge_checks_the_token_before_the_body_and_limits_bodies(ops) -> None:  # noqa: ANN001
    """service_app's RequestGuard, as on every service: a job request declaring a body over the
    limit is a 401 without the token (the body never read), a 413 with it; the e-stops need no
    token but keep the limit. Raw sockets: the answer comes while the body is still unsent."""
    from shared.http import DEFAULT_MAX_BODY_BYTES
    from tests.unit.test_http_guard import _raw_request

    client, _ = ops
    base = str(client.base_url)

    def head(path: str, extra: str = "") -> str:
        return (f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                f"Content-Length: {DEFAULT_MAX_BODY_BYTES + 1}\r\n{extra}")

    status, data, _ = await asyncio.to_thread(_raw_request, base, head("/v1/gantries/g1/jobs"), b"{")
    assert status == 401 and b'"unauthorized"' in data
    status, data, _ = await asyncio.to_thread(
        _raw_request, base, head("/v1/gantries/g1/jobs", f"Authorization: Bearer {TOKEN}\r\n"), b"{")
    assert status == 413 and b"payload_too_large" in data
    status, data, _ = await asyncio.to_thread(_raw_request, base, head("/v1/gantries/g1/estop"), b"{")
    assert status == 413, data
    assert (await client.post("/v1/gantries/g1/estop", json={"reason": "drill"})).status_code != 401
