"""Sim service configuration (``LEAFGRASP_SIM_*``): the bed, the emulators' links, rendering."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.sim.scenes import DEFAULT_CALIBRATION
from shared.calibration import StereoCalibration, load_calibration
from shared.errors import BadInput
from shared.machine.bed import Bed, grid_bed, load_bed
from shared.machine.kinematics import DEFAULT_IMAGING_HEIGHT_M, MotionCalibration, default_motion_calibration
from shared.settings import ServiceSettings

__all__ = ["SimSettings"]


class SimSettings(ServiceSettings):
    """Every field is read from ``LEAFGRASP_SIM_<FIELD>`` (shared ones also from ``LEAFGRASP_<FIELD>``)."""

    model_config = SettingsConfigDict(env_prefix="LEAFGRASP_SIM_", extra="ignore", validate_default=True)

    http_port: int = Field(default=8105, ge=0, le=65535)

    # the emulators' serial ports, as stable symlinks (default: <data_dir>/sim/gantry, …/gripper)
    gantry_link: Path | None = None
    gripper_link: Path | None = None
    homing_duration_s: float = Field(0.5, ge=0)
    gantry_max_rate_mm_per_min: float = Field(30000.0, gt=0)
    gripper_id: int = Field(1, ge=0, le=252)
    gripper_speed_ticks_per_s: float | None = Field(None, gt=0, description="default: the servo's velocity limit")

    # the bed
    bed_seed: int = 0
    difficulty: Literal["easy", "medium", "hard", "mixed"] = "mixed"
    bed_file: Path | None = Field(None, description="Bed JSON (as motion's GET /v1/bed); default: 2 x 4 grid")
    motion_calibration_file: Path | None = Field(None, description="the gantry's MotionCalibration JSON")

    # the camera
    stereo_calibration_file: Path | None = None
    render_scale: float = Field(1.0, gt=0, le=1.0, description="render at this share of the calibration's size")
    read_ahead: bool = Field(True, description="render the views a job is about to capture in a low-priority worker "
                                               "process (the bed's first plant at start, after a reset and on homing; "
                                               "the next plant after each view; a move's end at a plant's imaging "
                                               "station), so its captures find them ready")
    imaging_height_m: float | None = Field(
        DEFAULT_IMAGING_HEIGHT_M, gt=0, description="camera above the soil where jobs image from (motion's imaging_height_m): where the "
                               "read-ahead expects views before it has seen one; none: no guess")

    def resolved_gantry_link(self) -> Path:
        return self.gantry_link or self.data_dir / "sim" / "gantry"

    def resolved_gripper_link(self) -> Path:
        return self.gripper_link or self.data_dir / "sim" / "gripper"

    def bed(self) -> Bed:
        return grid_bed() if self.bed_file is None else load_bed(self.bed_file)

    def motion_calibration(self) -> MotionCalibration:
        if self.motion_calibration_file is None:
            return default_motion_calibration()
        return MotionCalibration.load(self.motion_calibration_file)

    def stereo_calibration(self) -> StereoCalibration:
        base = DEFAULT_CALIBRATION
        if self.stereo_calibration_file is not None:
            loaded = load_calibration(self.stereo_calibration_file)
            if not isinstance(loaded, StereoCalibration):
                raise BadInput("the sim renders rectified pairs: give a rectified calibration file")
            base = loaded
        return base if self.render_scale == 1.0 else base.scaled(self.render_scale)
