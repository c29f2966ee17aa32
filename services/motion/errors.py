"""Motion-specific errors, all under the project's one error root (`shared.errors`)."""

from __future__ import annotations

from shared.errors import DeviceError, UnsafeCommand

__all__ = [
    "GrblAlarm",
    "GrblCommandError",
    "ControllerReset",
    "MotionHeld",
    "DynamixelStatusError",
    "GripperFault",
    "GripperOverload",
    "LeaseExpired",
]


class GrblAlarm(DeviceError):
    """The gantry controller raised ``ALARM:N``; motion stopped and the machine needs recovery."""

    code = "gantry_alarm"

    def __init__(self, alarm_code: int, text: str) -> None:
        super().__init__(f"ALARM:{alarm_code} {text}")
        self.alarm_code = alarm_code


class GrblCommandError(DeviceError):
    """The controller answered a line with ``error:N`` (the line was not executed)."""

    code = "gantry_command_error"

    def __init__(self, error_code: int, text: str, *, command_id: str, line: str) -> None:
        super().__init__(f"error:{error_code} {text} (command {command_id}: {line!r})")
        self.error_code = error_code
        self.command_id = command_id
        self.line = line


class ControllerReset(DeviceError):
    """The controller restarted (banner seen); queued motion is gone and homing is lost."""

    code = "gantry_reset"


class MotionHeld(DeviceError):
    """Motion is in feed hold (e-stop, lease expiry, operator); it never resumes by itself."""

    code = "motion_held"


class DynamixelStatusError(DeviceError):
    """A servo answered with a nonzero error number in its status packet."""

    code = "dynamixel_status_error"

    def __init__(self, dxl_id: int, error_number: int, text: str) -> None:
        super().__init__(f"Dynamixel id {dxl_id}: {text}")
        self.dxl_id = dxl_id
        self.error_number = error_number


class GripperFault(DeviceError):
    code = "gripper_fault"


class GripperOverload(GripperFault):
    """The servo latched an overload (Hardware Error Status bit 5); clear with a reboot."""

    code = "gripper_overload"


class LeaseExpired(UnsafeCommand):
    """The heartbeat lease was not renewed in time; motion was held and must not auto-resume."""

    code = "lease_expired"
