"""The ops service's HTTP API (``/v1/…``, OpenAPI) and its dashboard page (``/``, ``/ui/…`` fragments).

E-stop routes take no token (stopping must never wait for a login); every other mutating
route needs the bearer token when one is configured, and ops passes the same token on to the
gantries' services.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Depends, FastAPI, Header, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles

from services.ops import ui
from services.ops.config import OpsSettings
from services.ops.schemas import (
    BedView,
    EstopReply,
    EstopRequestBody,
    GantryList,
    GantryView,
    JobCreate,
    JobPage,
    JobView,
    TrainerView,
)
from services.ops.service import OpsService
from shared.errors import LeafGraspError, NotFound
from shared.http import ErrorBody, error_response, new_registry, require_token, service_app
from shared.sse import parse_last_event_id, sse_stream

__all__ = ["create_app"]

STATIC_DIR = Path(__file__).with_name("static")

GantryId = Annotated[str, PathParam(pattern=r"^[A-Za-z0-9_\-]{1,64}$", description="the gantry's id (g1, …)")]
JobId = Annotated[str, PathParam(min_length=1, max_length=200)]

_RESPONSES: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorBody, "description": "No such gantry (not alive) or job"},
    409: {"model": ErrorBody, "description": "The gantry's state forbids it (e-stopped, …)"},
    503: {"model": ErrorBody, "description": "A gantry's service did not answer"},
}


def create_app(settings: OpsSettings | None = None) -> FastAPI:
    cfg = settings or OpsSettings()
    svc = OpsService(cfg)
    app = service_app(
        title="LeafGrasp ops service",
        summary="The site's API and dashboard over every gantry, found by Zenoh liveliness",
        service=svc,
        threads=cfg.threads,
        registry=new_registry(),
        api_token=cfg.api_token,  # the token before the body (RequestGuard); the e-stops take none
    )
    auth = [Depends(require_token(cfg.api_token))]
    api = APIRouter(prefix="/v1", responses=_RESPONSES)

    @api.get("/gantries", response_model=GantryList, summary="Every gantry alive: state, job, model, plan, success")
    async def list_gantries() -> GantryList:
        return svc.gantries()

    @api.get("/gantries/{gantry_id}", response_model=GantryView, summary="One gantry")
    async def get_gantry(gantry_id: GantryId) -> GantryView:
        return svc.view.view(svc.entry(gantry_id))

    @api.get("/gantries/{gantry_id}/bed", response_model=BedView, summary="The bed with each plant's last outcome")
    async def get_bed(gantry_id: GantryId) -> BedView:
        return await svc.bed(gantry_id)

    @api.get(
        "/gantries/{gantry_id}/picture",
        response_class=Response,
        responses={200: {"content": {"image/png": {}}, "description": "The latest scene with the chosen grasp"}},
        summary="The camera's latest scene with the chosen grasp drawn (PNG)",
    )
    async def get_picture(gantry_id: GantryId, plan: Annotated[str | None, Query(max_length=200)] = None) -> Response:
        # `plan` only makes each new plan's picture a new URL for browsers' caches.
        return Response(await svc.picture(gantry_id), media_type="image/png", headers={"Cache-Control": "no-store"})

    @api.get("/jobs", response_model=JobPage, summary="Jobs of every gantry, newest first, a page at a time")
    async def list_jobs(
        gantry: Annotated[str | None, Query(pattern=r"^[A-Za-z0-9_\-]{1,64}$")] = None,
        status: Annotated[Literal["queued", "running", "done", "failed", "cancelled"] | None, Query()] = None,
        limit: Annotated[int, Query(ge=1, le=500)] = 50,
        cursor: Annotated[str | None, Query(max_length=400)] = None,
    ) -> JobPage:
        return await svc.jobs(gantry=gantry, status=status, limit=limit, cursor=cursor)

    @api.post("/gantries/{gantry_id}/jobs", status_code=202, dependencies=auth, summary="Queue a sampling job",
              responses={202: {"description": "Queued on the gantry's motion service"}})
    async def post_job(
        gantry_id: GantryId,
        body: JobCreate,
        idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key", max_length=200)] = None,
    ) -> JSONResponse:
        payload, headers = await svc.submit_job(gantry_id, body.plants, idempotency_key)
        return JSONResponse(payload, status_code=202, headers=headers)

    @api.get("/gantries/{gantry_id}/jobs/{job_id}", response_model=JobView, summary="A job and its cycles")
    async def get_job(gantry_id: GantryId, job_id: JobId) -> JobView:
        return await svc.job(gantry_id, job_id)

    @api.post("/gantries/{gantry_id}/jobs/{job_id}/cancel", response_model=JobView, dependencies=auth,
              summary="Cancel a job")
    async def cancel_job(gantry_id: GantryId, job_id: JobId) -> JobView:
        return await svc.cancel_job(gantry_id, job_id)

    @api.post("/gantries/{gantry_id}/reset", dependencies=auth, summary="Clear the gantry's e-stop latch")
    async def reset(gantry_id: GantryId) -> dict[str, Any]:
        return await svc.reset(gantry_id)

    @api.post("/estop", response_model=EstopReply, summary="E-stop every gantry (no token: stopping is always allowed)")
    async def estop_all(body: Annotated[EstopRequestBody | None, Body()] = None) -> EstopReply:
        return await svc.estop(None, (body or EstopRequestBody()).reason)

    @api.post("/gantries/{gantry_id}/estop", response_model=EstopReply, summary="E-stop one gantry (no token)")
    async def estop_one(gantry_id: GantryId, body: Annotated[EstopRequestBody | None, Body()] = None) -> EstopReply:
        return await svc.estop([gantry_id], (body or EstopRequestBody()).reason)

    @api.get("/trainer", response_model=TrainerView, summary="The trainer's models, releases and gate decisions")
    async def trainer() -> TrainerView:
        return await svc.trainer()

    @api.get(
        "/events",
        response_class=StreamingResponse,
        responses={200: {"content": {"text/event-stream": {}}, "description": "Every gantry's events, merged"}},
        summary="Server-sent events of every gantry, merged and renumbered (resume with Last-Event-ID)",
    )
    async def events(
        request: Request, last_event_id: Annotated[str | None, Header(alias="Last-Event-ID")] = None
    ) -> StreamingResponse:
        resume = parse_last_event_id(last_event_id)
        return StreamingResponse(
            _bounded(sse_stream(svc.view.events, resume, request.is_disconnected), cfg.sse_max_stream_s),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    app.include_router(api)

    # ---- the page --------------------------------------------------------------------------
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    frag = APIRouter(prefix="/ui", include_in_schema=False, default_response_class=HTMLResponse)

    @frag.get("/estops")
    async def ui_estops() -> str:
        return ui.estop_bar(svc.gantries())

    @frag.get("/gantries")
    async def ui_gantries() -> str:
        gantries = svc.gantries().gantries
        beds: dict[str, BedView | None] = {}
        for g in gantries:
            try:
                beds[g.gantry_id] = await svc.bed(g.gantry_id)
            except LeafGraspError:  # a gantry whose motion is not reachable yet still gets its card
                beds[g.gantry_id] = None
        return ui.gantry_cards(gantries, beds)

    @frag.get("/gantries/{gantry_id}/status")
    async def ui_status(gantry_id: GantryId) -> str:
        return ui.status(svc.view.view(svc.entry(gantry_id)))

    @frag.get("/gantries/{gantry_id}/view")
    async def ui_view(gantry_id: GantryId) -> str:
        return ui.live_view(svc.view.view(svc.entry(gantry_id)))

    @frag.get("/gantries/{gantry_id}/bed")
    async def ui_bed(gantry_id: GantryId) -> str:
        return ui.bed_map(await svc.bed(gantry_id))

    @frag.get("/gantries/{gantry_id}/history")
    async def ui_history(gantry_id: GantryId) -> str:
        svc.entry(gantry_id)
        return ui.history_chart(gantry_id, svc.view.history(gantry_id), cfg.success_window_cycles)

    @frag.get("/jobs")
    async def ui_jobs() -> str:
        return ui.jobs_table(await svc.jobs(gantry=None, status=None, limit=12, cursor=None))

    @frag.get("/models")
    async def ui_models() -> str:
        return ui.models(await svc.trainer())

    app.include_router(frag)

    @app.exception_handler(NotFound)
    async def _not_found(request: Request, exc: NotFound) -> Response:
        if request.url.path.startswith("/ui/"):
            return HTMLResponse(f'<p class="muted">{ui.esc(exc.message)}</p>', status_code=200)
        return error_response(exc.http_status, exc.code, exc.message)

    return app


async def _bounded(body: Any, max_s: float | None) -> Any:
    """End a stream after `max_s` (the browser reconnects with Last-Event-ID and loses nothing)."""
    if max_s is None:
        async for chunk in body:
            yield chunk
        return
    loop = asyncio.get_running_loop()
    deadline = loop.time() + max_s
    iterator = body.__aiter__()
    try:
        while True:
            remaining = deadline - loop.time()
            if remaining <= 0:
                return
            try:
                chunk = await asyncio.wait_for(iterator.__anext__(), remaining)
            except (StopAsyncIteration, TimeoutError):
                return
            yield chunk
    finally:
        await iterator.aclose()
