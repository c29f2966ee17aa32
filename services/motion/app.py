"""The motion service's HTTP API (CONTRACTS.md "Sampling jobs" and "HTTP APIs").

`create_app` builds the FastAPI app; its lifespan builds (or takes) the `MotionService`, starts
it and stops it. Mutating routes require the bearer token when one is configured.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import logging
from collections.abc import AsyncIterator, Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Header, Request
from fastapi.responses import JSONResponse, StreamingResponse
from pydantic import BaseModel, Field, field_validator

from services.motion.config import MotionSettings
from services.motion.events import Event, format_sse
from services.motion.jobs import JobRecord, JobStatus
from services.motion.plan_source import PlanSource
from services.motion.service import EstopResult, JogResult, MotionService, MotionStatus
from shared.errors import BadInput
from shared.http import (
    ERROR_RESPONSES,
    ErrorBody,
    health_router,
    install_error_handlers,
    new_registry,
    require_token,
)
from shared.machine.bed import Bed

__all__ = [
    "JobCreate",
    "JobAccepted",
    "JobList",
    "JogRequest",
    "EstopBody",
    "load_plan_source",
    "create_app",
]

log = logging.getLogger(__name__)

_KEEPALIVE_S = 15.0


class JobCreate(BaseModel):
    plants: list[Annotated[str, Field(min_length=1, max_length=64)]] = Field(min_length=1, max_length=500)


class JobAccepted(BaseModel):
    job_id: str
    status: JobStatus


class JobList(BaseModel):
    jobs: list[JobRecord]


class JogRequest(BaseModel):
    axes: dict[str, float] = Field(description="axis letter (XYZABCU) → target, mm or degrees", min_length=1)
    relative: bool = Field(False, description="targets are offsets from the current position")
    feed_mm_per_min: float = Field(gt=0, allow_inf_nan=False)

    @field_validator("axes")
    @classmethod
    def _axes(cls, value: dict[str, float]) -> dict[str, float]:
        out: dict[str, float] = {}
        for key, v in value.items():
            axis = key.strip().upper()
            if len(axis) != 1 or axis not in "XYZABCU":
                raise ValueError(f"unknown axis {key!r}; axes are X Y Z A B C U")
            if v != v or v in (float("inf"), float("-inf")):
                raise ValueError(f"axis {axis} target must be finite")
            out[axis] = float(v)
        return out


class EstopBody(BaseModel):
    reason: str = Field("operator e-stop", max_length=500)


def load_plan_source(spec: str, settings: MotionSettings) -> PlanSource | None:
    """``"module:factory"`` → ``factory(settings)``; empty → None (jobs then fail: no planner)."""
    if not spec:
        return None
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise BadInput(f"plan source {spec!r} must look like 'package.module:factory'")
    module = importlib.import_module(module_name)
    factory: Callable[[MotionSettings], PlanSource] = getattr(module, attr)
    source = factory(settings)
    if not isinstance(source, PlanSource):
        raise BadInput(f"plan source factory {spec!r} returned {type(source).__name__}, not a PlanSource")
    return source


def _get_service(request: Request) -> MotionService:
    svc: MotionService = request.app.state.motion_service
    return svc


Svc = Annotated[MotionService, Depends(_get_service)]

_RESPONSES: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorBody, "description": "No such job"},
    409: {"model": ErrorBody, "description": "The current state forbids it (e-stopped, job running, …)"},
    503: {"model": ErrorBody, "description": "A device is not connected or failed"},
}


def create_app(
    settings: MotionSettings | None = None,
    *,
    service: MotionService | None = None,
    plan_source: PlanSource | None = None,
    wait_connected_s: float | None = None,
) -> FastAPI:
    """The app; `service` (built by the caller, started by the lifespan) or one built from settings."""
    cfg = settings or (service.settings if service is not None else MotionSettings())
    registry = service.registry if service is not None else new_registry()
    holder: dict[str, MotionService] = {}

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        svc = service
        if svc is None:
            source = plan_source if plan_source is not None else load_plan_source(cfg.plan_source, cfg)
            svc = MotionService(cfg, plan_source=source, registry=registry)
        holder["service"] = svc
        app.state.motion_service = svc
        await svc.start(wait_connected_s=wait_connected_s)
        try:
            yield
        finally:
            await svc.stop()

    app = FastAPI(
        title="leafgrasp motion",
        version="1",
        lifespan=lifespan,
        responses=ERROR_RESPONSES,
        description="Gantry, gripper and needle of one gantry: state, manual commands, e-stop, sampling jobs.",
    )
    install_error_handlers(app)

    def readiness() -> dict[str, bool]:
        svc = holder.get("service")
        return svc.readiness() if svc is not None else {"service": False}

    app.include_router(health_router(readiness, registry))
    auth = [Depends(require_token(cfg.api_token))]
    router = APIRouter(prefix="/v1", responses=_RESPONSES)

    @router.get("/state", response_model=MotionStatus, summary="Gantry, gripper, latch and job state")
    async def get_state(svc: Svc) -> MotionStatus:
        return svc.state()

    @router.get("/bed", response_model=Bed, summary="The plants of the bed")
    async def get_bed(svc: Svc) -> Bed:
        return svc.bed

    @router.post("/home", response_model=MotionStatus, dependencies=auth, summary="Run the homing cycle")
    async def post_home(svc: Svc) -> MotionStatus:
        return await svc.home()

    @router.post("/jog", response_model=JogResult, dependencies=auth, summary="Jog (limits checked first)")
    async def post_jog(body: JogRequest, svc: Svc) -> JogResult:
        return await svc.jog(body.axes, relative=body.relative, feed_mm_per_min=body.feed_mm_per_min)

    @router.post(
        "/estop", response_model=EstopResult, dependencies=auth, summary="Feed hold + torque off, latched until reset"
    )
    async def post_estop(svc: Svc, body: EstopBody | None = None) -> EstopResult:
        return await svc.estop((body or EstopBody()).reason, source="http")

    @router.post("/reset", response_model=MotionStatus, dependencies=auth, summary="Clear the e-stop latch")
    async def post_reset(svc: Svc) -> MotionStatus:
        return await svc.reset()

    @router.post(
        "/jobs",
        response_model=JobAccepted,
        status_code=202,
        dependencies=auth,
        summary="Queue a sampling job",
    )
    async def post_job(
        body: JobCreate,
        svc: Svc,
        idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key", max_length=200)] = None,
    ) -> JSONResponse:
        job, created = await svc.submit(body.plants, idempotency_key=idempotency_key)
        payload = JobAccepted(job_id=job.job_id, status=job.status).model_dump(mode="json")
        headers = {"Location": f"/v1/jobs/{job.job_id}"}
        if idempotency_key is not None and not created:
            headers["Idempotent-Replayed"] = "true"
        return JSONResponse(payload, status_code=202, headers=headers)

    @router.get("/jobs", response_model=JobList, summary="Recent jobs, newest first")
    async def list_jobs(svc: Svc, limit: int = 50) -> JobList:
        return JobList(jobs=await svc.list_jobs(max(1, min(limit, 500))))

    @router.get("/jobs/{job_id}", response_model=JobRecord, summary="A job and its cycles")
    async def get_job(job_id: str, svc: Svc) -> JobRecord:
        return await svc.get_job(job_id)

    @router.post("/jobs/{job_id}/cancel", response_model=JobRecord, dependencies=auth, summary="Cancel a job")
    async def cancel_job(job_id: str, svc: Svc) -> JobRecord:
        return await svc.cancel_job(job_id)

    @router.get(
        "/events",
        summary="Server-sent events: job, cycle, state, estop (resume with Last-Event-ID)",
        response_class=StreamingResponse,
        responses={200: {"content": {"text/event-stream": {}}, "description": "An event stream"}},
    )
    async def get_events(
        request: Request,
        svc: Svc,
        last_event_id: Annotated[str | None, Header(alias="Last-Event-ID")] = None,
    ) -> StreamingResponse:
        resume: int | None = None
        if last_event_id is not None and last_event_id.strip():
            try:
                resume = int(last_event_id)
            except ValueError:
                raise BadInput(f"Last-Event-ID must be an event id (integer), got {last_event_id!r}") from None
        return StreamingResponse(
            _sse(svc, resume, request),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    app.include_router(router)
    return app


async def _sse(svc: MotionService, resume: int | None, request: Request) -> AsyncIterator[bytes]:
    yield b"retry: 2000\n\n"
    events = svc.events.subscribe(resume)
    pending: asyncio.Future[Event] = asyncio.ensure_future(events.__anext__())
    try:
        while True:
            done, _ = await asyncio.wait({pending}, timeout=_KEEPALIVE_S)
            if not done:
                if await request.is_disconnected():
                    return
                yield b": keep-alive\n\n"
                continue
            try:
                event = pending.result()
            except StopAsyncIteration:
                return
            yield format_sse(event)
            pending = asyncio.ensure_future(events.__anext__())
    finally:
        pending.cancel()
        with contextlib.suppress(asyncio.CancelledError, StopAsyncIteration):
            await pending
        await events.aclose()
