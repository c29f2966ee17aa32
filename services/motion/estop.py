"""Software e-stop: feed hold + jog cancel on the gantry, then gripper torque off, timed.

Each device is stopped even if another fails; failures are reported, never swallowed. This is
the software path only: the hardware e-stop chain cuts power independently of it.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from services.motion.gantry import GantryController
from services.motion.gripper import Gripper
from shared.errors import DeviceError

__all__ = ["EstopReport", "emergency_stop"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EstopReport:
    gantry_s: float | None  # seconds until feed hold + jog cancel were written (None: no gantry)
    gripper_s: float | None  # seconds until torque off was written and answered
    total_s: float
    errors: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.errors


def emergency_stop(gantry: GantryController | None, gripper: Gripper | None) -> EstopReport:
    started = time.perf_counter()
    errors: list[str] = []
    gantry_s = gripper_s = None
    if gantry is not None:
        try:
            gantry.stop()
        except DeviceError as exc:
            errors.append(f"gantry: {exc}")
        gantry_s = time.perf_counter() - started
    if gripper is not None:
        try:
            gripper.torque_off()
        except DeviceError as exc:
            errors.append(f"gripper: {exc}")
        gripper_s = time.perf_counter() - started
    report = EstopReport(gantry_s, gripper_s, time.perf_counter() - started, tuple(errors))
    log.warning("e-stop: %.1f ms total, errors: %s", report.total_s * 1000, "; ".join(errors) or "none")
    return report
