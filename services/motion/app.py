"""The motion service's HTTP API (CONTRACTS.md "Sampling jobs" and "HTTP APIs").

`create_app` builds the `MotionService` (or takes one) and its app through `shared.http.service_app`,
whose lifespan starts and stops it. Mutating routes require the bearer token when one is configured, except the e-stop.
"""

from __future__ import annotations

import functools
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Header, Request
from fastapi.responses import JSONResponse, StreamingResponse

from services.motion.config import MotionSettings
from services.motion.plan_source import PlanSource
from services.motion.records import JobRecord
from services.motion.schemas import (
    EstopBody,
    EstopResult,
    JobAccepted,
    JobCreate,
    JobList,
    JogRequest,
    JogResult,
    MotionStatus,
    OutboxStatus,
)
from services.motion.service import MotionService
from shared.http import ErrorBody, new_registry, require_token, service_app
from shared.machine.bed import Bed
from shared.sse import parse_last_event_id, sse_stream

__all__ = ["create_app"]

_KEEPALIVE_S = 15.0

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
    """The app of `service` (built by the caller, started by the lifespan) or of one built from
    `settings` (the environment's unless given) with `plan_source` when the caller has one.
    `wait_connected_s`: the lifespan also waits that long for the devices."""
    cfg = settings or (service.settings if service is not None else MotionSettings())
    svc = service if service is not None else MotionService(cfg, plan_source=plan_source, registry=new_registry())
    app = service_app(
        title="LeafGrasp motion service",
        summary="Gantry, gripper and needle of one gantry: state, manual commands, e-stop, sampling jobs",
        service=svc,
        threads=cfg.threads,
        registry=svc.registry,
        api_token=cfg.api_token,
        start=functools.partial(svc.start, wait_connected_s=wait_connected_s),
    )
    auth = [Depends(require_token(cfg.api_token))]
    router = APIRouter(prefix="/v1", responses=_RESPONSES)

    @router.get("/state", response_model=MotionStatus, summary="Gantry, gripper, latch and job state")
    async def get_state() -> MotionStatus:
        return svc.state()

    @router.get("/bed", response_model=Bed, summary="The plants of the bed")
    async def get_bed() -> Bed:
        return svc.bed

    @router.post("/home", response_model=MotionStatus, dependencies=auth, summary="Run the homing cycle")
    async def post_home() -> MotionStatus:
        return await svc.home()

    @router.post("/jog", response_model=JogResult, dependencies=auth, summary="Jog (limits checked first)")
    async def post_jog(body: JogRequest) -> JogResult:
        return await svc.jog(body.axes, relative=body.relative, feed_mm_per_min=body.feed_mm_per_min)

    # No token on the e-stop, on purpose: whoever can reach the service must be able to stop the
    # machine (a missing or rotated token must never stand between an operator and a stop).
    # Clearing it (reset) and every motion route do need the token.
    @router.post(
        "/estop",
        response_model=EstopResult,
        summary="Stop everything, latched until reset (no token needed)",
        # The body is read by hand (below) so that no body, however malformed, stops a stop.
        openapi_extra={
            "requestBody": {
                "required": False,
                "content": {"application/json": {"schema": EstopBody.model_json_schema()}},
            }
        },
        description=(
            "Latches first, then feed hold + jog cancel on the gantry (a soft reset while homing: "
            "homing is required again) and gripper torque off. Every device is tried whatever the "
            "others do; `devices` reports each one's result and `errors` what failed. Needs no "
            "bearer token; `POST /v1/reset` does."
        ),
    )
    async def post_estop(request: Request) -> EstopResult:
        return await svc.estop(await _estop_reason(request), source="http")

    @router.get("/outbox", response_model=OutboxStatus, summary="Outcomes waiting for grasp, and dead letters")
    async def get_outbox() -> OutboxStatus:
        return await svc.outbox_status()

    @router.post("/reset", response_model=MotionStatus, dependencies=auth, summary="Clear the e-stop latch")
    async def post_reset() -> MotionStatus:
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
        idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key", max_length=200)] = None,
    ) -> JSONResponse:
        job, created = await svc.jobs.submit(body.plants, idempotency_key=idempotency_key)
        payload = JobAccepted(job_id=job.job_id, status=job.status).model_dump(mode="json")
        headers = {"Location": f"/v1/jobs/{job.job_id}"}
        if idempotency_key is not None and not created:
            headers["Idempotent-Replayed"] = "true"
        return JSONResponse(payload, status_code=202, headers=headers)

    @router.get("/jobs", response_model=JobList, summary="Recent jobs, newest first")
    async def list_jobs(limit: int = 50) -> JobList:
        return JobList(jobs=await svc.jobs.recent(max(1, min(limit, 500))))

    @router.get("/jobs/{job_id}", response_model=JobRecord, summary="A job and its cycles")
    async def get_job(job_id: str) -> JobRecord:
        return await svc.jobs.get(job_id)

    @router.post("/jobs/{job_id}/cancel", response_model=JobRecord, dependencies=auth, summary="Cancel a job")
    async def cancel_job(job_id: str) -> JobRecord:
        return await svc.jobs.cancel(job_id)

    @router.get(
        "/events",
        summary="Server-sent events: job, cycle, state, estop (resume with Last-Event-ID)",
        response_class=StreamingResponse,
        responses={200: {"content": {"text/event-stream": {}}, "description": "An event stream"}},
    )
    async def get_events(
        request: Request,
        last_event_id: Annotated[str | None, Header(alias="Last-Event-ID")] = None,
    ) -> StreamingResponse:
        resume = parse_last_event_id(last_event_id)
        return StreamingResponse(
            sse_stream(svc.events, resume, request.is_disconnected, keepalive_s=_KEEPALIVE_S),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    app.include_router(router)
    return app


_ESTOP_BODY_MAX_BYTES = 4096


async def _estop_reason(request: Request) -> str:
    """The reason an e-stop body gives; a default one for an empty, oversized or malformed body:
    an e-stop is honoured whatever it says (as on Zenoh), never answered 422."""
    raw = bytearray()
    async for chunk in request.stream():
        raw += chunk
        if len(raw) > _ESTOP_BODY_MAX_BYTES:
            return "operator e-stop (oversized request body)"
    if not raw.strip():
        return EstopBody().reason
    try:
        return EstopBody.model_validate_json(bytes(raw)).reason
    except ValueError:
        return "operator e-stop (unreadable request body)"
