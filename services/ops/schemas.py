"""The ops service's HTTP bodies: the site's view of each gantry, jobs across gantries, e-stops, models.

Job and cycle bodies mirror motion's (CONTRACTS.md "Sampling jobs") with the gantry added; they
are declared here because the ops service knows the other services only by their HTTP and Zenoh
contracts, never by their code. Unknown extra fields from a newer motion are kept (``extra="allow"``).
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "CycleView",
    "EstopOutcome",
    "EstopReply",
    "EstopRequestBody",
    "GantryList",
    "GantryView",
    "JobCreate",
    "JobPage",
    "JobView",
    "PlanView",
    "PlantView",
    "BedView",
    "TrainerView",
]

JobStatus = Literal["queued", "running", "done", "failed", "cancelled"]


class CycleView(BaseModel):
    """One plant's cycle as motion reports it (the contract's fields; the rest kept as sent)."""

    model_config = ConfigDict(extra="allow")

    plant_id: str
    outcome: Literal["sampled", "empty", "no_target", "fault"]
    reason: str = ""
    plan_id: str | None = None
    grasp_point_gantry_m: tuple[float, float, float] | None = None
    duration_s: float = 0.0
    cycle_id: str | None = None
    started_at: datetime | None = None


class JobView(BaseModel):
    model_config = ConfigDict(extra="allow")

    gantry_id: str
    job_id: str
    status: JobStatus
    plants: list[str] = Field(default_factory=list)
    cycles: list[CycleView] = Field(default_factory=list)
    reason: str | None = None
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None


class JobPage(BaseModel):
    """``GET /v1/jobs``: newest first; pass `next_cursor` back as ``cursor`` for the next page."""

    jobs: list[JobView]
    next_cursor: str | None = Field(None, description="None on the last page")
    unreachable: list[str] = Field(default_factory=list, description="gantries whose motion did not answer")


class JobCreate(BaseModel):
    plants: list[Annotated[str, Field(min_length=1, max_length=64)]] = Field(min_length=1, max_length=500)


class PlanView(BaseModel):
    plan_id: str
    scene: str
    plant_id: str | None = None
    cycle_id: str | None = None
    status: str
    reason: str | None = None
    leaf_id: int | None = None
    grasp_pixel: tuple[float, float] | None = None
    score: float | None = None
    decided_by: str | None = None
    model_version: str | None = None
    received_at: datetime
    picture_url: str = Field(description="the camera's latest scene with this plan's grasp drawn on it (PNG)")


class GantryView(BaseModel):
    """One gantry as the site sees it (``GET /v1/gantries``)."""

    gantry_id: str
    services: list[str] = Field(description="services alive now (liveliness tokens)")
    reachable: bool = Field(description="motion's HTTP API is known")
    state: str | None = Field(None, description="the gantry controller's state (Idle, Run, Hold, Alarm, …)")
    connected: bool | None = None
    homed: bool | None = None
    position_mm: dict[str, float] = Field(default_factory=dict)
    estopped: bool = False
    estop_reason: str | None = None
    state_age_s: float | None = Field(None, description="seconds since motion last reported its state")
    job_id: str | None = None
    job_status: JobStatus | None = None
    job_plants: int | None = None
    job_cycles_done: int | None = None
    current_plant: str | None = Field(None, description="the plant the running job works on next")
    model_version: str | None = None
    model_since: datetime | None = None
    last_plan: PlanView | None = None
    success_rate: float | None = Field(None, description="sampled / cycles over the last `success_window` cycles")
    success_window: int = Field(description="N: how many recent cycles the rate may cover")
    cycles_counted: int = Field(0, description="cycles behind `success_rate` (≤ N)")
    discovered_at: datetime


class GantryList(BaseModel):
    gantries: list[GantryView]
    at: datetime


class PlantView(BaseModel):
    plant_id: str
    x_m: float
    y_m: float
    last_outcome: str | None = None
    last_reason: str | None = None
    last_at: datetime | None = None


class BedView(BaseModel):
    gantry_id: str
    plants: list[PlantView]


class EstopRequestBody(BaseModel):
    reason: str = Field("operator e-stop (ops)", max_length=500)


class EstopOutcome(BaseModel):
    gantry_id: str
    zenoh_sent: bool = Field(description="the e-stop request was put on …/motion/estop")
    confirmed: bool = Field(description="motion answered that it is stopped")
    latency_ms: float = Field(description="from the request until motion's confirmation (or giving up)")
    motion_total_ms: float | None = Field(None, description="motion's own feed-hold + torque-off time")
    error: str | None = None


class EstopReply(BaseModel):
    results: list[EstopOutcome]
    all_confirmed: bool


class TrainerView(BaseModel):
    """The trainer's registry as the site sees it: models, champion history (releases), gate decisions."""

    reachable: bool
    url: str | None = None
    champion: int | None = None
    challenger: int | None = None
    champion_history: list[int] = Field(default_factory=list, description="every release, in order")
    models: list[dict[str, Any]] = Field(default_factory=list, description="the trainer's /v1/models entries")
    jobs: list[dict[str, Any]] = Field(default_factory=list, description="training jobs with their gate decisions")
    champion_changes: list[dict[str, Any]] = Field(
        default_factory=list, description="every release and rollback, with its time, reason, sequence and trainer")
    decisions: list[dict[str, Any]] = Field(
        default_factory=list, description="the registry's gate and release decisions (kept across trainer failovers)")
    store: str | None = Field(None, description="where the trainer keeps its registry: files or database")
    error: str | None = None
