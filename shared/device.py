"""The one lifecycle every hardware device shares: connect, close, is_connected, context manager.

Motion's gantry, gripper and needle and perception's stereo cameras all derive from `Device`, so
a service opens, checks and releases any of them the same way; `requires_connection` is the guard
a driver puts on calls that need an open device.
"""

from __future__ import annotations

import functools
from abc import ABC, abstractmethod
from collections.abc import Callable
from types import TracebackType
from typing import Any, Self, TypeVar, cast

from shared.errors import DeviceNotConnected

__all__ = ["Device", "requires_connection"]

F = TypeVar("F", bound=Callable[..., Any])


class Device(ABC):
    """A hardware device (or its simulator's client). Calls block on device or network I/O:
    async services run them in worker threads."""

    @abstractmethod
    def connect(self) -> None:
        """Open the device; DeviceNotConnected (or DeviceError) saying why when it cannot."""

    @abstractmethod
    def close(self) -> None:
        """Release the device (its port); idempotent, and never moves anything."""

    @property
    @abstractmethod
    def is_connected(self) -> bool: ...

    @property
    def device_label(self) -> str:
        """How errors and logs name this device (``DeviceNotConnected: <label> is not connected``)."""
        return type(self).__name__

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "connected" if self.is_connected else "disconnected"
        return f"<{type(self).__name__} {state}>"


def requires_connection(method: F) -> F:
    """Guard for a `Device` method: DeviceNotConnected unless the device is connected."""

    @functools.wraps(method)
    def guarded(self: Device, *args: Any, **kwargs: Any) -> Any:
        if not self.is_connected:
            raise DeviceNotConnected(f"{self.device_label} is not connected")
        return method(self, *args, **kwargs)

    return cast(F, guarded)
