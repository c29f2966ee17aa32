"""The trainer's FastAPI app: models, deploy/rollback, gantries, training jobs, health and metrics.

`create_app(settings)` builds the app; its lifespan opens Zenoh, the site dataset and the
registry (`TrainerService.start`) and closes them on shutdown. Mutating routes need
``Authorization: Bearer <token>`` when ``LEAFGRASP_TRAINER_API_TOKEN`` (or ``LEAFGRASP_API_TOKEN``)
is set.
"""

from __future__ import annotations

import logging
from typing import Annotated

from fastapi import Body, Depends, FastAPI, Path, Request
from pydantic import BaseModel, Field

from services.trainer.jobs import JobRecord
from services.trainer.service import (
    DecisionsPublic,
    GantriesPublic,
    LeadershipPublic,
    ModelsPublic,
    ReleasePublic,
    TrainerMetrics,
    TrainerService,
)
from services.trainer.settings import TrainerSettings
from shared.errors import DependencyUnavailable
from shared.http import ErrorBody, new_registry, require_token, service_app

__all__ = ["JobList", "TrainRequest", "create_app"]

log = logging.getLogger(__name__)

_MAX_VERSION = 2**31 - 1


class TrainRequest(BaseModel):
    note: str | None = Field(None, max_length=500, description="why (recorded in the job)")


class JobList(BaseModel):
    jobs: list[JobRecord]


def _service(request: Request) -> TrainerService:
    service: TrainerService = request.app.state.service
    if not service.started:
        raise DependencyUnavailable("the trainer is starting or stopping")
    return service


# Module level: with postponed annotations FastAPI resolves these names in the module's globals.
Service = Annotated[TrainerService, Depends(_service)]
Version = Annotated[int, Path(ge=1, le=_MAX_VERSION, description="registry version number")]
JobId = Annotated[str, Path(max_length=64, description="a job id from POST /v1/train or GET /v1/jobs")]


def _responses(*codes: int) -> dict[int | str, dict[str, object]]:
    described = {
        404: "Unknown version or job",
        409: "The current state forbids it (a job is running, nothing to roll back to, this trainer stands by)",
        503: "A dependency (Zenoh, the store) is unavailable",
    }
    return {code: {"model": ErrorBody, "description": described[code]} for code in codes}


def create_app(settings: TrainerSettings | None = None) -> FastAPI:
    settings = settings or TrainerSettings()
    metrics_registry = new_registry()
    service = TrainerService(settings, TrainerMetrics(metrics_registry))

    app = service_app(
        title="LeafGrasp trainer",
        summary="Site dataset, GraspPointCNN training, evaluation gate, model registry and releases.",
        service=service,
        threads=settings.threads,
        registry=metrics_registry, api_token=settings.api_token,
    )
    app.state.settings = settings
    auth = [Depends(require_token(settings.api_token))]

    @app.get("/v1/models", response_model=ModelsPublic, tags=["models"], responses=_responses(503))
    async def list_models(service: Service) -> ModelsPublic:
        """Registered versions with manifests, training metrics, gate evaluations and aliases."""
        return await service.models()

    @app.get("/v1/decisions", response_model=DecisionsPublic, tags=["models"], responses=_responses(503))
    async def decisions(service: Service) -> DecisionsPublic:
        """Every gate decision (pass, reject) and release decision, oldest first: the registry's audit trail."""
        return await service.decisions()

    @app.post(
        "/v1/models/{version}/deploy",
        response_model=ReleasePublic,
        tags=["models"],
        dependencies=auth,
        responses=_responses(404, 409, 503),
    )
    async def deploy(version: Version, service: Service) -> ReleasePublic:
        """Make `version` the champion and release it to every gantry."""
        return await service.deploy(version)

    @app.post(
        "/v1/models/rollback",
        response_model=ReleasePublic,
        tags=["models"],
        dependencies=auth,
        responses=_responses(409, 503),
    )
    async def rollback(service: Service) -> ReleasePublic:
        """Champion ← the previous champion, and release it."""
        return await service.rollback()

    @app.get("/v1/leadership", response_model=LeadershipPublic, tags=["leadership"], responses=_responses(503))
    async def leadership(service: Service) -> LeadershipPublic:
        """Whether this trainer leads the site (pulls, trains, releases) or stands by."""
        return service.leadership_state()

    @app.get("/v1/gantries", response_model=GantriesPublic, tags=["gantries"], responses=_responses(503))
    async def gantries(service: Service) -> GantriesPublic:
        """Discovered gantries: liveliness, cursor, samples pulled, throughput, model served."""
        return await service.gantries()

    @app.post(
        "/v1/train",
        response_model=JobRecord,
        status_code=202,
        tags=["jobs"],
        dependencies=auth,
        responses=_responses(409, 503),
    )
    async def train(service: Service, request: Annotated[TrainRequest | None, Body()] = None) -> JobRecord:
        """Start a training job now (one at a time)."""
        return service.submit_train(request.note if request else None)

    @app.get("/v1/jobs", response_model=JobList, tags=["jobs"], responses=_responses(503))
    async def jobs(service: Service) -> JobList:
        return JobList(jobs=service.job_list())

    @app.get("/v1/jobs/{job_id}", response_model=JobRecord, tags=["jobs"], responses=_responses(404, 503))
    async def job(job_id: JobId, service: Service) -> JobRecord:
        """A job's state, phase, epoch/total, metrics and gate decision."""
        return service.job(job_id)

    return app
