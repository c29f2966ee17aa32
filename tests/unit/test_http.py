"""The shared HTTP edge: error shapes, bearer auth, health/readiness/metrics, uvicorn helpers."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Mapping
from typing import Any

import httpx
import pytest
from fastapi import Depends, FastAPI, HTTPException
from prometheus_client import CollectorRegistry, Counter
from pydantic import BaseModel, Field, SecretStr

from shared import errors
from shared.http import (
    ERROR_RESPONSES,
    health_router,
    install_error_handlers,
    new_registry,
    require_token,
    running_server,
)

TOKEN = "s3cret-token-0123456789"


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


class AppClient:
    """A synchronous in-process client (Starlette's TestClient now wants `httpx2`).

    `raise_app_exceptions` stays on: an exception escaping the error handlers fails the test.
    """

    def __init__(self, app: FastAPI) -> None:
        self.app = app

    def request(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        async def go() -> httpx.Response:
            transport = httpx.ASGITransport(app=self.app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
                return await http.request(method, url, **kwargs)

        return asyncio.run(go())

    def get(self, url: str, **kwargs: Any) -> httpx.Response:
        return self.request("GET", url, **kwargs)

    def post(self, url: str, **kwargs: Any) -> httpx.Response:
        return self.request("POST", url, **kwargs)

    def delete(self, url: str, **kwargs: Any) -> httpx.Response:
        return self.request("DELETE", url, **kwargs)


class JobRequest(BaseModel):
    plants: list[str] = Field(min_length=1)
    speed_mm_per_s: float = Field(gt=0)


class JobAccepted(BaseModel):
    job_id: str
    status: str = "queued"


def make_app(
    *,
    token: SecretStr | str | None = TOKEN,
    readiness: Callable[[], Any] | None = None,
    registry: CollectorRegistry | None = None,
) -> FastAPI:
    app = FastAPI(responses=ERROR_RESPONSES)
    install_error_handlers(app)
    app.include_router(health_router(readiness or (lambda: {"zenoh": True}), registry))
    auth = require_token(token)

    @app.get("/v1/raise/{name}")
    async def raise_error(name: str) -> None:
        raise getattr(errors, name)(f"{name} happened")

    @app.get("/v1/http/{status}")
    async def http_error(status: int) -> None:
        raise HTTPException(status, detail=f"status {status}")

    @app.get("/v1/crash")
    async def crash() -> None:
        raise RuntimeError("secret internals")

    @app.post("/v1/jobs", status_code=202, dependencies=[Depends(auth)])
    async def post_job(body: JobRequest) -> JobAccepted:
        return JobAccepted(job_id=f"job-{len(body.plants)}")

    return app


@pytest.fixture
def client() -> AppClient:
    return AppClient(make_app())


def _error(resp: httpx.Response) -> dict[str, Any]:
    body = resp.json()
    assert set(body) == {"error"}, body
    assert {"code", "message"} <= set(body["error"]), body
    assert isinstance(body["error"]["message"], str) and body["error"]["message"]
    err: dict[str, Any] = body["error"]
    return err


def _error_classes() -> list[type[errors.LeafGraspError]]:
    return [getattr(errors, n) for n in errors.__all__]


@pytest.mark.parametrize("cls", _error_classes(), ids=lambda c: c.__name__)
def test_each_leafgrasp_error_maps_to_its_status_and_code(
    client: AppClient, cls: type[errors.LeafGraspError]
) -> None:
    resp = client.get(f"/v1/raise/{cls.__name__}")
    assert resp.status_code == cls.http_status
    err = _error(resp)
    assert err["code"] == cls.code
    assert err["message"] == f"{cls.__name__} happened"


def test_specific_statuses(client: AppClient) -> None:
    expected = {
        "BadInput": (422, "bad_input"),
        "NotFound": (404, "not_found"),
        "Conflict": (409, "conflict"),
        "UnsafeCommand": (409, "unsafe_command"),
        "DeviceTimeout": (503, "device_timeout"),
        "DependencyUnavailable": (503, "dependency_unavailable"),
    }
    for name, (status, code) in expected.items():
        resp = client.get(f"/v1/raise/{name}")
        assert (resp.status_code, _error(resp)["code"]) == (status, code)


def test_request_validation_error_shape(client: AppClient) -> None:
    resp = client.post(
        "/v1/jobs", json={"plants": [], "speed_mm_per_s": -1}, headers={"Authorization": f"Bearer {TOKEN}"}
    )
    assert resp.status_code == 422
    err = _error(resp)
    assert err["code"] == "validation_error"
    assert "body.plants" in err["message"] and "body.speed_mm_per_s" in err["message"]
    assert {d["loc"] for d in err["details"]} == {"body.plants", "body.speed_mm_per_s"}
    resp = client.post("/v1/jobs", content=b"{not json", headers={"Authorization": f"Bearer {TOKEN}"})
    assert resp.status_code == 422 and _error(resp)["code"] == "validation_error"


def test_http_exceptions_and_routing_errors_share_the_shape(client: AppClient) -> None:
    resp = client.get("/v1/http/404")
    assert resp.status_code == 404 and _error(resp) == {"code": "not_found", "message": "status 404"}
    assert _error(client.get("/v1/http/418"))["code"] == "im_a_teapot"
    resp = client.get("/no/such/route")
    assert resp.status_code == 404 and _error(resp)["code"] == "not_found"
    resp = client.delete("/v1/crash")
    assert resp.status_code == 405 and _error(resp)["code"] == "method_not_allowed"


def test_unexpected_exception_is_a_logged_500(client: AppClient, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.ERROR, logger="shared.http"):
        resp = client.get("/v1/crash")
    assert resp.status_code == 500
    err = _error(resp)
    assert err["code"] == "internal_error"
    assert "secret internals" not in resp.text
    assert "RuntimeError: secret internals" in caplog.text


def test_bearer_token_on_mutating_routes(client: AppClient) -> None:
    body = {"plants": ["A01"], "speed_mm_per_s": 10}
    resp = client.post("/v1/jobs", json=body)
    assert resp.status_code == 401
    assert _error(resp)["code"] == "unauthorized"
    assert resp.headers["WWW-Authenticate"].startswith("Bearer")

    resp = client.post("/v1/jobs", json=body, headers={"Authorization": "Bearer wrong-token"})
    assert resp.status_code == 401 and _error(resp)["code"] == "unauthorized"
    assert 'error="invalid_token"' in resp.headers["WWW-Authenticate"]

    resp = client.post("/v1/jobs", json=body, headers={"Authorization": f"Basic {TOKEN}"})
    assert resp.status_code == 401

    resp = client.post("/v1/jobs", json=body, headers={"Authorization": f"Bearer {TOKEN}"})
    assert resp.status_code == 202 and resp.json() == {"job_id": "job-1", "status": "queued"}

    assert client.get("/healthz").status_code == 200  # reads need no token


@pytest.mark.parametrize("token", [None, "", SecretStr("")])
def test_no_token_configured_means_open(token: SecretStr | str | None) -> None:
    resp = AppClient(make_app(token=token)).post("/v1/jobs", json={"plants": ["A"], "speed_mm_per_s": 1})
    assert resp.status_code == 202


def test_secretstr_token_works() -> None:
    c = AppClient(make_app(token=SecretStr(TOKEN)))
    body = {"plants": ["A"], "speed_mm_per_s": 1}
    assert c.post("/v1/jobs", json=body).status_code == 401
    assert c.post("/v1/jobs", json=body, headers={"Authorization": f"bearer {TOKEN}"}).status_code == 202


def test_healthz_and_readyz() -> None:
    state = {"zenoh": True, "serial": True}
    c = AppClient(make_app(readiness=lambda: state))
    assert c.get("/healthz").json() == {"status": "ok"}
    resp = c.get("/readyz")
    assert resp.status_code == 200 and resp.json() == {"status": "ready", "checks": state}
    state["serial"] = False
    resp = c.get("/readyz")
    assert resp.status_code == 503
    assert resp.json() == {"status": "not_ready", "checks": {"zenoh": True, "serial": False}}
    assert c.get("/healthz").status_code == 200  # alive even when not ready


def test_readyz_async_and_failing_checks(caplog: pytest.LogCaptureFixture) -> None:
    async def ready() -> Mapping[str, bool]:
        return {"model": True}

    assert AppClient(make_app(readiness=ready)).get("/readyz").status_code == 200

    def broken() -> Mapping[str, bool]:
        raise RuntimeError("check crashed")

    with caplog.at_level(logging.ERROR, logger="shared.http"):
        resp = AppClient(make_app(readiness=broken)).get("/readyz")
    assert resp.status_code == 503 and resp.json()["status"] == "not_ready"
    assert "check crashed" in caplog.text


def test_metrics_per_app_registries_do_not_clash() -> None:
    apps = []
    for n in (1, 2):
        registry = new_registry()
        counter = Counter("leafgrasp_plans_total", "plans made", registry=registry)
        counter.inc(n)
        apps.append(AppClient(make_app(registry=registry)))
    for n, c in zip((1, 2), apps, strict=True):
        resp = c.get("/metrics")
        assert resp.status_code == 200
        assert resp.headers["content-type"].startswith("text/plain")
        assert f"leafgrasp_plans_total {float(n)}" in resp.text
        assert "process_cpu_seconds_total" in resp.text


def test_openapi_lists_the_models_and_the_bearer_scheme(client: AppClient) -> None:
    spec = client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    assert {"HealthStatus", "ReadinessStatus", "ErrorBody", "ErrorDetail"} <= set(schemas)
    assert spec["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    post = spec["paths"]["/v1/jobs"]["post"]
    assert post["security"] == [{"HTTPBearer": []}]
    assert post["responses"]["422"]["content"]["application/json"]["schema"]["$ref"].endswith("/ErrorBody")
    ready = spec["paths"]["/readyz"]["get"]["responses"]
    assert ready["503"]["content"]["application/json"]["schema"]["$ref"].endswith("/ReadinessStatus")


@pytest.mark.anyio
async def test_running_server_serves_over_tcp_and_stops() -> None:
    app = make_app()
    async with running_server(app) as base_url, httpx.AsyncClient(base_url=base_url) as http:
        assert (await http.get("/healthz")).json() == {"status": "ok"}
        resp = await http.post("/v1/jobs", json={"plants": ["A"], "speed_mm_per_s": 1})
        assert resp.status_code == 401
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"{base_url}/healthz", timeout=1.0)
