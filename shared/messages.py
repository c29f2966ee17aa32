"""Typed messages between the services (Zenoh payloads and HTTP bodies), beside scene.py and plan.py.

Each message model names its wire schema in `SCHEMA` (see `shared.wire`); arrays travel as raw
wire arrays next to the JSON header, never inside it.
"""

from __future__ import annotations

from datetime import datetime
from typing import ClassVar, Literal

from pydantic import BaseModel, Field

from shared.calibration import StereoCalibration
from shared.model_manifest import ModelManifest
from shared.scene import CameraPose

__all__ = [
    "StereoFrameInfo",
    "CaptureRequest",
    "PlanRequest",
    "OutcomeKind",
    "GraspOutcome",
    "MotionState",
    "EstopRequest",
    "EstopDeviceStatus",
    "EstopReport",
    "SampleRecord",
    "SampleBatch",
    "SampleAck",
    "ModelRelease",
    "ModelStatus",
    "ServiceEndpoint",
]


class StereoFrameInfo(BaseModel):
    """Header of `…/perception/frame`; arrays `left_bgr`, `right_bgr` (uint8 H×W×3, PNG-encoded on the wire)."""

    SCHEMA: ClassVar[str] = "leafgrasp.frame/1"

    frame_id: str
    cycle_id: str | None = None
    plant_id: str | None = None
    captured_at: datetime
    calibration: StereoCalibration
    camera_pose: CameraPose | None = None


class CaptureRequest(BaseModel):
    """Payload of the `…/perception/capture` query: capture now, perceive, publish the scene on
    `…/perception/scene`; the reply is the scene's header only (`shared.scene.SceneInfo`, no maps)."""

    SCHEMA: ClassVar[str] = "leafgrasp.capture/1"

    cycle_id: str
    plant_id: str | None = None
    camera_pose: CameraPose | None = None


class PlanRequest(BaseModel):
    """Ask grasp for the plan of one published scene, named by the capture reply's header (grasp
    plans every published scene; this waits for that plan)."""

    SCHEMA: ClassVar[str] = "leafgrasp.plan_request/2"

    scene_id: str
    cycle_id: str
    plant_id: str | None = None


OutcomeKind = Literal["held", "empty", "fault", "no_target"]


class GraspOutcome(BaseModel):
    """Published by motion on `…/motion/outcome` after a cycle; joined to the logged sample by plan_id."""

    SCHEMA: ClassVar[str] = "leafgrasp.outcome/1"

    outcome_id: str
    plan_id: str | None
    cycle_id: str
    gantry_id: str
    plant_id: str | None = None
    outcome: OutcomeKind
    reason: str | None = None
    gripper_position_ticks: int | None = None
    gripper_current_ma: float | None = None
    grasp_point_gantry_m: tuple[float, float, float] | None = None
    duration_s: float = 0.0
    at: datetime


class MotionState(BaseModel):
    """Published by motion on `…/motion/state` at 5–10 Hz."""

    SCHEMA: ClassVar[str] = "leafgrasp.motion_state/1"

    gantry_id: str
    connected: bool
    homed: bool
    state: str
    position_mm: dict[str, float] = Field(default_factory=dict)
    status_age_s: float | None = None
    estopped: bool = False
    job_id: str | None = None
    at: datetime


class EstopRequest(BaseModel):
    SCHEMA: ClassVar[str] = "leafgrasp.estop/1"

    reason: str
    source: str = "zenoh"


class EstopDeviceStatus(BaseModel):
    device: str
    ok: bool
    action: str
    elapsed_ms: float
    error: str | None = None


class EstopReport(BaseModel):
    """Published by motion on `…/motion/estop/result` after every e-stop, whatever its source:
    the latch is set (`estopped`) and what each device did."""

    SCHEMA: ClassVar[str] = "leafgrasp.estop_report/1"

    gantry_id: str
    reason: str
    source: str
    estopped: bool
    devices: list[EstopDeviceStatus] = Field(default_factory=list)
    errors: list[str] = Field(default_factory=list)
    total_ms: float
    job_id: str | None = None
    at: datetime


class SampleRecord(BaseModel):
    """One logged grasp candidate (its 9×32×32 patch travels as wire array `patches[i]`)."""

    sample_id: str = Field(description="stable: <gantry>/<plan_id>/<candidate index>")
    cursor: int = Field(description="monotonically increasing position in the gantry's sample log")
    gantry_id: str
    plan_id: str
    scene_id: str
    candidate_index: int
    chosen: bool
    geometric: float
    cnn: float | None = None
    outcome: OutcomeKind | None = Field(None, description="joined from the GraspOutcome of the plan")
    label: int | None = Field(None, description="1 held, 0 empty; None while unlabelled or for faults")
    valid_depth_fraction: float = 1.0
    created_at: datetime
    # Older grasp services send no version: their patches were score maps version 1.
    maps_version: int = Field(1, ge=1, description="score maps version of the patch (shared.patch_spec)")
    # Issue 11 (sample log schema 3; older services send none of these):
    validated: bool | None = Field(None, description="passed pre-grasp validation (None: not checked)")
    propensity: float | None = Field(None, description="probability the plan's policy had of executing it")
    reason: str | None = Field(None, description="the outcome's reason (the physics' rule in simulation)")
    # Sample log schema 4: the plant the plan was for (the trainer splits by it; None from older
    # services or when neither the scene nor the outcome named one: the trainer uses scene_id).
    plant_id: str | None = Field(None, description="the plant the plan was for (splits are per plant)")


class SampleBatch(BaseModel):
    """Reply of `…/grasp/samples?after=<cursor>;limit=<n>`; array `patches` [N, 9, 32, 32] float32."""

    SCHEMA: ClassVar[str] = "leafgrasp.sample_batch/1"

    gantry_id: str
    samples: list[SampleRecord]
    next_cursor: int
    more: bool


class SampleAck(BaseModel):
    """Trainer → grasp: samples up to this cursor are stored in the site dataset and may be pruned."""

    SCHEMA: ClassVar[str] = "leafgrasp.sample_ack/1"

    gantry_id: str
    up_to_cursor: int


class ModelRelease(BaseModel):
    """`leafgrasp/site/models/graspcnn`: a signed envelope; the ONNX bytes travel as array `model`.

    The Ed25519 signature covers the envelope (`shared.signing.release_envelope`): the manifest
    exactly as sent, the weights' sha256 and the release `sequence`, which the trainer raises
    with every release. A gantry serves only a sequence above the highest it has seen, so an old
    signed release offered again is refused; a rollback is a new release (higher sequence)
    pointing at older weights.
    """

    SCHEMA: ClassVar[str] = "leafgrasp.model_release/2"

    version: str
    sequence: int = Field(ge=1)
    manifest_json: str
    weights_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    signature_hex: str
    key_id: str
    released_at: datetime

    def manifest(self) -> ModelManifest:
        return ModelManifest.model_validate_json(self.manifest_json)


class ModelStatus(BaseModel):
    """Published by grasp on `…/grasp/model`: what it serves, since when, and what it refused."""

    SCHEMA: ClassVar[str] = "leafgrasp.model_status/1"

    gantry_id: str
    version: str | None
    since: datetime
    previous_version: str | None = None
    last_rejected: str | None = None
    last_rejection_reason: str | None = None


class ServiceEndpoint(BaseModel):
    """Reply of `…/<service>/http`: where a service's HTTP API is, so that a site-wide client (the
    ops service) finds every gantry's APIs from liveliness alone, with no list of ports to keep."""

    SCHEMA: ClassVar[str] = "leafgrasp.service_endpoint/1"

    service: str
    gantry_id: str | None
    http_url: str
