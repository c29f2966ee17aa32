"""Build the device drivers a configuration names; a driver module is imported only when chosen."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from services.motion.gantry import GantryController
from services.motion.gripper import Gripper
from services.motion.needle import Needle
from shared.errors import BadInput

__all__ = ["GANTRY_KINDS", "GRIPPER_KINDS", "NEEDLE_KINDS", "make_gantry", "make_gripper", "make_needle"]

GANTRY_KINDS = ("grbl",)
GRIPPER_KINDS = ("dynamixel",)
NEEDLE_KINDS = ("grbl-axis",)


def make_gantry(kind: str, settings: Mapping[str, Any]) -> GantryController:
    if kind == "grbl":
        from services.motion.grbl_driver import GrblConfig, GrblDriver

        return GrblDriver(GrblConfig.model_validate(dict(settings)))
    raise BadInput(f"unknown gantry driver {kind!r}; known: {', '.join(GANTRY_KINDS)}")


def make_gripper(kind: str, settings: Mapping[str, Any]) -> Gripper:
    if kind == "dynamixel":
        from services.motion.dynamixel_gripper import DynamixelGripper, DynamixelGripperConfig

        return DynamixelGripper(DynamixelGripperConfig.model_validate(dict(settings)))
    raise BadInput(f"unknown gripper driver {kind!r}; known: {', '.join(GRIPPER_KINDS)}")


def make_needle(kind: str, gantry: GantryController, settings: Mapping[str, Any] | None = None) -> Needle:
    if kind == "grbl-axis":
        from services.motion.grbl_driver import GrblDriver
        from services.motion.grbl_needle import GrblNeedle, GrblNeedleConfig

        if not isinstance(gantry, GrblDriver):
            raise BadInput("the grbl-axis needle needs the grbl gantry driver")
        return GrblNeedle(gantry, GrblNeedleConfig.model_validate(dict(settings or {})))
    raise BadInput(f"unknown needle driver {kind!r}; known: {', '.join(NEEDLE_KINDS)}")
