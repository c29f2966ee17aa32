"""The motion service's HTTP bodies (CONTRACTS.md "Sampling jobs" and "HTTP APIs"), requests and replies.

`MotionStatus` is also what the Zenoh node publishes, as `shared.messages.MotionState`.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import BaseModel, Field, field_validator

from services.motion.records import JobRecord, JobStatus
from shared.messages import MotionState

__all__ = [
    "AXES",
    "Latch",
    "EstopDeviceResult",
    "EstopResult",
    "DeadLetterInfo",
    "OutboxStatus",
    "JogResult",
    "MotionStatus",
    "JobCreate",
    "JobAccepted",
    "JobList",
    "JogRequest",
    "EstopBody",
]

AXES = "XYZABCU"


class Latch(BaseModel):
    """Why motion is stopped until `POST /v1/reset`."""

    kind: Literal["estop", "lease_expired"]
    reason: str
    source: str
    at: datetime


class EstopDeviceResult(BaseModel):
    """One device's part of an e-stop."""

    device: str = Field(description="gantry | gripper")
    ok: bool
    action: str = Field(description="what was sent: feed hold + jog cancel, soft reset (homing), torque off, …")
    elapsed_ms: float = Field(description="since the e-stop began, when this device's stop returned")
    error: str | None = None


class EstopResult(BaseModel):
    """The service is latched (`estopped` true) before any device is tried, whatever they do."""

    estopped: bool = True
    reason: str
    gantry_ms: float | None = Field(None, description="until the gantry's stop bytes were written")
    gripper_ms: float | None = Field(None, description="until torque off was written and answered")
    total_ms: float
    devices: list[EstopDeviceResult] = Field(default_factory=list, description="each device's result")
    errors: list[str] = Field(default_factory=list)
    job_id: str | None = Field(None, description="the job this e-stop failed, if one was running")


class JogResult(BaseModel):
    command_id: str
    target_mm: dict[str, float]


class MotionStatus(BaseModel):
    """``GET /v1/state``."""

    gantry_id: str
    connected: bool
    homed: bool
    state: str
    substate: int | None = None
    position_mm: dict[str, float] = Field(default_factory=dict)
    status_age_s: float | None = None
    alarm_code: int | None = None
    estopped: bool
    latch: Latch | None = None
    gripper_connected: bool
    job_id: str | None = None
    queued_jobs: int = 0
    plan_source: str | None = None
    at: datetime

    def to_message(self) -> MotionState:
        return MotionState(
            gantry_id=self.gantry_id,
            connected=self.connected,
            homed=self.homed,
            state=self.state,
            position_mm=self.position_mm,
            status_age_s=self.status_age_s,
            estopped=self.estopped,
            job_id=self.job_id,
            at=self.at,
        )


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


class DeadLetterInfo(BaseModel):
    outcome_id: str
    refusals: int = Field(description="error replies grasp gave this outcome")
    last_error: str | None = None
    dead_at: datetime | None = None


class OutboxStatus(BaseModel):
    """``GET /v1/outbox``: what still waits for grasp; null counts when Zenoh is not configured."""

    enabled: bool
    writable: bool = Field(True, description="false while outcomes wait in memory: the disk refused them")
    last_write_error: str | None = None
    pending: int = 0
    dead: int = 0
    unwritten: int = 0
    delivered_since_start: int = 0
    dead_letters: list[DeadLetterInfo] = Field(default_factory=list)
