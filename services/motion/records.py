"""Sampling job and cycle records (CONTRACTS.md "Sampling jobs"), and a cycle as the wire's `GraspOutcome`.

Plain data shared by the job runner (which makes cycles), the job queue (which keeps jobs), the
job store (which persists them) and the HTTP schemas; it imports none of them.
"""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from typing import Literal

from pydantic import BaseModel, Field

from shared.messages import GraspOutcome, OutcomeKind

__all__ = ["JobStatus", "CycleOutcome", "FINISHED", "CycleRecord", "JobRecord", "outcome_message"]

JobStatus = Literal["queued", "running", "done", "failed", "cancelled"]
CycleOutcome = Literal["sampled", "empty", "no_target", "fault"]
FINISHED: frozenset[str] = frozenset({"done", "failed", "cancelled"})

_OUTCOME_KIND: dict[str, OutcomeKind] = {
    "sampled": "held",
    "empty": "empty",
    "no_target": "no_target",
    "fault": "fault",
}


class CycleRecord(BaseModel):
    """One plant's cycle; the first six fields are the contract's, the rest extend it."""

    plant_id: str
    outcome: CycleOutcome
    reason: str
    plan_id: str | None = None
    grasp_point_gantry_m: tuple[float, float, float] | None = None
    duration_s: float = 0.0
    cycle_id: str
    started_at: datetime
    grasp_cycle_s: float | None = Field(None, description="pre-grasp → retract, seconds")
    steps_s: dict[str, float] = Field(default_factory=dict)
    yaw_deg: float | None = None
    leaf_id: int | None = None
    gripper_position_ticks: int | None = None
    gripper_current_ma: float | None = None
    gripper_shortfall_ticks: int | None = None


class JobRecord(BaseModel):
    job_id: str
    status: JobStatus
    plants: list[str]
    cycles: list[CycleRecord] = Field(default_factory=list)
    reason: str | None = None
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None

    @property
    def finished(self) -> bool:
        return self.status in FINISHED


def outcome_message(gantry_id: str, cycle: CycleRecord) -> GraspOutcome:
    """The cycle as grasp's training signal: ``sampled`` on the record is ``held`` on the wire."""
    return GraspOutcome(
        outcome_id=uuid.uuid4().hex,
        plan_id=cycle.plan_id,
        cycle_id=cycle.cycle_id,
        gantry_id=gantry_id,
        plant_id=cycle.plant_id,
        outcome=_OUTCOME_KIND[cycle.outcome],
        reason=cycle.reason,
        gripper_position_ticks=cycle.gripper_position_ticks,
        gripper_current_ma=cycle.gripper_current_ma,
        grasp_point_gantry_m=cycle.grasp_point_gantry_m,
        duration_s=cycle.duration_s,
        at=datetime.now(UTC),
    )
