"""GraspPlan: the plan result of CONTRACTS.md, as published by grasp and consumed by motion and users."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import BaseModel, Field

__all__ = ["GraspScores", "Grasp", "LeafSummary", "Candidate", "GraspPlan", "PlanStatus", "Mode"]

PlanStatus = Literal["ok", "no_target", "error"]
Mode = Literal["hybrid", "geometric", "neural", "static"]


class GraspScores(BaseModel):
    geometric: float
    cnn: float | None = None
    cnn_confidence: float | None = None
    cnn_weight: float = 0.0


class Grasp(BaseModel):
    pixel: tuple[float, float] = Field(description="(u, v) in the left rectified image")
    point_m: tuple[float, float, float] = Field(description="camera frame, metres")
    approach: tuple[float, float, float] = Field(description="unit approach direction, camera frame")
    score: float
    scores: GraspScores
    leaf_axis_rad: float = Field(0.0, description="image angle of the leaf's midrib axis at the grasp")
    point_raw_m: tuple[float, float, float] | None = Field(None, description="before temporal smoothing")


class LeafSummary(BaseModel):
    id: int
    score: float
    centroid_m: tuple[float, float, float]
    area_cm2: float
    pixels: int
    touches_border: bool
    clutter: float = 0.0
    distance: float = 0.0
    visibility: float = 0.0


class Candidate(BaseModel):
    pixel: tuple[int, int]
    geometric: float
    cnn: float | None = None
    confidence: float | None = None
    weight: float = 0.0
    score: float
    rejected: str | None = Field(None, description="why pre-grasp validation refused it")
    validated: bool | None = Field(None, description="passed every pre-grasp check (None: not checked)")


class GraspPlan(BaseModel):
    SCHEMA: ClassVar[str] = "leafgrasp.plan/1"

    scene: str
    plan_id: str = ""
    cycle_id: str | None = None
    plant_id: str | None = None
    status: PlanStatus
    reason: str | None = None
    error: str | None = None
    leaf_id: int | None = None
    grasp: Grasp | None = None
    leaves: list[LeafSummary] = Field(default_factory=list)
    pareto_front: list[int] = Field(default_factory=list)
    candidates: list[Candidate] = Field(default_factory=list)
    mode: str = "hybrid"
    decided_by: str | None = Field(None, description="hybrid | geometric | neural | static | geometric_fallback")
    choice: str | None = Field(None, description="greedy | exploit | explore: how the executed candidate was "
                               "picked among the validated top-k (services/grasp/exploration.py)")
    propensity: float | None = Field(None, description="probability the executed candidate had of being chosen")
    model_version: str | None = None
    vertical: str | None = Field(None, description=(
        "where the descent direction came from: pose (the gantry's reported camera pose), ground_plane "
        "(estimated from the soil/tray/bench plane; no pose) or camera_axis (neither; margins widened)"))
    timing_ms: dict[str, float] = Field(default_factory=dict)
