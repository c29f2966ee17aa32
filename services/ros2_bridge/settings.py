"""The bridge's settings (``LEAFGRASP_ROS2_BRIDGE_*``, shared ones from ``LEAFGRASP_*``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from shared.machine.kinematics import MotionCalibration, default_motion_calibration
from shared.settings import ServiceSettings

__all__ = ["Ros2BridgeSettings"]


class Ros2BridgeSettings(ServiceSettings):
    """- ``DOMAIN``: the ROS 2 domain id (``ROS_DOMAIN_ID`` of the ROS nodes that should see the gantry);
    - ``NODE_NAME``: the bridge's node, in namespace ``/<gantry id>``;
    - ``MOTION_CALIBRATION_FILE``: motion's calibration (camera → tool → gantry) for TF; default the sim's;
    - ``IMAGES``: publish the left image and depth (the bulk of the bytes; default true).
    """

    model_config = SettingsConfigDict(env_prefix="LEAFGRASP_ROS2_BRIDGE_")

    http_port: int = Field(default=8106, ge=0, le=65535)
    domain: int = Field(default=0, ge=0, le=232)
    node_name: str = Field(default="leafgrasp_bridge", pattern=r"^[A-Za-z][A-Za-z0-9_]*$")
    motion_calibration_file: Path | None = None
    images: bool = True

    def motion_calibration(self) -> MotionCalibration:
        if self.motion_calibration_file is None:
            return default_motion_calibration()
        return MotionCalibration.load(self.motion_calibration_file)
