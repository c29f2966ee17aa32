"""Perception's frame wait is learned from the camera's grab times: a slow spell (a frame timing
out) raises it for the next try, and it is stated in `GET /v1/camera`'s status."""

from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from services.perception.cameras.camera import StereoCamera, StereoFrame
from services.perception.service import PerceptionService
from services.perception.settings import PerceptionSettings
from shared.calibration import StereoCalibration
from shared.errors import DeviceTimeout

CALIB = StereoCalibration(width=64, height=48, fx=60.0, fy=60.0, cx=31.5, cy=23.5, baseline_m=0.08)


class SlowCamera(StereoCamera):
    """A camera whose frames take `frame_s` (a loaded machine's sim camera), honouring the wait it is given."""

    driver = "slow"

    def __init__(self, frame_s: float) -> None:
        super().__init__()
        self.frame_s = frame_s
        self.waits: list[float] = []
        self._connected = False
        self._never = threading.Event()

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def calibration(self) -> StereoCalibration:
        return CALIB

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def _grab(self, timeout_s: float) -> StereoFrame:
        self.waits.append(timeout_s)
        # The device's own time: the frame is ready after frame_s, or the wait runs out first.
        if self._never.wait(min(self.frame_s, timeout_s)) or self.frame_s > timeout_s:
            raise DeviceTimeout(f"slow camera sent no frame within {timeout_s:g} s")
        stamp, mono = self._stamp()
        img = np.zeros((CALIB.height, CALIB.width, 3), np.uint8)
        return StereoFrame(img, img.copy(), CALIB, stamp, mono)


def test_the_frame_wait_follows_the_camera_and_a_timeout_raises_it_for_the_next_try() -> None:
    settings = PerceptionSettings(grab_timeout_s=0.1, grab_timeout_initial_s=5.0, budget_headroom=3.0, zenoh_connect="")
    camera = SlowCamera(frame_s=0.2)
    camera.connect()
    service = PerceptionService(settings, CollectorRegistry(), camera=camera)

    async def scenario() -> None:
        loop = asyncio.get_running_loop()
        await service._grab(loop)  # before any frame was timed: the initial budget
        assert camera.waits[-1] == pytest.approx(5.0)
        learned = service.frame_budget.timeout_s
        took = service.frame_budget.recent_quantile_s()
        assert took is not None and took >= 0.2 and learned == pytest.approx(3.0 * took)  # 3 x what the frame took
        camera.frame_s = 2.0 * learned  # the machine got much busier
        with pytest.raises(DeviceTimeout):
            await service._grab(loop)
        assert service.frame_budget.timeout_s > 2.0 * learned  # the timeout's wait counted
        await service._grab(loop)  # and the next try waits long enough
        status = service.camera_status()
        assert status.frame_budget_s == pytest.approx(service.frame_budget.timeout_s, abs=1e-3)
        assert status.frame_budget is not None and "camera frame budget" in status.frame_budget

    try:
        asyncio.run(scenario())
    finally:
        service._camera_pool.shutdown(wait=True)
        service._perceive_pool.shutdown(wait=True)
