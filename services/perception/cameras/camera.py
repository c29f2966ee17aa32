"""The one abstract base of a stereo camera, and the rectified frame every driver delivers.

The lifecycle (connect / close / is_connected, context manager, the connection guard) is the
`shared.device.Device` every hardware device shares; this adds grabbing frames.
"""

from __future__ import annotations

import time
import uuid
from abc import abstractmethod
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import ClassVar

import numpy as np

from shared.calibration import Rectifier, StereoCalibration
from shared.device import Device, requires_connection
from shared.errors import DeviceError
from shared.scene import CameraPose

__all__ = ["StereoCamera", "StereoFrame", "rectify_pair"]


@dataclass(frozen=True, slots=True)
class StereoFrame:
    """A synchronized, rectified stereo pair (BGR uint8) with the calibration that describes it.

    `captured_at` is wall-clock UTC; `monotonic_s` is ``time.monotonic()`` at capture (ages).
    """

    left_bgr: np.ndarray
    right_bgr: np.ndarray
    calibration: StereoCalibration
    captured_at: datetime
    monotonic_s: float
    frame_id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    camera_pose: CameraPose | None = None
    plant_id: str | None = None  # what a simulated camera says it sees (a check on bed layouts)
    source: str | None = None

    def age_s(self, now_monotonic_s: float | None = None) -> float:
        now = time.monotonic() if now_monotonic_s is None else now_monotonic_s
        return max(0.0, now - self.monotonic_s)


def rectify_pair(
    left: np.ndarray, right: np.ndarray, calibration: StereoCalibration | Rectifier
) -> tuple[np.ndarray, np.ndarray, StereoCalibration]:
    """The pair as the LEFT rectified camera sees it (CONTRACTS.md), and its rectified calibration.

    DeviceError when the images do not have the calibrated size: a driver delivering another
    resolution than it was calibrated for would give silently wrong depth.
    """
    calib = calibration.calibration if isinstance(calibration, Rectifier) else calibration
    want = (calib.height, calib.width)
    if left.shape[:2] != want or right.shape[:2] != want:
        raise DeviceError(
            f"camera delivers {left.shape[1]}x{left.shape[0]} / {right.shape[1]}x{right.shape[0]} images, "
            f"the calibration is for {calib.width}x{calib.height}"
        )
    if isinstance(calibration, Rectifier):
        left, right = calibration.rectify(left, right)
    return left, right, calib


class StereoCamera(Device):
    """A stereo camera: the device lifecycle and `grab`.

    Every call blocks (device or network I/O): the service runs them in a worker thread.
    """

    driver: ClassVar[str]

    def __init__(self) -> None:
        self._last_frame_at: float | None = None
        self.frames = 0

    @property
    def device_label(self) -> str:
        return f"{self.driver} camera"

    @property
    @abstractmethod
    def calibration(self) -> StereoCalibration | None:
        """The rectified calibration of the frames, once known."""

    @abstractmethod
    def _grab(self, timeout_s: float) -> StereoFrame: ...

    @requires_connection
    def grab(self, timeout_s: float = 2.0) -> StereoFrame:
        """The next stereo pair, within `timeout_s` (DeviceTimeout otherwise)."""
        frame = self._grab(timeout_s)
        self._last_frame_at = frame.monotonic_s
        self.frames += 1
        return frame

    @property
    def last_frame_age_s(self) -> float | None:
        """Seconds since the last frame `grab` returned (None before the first)."""
        at = self._last_frame_at
        return None if at is None else max(0.0, time.monotonic() - at)

    @staticmethod
    def _stamp() -> tuple[datetime, float]:
        return datetime.now(UTC), time.monotonic()
