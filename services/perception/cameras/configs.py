"""Configuration of each stereo camera driver (pydantic only: importing this loads no driver)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["CameraConfig", "FilesCameraConfig", "OpenCVCameraConfig", "SimCameraConfig"]


class SimCameraConfig(BaseModel):
    """The sim service's camera: ``GET <url>/v1/camera/stereo`` → wire StereoFrameInfo + PNGs."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    driver: Literal["sim"] = "sim"
    url: str = Field("http://127.0.0.1:8105", description="base URL of the sim service")
    connect_timeout_s: float = Field(2.0, gt=0)


class FilesCameraConfig(BaseModel):
    """Replays a `--scenes` folder (sub-folders with left.png, right.png, calib.json) in name order."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    driver: Literal["files"] = "files"
    folder: Path
    loop: bool = True


class OpenCVCameraConfig(BaseModel):
    """A UVC stereo camera: one device giving side-by-side frames (left half = left camera), or
    two devices (`right_device` set). The calibration file describes ONE camera's image."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    driver: Literal["opencv"] = "opencv"
    device: int | str = 0
    right_device: int | str | None = None
    calibration_path: Path
    width: int | None = Field(None, gt=0, description="requested capture width (the whole side-by-side frame)")
    height: int | None = Field(None, gt=0)
    fps: float | None = Field(None, gt=0)
    fourcc: str | None = Field(None, min_length=4, max_length=4, description="e.g. MJPG")
    max_consecutive_failures: int = Field(30, ge=1, description="failed reads before it counts as disconnected")


CameraConfig = Annotated[
    SimCameraConfig | FilesCameraConfig | OpenCVCameraConfig, Field(discriminator="driver")
]
