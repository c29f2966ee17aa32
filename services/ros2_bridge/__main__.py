"""``python -m services.ros2_bridge``: one gantry's ROS 2 bridge (``LEAFGRASP_ROS2_BRIDGE_*`` settings)."""

from __future__ import annotations

import sys

from services.ros2_bridge.app import create_app
from services.ros2_bridge.settings import Ros2BridgeSettings
from shared.entrypoint import run_service

__all__ = ["main"]


def main() -> int:
    return run_service("ros2_bridge", Ros2BridgeSettings, create_app)


if __name__ == "__main__":
    sys.exit(main())
