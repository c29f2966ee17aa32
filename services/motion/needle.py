"""The microneedle interface: stroke to sampling depth, dwell, return."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from types import TracebackType

__all__ = ["NeedleResult", "Needle"]


@dataclass(frozen=True)
class NeedleResult:
    depth_mm: float
    dwell_s: float
    duration_s: float
    command_ids: tuple[str, ...]


class Needle(ABC):
    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @property
    @abstractmethod
    def is_connected(self) -> bool: ...

    def __enter__(self) -> Needle:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @abstractmethod
    def sample(self, depth_mm: float, dwell_s: float, *, timeout_s: float | None = None) -> NeedleResult:
        """Stroke to `depth_mm`, wait `dwell_s`, return to retracted; blocks until retracted."""

    @abstractmethod
    def retract(self, *, timeout_s: float | None = None) -> None: ...
