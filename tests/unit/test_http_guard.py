"""`RequestGuard` on a real uvicorn: the token is checked before the body, and a body limit holds
before anything parses it (the probe's 64 MiB unauthenticated upload, spooled then refused).

Raw sockets show what a client-side library would hide: the answer comes back while the body
has not even been sent.
"""

from __future__ import annotations

import asyncio
import socket
import time
from typing import Annotated
from urllib.parse import urlsplit

import httpx
import pytest
from fastapi import Depends, File, UploadFile
from pydantic import BaseModel

from shared.http import new_registry, require_token, running_server, service_app

TOKEN = "guard-token-0123456789"
LIMIT = 256 * 1024
pytestmark = pytest.mark.anyio


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


class _Service:
    def __init__(self) -> None:
        self.bodies_read = 0

    async def start(self) -> None:
        return None

    async def stop(self) -> None:
        return None

    def readiness(self) -> dict[str, bool]:
        return {"ok": True}


class Echo(BaseModel):
    n: int


def _app() -> tuple[object, _Service]:
    service = _Service()
    app = service_app(title="guard", summary="guard test", service=service, threads=1, registry=new_registry(),
                      api_token=TOKEN, max_body_bytes=LIMIT)
    auth = [Depends(require_token(TOKEN))]

    @app.post("/v1/upload", dependencies=auth)
    async def upload(image: Annotated[UploadFile, File()]) -> dict[str, int]:
        service.bodies_read += 1
        return {"bytes": len(await image.read())}

    @app.post("/v1/open")
    async def open_route(body: Echo) -> Echo:
        service.bodies_read += 1
        return body

    return app, service


def _raw_request(base_url: str, head: str, body_prefix: bytes) -> tuple[int, bytes, float]:
    """Send the headers and only `body_prefix` of the declared body; return (status, response, seconds)."""
    url = urlsplit(base_url)
    t0 = time.perf_counter()
    with socket.create_connection((url.hostname, url.port), timeout=10.0) as sock:
        sock.sendall(head.encode() + b"\r\n" + body_prefix)
        data = b""
        while b"\r\n\r\n" not in data or (b"content-length" in data.lower() and not data.endswith(b"}")):
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    status = int(data.split(b" ", 2)[1])
    return status, data, time.perf_counter() - t0


async def test_an_unauthenticated_upload_is_refused_before_its_body_is_read() -> None:
    app, service = _app()
    async with running_server(app) as base_url:  # type: ignore[arg-type]
        declared = 64 * 1024 * 1024
        head = (f"POST /v1/upload HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
                f"Content-Length: {declared}\r\n")
        status, data, seconds = await asyncio.to_thread(_raw_request, base_url, head, b"--b\r\n")
        assert status == 401 and b'"unauthorized"' in data and b"www-authenticate" in data.lower()
        status, data, _ = await asyncio.to_thread(
            _raw_request, base_url, head + "Authorization: Bearer wrong-token\r\n", b"--b\r\n")
        assert status == 401 and b'error="invalid_token"' in data
        # With the token the size is judged, still before the body: 413.
        status, data, _ = await asyncio.to_thread(
            _raw_request, base_url, head + f"Authorization: Bearer {TOKEN}\r\n", b"--b\r\n")
        assert status == 413 and b"payload_too_large" in data
        assert service.bodies_read == 0
        print(f"\n64 MiB unauthenticated upload answered 401 in {seconds * 1000:.1f} ms, 5 bytes of it sent")


async def test_a_streamed_body_over_the_limit_is_refused_and_one_under_it_passes() -> None:
    app, service = _app()
    async with running_server(app) as base_url, httpx.AsyncClient(base_url=base_url) as http:  # type: ignore[arg-type]
        # No Content-Length: a chunked body, counted as it streams in (sent whole by a raw socket,
        # so that the early answer cannot cut the client off mid-send).
        piece = b"x" * (64 * 1024)
        chunked = b"".join(b"%x\r\n%s\r\n" % (len(piece), piece) for _ in range(LIMIT // len(piece) + 1)) + b"0\r\n\r\n"
        head = "POST /v1/open HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n"
        status, data, _ = await asyncio.to_thread(_raw_request, base_url, head, chunked)
        assert status == 413 and b"payload_too_large" in data
        reply = await http.post("/v1/open", content=b'{"n": 3}', headers={"Content-Type": "application/json"})
        assert reply.status_code == 200 and reply.json() == {"n": 3}

        async def small():  # noqa: ANN202
            yield b'{"n": '
            yield b"4}"
        reply = await http.post("/v1/open", content=small(), headers={"Content-Type": "application/json"})
        assert reply.status_code == 200 and reply.json() == {"n": 4}
        files = {"image": ("a.png", b"\x89PNG" + b"0" * 1000, "image/png")}
        reply = await http.post("/v1/upload", files=files, headers={"Authorization": f"Bearer {TOKEN}"})
        assert reply.status_code == 200 and reply.json() == {"bytes": 1004}
        assert service.bodies_read == 3
        spec = (await http.get("/openapi.json")).json()
        for path in ("/v1/upload", "/v1/open"):
            assert {"400", "401", "413", "422"} <= set(spec["paths"][path]["post"]["responses"]), path
