"""Build the device drivers the motion settings name, each from its driver's own typed config;
a driver module is imported only when chosen, so loading one driver never loads the others."""

from __future__ import annotations

from services.motion.config import MotionSettings
from services.motion.gantry import GantryController
from services.motion.gripper import Gripper
from services.motion.needle import Needle
from shared.errors import BadInput

__all__ = ["make_gantry", "make_gripper", "make_needle"]


def make_gantry(settings: MotionSettings) -> GantryController:
    if settings.gantry_driver == "grbl":
        from services.motion.grbl_driver import GrblConfig, GrblDriver

        return GrblDriver(
            GrblConfig(
                port=settings.resolved_gantry_port(),
                baudrate=settings.gantry_baudrate,
                limits=settings.limits(),
                max_feed_mm_per_min=settings.max_feed_mm_per_min,
                banner_wait_s=settings.gantry_banner_wait_s,
                command_timeout_s=settings.gantry_command_timeout_s,
                homing_timeout_s=settings.home_timeout_s,
                reconnect_backoff_initial_s=settings.gantry_reconnect_backoff_initial_s,
                reconnect_backoff_max_s=settings.gantry_reconnect_backoff_max_s,
                max_queued_travel_mm=settings.gantry_max_queued_travel_mm,
                max_segment_mm=settings.gantry_max_segment_mm,
            )
        )
    raise BadInput(f"unknown gantry driver {settings.gantry_driver!r}")


def make_gripper(settings: MotionSettings) -> Gripper:
    if settings.gripper_driver == "dynamixel":
        from services.motion.dynamixel_gripper import DynamixelGripper, DynamixelGripperConfig

        return DynamixelGripper(
            DynamixelGripperConfig(
                port=settings.resolved_gripper_port(),
                baudrate=settings.gripper_baudrate,
                dxl_id=settings.gripper_id,
                open_position_ticks=settings.gripper_open_ticks,
                closed_position_ticks=settings.gripper_closed_ticks,
                goal_current_ma=settings.gripper_goal_current_ma,
                reply_timeout_s=settings.gripper_reply_timeout_s,
            )
        )
    raise BadInput(f"unknown gripper driver {settings.gripper_driver!r}")


def make_needle(settings: MotionSettings, gantry: GantryController) -> Needle:
    """The needle rides on `gantry` (the grbl-axis needle is the controller's U axis)."""
    if settings.needle_driver == "grbl-axis":
        from services.motion.grbl_driver import GrblDriver
        from services.motion.grbl_needle import GrblNeedle, GrblNeedleConfig

        if not isinstance(gantry, GrblDriver):
            raise BadInput("the grbl-axis needle needs the grbl gantry driver")
        return GrblNeedle(gantry, GrblNeedleConfig())
    raise BadInput(f"unknown needle driver {settings.needle_driver!r}")
