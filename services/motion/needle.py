"""The microneedle interface: stroke to sampling depth, dwell, return."""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass

from shared.device import Device

__all__ = ["NeedleResult", "Needle"]


@dataclass(frozen=True)
class NeedleResult:
    depth_mm: float
    dwell_s: float
    duration_s: float
    command_ids: tuple[str, ...]


class Needle(Device):
    @abstractmethod
    def sample(self, depth_mm: float, dwell_s: float, *, timeout_s: float | None = None) -> NeedleResult:
        """Stroke to `depth_mm`, wait `dwell_s`, return to retracted; blocks until retracted."""

    @abstractmethod
    def retract(self, *, timeout_s: float | None = None) -> None: ...
