"""A UVC stereo camera through OpenCV: one device with side-by-side frames, or two devices.

A named daemon thread reads the device(s) as fast as they deliver and keeps only the latest
pair, under a lock with a condition that wakes waiters on each new pair. `grab` returns the
next pair after the call (within a timeout); `read_latest` returns the newest pair if it is no
older than a given age. Two devices are read with ``grab()`` on both, then ``retrieve()`` on
both, so that the two exposures are as close together as the driver allows.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from datetime import datetime
from typing import Protocol

import cv2
import numpy as np

from services.perception.cameras.camera import StereoCamera, StereoFrame, rectify_pair
from services.perception.cameras.configs import OpenCVCameraConfig
from shared.calibration import Rectifier, StereoCalibration, load_calibration
from shared.device import requires_connection
from shared.errors import BadInput, DeviceError, DeviceNotConnected, DeviceTimeout

__all__ = ["CaptureFactory", "OpenCVStereoCamera", "VideoCaptureLike"]

log = logging.getLogger(__name__)


class VideoCaptureLike(Protocol):
    """The part of ``cv2.VideoCapture`` this driver uses (tests pass a subclass of it)."""

    def isOpened(self) -> bool: ...  # noqa: N802 - OpenCV's names
    def read(self) -> tuple[bool, np.ndarray | None]: ...
    def grab(self) -> bool: ...
    def retrieve(self) -> tuple[bool, np.ndarray | None]: ...
    def set(self, prop_id: int, value: float) -> bool: ...
    def release(self) -> None: ...


CaptureFactory = Callable[[int | str], VideoCaptureLike]


def _open_capture(device: int | str) -> VideoCaptureLike:
    return cv2.VideoCapture(device)  # type: ignore[return-value]


_RawPair = tuple[np.ndarray, np.ndarray, datetime, float]


class OpenCVStereoCamera(StereoCamera):
    driver = "opencv"

    def __init__(self, config: OpenCVCameraConfig, *, capture_factory: CaptureFactory = _open_capture) -> None:
        super().__init__()
        self.config = config
        self._factory = capture_factory
        self._caps: list[VideoCaptureLike] = []
        self._calib_source: StereoCalibration | Rectifier | None = None
        self._calibration: StereoCalibration | None = None
        self._cond = threading.Condition(threading.Lock())
        self._latest: _RawPair | None = None
        self._seq = 0
        self._failures = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.dropped_reads = 0

    # ---------------------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        thread = self._thread
        return (
            thread is not None
            and thread.is_alive()
            and not self._stop.is_set()
            and self._failures < self.config.max_consecutive_failures
        )

    @property
    def calibration(self) -> StereoCalibration | None:
        return self._calibration

    def connect(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        try:
            source = load_calibration(self.config.calibration_path)
        except BadInput as exc:
            raise DeviceError(f"opencv camera: {exc.message}") from exc
        self._calib_source = source
        self._calibration = source.calibration if isinstance(source, Rectifier) else source
        devices = [self.config.device] + ([self.config.right_device] if self.config.right_device is not None else [])
        caps: list[VideoCaptureLike] = []
        try:
            for device in devices:
                cap = self._factory(device)
                caps.append(cap)
                if not cap.isOpened():
                    raise DeviceNotConnected(f"opencv camera: device {device!r} cannot be opened")
                self._configure(cap)
        except Exception:
            for cap in caps:
                cap.release()
            raise
        self._caps = caps
        self._failures = 0
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"opencv camera {self.config.device}", daemon=True)
        self._thread.start()
        log.info("opencv camera on %s started (%s)", devices, "two devices" if len(caps) == 2 else "side by side")

    def _configure(self, cap: VideoCaptureLike) -> None:
        c = self.config
        if c.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, float(cv2.VideoWriter.fourcc(*c.fourcc)))
        if c.width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, float(c.width))
        if c.height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, float(c.height))
        if c.fps:
            cap.set(cv2.CAP_PROP_FPS, float(c.fps))
        # Keep the driver's own queue short: the newest frame is what a capture wants.
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1.0)

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
        for cap in self._caps:
            cap.release()
        self._caps = []

    # ---------------------------------------------------------------------------------------
    # Reader thread

    def _read_pair(self) -> tuple[np.ndarray, np.ndarray] | None:
        if len(self._caps) == 2:
            left_cap, right_cap = self._caps
            if not (left_cap.grab() and right_cap.grab()):
                return None
            ok_l, left = left_cap.retrieve()
            ok_r, right = right_cap.retrieve()
            if not (ok_l and ok_r) or left is None or right is None:
                return None
            return left, right
        ok, frame = self._caps[0].read()
        if not ok or frame is None or frame.ndim < 2 or frame.shape[1] < 2 or frame.shape[1] % 2:
            return None
        half = frame.shape[1] // 2
        return frame[:, :half], frame[:, half:]

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                pair = self._read_pair()
            except cv2.error as exc:
                log.warning("opencv camera read failed: %s", exc)
                pair = None
            if pair is None:
                self._failures += 1
                self.dropped_reads += 1
                if self._failures == 1 or self._failures % 100 == 0:
                    log.warning("opencv camera: %d consecutive failed reads", self._failures)
                # Back off a little so a dead device does not spin a core.
                self._stop.wait(min(0.005 * self._failures, 0.2))
                continue
            stamp, mono = self._stamp()
            with self._cond:
                self._latest = (pair[0], pair[1], stamp, mono)
                self._seq += 1
                self._failures = 0
                self._cond.notify_all()

    # ---------------------------------------------------------------------------------------
    # Readers

    def _grab(self, timeout_s: float) -> StereoFrame:
        with self._cond:
            seq0 = self._seq
            ok = self._cond.wait_for(lambda: self._seq > seq0 or self._stop.is_set(), timeout=timeout_s)
            latest = self._latest
        if self._stop.is_set():
            raise DeviceNotConnected("opencv camera was closed")
        if not ok or latest is None:
            raise DeviceTimeout(f"opencv camera delivered no frame within {timeout_s:g} s")
        return self._frame(latest)

    @requires_connection
    def read_latest(self, max_age_s: float) -> StereoFrame:
        """The newest pair if it is at most `max_age_s` old (DeviceTimeout otherwise); no waiting."""
        with self._cond:
            latest = self._latest
        if latest is None:
            raise DeviceTimeout("opencv camera has delivered no frame yet")
        age = max(0.0, self._stamp()[1] - latest[3])
        if age > max_age_s:
            raise DeviceTimeout(f"opencv camera's latest frame is {age:.3f} s old (max {max_age_s:g} s)")
        frame = self._frame(latest)
        self._last_frame_at = frame.monotonic_s
        self.frames += 1
        return frame

    def _frame(self, raw: _RawPair) -> StereoFrame:
        left, right, stamp, mono = raw
        assert self._calib_source is not None
        left, right = _bgr(left), _bgr(right)
        left, right, calib = rectify_pair(left, right, self._calib_source)
        return StereoFrame(np.ascontiguousarray(left), np.ascontiguousarray(right), calib, stamp, mono,
                           source=f"opencv:{self.config.device}")


def _bgr(img: np.ndarray) -> np.ndarray:
    if img.dtype != np.uint8:
        raise DeviceError(f"opencv camera delivers {img.dtype} images, not 8-bit")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img
