"""Motion service configuration (``LEAFGRASP_MOTION_*``).

The settings name the geometry files; the geometry itself (calibration, bed layout, limits) is
`shared.machine`, which the sim's digital twin reads too.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import SettingsConfigDict

from shared.machine.bed import Bed, grid_bed, load_bed
from shared.machine.kinematics import DEFAULT_IMAGING_HEIGHT_M, MotionCalibration, default_motion_calibration
from shared.machine.limits import WorkspaceLimits
from shared.settings import ServiceSettings

__all__ = ["MotionSettings"]


class MotionSettings(ServiceSettings):
    """Every field is read from ``LEAFGRASP_MOTION_<FIELD>`` (shared ones also from ``LEAFGRASP_<FIELD>``).

    Motion is on Zenoh (e-stop requests, state, outcome delivery, liveliness) whenever the shared
    ``zenoh_connect`` is non-empty, whatever the plan source; an empty one keeps it off Zenoh.
    """

    model_config = SettingsConfigDict(env_prefix="LEAFGRASP_MOTION_", extra="ignore", validate_default=True)

    http_port: int = Field(default=8103, ge=0, le=65535)

    # devices
    gantry_driver: Literal["grbl"] = "grbl"
    gantry_port: str | None = Field(None, description="default: <data_dir>/sim/gantry (the sim's link)")
    gantry_baudrate: int = 115200
    gantry_banner_wait_s: float = Field(1.5, ge=0)
    gantry_command_timeout_s: float = Field(5.0, gt=0)
    gripper_driver: Literal["dynamixel"] = "dynamixel"
    gripper_port: str | None = Field(None, description="default: <data_dir>/sim/gripper (the sim's link)")
    gripper_baudrate: int = 57600
    gripper_id: int = Field(1, ge=0, le=252)
    gripper_open_ticks: int = 2900
    gripper_closed_ticks: int = 1100
    gripper_goal_current_ma: float = Field(250.0, gt=0)
    gripper_reply_timeout_s: float = Field(0.05, gt=0, description="Dynamixel status packet wait")
    needle_driver: Literal["grbl-axis"] = "grbl-axis"
    connect_attempts: int = Field(
        20, ge=1, description="failed connects logged as warnings; it keeps trying (the sim may start later)"
    )
    gantry_reconnect_backoff_initial_s: float = Field(0.1, gt=0, description="after a lost gantry port; doubles")
    gantry_reconnect_backoff_max_s: float = Field(2.0, gt=0, description="cap of that delay; it never gives up")
    gantry_max_queued_travel_mm: float = Field(
        240.0, gt=0, description="most travel the controller may have queued: what it still runs if motion dies "
        "(grbl has no host watchdog); the reasoning is at GrblConfig.max_queued_travel_mm"
    )
    gantry_max_segment_mm: float = Field(60.0, gt=0, description="long moves are sent as lines of at most this")
    connect_retry_s: float = Field(0.5, gt=0, description="first reconnect delay; doubles per failure")
    connect_retry_max_s: float = Field(5.0, gt=0, description="reconnect delay cap; retries never stop")
    gripper_link_check_s: float = Field(
        1.0, gt=0, description="PING the gripper this often between jobs so a pulled cable is noticed"
    )
    device_watch_period_s: float = Field(0.1, gt=0, description="how often the device watch looks")

    # geometry
    calibration_file: Path | None = Field(None, description="MotionCalibration JSON; default: the sim's")
    bed_file: Path | None = Field(None, description="Bed JSON (as GET /v1/bed); default: 2 x 4 grid on 3 x 1.5 m")
    imaging_height_m: float = Field(DEFAULT_IMAGING_HEIGHT_M, gt=0, description="camera above the pot's soil surface when imaging")
    approach_height_m: float = Field(0.08, gt=0, description="pre-grasp above the grasp point")
    envelope_xy_radius_m: float = Field(
        0.35, gt=0, description="a plan's grasp point lies at most this far (horizontally) from its plant's pot centre"
    )
    envelope_min_height_m: float = Field(-0.02, description="… and at least this high above the pot's soil")
    envelope_max_height_m: float = Field(0.5, gt=0, description="… and at most this high above the pot's soil")
    grasp_depth_m: float = Field(
        0.006, ge=0, description="fingertips go this far below the planned point so the leaf sits in the slot"
    )

    # feeds (mm/min)
    travel_feed_mm_per_min: float = Field(15000.0, gt=0)
    approach_feed_mm_per_min: float = Field(6000.0, gt=0)
    descent_feed_mm_per_min: float = Field(2000.0, gt=0)
    retract_feed_mm_per_min: float = Field(4000.0, gt=0)
    jog_max_feed_mm_per_min: float = Field(6000.0, gt=0)
    max_feed_mm_per_min: float = Field(20000.0, gt=0)

    # sampling
    needle_depth_mm: float = Field(3.0, gt=0)
    needle_dwell_s: float = Field(0.3, ge=0)
    max_held_shortfall_ticks: int = Field(
        200, gt=0, description="a stall further from closed than this is not a leaf (a stem?)"
    )

    # safety and jobs
    lease_period_s: float = Field(
        20.0, gt=0, description="device steps must show progress within this; a plan wait gets the plan source's budget if longer"
    )
    home_timeout_s: float = Field(120.0, gt=0)
    plan_source: Literal["zenoh", "none"] = Field(
        "zenoh",
        description="'zenoh': perception and grasp over Zenoh; 'none': no planner, jobs fail (unless the "
        "caller hands the service a PlanSource object: tests, the in-process site layer)",
    )
    capture_timeout_s: float = Field(
        15.0, gt=0, description="least wait of a plan source's capture step (Zenoh: perception/capture); learned above it"
    )
    capture_timeout_max_s: float = Field(120.0, gt=0, description="ceiling of the learned capture wait")
    plan_timeout_s: float = Field(
        10.0, gt=0, description="least wait of a plan source's planning step (Zenoh: grasp/plan_request); learned above it"
    )
    plan_timeout_max_s: float = Field(60.0, gt=0, description="ceiling of the learned planning wait")
    delivery_timeout_s: float = Field(
        5.0, gt=0, description="least wait for grasp to confirm one outcome (Zenoh: grasp/outcome); learned above it"
    )
    delivery_timeout_max_s: float = Field(60.0, gt=0, description="ceiling of the learned outcome-delivery wait")
    budget_headroom: float = Field(3.0, ge=1.0, le=20.0, description="a learned wait is headroom x p95 of recent ones")
    plan_attempts: int = Field(3, ge=1, le=10, description="tries per cycle for a failed capture or plan, with backoff")
    retry_backoff_s: float = Field(0.5, ge=0, description="wait before the second try; doubles for each one after")
    events_ring: int = Field(1000, ge=10, description="server-sent events kept for Last-Event-ID resume")
    state_event_period_s: float = Field(0.0, ge=0, description="periodic 'state' events (0: only on changes)")

    @model_validator(mode="after")
    def _zenoh_plan_source_needs_zenoh(self) -> MotionSettings:
        if self.plan_source == "zenoh" and not self.uses_zenoh:
            raise ValueError("plan_source 'zenoh' needs zenoh_connect (a router endpoint); use plan_source 'none'")
        return self

    @property
    def uses_zenoh(self) -> bool:
        return bool(self.zenoh_connect.strip())

    def resolved_gantry_port(self) -> str:
        return self.gantry_port or str(self.data_dir / "sim" / "gantry")

    def resolved_gripper_port(self) -> str:
        return self.gripper_port or str(self.data_dir / "sim" / "gripper")

    def motion_dir(self) -> Path:
        return self.data_dir / "motion"

    def calibration(self) -> MotionCalibration:
        if self.calibration_file is None:
            return default_motion_calibration()
        return MotionCalibration.load(self.calibration_file)

    def bed(self) -> Bed:
        return grid_bed() if self.bed_file is None else load_bed(self.bed_file)

    def limits(self) -> WorkspaceLimits:
        return WorkspaceLimits()
