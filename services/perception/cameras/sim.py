"""The sim service's camera over HTTP: ``GET /v1/camera/stereo`` returns one wire message,
a StereoFrameInfo header plus PNG images ``left_bgr`` / ``right_bgr`` (rectified, as rendered)."""

from __future__ import annotations

import logging

import httpx
import numpy as np

from services.perception.cameras.camera import StereoCamera, StereoFrame
from services.perception.cameras.configs import SimCameraConfig
from shared.calibration import StereoCalibration
from shared.errors import BadInput, DeviceError, DeviceNotConnected, DeviceTimeout
from shared.messages import StereoFrameInfo
from shared.wire import decode

__all__ = ["FRAME_PATH", "SimStereoCamera"]

log = logging.getLogger(__name__)

FRAME_PATH = "/v1/camera/stereo"
_PROBE_PATH = "/healthz"


class SimStereoCamera(StereoCamera):
    """A client of the sim's camera endpoint. `transport` lets tests swap the network out."""

    driver = "sim"

    def __init__(self, config: SimCameraConfig, *, transport: httpx.BaseTransport | None = None) -> None:
        super().__init__()
        self.config = config
        self._transport = transport
        self._client: httpx.Client | None = None
        self._connected = False
        self._calibration: StereoCalibration | None = None

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def calibration(self) -> StereoCalibration | None:
        return self._calibration

    def connect(self) -> None:
        if self._client is None:
            self._client = httpx.Client(base_url=self.config.url, transport=self._transport)
        try:
            response = self._client.get(_PROBE_PATH, timeout=self.config.connect_timeout_s)
        except httpx.HTTPError as exc:
            raise DeviceNotConnected(f"sim camera at {self.config.url} is not reachable: {exc}") from exc
        if response.status_code != 200:
            raise DeviceNotConnected(f"sim camera at {self.config.url}: {_PROBE_PATH} answered {response.status_code}")
        self._connected = True
        log.info("sim camera connected at %s", self.config.url)

    def close(self) -> None:
        self._connected = False
        client, self._client = self._client, None
        if client is not None:
            client.close()

    def _grab(self, timeout_s: float) -> StereoFrame:
        assert self._client is not None
        try:
            response = self._client.get(FRAME_PATH, timeout=timeout_s)
        except httpx.TimeoutException as exc:
            raise DeviceTimeout(f"sim camera sent no frame within {timeout_s:g} s") from exc
        except httpx.HTTPError as exc:
            # The sim went away: a reconnect (the service's watchdog) must succeed first.
            self._connected = False
            raise DeviceNotConnected(f"sim camera at {self.config.url} failed: {exc}") from exc
        if response.status_code != 200:
            raise DeviceError(f"sim camera answered {response.status_code}: {_error_message(response)}")
        stamp, mono = self._stamp()
        try:
            info, images = decode(response.content, StereoFrameInfo)
        except BadInput as exc:
            raise DeviceError(f"sim camera sent a malformed frame: {exc.message}") from exc
        left, right = images.get("left_bgr"), images.get("right_bgr")
        cal = info.calibration
        for name, img in (("left_bgr", left), ("right_bgr", right)):
            if img is None or img.dtype != np.uint8 or img.shape != (cal.height, cal.width, 3):
                got = "nothing" if img is None else f"{img.dtype} {img.shape}"
                raise DeviceError(f"sim frame {name} is {got}, expected uint8 {(cal.height, cal.width, 3)}")
        assert left is not None and right is not None
        self._calibration = cal
        # The sim's capture time is the truth for the image; our monotonic stamp is for ages.
        return StereoFrame(
            left_bgr=left,
            right_bgr=right,
            calibration=cal,
            captured_at=info.captured_at or stamp,
            monotonic_s=mono,
            frame_id=info.frame_id,
            camera_pose=info.camera_pose,
            plant_id=info.plant_id,
            source="sim",
        )


def _error_message(response: httpx.Response) -> str:
    try:
        body = response.json()
        return str(body["error"]["message"])
    except (ValueError, KeyError, TypeError):
        return response.text[:200]
