"""The one error root of LeafGrasp; every subclass carries its machine code and HTTP status.

Library code raises these; the HTTP edge maps them in one place (`shared.http`) and the CLI maps
`BadInput` to exit status 2.
"""

from __future__ import annotations

__all__ = [
    "LeafGraspError",
    "BadInput",
    "NotFound",
    "Conflict",
    "UnsafeCommand",
    "Unauthorized",
    "DeviceError",
    "DeviceNotConnected",
    "DeviceTimeout",
    "DependencyUnavailable",
    "ModelError",
]


class LeafGraspError(Exception):
    """Root of every error LeafGrasp raises on purpose."""

    code: str = "internal_error"
    http_status: int = 500

    def __init__(self, message: str, *, code: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code


class BadInput(LeafGraspError):
    """The caller sent something unusable (malformed file, wrong size, missing field)."""

    code = "bad_input"
    http_status = 422


class NotFound(LeafGraspError):
    code = "not_found"
    http_status = 404


class Conflict(LeafGraspError):
    """The request is well formed but the current state forbids it (e.g. a job already running)."""

    code = "conflict"
    http_status = 409


class UnsafeCommand(LeafGraspError):
    """A robot command that would be unsafe; refused before anything moves, never fixed up."""

    code = "unsafe_command"
    http_status = 409


class Unauthorized(LeafGraspError):
    code = "unauthorized"
    http_status = 401


class DeviceError(LeafGraspError):
    """A hardware controller reported a fault or answered outside its protocol."""

    code = "device_error"
    http_status = 503


class DeviceNotConnected(DeviceError):
    code = "device_not_connected"


class DeviceTimeout(DeviceError):
    code = "device_timeout"


class DependencyUnavailable(LeafGraspError):
    """Another service, the router or a store cannot be reached."""

    code = "dependency_unavailable"
    http_status = 503


class ModelError(LeafGraspError):
    """A model file is missing, malformed, unsigned or does not match its declared spec."""

    code = "model_error"
    http_status = 422
