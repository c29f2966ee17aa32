"""Machine-coordinate targets and the workspace limits every motion is checked against.

Machine coordinates are what the controller moves: X Y Z (mm) of the wrist centre, A B C wrist
yaw / pitch / roll (degrees), U the needle stroke (mm). A target outside the limits is refused
with `UnsafeCommand` before anything is sent; it is never clipped.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, model_validator

from shared.errors import BadInput, UnsafeCommand

__all__ = ["AxisRange", "WorkspaceLimits", "MachinePose", "AXIS_FIELDS"]

# Axis letter → the WorkspaceLimits field that bounds it (units in the name).
AXIS_FIELDS: dict[str, str] = {
    "X": "x_mm",
    "Y": "y_mm",
    "Z": "z_mm",
    "A": "a_deg",
    "B": "b_deg",
    "C": "c_deg",
    "U": "u_mm",
}


class AxisRange(BaseModel):
    model_config = ConfigDict(frozen=True)

    min: float
    max: float

    @model_validator(mode="after")
    def _ordered(self) -> AxisRange:
        if not (math.isfinite(self.min) and math.isfinite(self.max)) or self.min > self.max:
            raise ValueError(f"axis range needs finite min <= max, got {self.min}..{self.max}")
        return self

    def contains(self, value: float) -> bool:
        return self.min <= value <= self.max


class WorkspaceLimits(BaseModel):
    """Soft limits in machine coordinates; defaults are the 3 m × 1.5 m bed."""

    model_config = ConfigDict(frozen=True)

    x_mm: AxisRange = AxisRange(min=0.0, max=3000.0)
    y_mm: AxisRange = AxisRange(min=0.0, max=1500.0)
    z_mm: AxisRange = AxisRange(min=0.0, max=500.0)
    a_deg: AxisRange = AxisRange(min=-180.0, max=180.0)
    b_deg: AxisRange = AxisRange(min=-90.0, max=90.0)
    c_deg: AxisRange = AxisRange(min=-180.0, max=180.0)
    u_mm: AxisRange = AxisRange(min=0.0, max=30.0)

    def range_for(self, axis: str) -> AxisRange:
        name = AXIS_FIELDS.get(axis.upper())
        if name is None:
            raise BadInput(f"unknown axis {axis!r}; axes are {''.join(AXIS_FIELDS)}")
        value: AxisRange = getattr(self, name)
        return value

    def violations(self, targets: Mapping[str, float]) -> list[str]:
        """Human-readable reasons, one per axis target outside its range (empty when all fit)."""
        problems = []
        for axis, value in targets.items():
            rng = self.range_for(axis)
            unit = AXIS_FIELDS[axis.upper()].rsplit("_", 1)[1]
            if not math.isfinite(value):
                problems.append(f"{axis.upper()}={value} is not a finite number")
            elif not rng.contains(value):
                problems.append(f"{axis.upper()}={value:.3f} {unit} outside {rng.min:g}..{rng.max:g} {unit}")
        return problems

    def check(self, targets: Mapping[str, float]) -> None:
        problems = self.violations(targets)
        if problems:
            raise UnsafeCommand("target outside workspace limits: " + "; ".join(problems))


@dataclass(frozen=True)
class MachinePose:
    """A full wrist pose in machine coordinates (the needle axis is moved separately)."""

    x_mm: float
    y_mm: float
    z_mm: float
    a_deg: float = 0.0
    b_deg: float = 0.0
    c_deg: float = 0.0

    def axes(self) -> dict[str, float]:
        return {
            "X": self.x_mm,
            "Y": self.y_mm,
            "Z": self.z_mm,
            "A": self.a_deg,
            "B": self.b_deg,
            "C": self.c_deg,
        }

    @classmethod
    def from_axes(cls, axes: Mapping[str, float]) -> MachinePose:
        return cls(
            axes["X"], axes["Y"], axes["Z"], axes.get("A", 0.0), axes.get("B", 0.0), axes.get("C", 0.0)
        )
