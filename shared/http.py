"""The HTTP edge every LeafGrasp FastAPI service shares (CONTRACTS.md "HTTP APIs").

An app factory typically does::

    registry = new_registry()
    app = FastAPI(title="grasp", lifespan=lifespan, responses=ERROR_RESPONSES)
    install_error_handlers(app)
    app.include_router(health_router(lambda: {"zenoh": state.zenoh_ok}, registry))
    auth = require_token(settings.api_token)
    app.post("/v1/model/rollback", dependencies=[Depends(auth)])(rollback)

Errors leave as ``{"error": {"code", "message"}}``: a LeafGraspError with its own status, request
validation as 422 ``validation_error``, HTTPException with its status, anything else as a logged
500 ``internal_error`` that does not leak internals.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import inspect
import logging
import re
import socket
import threading
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping
from http import HTTPStatus
from typing import Annotated, Any, Literal, Protocol

import httpx
import uvicorn
from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    gc_collector,
    generate_latest,
    platform_collector,
    process_collector,
)
from pydantic import BaseModel, SecretStr
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import compile_path
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from shared.errors import LeafGraspError, Unauthorized

__all__ = [
    "DEFAULT_MAX_BODY_BYTES",
    "ERROR_RESPONSES",
    "RequestGuard",
    "ErrorBody",
    "ErrorDetail",
    "HealthStatus",
    "ReadinessStatus",
    "ValidationIssue",
    "error_response",
    "health_router",
    "install_error_handlers",
    "new_registry",
    "require_token",
    "running_server",
    "serve",
    "json_response",
    "service_app",
    "ServiceLifecycle",
    "instrument_routes",
]

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------
# Response models (so that they appear in OpenAPI)


class ValidationIssue(BaseModel):
    loc: str
    message: str


class ErrorDetail(BaseModel):
    code: str
    message: str
    details: list[ValidationIssue] | None = None


class ErrorBody(BaseModel):
    """Every error response: ``{"error": {"code": "<machine_code>", "message": "..."}}``."""

    error: ErrorDetail


class HealthStatus(BaseModel):
    status: Literal["ok"] = "ok"


class ReadinessStatus(BaseModel):
    status: Literal["ready", "not_ready"]
    checks: dict[str, bool]


# Pass as ``FastAPI(responses=ERROR_RESPONSES)`` to document the error shape on every route:
# every status the shared edge itself can answer, whatever the route.
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorBody, "description": "The body could not be parsed (malformed JSON or multipart)"},
    401: {"model": ErrorBody, "description": "Missing or wrong bearer token"},
    413: {"model": ErrorBody, "description": "The body is larger than this service accepts"},
    422: {"model": ErrorBody, "description": "The request is malformed"},
    500: {"model": ErrorBody, "description": "The service failed"},
}

DEFAULT_MAX_BODY_BYTES = 1024 * 1024  # JSON commands; an upload route's app raises it


def error_response(
    status: int, code: str, message: str, *, headers: Mapping[str, str] | None = None, **extra: Any
) -> JSONResponse:
    detail = ErrorDetail(code=code, message=message, **extra)
    body = ErrorBody(error=detail).model_dump(mode="json", exclude_none=True)
    return JSONResponse(body, status_code=status, headers=dict(headers) if headers else None)


# --------------------------------------------------------------------------------------------
# Error handlers

_REALM = 'Bearer realm="leafgrasp"'


class _InvalidToken(Unauthorized):
    """A token was sent but is wrong (RFC 6750 ``error="invalid_token"``)."""


async def _on_leafgrasp_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, LeafGraspError)
    headers: dict[str, str] | None = None
    if isinstance(exc, Unauthorized):
        headers = {
            "WWW-Authenticate": _REALM + (', error="invalid_token"' if isinstance(exc, _InvalidToken) else "")
        }
    level = logging.ERROR if exc.http_status >= 500 else logging.INFO
    log.log(
        level, "%s %s -> %d %s: %s", request.method, request.url.path, exc.http_status, exc.code, exc.message
    )
    return error_response(exc.http_status, exc.code, exc.message, headers=headers)


def _loc(parts: Any) -> str:
    return ".".join(str(p) for p in parts) if isinstance(parts, list | tuple) else str(parts)


async def _on_validation_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    issues = [
        ValidationIssue(loc=_loc(e.get("loc", ())), message=str(e.get("msg", ""))) for e in exc.errors()
    ]
    shown = "; ".join(f"{i.loc}: {i.message}" for i in issues[:5])
    more = f" (and {len(issues) - 5} more)" if len(issues) > 5 else ""
    return error_response(422, "validation_error", f"invalid request: {shown}{more}", details=issues)


async def _on_http_exception(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    try:
        code = HTTPStatus(exc.status_code).name.lower()
    except ValueError:
        code = f"http_{exc.status_code}"
    message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    return error_response(exc.status_code, code, message, headers=exc.headers)


class _UnexpectedErrors:
    """Turns an exception no handler took into a 500 error body, logged once.

    A pure ASGI middleware rather than an ``Exception`` handler: Starlette re-raises after
    calling such a handler, which logs every failure twice and breaks in-process test clients.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def send_tracking(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, send_tracking)
        except Exception:
            log.exception("unhandled error in %s %s", scope.get("method"), scope.get("path"))
            if started:  # too late for an error body; let the server drop the connection
                raise
            response = error_response(
                500, "internal_error", "internal error; the service log has the details"
            )
            await response(scope, receive, send)


class RequestGuard:
    """Auth before the body, and a body limit before parsing: a pure ASGI middleware.

    For an operation whose OpenAPI requires the bearer token (the routes with `require_token`'s
    dependency), the token is checked from the headers before a byte of the body is read: an
    unauthenticated 64 MiB upload is answered 401 at once, never spooled. Then a body larger
    than `max_body_bytes` is refused with 413: at once when Content-Length says so (the server
    holds a client to its Content-Length), else counted while it streams in and refused before
    the app sees it. The secured operations are read from the app's own OpenAPI on the first
    request (routes are added after the middleware); the route dependencies stay, so a route is
    guarded without the middleware too.
    """

    def __init__(
        self,
        app: ASGIApp,
        *,
        routes_of: FastAPI,
        token: SecretStr | str | None,
        max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
    ) -> None:
        if max_body_bytes < 1:
            raise ValueError(f"max_body_bytes must be positive, got {max_body_bytes}")
        self.app = app
        self.max_body_bytes = max_body_bytes
        secret = token.get_secret_value() if isinstance(token, SecretStr) else token
        self._expected = secret.encode("utf-8") if secret else None
        self._routes_of = routes_of
        self._secured: list[tuple[str, re.Pattern[str]]] | None = None

    def _secured_operations(self) -> list[tuple[str, re.Pattern[str]]]:
        if self._secured is None:
            found: list[tuple[str, re.Pattern[str]]] = []
            for path, operations in self._routes_of.openapi().get("paths", {}).items():
                regex, _, _ = compile_path(path)
                for method, operation in operations.items():
                    if isinstance(operation, dict) and any("HTTPBearer" in req for req in operation.get("security", [])):
                        found.append((method.upper(), regex))
            self._secured = found
        return self._secured

    def _needs_token(self, scope: Scope) -> bool:
        method, path = scope.get("method", ""), scope.get("path", "")
        return any(m == method and regex.match(path) for m, regex in self._secured_operations())

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.lower(): v for k, v in scope.get("headers", [])}
        if self._expected is not None and self._needs_token(scope):
            refusal = _token_refusal(headers.get(b"authorization"), self._expected)
            if refusal is not None:
                log.info("%s %s -> 401 before the body: %s", scope.get("method"), scope.get("path"), refusal.message)
                await _on_leafgrasp_error_asgi(refusal, scope, receive, send)
                return
        length = headers.get(b"content-length")
        if length is not None:
            try:
                declared = int(length)
            except ValueError:
                await error_response(400, "bad_content_length", "Content-Length is not a number")(scope, receive, send)
                return
            if declared > self.max_body_bytes:
                await self._too_large(scope, receive, send, f"{declared} bytes declared")
                return
            await self.app(scope, receive, send)
            return
        if b"transfer-encoding" not in headers:
            await self.app(scope, receive, send)  # no body at all
            return
        # A streamed body of unknown length: read it here, up to the limit, then replay it.
        chunks: list[bytes] = []
        total = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went away
            chunk = message.get("body", b"")
            total += len(chunk)
            if total > self.max_body_bytes:
                await self._too_large(scope, receive, send, f"more than {self.max_body_bytes} bytes streamed")
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _too_large(self, scope: Scope, receive: Receive, send: Send, what: str) -> None:
        log.info("%s %s -> 413: %s", scope.get("method"), scope.get("path"), what)
        response = error_response(
            413, "payload_too_large", f"the body is too large ({what}); this service accepts at most "
            f"{self.max_body_bytes} bytes", headers={"Connection": "close"},
        )
        await response(scope, receive, send)


def _token_refusal(header: bytes | None, expected: bytes) -> Unauthorized | None:
    if header is None:
        return Unauthorized("this route needs an 'Authorization: Bearer <token>' header")
    scheme, _, credentials = header.partition(b" ")
    if scheme.lower() != b"bearer" or not credentials.strip():
        return Unauthorized("this route needs an 'Authorization: Bearer <token>' header")
    # Constant time: the comparison must not tell how much of a guess was right.
    if not hmac.compare_digest(credentials.strip(), expected):
        return _InvalidToken("the bearer token is not valid")
    return None


async def _on_leafgrasp_error_asgi(exc: Unauthorized, scope: Scope, receive: Receive, send: Send) -> None:
    headers = {"WWW-Authenticate": _REALM + (', error="invalid_token"' if isinstance(exc, _InvalidToken) else "")}
    await error_response(exc.http_status, exc.code, exc.message, headers=headers)(scope, receive, send)


def install_error_handlers(app: FastAPI) -> None:
    """Map every error to the contract's error body (call once, in the app factory)."""
    app.add_exception_handler(LeafGraspError, _on_leafgrasp_error)
    app.add_exception_handler(RequestValidationError, _on_validation_error)
    app.add_exception_handler(StarletteHTTPException, _on_http_exception)
    app.add_middleware(_UnexpectedErrors)


# --------------------------------------------------------------------------------------------
# Health, readiness, metrics

Readiness = Callable[[], Mapping[str, bool] | Awaitable[Mapping[str, bool]]]


def new_registry(*, process_metrics: bool = True) -> CollectorRegistry:
    """A Prometheus registry for one app (several apps in one test process must not share one)."""
    registry = CollectorRegistry(auto_describe=True)
    if process_metrics:
        process_collector.ProcessCollector(registry=registry)
        platform_collector.PlatformCollector(registry=registry)
        gc_collector.GCCollector(registry=registry)
    return registry


def health_router(readiness: Readiness, registry: CollectorRegistry | None = None) -> APIRouter:
    """``GET /healthz``, ``GET /readyz`` (503 unless every check is true) and ``GET /metrics``.

    `readiness` must be quick (flags the service keeps, no I/O); it may be async.
    """
    reg = registry if registry is not None else new_registry()
    router = APIRouter(tags=["health"])

    @router.get("/healthz", response_model=HealthStatus, summary="The process is alive")
    async def healthz() -> HealthStatus:
        return HealthStatus()

    @router.get(
        "/readyz",
        response_model=ReadinessStatus,
        responses={503: {"model": ReadinessStatus, "description": "A dependency is not ready"}},
        summary="Every dependency is connected",
    )
    async def readyz() -> JSONResponse:
        try:
            result = readiness()
            checks = dict(await result if inspect.isawaitable(result) else result)
        except Exception:
            log.exception("readiness check failed")
            checks = {"readiness_check": False}
        ready = all(checks.values())
        body = ReadinessStatus(status="ready" if ready else "not_ready", checks=checks)
        return JSONResponse(body.model_dump(mode="json"), status_code=200 if ready else 503)

    @router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics")
    async def metrics() -> Response:
        return Response(generate_latest(reg), media_type=CONTENT_TYPE_LATEST)

    return router


# --------------------------------------------------------------------------------------------
# Bearer token

_bearer = HTTPBearer(auto_error=False, description="The service's API token (LEAFGRASP_API_TOKEN)")


def require_token(token: SecretStr | str | None) -> Callable[..., Awaitable[None]]:
    """A dependency for mutating routes: checks ``Authorization: Bearer <token>`` when a token
    is configured, and lets everything through when `token` is None or empty."""
    secret = token.get_secret_value() if isinstance(token, SecretStr) else token
    if not secret:

        async def no_token_configured() -> None:
            return None

        return no_token_configured
    expected = secret.encode("utf-8")

    async def check_bearer_token(
        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    ) -> None:
        if credentials is None:
            raise Unauthorized("this route needs an 'Authorization: Bearer <token>' header")
        # Constant time: the comparison must not tell how much of a guess was right.
        if not hmac.compare_digest(credentials.credentials.encode("utf-8"), expected):
            raise _InvalidToken("the bearer token is not valid")

    return check_bearer_token


# --------------------------------------------------------------------------------------------
# Running uvicorn


def _config(app: ASGIApp, host: str, port: int, log_level: str, access_log: bool) -> uvicorn.Config:
    return uvicorn.Config(
        app,
        host=host,
        port=port,
        log_level=log_level.lower(),
        # None: keep `configure_logging`'s handlers instead of uvicorn's own dictConfig.
        log_config=None,
        access_log=access_log,
        ws="none",
        lifespan="on",
        server_header=False,
        timeout_graceful_shutdown=5,
    )


def serve(app: ASGIApp, host: str, port: int, *, log_level: str = "info", access_log: bool = False) -> None:
    """Serve `app` until SIGTERM/SIGINT (blocking; uvicorn installs the signal handlers). The
    server is left on ``app.state.server`` so that the service can end it itself
    (``should_exit``), e.g. when it finds it must not run."""
    server = uvicorn.Server(_config(app, host, port, log_level, access_log))
    state = getattr(app, "state", None)
    if state is not None:
        state.server = server
    server.run()


def _free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        port: int = sock.getsockname()[1]
        return port


@contextlib.asynccontextmanager
async def running_server(
    app: ASGIApp, port: int | None = None, *, host: str = "127.0.0.1", timeout_s: float = 10.0
) -> AsyncIterator[str]:
    """Run `app` under uvicorn in a thread (lifespan included); yields its base URL once
    ``GET /healthz`` answers 200, and stops it on exit. For tests and local tools."""
    port = port if port is not None else _free_port(host)
    server = uvicorn.Server(_config(app, host, port, "warning", False))
    thread = threading.Thread(target=server.run, name=f"uvicorn {host}:{port}", daemon=True)
    thread.start()
    base_url = f"http://{host}:{port}"
    loop = asyncio.get_running_loop()
    try:
        deadline = loop.time() + timeout_s
        async with httpx.AsyncClient(base_url=base_url, timeout=1.0) as client:
            while True:
                if not thread.is_alive():
                    raise RuntimeError(f"uvicorn on {base_url} exited during startup (port in use?)")
                with contextlib.suppress(httpx.TransportError):
                    if (await client.get("/healthz")).status_code == 200:
                        break
                if loop.time() > deadline:
                    raise TimeoutError(f"{base_url}/healthz did not answer 200 within {timeout_s:g} s")
                await asyncio.sleep(0.02)
        yield base_url
    finally:
        server.should_exit = True
        await asyncio.to_thread(thread.join, timeout_s)


class ServiceLifecycle(Protocol):
    """What `service_app` needs of a service object."""

    async def start(self) -> None: ...

    async def stop(self) -> None: ...

    def readiness(self) -> dict[str, bool]: ...


def json_response(model: BaseModel) -> Response:
    """pydantic's own JSON: NaN/inf become null where Starlette's json.dumps would fail with a 500."""
    return Response(model.model_dump_json(), media_type="application/json")


def service_app(*, title: str, summary: str, service: ServiceLifecycle, threads: int,
                registry: CollectorRegistry, start: Callable[[], Awaitable[None]] | None = None,
                api_token: SecretStr | str | None = None,
                max_body_bytes: int = DEFAULT_MAX_BODY_BYTES) -> FastAPI:
    """A service's FastAPI app with the house conventions: thread budget and start/stop in the
    lifespan, typed errors, /healthz /readyz /metrics, `api_token` (the one its `require_token`
    routes use) checked before the body and a body limit (`max_body_bytes`) before parsing
    (`RequestGuard`); the caller adds its /v1 routes.

    `start`: awaited instead of ``service.start()`` where starting takes options (motion waiting
    for its devices)."""
    from shared.threads import apply_thread_budget

    @contextlib.asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        apply_thread_budget(threads)
        await (start() if start is not None else service.start())
        try:
            yield
        finally:
            await service.stop()

    app = FastAPI(title=title, version="1", summary=summary, lifespan=lifespan, responses=ERROR_RESPONSES)
    app.state.service = service
    install_error_handlers(app)
    # Added last: outermost of the app's own middleware, before anything reads the body.
    # A SecretStr even when given a str: the middleware's repr must not print the token.
    token = SecretStr(api_token) if isinstance(api_token, str) else api_token
    app.add_middleware(RequestGuard, routes_of=app, token=token, max_body_bytes=max_body_bytes)
    app.include_router(health_router(service.readiness, registry))
    instrument_routes(app, registry)
    return app


# Streams (server-sent events) last as long as their client stays: a duration there says nothing
# about the service's speed and would swamp the histogram's top bucket. /metrics is the scraper's.
STREAMING_OR_SCRAPE_ROUTES = (r".*/events$", r"^/metrics$")
ROUTE_DURATION_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


def instrument_routes(app: FastAPI, registry: CollectorRegistry) -> None:
    """``leafgrasp_http_request_duration_seconds{handler,method,status}``: one histogram per route
    template (prometheus-fastapi-instrumentator), streaming routes and /metrics excluded."""
    from prometheus_fastapi_instrumentator import Instrumentator, metrics

    instrumentator = Instrumentator(
        should_group_status_codes=True,
        should_ignore_untemplated=True,  # a scan of random paths must not mint new label values
        excluded_handlers=list(STREAMING_OR_SCRAPE_ROUTES),
        registry=registry,
    )
    instrumentator.add(metrics.latency(metric_namespace="leafgrasp", buckets=ROUTE_DURATION_BUCKETS_S,
                                       registry=registry))
    instrumentator.instrument(app)
