"""Settings of the perception service (pydantic-settings), and the camera/pipeline configs built from them."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

from services.perception.cameras.configs import FilesCameraConfig, OpenCVCameraConfig, SimCameraConfig
from services.perception.depth import DepthConfig
from services.perception.leaf_depth_fill import LeafDepthFillConfig
from services.perception.pipeline import PerceptionConfig
from services.perception.segmentation import SegmentationConfig
from shared.settings import ServiceSettings

__all__ = ["PerceptionSettings"]


class PerceptionSettings(ServiceSettings):
    """The perception service's settings, from the environment.

    Shared (``LEAFGRASP_PERCEPTION_<NAME>`` first, else ``LEAFGRASP_<NAME>``): ``GANTRY_ID``,
    ``ZENOH_CONNECT``, ``HTTP_HOST``, ``HTTP_PORT`` (default 8101), ``API_TOKEN``,
    ``ENVIRONMENT``, ``LOG_JSON``, ``LOG_LEVEL``, ``THREADS``, ``DATA_DIR``.

    Own (``LEAFGRASP_PERCEPTION_<NAME>``):

    - ``CAMERA``: ``sim`` (default), ``files`` or ``opencv``;
    - ``SIM_URL``: the sim service's base URL (default ``http://127.0.0.1:8105``);
    - ``SCENES_DIR``: the folder the ``files`` camera replays; ``LOOP``: start over at the end (default true);
    - ``OPENCV_DEVICE`` (default 0), ``OPENCV_RIGHT_DEVICE`` (two-device rigs), ``OPENCV_WIDTH``,
      ``OPENCV_HEIGHT``, ``OPENCV_FPS``, ``OPENCV_FOURCC``; ``CALIBRATION``: the calibration file
      of the ``opencv`` camera (CONTRACTS.md format, one camera's image size);
    - ``GRAB_TIMEOUT_S``: the least a capture waits for a frame (default 5 s); the wait is learned:
      ``BUDGET_HEADROOM`` (3) × the p95 of recent grab times, at most ``GRAB_TIMEOUT_MAX_S`` (120 s),
      and ``GRAB_TIMEOUT_INITIAL_S`` (30 s) before the first frame was timed;
    - ``DEPTH_BACKEND`` (``sgbm``/``raft_onnx``), ``RAFT_MODEL``, ``SEGMENTATION_BACKEND``
      (``classical``/``learned``/``yolo_onnx``), ``YOLO_MODEL``;
    - ``PUBLISH_FRAMES``: publish each captured pair on ``…/perception/frame`` (default true);
    - ``MAX_UPLOAD_BYTES``: largest image file ``POST /v1/perceive`` accepts (default 32 MiB);
    - ``MAX_UPLOAD_PIXELS``: largest image (width × height) it accepts (default 16 Mpx).
    """

    model_config = SettingsConfigDict(env_prefix="LEAFGRASP_PERCEPTION_", extra="ignore", validate_default=True)

    http_port: int = Field(default=8101, ge=0, le=65535)
    camera: Literal["sim", "files", "opencv"] = "sim"
    sim_url: str = "http://127.0.0.1:8105"
    scenes_dir: Path | None = None
    loop: bool = True
    opencv_device: int | str = 0
    opencv_right_device: int | str | None = None
    opencv_width: int | None = Field(default=None, gt=0)
    opencv_height: int | None = Field(default=None, gt=0)
    opencv_fps: float | None = Field(default=None, gt=0)
    opencv_fourcc: str | None = Field(default=None, min_length=4, max_length=4)
    calibration: Path | None = None
    grab_timeout_s: float = Field(default=5.0, gt=0, le=120, description="floor of the learned frame budget")
    grab_timeout_initial_s: float = Field(default=30.0, gt=0, le=600, description="frame budget before any grab was timed")
    grab_timeout_max_s: float = Field(default=120.0, gt=0, le=600, description="ceiling of the learned frame budget")
    budget_headroom: float = Field(default=3.0, ge=1.0, le=20.0, description="learned budget = headroom x p95")
    depth_backend: Literal["sgbm", "raft_onnx"] = "sgbm"
    raft_model: Path | None = None
    segmentation_backend: Literal["classical", "cascade", "learned", "yolo_onnx"] = "cascade"
    yolo_model: Path | None = None
    fill_depth: bool = Field(default=False, description="fill each leaf's stereo holes from its fitted surface")
    publish_frames: bool = True
    max_upload_bytes: int = Field(default=32 * 1024 * 1024, ge=1024)
    max_upload_pixels: int = Field(default=16 * 1024 * 1024, ge=64 * 64)

    @field_validator("opencv_device", "opencv_right_device", mode="before")
    @classmethod
    def _device_index(cls, value: object) -> object:
        # From the environment everything is a string; "0" means /dev/video0's index, not a file.
        return int(value) if isinstance(value, str) and value.strip().isdigit() else value

    @model_validator(mode="after")
    def _camera_needs(self) -> PerceptionSettings:
        if self.camera == "files" and self.scenes_dir is None:
            raise ValueError("camera 'files' needs LEAFGRASP_PERCEPTION_SCENES_DIR")
        if self.camera == "opencv" and self.calibration is None:
            raise ValueError("camera 'opencv' needs LEAFGRASP_PERCEPTION_CALIBRATION (a calibration file)")
        return self

    def camera_config(self) -> SimCameraConfig | FilesCameraConfig | OpenCVCameraConfig:
        if self.camera == "files":
            assert self.scenes_dir is not None
            return FilesCameraConfig(folder=self.scenes_dir, loop=self.loop)
        if self.camera == "opencv":
            assert self.calibration is not None
            return OpenCVCameraConfig(
                device=self.opencv_device,
                right_device=self.opencv_right_device,
                calibration_path=self.calibration,
                width=self.opencv_width,
                height=self.opencv_height,
                fps=self.opencv_fps,
                fourcc=self.opencv_fourcc,
            )
        return SimCameraConfig(url=self.sim_url)

    def perception_config(self) -> PerceptionConfig:
        depth = DepthConfig(backend=self.depth_backend, raft_model_path=self.raft_model, threads=self.threads)
        seg = SegmentationConfig(
            backend=self.segmentation_backend, yolo_model_path=self.yolo_model, threads=self.threads
        )
        return PerceptionConfig(depth=depth, segmentation=seg, fill=LeafDepthFillConfig(enabled=self.fill_depth))
