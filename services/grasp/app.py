"""The grasp service's HTTP edge (FastAPI on 8102) and lifespan; the Zenoh side is `service.py`.

Routes: ``GET /v1/plans/latest``, ``GET /v1/plans/{plan_id}``, ``GET|PUT /v1/config``,
``GET /v1/model``, ``POST /v1/model/rollback``, ``GET /v1/samples/stats``, plus ``/healthz``,
``/readyz`` (Zenoh session + model loaded) and ``/metrics``. Mutating routes need the bearer
token when one is configured.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, FastAPI
from fastapi import Path as PathParam
from fastapi.responses import Response

from services.grasp.model_slot import ModelInfo
from services.grasp.sample_log import SampleLogStats
from services.grasp.schemas import ConfigUpdate, ConfigView
from services.grasp.service import GraspService
from services.grasp.settings import GraspSettings
from shared.http import (
    ErrorBody,
    json_response,
    new_registry,
    require_token,
    service_app,
)
from shared.plan import GraspPlan

__all__ = ["create_app", "json_response"]

_NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorBody, "description": "Nothing of that name (yet)"}}
_CONFLICT: dict[int | str, dict[str, Any]] = {409: {"model": ErrorBody, "description": "The current state forbids it"}}


def create_app(settings: GraspSettings | None = None) -> FastAPI:
    """The grasp service app; settings from the environment unless given."""
    settings = settings if settings is not None else GraspSettings()
    registry = new_registry()
    service = GraspService(settings, registry)

    app = service_app(title="LeafGrasp grasp service",
                      summary="Leaf choice, grasp point, GraspPointCNN, sample log and model slot of one gantry",
                      service=service, threads=settings.threads, registry=registry, api_token=settings.api_token)
    auth = [Depends(require_token(settings.api_token))]

    @app.get("/v1/plans/latest", response_model=GraspPlan, responses=_NOT_FOUND, tags=["plans"])
    async def latest_plan() -> Response:
        """The most recent plan (published on ``…/grasp/plan``)."""
        return json_response(service.latest_plan())

    @app.get("/v1/plans/{plan_id}", response_model=GraspPlan, responses=_NOT_FOUND, tags=["plans"])
    async def plan_by_id(plan_id: Annotated[str, PathParam(min_length=1, max_length=128)]) -> Response:
        """One plan by id (recent ones, and every plan the sample log still holds)."""
        return json_response(await service.get_plan(plan_id))

    @app.get("/v1/config", response_model=ConfigView, tags=["config"])
    async def get_config() -> ConfigView:
        """The planner settings the next plan uses."""
        return service.config_view()

    @app.put("/v1/config", response_model=ConfigView, dependencies=auth, tags=["config"])
    async def put_config(update: ConfigUpdate) -> ConfigView:
        """Change planner settings; applied as a whole to the next plan (a plan in flight keeps
        the settings it started with). Invalid combinations are refused with 422."""
        return service.update_config(update)

    @app.get("/v1/model", response_model=ModelInfo, tags=["model"])
    async def get_model() -> ModelInfo:
        """The GraspPointCNN served, the one before it, and the last release refused."""
        return service.model_info()

    @app.post(
        "/v1/model/rollback", response_model=ModelInfo, dependencies=auth, responses=_CONFLICT, tags=["model"]
    )
    async def rollback_model() -> ModelInfo:
        """Serve the previous model again (409 when there is none)."""
        return await service.rollback()

    @app.get("/v1/samples/stats", response_model=SampleLogStats, tags=["samples"])
    async def sample_stats() -> SampleLogStats:
        """Counts and cursors of the sample log (the trainer pulls samples over Zenoh)."""
        return await service.sample_stats()

    return app
