"""The needle as the gantry controller's U axis: one stroke, a controller-side dwell, the return.

The dwell is a G4 on the controller, so its length does not depend on host timing and it sits in
the same queue as the stroke (a feed hold or reset stops the whole sequence).
"""

from __future__ import annotations

import logging
import math
import time

from pydantic import BaseModel, ConfigDict, Field

from services.motion.grbl_driver import GrblDriver
from services.motion.needle import Needle, NeedleResult
from shared.errors import BadInput, DeviceNotConnected

__all__ = ["GrblNeedleConfig", "GrblNeedle"]

log = logging.getLogger(__name__)


class GrblNeedleConfig(BaseModel):
    model_config = ConfigDict(frozen=True)

    axis: str = "U"
    retracted_mm: float = 0.0
    max_depth_mm: float = Field(default=20.0, gt=0)
    stroke_feed_mm_per_min: float = Field(default=600.0, gt=0)
    return_feed_mm_per_min: float = Field(default=1200.0, gt=0)
    max_dwell_s: float = Field(default=10.0, gt=0)
    timeout_s: float = Field(default=30.0, gt=0)


class GrblNeedle(Needle):
    """Shares the gantry driver's port; `connect` / `close` do not open or close it."""

    def __init__(self, gantry: GrblDriver, config: GrblNeedleConfig | None = None) -> None:
        self.gantry = gantry
        self.config = config or GrblNeedleConfig()

    @property
    def is_connected(self) -> bool:
        return self.gantry.is_connected

    def connect(self) -> None:
        if not self.gantry.is_connected:
            raise DeviceNotConnected("needle axis needs the gantry controller connected")

    def close(self) -> None:
        """Nothing to release: the gantry driver owns the port."""

    def sample(self, depth_mm: float, dwell_s: float, *, timeout_s: float | None = None) -> NeedleResult:
        cfg = self.config
        if not (math.isfinite(depth_mm) and 0 < depth_mm <= cfg.max_depth_mm):
            raise BadInput(f"needle depth must be in (0, {cfg.max_depth_mm}] mm, got {depth_mm}")
        if not (math.isfinite(dwell_s) and 0 <= dwell_s <= cfg.max_dwell_s):
            raise BadInput(f"needle dwell must be in [0, {cfg.max_dwell_s}] s, got {dwell_s}")
        started = time.monotonic()
        timeout = timeout_s or cfg.timeout_s
        target = cfg.retracted_mm + depth_mm
        # Limits are checked by the driver before anything is sent (UnsafeCommand).
        stroke = self.gantry.move_to(
            {cfg.axis: target}, feed_mm_per_min=cfg.stroke_feed_mm_per_min, wait=False
        )
        dwell = self.gantry.dwell(dwell_s)
        back = self.gantry.move_to(
            {cfg.axis: cfg.retracted_mm},
            feed_mm_per_min=cfg.return_feed_mm_per_min,
            wait=True,
            timeout_s=timeout,
        )
        result = NeedleResult(
            depth_mm,
            dwell_s,
            time.monotonic() - started,
            (stroke.command_id, dwell.command_id, back.command_id),
        )
        log.info("needle sample: %.2f mm, dwell %.2f s, %.2f s total", depth_mm, dwell_s, result.duration_s)
        return result

    def retract(self, *, timeout_s: float | None = None) -> None:
        cfg = self.config
        self.gantry.move_to(
            {cfg.axis: cfg.retracted_mm},
            feed_mm_per_min=cfg.return_feed_mm_per_min,
            wait=True,
            timeout_s=timeout_s or cfg.timeout_s,
        )
