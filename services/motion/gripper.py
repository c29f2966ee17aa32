"""The gripper interface: open the fingers, close them and say whether a leaf is held.

`close_fingers` returns HELD when the fingers stalled short of closed at the current limit (a
leaf between them) and EMPTY when they closed fully, with the evidence either way. Finger methods
are named `open_fingers` / `close_fingers` because `close()` is the device lifecycle call every
device base shares. `torque_off` is the e-stop fast path.
"""

from __future__ import annotations

import enum
from abc import abstractmethod
from dataclasses import dataclass

from shared.device import Device

__all__ = ["GripOutcome", "GripperReading", "GripResult", "Gripper"]


class GripOutcome(enum.StrEnum):
    HELD = "held"
    EMPTY = "empty"


@dataclass(frozen=True)
class GripperReading:
    position_ticks: int
    current_ma: float
    moving: bool
    torque_on: bool
    hardware_error: int = 0


@dataclass(frozen=True)
class GripResult:
    """Outcome of a close, with the evidence it was decided on."""

    outcome: GripOutcome
    position_ticks: int
    current_ma: float
    goal_current_ma: float
    closed_position_ticks: int
    shortfall_ticks: int  # how far short of fully closed the fingers stopped
    duration_s: float

    @property
    def held(self) -> bool:
        return self.outcome == GripOutcome.HELD


class Gripper(Device):
    @abstractmethod
    def open_fingers(self, *, timeout_s: float | None = None) -> GripperReading: ...

    @abstractmethod
    def close_fingers(self, *, timeout_s: float | None = None) -> GripResult: ...

    @abstractmethod
    def torque_off(self) -> float:
        """Drop torque now (e-stop); returns the seconds it took. Latched until `enable_torque`."""

    @abstractmethod
    def enable_torque(self) -> None: ...

    @abstractmethod
    def read(self) -> GripperReading: ...

    def check_link(self) -> None:
        """Talk to the device once so that a lost port is noticed between commands
        (DeviceNotConnected, and `is_connected` false, when it is gone). The default has no
        link to check."""
        return None

    @abstractmethod
    def clear_fault(self) -> None:
        """Clear a latched hardware fault (reboot) and restore the operating configuration."""
