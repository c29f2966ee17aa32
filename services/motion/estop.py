"""Software e-stop: stop the gantry (feed hold + jog cancel, a soft reset while homing), then
gripper torque off, timed per device.

Every device is tried whatever happened to the one before it, and whatever it raises (a pulled
cable surfaces from pyserial as `termios.error`, not an OSError): nothing escapes
`emergency_stop`, and each device's result is reported. The caller latches before calling. This
is the software path only: the hardware e-stop chain cuts power independently of it.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from services.motion.gantry import GantryController
from services.motion.gripper import Gripper
from shared.errors import LeafGraspError

__all__ = ["DeviceStop", "EstopReport", "emergency_stop"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DeviceStop:
    """What one device's stop did: `action` when it was sent, `error` when it failed."""

    device: str  # "gantry" | "gripper"
    ok: bool
    action: str  # e.g. "feed hold + jog cancel", "soft reset (homing)", "torque off", "not attempted"
    elapsed_s: float  # since the e-stop began, when this device's call returned
    error: str | None = None


@dataclass(frozen=True)
class EstopReport:
    devices: tuple[DeviceStop, ...]
    total_s: float

    @property
    def errors(self) -> tuple[str, ...]:
        return tuple(f"{d.device}: {d.error}" for d in self.devices if d.error is not None)

    @property
    def ok(self) -> bool:
        return all(d.ok for d in self.devices)

    def device(self, name: str) -> DeviceStop | None:
        return next((d for d in self.devices if d.device == name), None)

    @property
    def gantry_s(self) -> float | None:
        d = self.device("gantry")
        return None if d is None else d.elapsed_s

    @property
    def gripper_s(self) -> float | None:
        d = self.device("gripper")
        return None if d is None else d.elapsed_s


def _describe(exc: BaseException) -> str:
    if isinstance(exc, LeafGraspError):
        return exc.message
    return f"{type(exc).__name__}: {exc}"


def emergency_stop(gantry: GantryController | None, gripper: Gripper | None) -> EstopReport:
    """Stop every device; never raises (each failure is in the report)."""
    started = time.perf_counter()
    results: list[DeviceStop] = []
    if gantry is not None:
        try:
            action = gantry.stop()
            results.append(DeviceStop("gantry", True, action, time.perf_counter() - started))
        except Exception as exc:  # an e-stop goes on to the next device whatever this one raised
            log.error("e-stop: gantry stop failed: %s", _describe(exc))
            results.append(DeviceStop("gantry", False, "stop failed", time.perf_counter() - started, _describe(exc)))
    if gripper is not None:
        try:
            gripper.torque_off()
            results.append(DeviceStop("gripper", True, "torque off", time.perf_counter() - started))
        except Exception as exc:  # as above: report it, never abandon the stop
            log.error("e-stop: gripper torque off failed: %s", _describe(exc))
            results.append(
                DeviceStop("gripper", False, "torque off failed", time.perf_counter() - started, _describe(exc))
            )
    report = EstopReport(tuple(results), time.perf_counter() - started)
    log.warning(
        "e-stop: %.1f ms total; %s",
        report.total_s * 1000,
        "; ".join(f"{d.device} {d.action}" + ("" if d.ok else f" ({d.error})") for d in results) or "no devices",
    )
    return report
